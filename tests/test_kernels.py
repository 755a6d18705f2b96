"""Taichi kernels against the NumPy reference, patch test, reproducibility, DR against Newton."""
from dataclasses import replace

import numpy as np
import pytest

from fuzzy_mtled.taichi_kernels import reference
from fuzzy_mtled.taichi_kernels.neohookean import first_piola_kirchhoff, strain_energy_density
from fuzzy_mtled.taichi_kernels.relax import SolveSettings, solve
from fuzzy_mtled.taichi_kernels.system import build_system
from tests.models import block_model, face_loading


def test_stress_is_the_derivative_of_the_energy():
    rng = np.random.default_rng(0)
    for d in (2, 3):
        F = np.eye(d)[None] + 0.2 * rng.standard_normal((5, d, d))
        mu, kappa = np.full(5, 1000.0), np.full(5, 5e4)
        P = first_piola_kirchhoff(F, mu, kappa)
        h = 1e-6
        for a in range(d):
            for b in range(d):
                E = np.zeros((d, d))
                E[a, b] = h
                dU = (strain_energy_density(F + E, mu, kappa) - strain_energy_density(F - E, mu, kappa)) / (2 * h)
                np.testing.assert_allclose(P[:, a, b], dU, rtol=1e-6, atol=1e-6)


def test_j_minus_two_thirds_is_pow_to_rounding(taichi_f64):
    """The kernels' J^(-2/3) (Newton near J = 1, pow elsewhere) against NumPy's power, across both branches
    and their boundary |J - 1| = JM23_NEWTON, to a few ulps."""
    import taichi as ti
    from fuzzy_mtled.taichi_kernels.physics import JM23_NEWTON, j_minus_two_thirds

    x = np.concatenate([np.linspace(-JM23_NEWTON, JM23_NEWTON, 2001), np.linspace(-0.7, 2.0, 1001),
                        JM23_NEWTON * np.array([-1 - 1e-15, -1 + 1e-15, 1 - 1e-15, 1 + 1e-15]), [0.0, 1e-300, -1e-17]])
    out = np.zeros_like(x)

    @ti.kernel
    def evaluate(xs: ti.types.ndarray(), r: ti.types.ndarray()):
        for i in range(xs.shape[0]):
            r[i] = j_minus_two_thirds(1.0 + xs[i], xs[i])

    evaluate(x, out)
    np.testing.assert_allclose(out, (1.0 + x) ** (-2.0 / 3.0), rtol=8 * np.finfo(float).eps, atol=0)


@pytest.mark.parametrize("shape, partial, chunks", [((9, 7, 0), False, None), pytest.param((6, 5, 4), False, None, marks=pytest.mark.slow),
                                                    ((9, 7, 0), True, None), pytest.param((6, 5, 4), True, None, marks=pytest.mark.slow),
                                                    ((9, 7, 0), False, 3), pytest.param((6, 5, 4), False, 3, marks=pytest.mark.slow),
                                                    ((9, 7, 0), False, 0), ((6, 5, 4), False, 0), ((9, 7, 0), False, "parallel"),
                                                    pytest.param((6, 5, 4), False, "parallel", marks=pytest.mark.slow)])
def test_taichi_step_matches_numpy_reference(taichi_f64, shape, partial, chunks):
    """One step, kernel against NumPy, under a nodal body force; ``partial``: loaded nodes prescribe only some components (rollers);
    ``chunks``: the force pass's assembly (None: this model's default, one serial chunk, its steps run by the
    fused kernel ``_steps``; 3: three chunks in
    parallel, as a large model on the CPU; 0: the GPU's gather pass and closing loop; "parallel": every loop a large model
    runs in parallel does so, the contact blocks included)."""
    from fuzzy_mtled.taichi_kernels.solver import TLEDSolver

    m = block_model(shape=shape, loading=face_loading({"shape": shape}, {(0, 1): [0.5] + [0.0] * (len(shape) - (shape[2] == 0) - 1)}))
    comp = np.random.default_rng(3).random(m.nodes.shape) < 0.6 if partial else None
    s = build_system(m, components=comp)
    rng = np.random.default_rng(5)
    u_prev = 0.05 * rng.standard_normal(m.nodes.shape)
    u = u_prev + 0.01 * rng.standard_normal(m.nodes.shape)
    # a nodal body force as large as the internal forces (a gravity stage's dead load)
    s = replace(s, body=0.3 * np.abs(reference.internal_forces(s, u)[0]).max() * rng.standard_normal(m.nodes.shape))
    kw = {"serial_pairs": 0} if chunks == "parallel" else {"force_chunks": chunks}
    sol = TLEDSolver(s, 10, **kw)
    assert chunks != "parallel" or not (sol.serial_contact or sol.serial_volume)
    if chunks == 0:
        sol.on_cpu = False  # the GPU's loops as well (read when the kernels compile, at the first step)
    sol.set_state(u_prev, u)
    sol.step(0.95, 0.3 * s.dt**2, 0.7)
    ref, f_ref, _, _ = reference.relaxation_step(s, u_prev, u, 0.95, 0.3 * s.dt**2, 0.7)
    np.testing.assert_allclose(sol.displacement(), ref, rtol=0, atol=1e-12 * np.abs(ref).max())
    np.testing.assert_allclose(sol.forces(), f_ref, rtol=0, atol=1e-12 * np.abs(f_ref).max())


@pytest.mark.parametrize("shape, parallel, steps", [((20, 14, 0), False, 60), pytest.param((7, 6, 5), True, 40, marks=pytest.mark.slow)])
def test_steps_with_contact_match_the_reference(taichi_f64, shape, parallel, steps):
    """Forty or sixty steps through the load ramp into contact, kernel against NumPy: the contact points whose gap the
    kernel bounds from an earlier lookup instead of looking it up (_contact_point; the points away from the walls,
    from the second step on) move, and are flagged near, as the reference's lookups say. ``parallel``: the
    contact blocks and the force chunks in parallel, as the 3D case runs them."""
    from fuzzy_mtled.taichi_kernels.relaxation import load_ramp
    from fuzzy_mtled.taichi_kernels.layout import sdf_slopes
    from fuzzy_mtled.taichi_kernels.solver import TLEDSolver
    from fuzzy_mtled.taichi_kernels.system import CONTACT_MARGIN

    m = block_model(shape=shape, loading=face_loading({"shape": shape}, {(1, 1): [0.0, -1.0] + [0.0] * (shape[2] > 0)}))
    s = build_system(m)
    sol = TLEDSolver(s, 100, **({"serial_pairs": 0} if parallel else {}))
    assert sol.serial_contact != parallel
    u_prev = u = np.zeros(m.nodes.shape)
    lam, normals = np.zeros(len(s.knode)), s.kn0.copy()
    for n in range(steps):
        ramp = load_ramp(n, 25)
        sol.step(0.95, 0.5 * s.dt**2, ramp)
        u_prev, u = u, reference.relaxation_step(s, u_prev, u, 0.95, 0.5 * s.dt**2, ramp, lam, normals, n)[0]
    gap, _ = reference.contact_gaps(s, u)
    assert (gap > -1e-3).sum() >= 5  # in contact
    # the 3D block's rounded top corners part from the skull (the 2D block's walls all stay held)
    far = shape[2] > 0
    assert not far or (gap < -2 * CONTACT_MARGIN).sum() >= 5
    np.testing.assert_allclose(sol.displacement(), u, rtol=0, atol=1e-10 * np.abs(u).max())
    # the bound is in use: the next scan leaves out the lookups of points whose bounded gap is below the margin
    K = len(s.kx)
    x = reference.contact_positions(s, sol.displacement())
    bound = sol.kglook.to_numpy()[:K] + np.abs(x - sol.kxlook.to_numpy()[:K]) @ sdf_slopes(s.sdf_grid, s.sdf_spacing)
    assert not far or (bound < -CONTACT_MARGIN).sum() >= 5


def _blade_block(shape=(20, 14, 0)):
    """The 40 x 28 mm block of block_model, its bottom face held, every other surface node held off the skull and off
    a blade (12 x 2 mm) that starts on the middle of the top face and is pushed 2 mm down into it."""
    from fuzzy_mtled.preprocessing.blade import make_blade
    from fuzzy_mtled.preprocessing.model import with_loading

    loading = dict(face_loading({"shape": shape}, {(1, 0): [0.0, 0.0]}), hold=True)
    m = block_model(shape=shape, loading=loading, cell_size=1.0)  # 4 points per node: no spurious mode to excite
    top = m.nodes[:, 1].max()
    blade = make_blade([23.0, top + 1.0], [0.0, -1.0], 12.0, 2.0, 2.0)
    return with_loading(m.discretisation, replace(m.loading, contact=m.surface & ~m.loading.loaded, blade=blade))


def _blade_steps(s):
    """Sixty steps of ``s`` (a System with a blade, its load ramp over 40), kernel and NumPy side by side: (the
    solver, the reference's displacement, the most contact points inside the blade at any step)."""
    from fuzzy_mtled.taichi_kernels.relaxation import load_ramp
    from fuzzy_mtled.taichi_kernels.solver import TLEDSolver

    sol = TLEDSolver(s, 100)
    u_prev = u = np.zeros(s.X.shape)
    lam, normals = np.zeros(len(s.knode)), s.kn0.copy()
    held = 0
    for n in range(60):
        ramp = load_ramp(n, 40)
        sol.step(0.95, 0.5 * s.dt**2, ramp)
        u_prev, u = u, reference.relaxation_step(s, u_prev, u, 0.95, 0.5 * s.dt**2, ramp, lam, normals, n)[0]
        held = max(held, int((reference.blade_gaps(s, reference.contact_positions(s, u), ramp)[0] > -1e-9).sum()))
    return sol, u, held


def test_steps_against_a_moving_blade_match_the_reference(taichi_f64):
    """Sixty steps of a blade pushed into a block, kernel against NumPy: the points it presses take its gap and
    its normals (the larger of the skull's and the blade's), the blade moving with the load ramp."""
    m = _blade_block()
    s = build_system(m)
    assert s.blade is not None
    sol, u, held = _blade_steps(s)
    assert held >= 4 and m.node_sf.interpolate(u)[:, 1].min() < -0.5  # the blade held points and pressed them in
    np.testing.assert_allclose(sol.displacement(), u, rtol=0, atol=1e-10 * np.abs(u).max())


def test_steps_against_a_blade_in_a_cut_match_the_reference(taichi_f64):
    """Sixty steps of a blade that starts in a cut down the block's middle, moved 2 mm along its normal, kernel
    against NumPy: each side of the cut meets the blade's face on its side (System.kside), the front is pushed, the
    back left behind."""
    from fuzzy_mtled.preprocessing.blade import make_blade
    from fuzzy_mtled.preprocessing.model import cut_discretisation, loading_on, with_loading

    loading = dict(face_loading({"shape": (20, 14, 0)}, {(1, 0): [0.0, 0.0]}), hold=True)
    m = block_model(shape=(20, 14, 0), loading=loading, cell_size=1.0)
    top = m.nodes[:, 1].max()
    blade = make_blade([21.0, top - 4.0], [1.0, 0.0], 14.0, 2.0, 2.0, cut=True)
    disc, old = cut_discretisation(m.discretisation, blade.slit(), 2.0, 1.1)
    ld = loading_on(m.loading, old, disc, m.discretisation)
    m = with_loading(disc, replace(ld, contact=disc.surface & ~ld.loaded, blade=blade))
    s = build_system(m)
    assert set(np.unique(s.kside).tolist()) == {-1.0, 1.0}
    sol, u, held = _blade_steps(s)
    front = (m.nodes[:, 0] > 21.0) & (m.nodes[:, 0] < 22.0) & (m.nodes[:, 1] > top - 8.0)
    assert held >= 4 and m.node_sf.interpolate(u)[front, 0].mean() > 0.5  # the blade held the front face and pushed it
    np.testing.assert_allclose(sol.displacement(), u, rtol=0, atol=1e-10 * np.abs(u).max())


def test_distance_grid_slopes_bound_the_interpolated_distance():
    """sdf_slopes: |f(x) - f(y)| <= sum_a L_a |x_a - y_a| for the distance grid's multilinear interpolant f
    (clamped at the border, as the kernel samples it), for pairs inside the grid, outside it and across cells; and
    the bound is tight along an axis (so the kernel's skipped lookups are not few by a loose L)."""
    from scipy import ndimage

    from fuzzy_mtled.taichi_kernels.layout import sdf_slopes

    for shape in ((20, 14, 0), (7, 6, 5)):
        s = build_system(block_model(shape=shape))
        grid = s.sdf_grid
        L = sdf_slopes(grid, s.sdf_spacing)
        assert np.all(L > 0.5) and np.all(L < 1.5)  # a distance field

        def f(x):
            return ndimage.map_coordinates(grid, ((x - s.sdf_origin) / s.sdf_spacing).T, order=1, mode="nearest")

        rng = np.random.default_rng(1)
        lo = s.sdf_origin - 3.0
        hi = s.sdf_origin + (s.sdf_shape - 1) * s.sdf_spacing + 3.0
        x = lo + (hi - lo) * rng.random((20000, s.dim))
        for step in (0.3, 3.0, 30.0):
            y = x + step * rng.standard_normal(x.shape)
            assert np.all(np.abs(f(x) - f(y)) <= np.abs(x - y) @ L + 1e-12)
        ratio = [np.abs(f(x) - f(x + 0.1 * np.eye(s.dim)[a])).max() / (0.1 * L[a]) for a in range(s.dim)]
        assert min(ratio) > 0.9, ratio


@pytest.mark.parametrize("shape", [(16, 14, 0), (14, 14, 14)])
def test_patch_test_linear_field(shape):
    """u = A X gives F = I + A at every integration point, and zero force at nodes deep inside (symmetric
    lattice: nodes and Gauss points coincide, so integration is consistent there)."""
    m = block_model(shape=shape)
    s = build_system(m)
    d = m.dim
    A = 0.02 * np.arange(1, d * d + 1).reshape(d, d) / d
    u = m.nodes @ A.T
    F = reference.deformation_gradients(s, u)
    np.testing.assert_allclose(F, np.broadcast_to(np.eye(d) + A, F.shape), atol=1e-10)
    f, _ = reference.internal_forces(s, u)
    depth = -m.domain.signed_distance(m.nodes)
    deep = depth > 2 * m.radii.max() + 1.0
    assert deep.sum() >= 4
    scale = np.abs(f).max()
    assert np.abs(f[deep]).max() <= 1e-10 * scale


@pytest.mark.parametrize("chunks", [None, 4])
@pytest.mark.slow
def test_forces_are_bitwise_reproducible(taichi_f64, chunks):
    """Two runs agree to the last bit: no atomics in the force sums, also with chunks assembled in parallel."""
    from fuzzy_mtled.taichi_kernels.solver import TLEDSolver

    m = block_model(shape=(20, 14, 0), loading=face_loading({"shape": (20, 14, 0)}, {(1, 1): [0.0, -1.0]}))
    out = []
    for _ in range(2):
        sol = TLEDSolver(build_system(m), 300, force_chunks=chunks)
        for n in range(300):
            sol.step(0.97, 0.5 * m.dt**2, min(1.0, n / 100))
        out.append(sol.displacement())
    assert np.array_equal(out[0], out[1])


@pytest.mark.parametrize("shape", [(20, 14, 0), (7, 6, 5)])
@pytest.mark.slow
def test_blocks_of_steps_in_one_launch_equal_single_steps(taichi_f64, shape):
    """A fully serial model's fused launch (advance: up to STEP_BLOCK steps per launch) gives, to the last bit,
    the same steps one at a time, through the load ramp, a change of alpha and blocks longer than STEP_BLOCK; and
    what one pair of launches per step gives, to rounding (the same arithmetic, but fast-math LLVM contracts
    the two kernels' expressions differently: 3e-15 mm of 3e-3 after one 3D step)."""
    from fuzzy_mtled.taichi_kernels.relaxation import load_ramp
    from fuzzy_mtled.taichi_kernels.layout import STEP_BLOCK
    from fuzzy_mtled.taichi_kernels.solver import TLEDSolver

    m = block_model(shape=shape, loading=face_loading({"shape": shape}, {(1, 1): [0.0, -1.0] + [0.0] * (shape[2] > 0)}))
    s = build_system(m)
    blocks = [(0.97, 7), (0.97, 10), (0.9, STEP_BLOCK + 8), (0.95, 1), (0.95, 40)]
    out = []
    for fused, split in ((True, False), (True, True), (False, False)):
        sol = TLEDSolver(s, 200, fuse_steps=fused)
        assert sol.fused == fused and (sol.serial_contact and sol.serial_volume)
        n = 0
        for alpha, k in blocks:
            ramps = [load_ramp(n + i, 30) for i in range(k)]
            for part in ([[r] for r in ramps] if split else [ramps]):
                sol.advance(alpha, 0.5 * s.dt**2, part)
            n += k
        out.append((sol.displacement(), sol.forces(), sol.history(0, n)[0], np.array(sol.rayleigh_sums())))
    assert np.abs(out[0][0]).max() > 0.05  # loaded and moving
    for a, b, c in zip(*out):
        assert np.array_equal(a, b)
        np.testing.assert_allclose(a, c, rtol=0, atol=1e-11 * np.abs(c).max())


@pytest.mark.parametrize("options", [{}, {"force_chunks": 4}])
@pytest.mark.slow
def test_a_model_loaded_on_a_solver_steps_as_on_a_new_one(taichi_f64, options):
    """TLEDSolver.load (sweeps): a second model of the same layout (another modulus and another load), put on a
    solver that compiled and stepped the first, takes to the last bit the steps a new solver for it takes, fused
    and in chunks (one launch per pass); a model of another layout does not fit and is refused."""
    from fuzzy_mtled.taichi_kernels.relaxation import load_ramp
    from fuzzy_mtled.taichi_kernels.solver import TLEDSolver

    shape = (20, 14, 0)

    def model(E, dv, node_spacing=2.0):
        load = face_loading({"shape": shape, "node_spacing": node_spacing}, {(1, 1): [0.0, dv]})
        return build_system(block_model(shape=shape, E=E, node_spacing=node_spacing, loading=load))

    first, second = model(3000.0, -1.0), model(6000.0, -1.5)
    assert not np.array_equal(first.mass, second.mass)  # the fictitious mass follows the material

    def run(sol, s):
        for n in range(0, 60, 12):
            sol.advance(0.95, 0.5 * s.dt**2, [load_ramp(n + i, 30) for i in range(12)])
        return sol.displacement(), sol.forces(), sol.history(0, 60)[0]

    used = TLEDSolver(first, 100, **options)
    run(used, first)
    assert used.fits(second, 100)
    used.load(second)
    fresh = TLEDSolver(second, 100, **options)
    assert used.fused == fresh.fused == (not options)
    a, b = run(used, second), run(fresh, second)
    assert np.abs(a[0]).max() > 0.05  # loaded and moving
    for x, y in zip(a, b):
        assert np.array_equal(x, y)
    other = model(3000.0, -1.0, node_spacing=3.0)
    assert not used.fits(other, 100) and not used.fits(second, 101)
    with pytest.raises(ValueError, match="layout"):
        used.load(other)
    for sol in (used, fresh):
        sol.close()


def newton_reference(s, node_sf, n_iter=30):
    """Static equilibrium with Phi_B u = ubar by Newton on the KKT system (finite-difference stiffness)."""
    N, d = s.n_nodes, s.dim
    Phi = node_sf.matrix(N).toarray()[s.bnode]
    C = np.kron(Phi, np.eye(d))  # rows (b, a) on dofs (j, a)
    ubar = s.ubar.ravel()
    n = N * d
    u = np.zeros(n)
    lam = np.zeros(len(ubar))
    for _ in range(n_iter):
        f, _ = reference.internal_forces(s, u.reshape(N, d))
        f = f.ravel()
        K = np.zeros((n, n))
        h = 1e-7
        for k in range(n):
            e = np.zeros(n)
            e[k] = h
            K[:, k] = -(reference.internal_forces(s, (u + e).reshape(N, d))[0].ravel() - reference.internal_forces(s, (u - e).reshape(N, d))[0].ravel()) / (2 * h)
        # stationarity: -f - C^T lam = 0 ; constraint C u = ubar
        r1 = -f - C.T @ lam
        r2 = C @ u - ubar
        KKT = np.block([[K, -C.T], [C, np.zeros((len(ubar), len(ubar)))]])
        step = np.linalg.solve(KKT, -np.concatenate([r1, r2]))
        u += step[:n]
        lam += step[n:]
        if np.abs(step[:n]).max() < 1e-10:
            break
    return u.reshape(N, d)


def test_dynamic_relaxation_reaches_the_newton_solution(taichi_f64):
    from fuzzy_mtled.taichi_kernels.solver import TLEDSolver

    kw = {"shape": (8, 5, 0), "contact": False}
    m = block_model(**kw, loading=face_loading(kw, {(0, 0): [0.0, 0.0], (0, 1): [1.2, 0.4]}))
    s = build_system(m)
    u_newton = newton_reference(s, m.node_sf)
    tol = 1e-4
    run = solve(m, SolveSettings(tolerance=tol, ramp_steps=50), system=s)
    approx_dr = m.node_sf.interpolate(run.nodal)
    approx_nt = m.node_sf.interpolate(u_newton)
    assert run.converged
    assert np.abs(approx_dr - approx_nt).max() <= 10 * tol
    # the loaded nodes carry the prescribed *approximated* displacement
    np.testing.assert_allclose(approx_dr[s.bnode], s.ubar, atol=1e-9)


def test_exact_essential_bcs_beat_naive_nodal_imposition(taichi_f64):
    """Setting nodal parameters to the prescribed values leaves an error in the approximated field;
    the projection removes it."""
    kw = {"shape": (10, 6, 0), "contact": False}
    m = block_model(**kw, loading=face_loading(kw, {(0, 0): [0.0, 0.0], (0, 1): [1.0, 0.5]}))
    s = build_system(m)
    u = np.zeros(m.nodes.shape)
    u[s.bnode] = s.ubar  # naive
    naive_err = np.abs(m.node_sf.interpolate(u)[s.bnode] - s.ubar).max()
    exact = reference.impose_essential(s, u, 1.0)
    exact_err = np.abs(m.node_sf.interpolate(exact)[s.bnode] - s.ubar).max()
    assert naive_err > 0.05
    assert exact_err < 1e-12


def test_window_error_is_exact_for_one_geometric_mode_and_sees_a_slow_mode_that_eq9_misses():
    """dr.window_error on u_n = u* + sum_m rho_m^n e_m (a linearly converging iteration, mm)."""
    from fuzzy_mtled.taichi_kernels import relaxation as dr

    rng = np.random.default_rng(3)
    u_star, e_fast, e_slow = rng.normal(size=(3, 40, 2))
    one = lambda n: u_star + 0.9**n * e_fast  # noqa: E731
    W = 20
    true = np.abs(one(100) - u_star).max()
    np.testing.assert_allclose(dr.window_error(one(100), one(100 - W), one(100 - 2 * W)), true, rtol=1e-6)
    # a fast mode (rho 0.98, what the last increment shows) and a slow one (rho 0.9995, a tenth of its size)
    two = lambda n: u_star + 0.98**n * e_fast + 0.1 * 0.9995**n * e_slow  # noqa: E731
    n = 2000  # the fast mode has decayed; the damping's rate (eq. 9's rho) is still the fast one
    true = np.abs(two(n) - u_star).max()
    eq9 = dr.estimated_error(np.abs(two(n + 1) - two(n)).max(), 0.98)
    assert eq9 < 0.05 * true, (eq9, true)  # eq. 9 with the fast rate sees almost nothing
    w = int(0.25 * n)
    est = dr.window_error(two(n), two(n - w), two(n - 2 * w))
    np.testing.assert_allclose(est, true, rtol=0.1)
    # no decay over the window (r >= 1): a large estimate, never a convergence
    assert dr.window_error(np.ones(3), np.zeros(3), np.ones(3)) > 100


def test_snapshots_stay_few_and_cover_the_window():
    from fuzzy_mtled.taichi_kernels.relax import MAX_SNAPSHOTS, Snapshots

    snaps = Snapshots(25)
    for n in range(25, 20001, 25):
        snaps.add(n, np.full((2, 2), float(n)), np.full((2, 2), -float(n)))
        assert len(snaps.states) <= MAX_SNAPSHOTS + 4
    n = max(snaps.states)
    assert np.isfinite(snaps.window_error(n))  # states n, n - w, n - 2w with w ~ n/4 are all kept


def _chain(n=60, d=2, seed=5):
    """A linear model: d independent fixed-free chains of n springs (K tridiagonal, 1/s^2 x mass) with random
    lumped masses; returns (K (n d, n d) acting on the flattened (n, d) layout, mass (n,))."""
    rng = np.random.default_rng(seed)
    k1 = 2.0 * np.eye(n) - np.eye(n, k=1) - np.eye(n, k=-1)
    k1[-1, -1] = 1.0
    return np.kron(k1, np.eye(d)), rng.uniform(0.5, 2.0, n)


def test_window_ritz_estimate_finds_the_lowest_mode_that_the_last_increment_overestimates():
    """DR on a linear model (eq. 5 with alpha, beta of dr.fixed_beta_coefficients), damped for a lambda 30x the
    lowest one, as the increment's Rayleigh quotient left it: the slowest mode is over-damped and creeps. Over
    the last half of the run dr.ritz_lowest recovers lambda_1 from the kept states and forces (K du = -df),
    never below it."""
    from scipy.linalg import eigh

    from fuzzy_mtled.taichi_kernels import relaxation as dr

    n, d = 60, 2
    K, mass = _chain(n, d)
    Mv = np.repeat(mass, d)
    lam = eigh(K, np.diag(Mv), eigvals_only=True)
    lam1, lam_max = lam[0], lam[-1]
    dt = 1.9 / np.sqrt(lam_max)
    alpha, beta = dr.fixed_beta_coefficients(30.0 * lam1, dt)
    b = np.random.default_rng(1).normal(size=n * d)
    force = lambda u: b - K @ u  # noqa: E731
    u_prev = u = np.zeros(n * d)
    us, fs = [], []
    steps = 4000
    for k in range(1, steps + 1):
        f = force(u)
        if k % 25 == 0 and k > steps // 2:
            us.append(u.reshape(n, d).copy())
            fs.append(f.reshape(n, d).copy())
        u, u_prev = u + alpha * (u - u_prev) + beta * f / Mv, u
    free = np.ones(n, dtype=np.int32)
    est = dr.ritz_lowest(us, fs, mass, free, lam_max)
    assert est >= lam1 * (1 - 1e-9)
    np.testing.assert_allclose(est, lam1, rtol=0.02)
    # no larger than the quotient of any one difference in the span (Courant-Fischer), e.g. the whole window's
    du, df = (us[-1] - us[0]).ravel(), (fs[-1] - fs[0]).ravel()
    assert est <= dr.rayleigh_lowest(float(du @ df), float(du @ (Mv * du)), lam_max) * (1 + 1e-9)


def test_eq9_rate_of_an_under_damped_mode_is_its_change_per_step():
    """dr.increment_rate: for a critically or over-damped mode it is the convergence rate |z| (eq. 9 as the
    paper states it); for a mode the damping leaves under-damped, |e| ~ |du| / |1 - z|, so eq. 9 with it tracks
    the error's envelope, where |z| would overestimate it by ~2 / (1 - |z|)."""
    from fuzzy_mtled.taichi_kernels import relaxation as dr

    dt = 1.0
    alpha, beta = dr.fixed_beta_coefficients(1e-4, dt)  # critical for lambda = 1e-4: |z| = 0.99
    for lam in (1e-5, 1e-4):
        assert dr.increment_rate(alpha, beta, lam) == pytest.approx(dr.convergence_rate(alpha, beta, lam), rel=1e-12)
    lam = 0.04  # under-damped: theta ~ 0.2 per step
    e = [1.0, 1.0]
    for _ in range(3000):
        e.append((1 + alpha - beta * lam) * e[-1] - alpha * e[-2])
    e = np.array(e)
    tail = slice(-200, None)  # several periods
    envelope = np.abs(e[tail]).max()
    change = np.abs(np.diff(e))[-200:].max()
    est = dr.estimated_error(change, dr.increment_rate(alpha, beta, lam))
    assert 0.7 * envelope < est < 1.3 * envelope, (est, envelope)
    assert dr.estimated_error(change, dr.convergence_rate(alpha, beta, lam)) > 10 * envelope


def test_windowed_check_looks_at_the_approximated_displacement():
    """Snapshots.window_error applies the system's approximation (nodal parameters -> displacement at the nodes):
    parameters still drifting along a direction the approximation does not see (the light damping of the slowest
    mode lets them, measured in 3D) do not hold the run, a drift it sees does."""
    from fuzzy_mtled.taichi_kernels.relax import Snapshots

    P = np.diag([1.0, 1.0, 0.0])  # the approximation ignores the third parameter
    snaps, seen = Snapshots(25, lambda u: P @ u), Snapshots(25)
    for n in range(25, 1001, 25):
        u = np.array([[1.0], [2.0], [1e-3 * n]])  # converged, but for a steady drift of the third parameter
        snaps.add(n, u)
        seen.add(n, u)
    assert snaps.window_error(1000) == 0.0
    assert seen.window_error(1000) > 100.0  # no decay: 999 window changes of 0.25 mm


def test_lanczos_finds_the_largest_eigenvalue_from_below():
    """dr.lanczos_largest on M^-1 K of a spring chain with random masses: within 1e-6 of the largest generalised
    eigenvalue, never above it (Lanczos converges from below; the caller adds a margin)."""
    from scipy.linalg import eigh

    from fuzzy_mtled.taichi_kernels import relaxation as dr

    K, mass = _chain(200, 2)
    Mv = np.repeat(mass, 2)
    lam_max = eigh(K, np.diag(Mv), eigvals_only=True)[-1]
    est, res = dr.lanczos_largest(lambda v: K @ v, Mv, iterations=120, rtol=1e-8)
    assert est <= lam_max * (1 + 1e-12)
    np.testing.assert_allclose(est, lam_max, rtol=1e-6)
    assert res <= 1e-8 * est


def test_solver_forces_at_an_arbitrary_state_match_the_reference(taichi_f64):
    """TLEDSolver.forces_at (the Lanczos probe's K v) is the step's own force pass: equal to the NumPy forces."""
    from fuzzy_mtled.taichi_kernels.solver import TLEDSolver

    m = block_model(shape=(12, 10, 0))
    s = build_system(m)
    u = 0.05 * np.random.default_rng(2).standard_normal(m.nodes.shape)
    f_ref, _ = reference.internal_forces(s, u)
    np.testing.assert_allclose(TLEDSolver(s, 10).forces_at(u), f_ref, rtol=0, atol=1e-12 * np.abs(f_ref).max())


def sphere_contact_rows():
    """3000 contact points on a 10 mm sphere (K, 3) mm and their rows (CSR (K, N)) on a 2 mm node grid, hat
    functions of radius 4.5 mm."""
    from scipy.sparse import csr_matrix

    rng = np.random.default_rng(0)
    g = np.stack(np.meshgrid(*[np.arange(-12.0, 13.0, 2.0)] * 3, indexing="ij"), -1).reshape(-1, 3)
    p = rng.standard_normal((3000, 3))
    p = 10.0 * p / np.linalg.norm(p, axis=1, keepdims=True)
    dist = np.linalg.norm(p[:, None, :] - g[None, :, :], axis=2)
    return p, csr_matrix(np.where(dist < 4.5, 1.0 - dist / 4.5, 0.0))


def test_contact_schedule_pairs_blocks_that_share_no_parameter():
    """Nested dissection of the contact points (system.contact_schedule): the order is a permutation, the two
    blocks of each pair touch disjoint parameter sets (so sweeping them at once is Gauss-Seidel in that order),
    the blocks of a pair hold nearly equal numbers of points, and few points are left to the serial rest."""
    from fuzzy_mtled.taichi_kernels.system import contact_schedule

    p, Phi = sphere_contact_rows()
    perm, ends = contact_schedule(p, Phi, levels=2)
    assert np.array_equal(np.sort(perm), np.arange(len(p)))
    rows = Phi[perm]
    bounds = np.concatenate([[0], ends])
    for level in range(2):
        a, b, c = bounds[2 * level], bounds[2 * level + 1], bounds[2 * level + 2]
        first, second = set(rows[a:b].indices), set(rows[b:c].indices)
        assert b > a and c > b and not first & second
        assert abs((b - a) - (c - b)) <= 0.1 * (c - a), (a, b, c)
    assert len(p) - ends[-1] <= 0.15 * len(p), ends


def test_contact_colours_share_no_parameter():
    """Greedy colouring of the contact points (system.contact_colours): the order is a permutation, no two points
    of a colour touch a common parameter (so a colour's points can move at once), and the colours are few."""
    from fuzzy_mtled.taichi_kernels.system import contact_colours

    p, Phi = sphere_contact_rows()
    perm, starts = contact_colours(Phi)
    assert np.array_equal(np.sort(perm), np.arange(len(p))) and starts[0] == 0 and starts[-1] == len(p)
    rows = Phi[perm]
    for c in range(len(starts) - 1):
        cols = rows[starts[c]:starts[c + 1]].indices
        assert len(cols) == len(set(cols)), c  # a parameter appears in one row of the colour at most
    degree = np.diff((Phi @ Phi.T).tocsr().indptr).max()
    assert len(starts) - 1 <= degree  # greedy: at most the largest number of conflicts (self included)


def test_colour_sweep_is_gauss_seidel_in_colour_order(taichi_f64):
    """The GPU's contact sweep (colour by colour, each colour's points at once) gives what the serial sweep of the
    same coloured model gives, to rounding (separate launches: LLVM contracts the expressions differently), with
    the load ramp and contact."""
    from fuzzy_mtled.taichi_kernels.relaxation import load_ramp
    from fuzzy_mtled.taichi_kernels.solver import TLEDSolver

    shape = (20, 14, 0)
    m = block_model(shape=shape, loading=face_loading({"shape": shape}, {(1, 1): [0.0, -1.0]}))
    s = build_system(m, colour_contact=True)
    assert len(s.kcolour) > 3
    out = []
    for kw in ({"colour_sweep": True}, {"fuse_steps": False}):
        sol = TLEDSolver(s, 100, **kw)
        assert sol.colours == ("colour_sweep" in kw)
        for n in range(0, 60, 10):
            sol.advance(0.95, 0.5 * s.dt**2, [load_ramp(n + i, 30) for i in range(10)])
        out.append((sol.displacement(), sol.history(0, 60)[0]))
        sol.close()
    assert np.abs(out[0][0]).max() > 0.5  # loaded and moving
    for a, b in zip(*out):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-11 * np.abs(b).max())
    with pytest.raises(ValueError, match="colour_contact"):
        TLEDSolver(build_system(m), 10, colour_sweep=True)
