"""Closed-form and contact checks of the full solver (float64, CPU)."""
import numpy as np
import pytest

from fuzzy_mtled.taichi_kernels.neohookean import second_piola_kirchhoff
from fuzzy_mtled.taichi_kernels.relax import SolveSettings, solve
from fuzzy_mtled.taichi_kernels.reference import contact_gaps, contact_positions, deformation_gradients, internal_forces, patch_gaps
from fuzzy_mtled.taichi_kernels.system import build_system
from tests.models import block_model


LEVELS = (2.0, 1.0, 0.5)  # mm: node spacing = cell size, halved twice


def _confined(h, gauss):
    """Block 24 x 20 mm (voxels h / 2) in rigid frictionless walls, top face pushed down 5 %: approximated
    displacement error against u = (0, -delta (y - y0) / H) at the nodes, and the model/system/run."""

    kw = {"shape": (int(round(48 / h)), int(round(40 / h)), 0), "spacing": h / 2, "node_spacing": h, "cell_size": h,
          "gauss_per_cell": gauss}
    base = block_model(**kw)
    y0, y1 = base.nodes[:, 1].min(), base.nodes[:, 1].max()
    delta = 0.05 * (y1 - y0)
    Xs = base.nodes[base.surface]
    # the loaded face includes its corners: the walls' surface nodes in the top voxel row move with it
    top = Xs[:, 1] >= y1 - 0.51 * h / 2
    vec = np.stack([np.zeros(top.sum()), -delta * (Xs[top, 1] - y0) / (y1 - y0)], axis=1)
    m = block_model(**kw, loading={"type": "surface-displacements", "points": Xs[top], "vectors": vec, "match_distance": 1e-6})
    s = build_system(m)
    run = solve(m, SolveSettings(tolerance=1e-4, ramp_steps=100), system=s)
    assert run.converged
    exact = np.stack([np.zeros(len(m.nodes)), -delta * (m.nodes[:, 1] - y0) / (y1 - y0)], axis=1)
    err = np.linalg.norm(m.node_sf.interpolate(run.nodal) - exact, axis=1)
    return err, m, s, run, delta / (y1 - y0)


@pytest.mark.slow
def test_confined_compression_converges_to_the_exact_linear_field(taichi_f64):
    """A block in rigid frictionless walls compressed 5 % from the top: u = (0, -delta (y - y0) / H). With
    two Gauss points per cell the mean error falls at order ~1.5 as node spacing and cell size halve
    (2, 1, 0.5 mm: 0.093, 0.034, 0.011 mm measured, order 1.47 and 1.60); the walls let the block slide freely
    (a frictional wall would hold the sides and bend the field). S_yy is the closed form within 2 %. What is
    left at each level is the smooth surface's rounded corners (voxels of h / 2) and the contact's fixed point
    (docs/solver.md), so the rate is asserted at 1.25 and each level's error in mm."""
    errs = []
    for h in LEVELS:
        err, m, s, run, strain = _confined(h, 2)
        errs.append(err.mean())
    errs = np.array(errs)
    order = np.log2(errs[:-1] / errs[1:])
    assert np.all(order >= 1.25), (errs, order)
    assert np.all(errs <= [0.1, 0.037, 0.012]), errs
    F = deformation_gradients(s, run.nodal)
    S_exact = second_piola_kirchhoff(np.diag([1.0, 1.0 - strain])[None], m.mu[:1], m.kappa[:1])[0]
    S = second_piola_kirchhoff(F, m.mu, m.kappa)
    inner = -m.domain.signed_distance(m.points) > 2.0
    # nu = 0.49: S_yy is mostly pressure, kappa (J - 1), so a 1e-4 volume error is 1.5 % of it (measured 2.1 %)
    np.testing.assert_allclose(np.median(S[inner, 1, 1]), S_exact[1, 1], rtol=0.03)


def _rollers(h, gauss):
    """Plane strain 24 x 20 mm, rollers on the bottom (u_y = 0) and on the left face (u_x = 0, a symmetry
    plane), top face pushed down 5 % (u_y only), right face free: errors against the homogeneous solution
    F = diag(lambda_x, 0.95), lambda_x from P_xx = 0; and F, S at the interior points with the closed form."""
    from scipy.optimize import brentq

    from fuzzy_mtled.preprocessing.boundary import Loading
    from fuzzy_mtled.taichi_kernels.neohookean import first_piola_kirchhoff

    kw = dict(shape=(int(round(48 / h)), int(round(40 / h)), 0), spacing=h / 2, node_spacing=h, cell_size=h, nu=0.45,
              contact=False, gauss_per_cell=gauss)
    m = block_model(**kw)
    lo, hi = m.nodes.min(axis=0), m.nodes.max(axis=0)
    H = hi[1] - lo[1]
    delta = 0.05 * H
    X = m.nodes
    bottom, top = m.surface & (np.abs(X[:, 1] - lo[1]) < 1e-9), m.surface & (np.abs(X[:, 1] - hi[1]) < 1e-9)
    left = m.surface & (np.abs(X[:, 0] - lo[0]) < 1e-9)
    prescribed = np.zeros_like(X)
    prescribed[top, 1] = -delta
    comp = np.zeros((m.n_nodes, 2), bool)
    comp[bottom | top, 1] = True  # rollers: only the normal component is prescribed
    comp[left, 0] = True
    # the loading goes into the model, not onto a built one: the consistent integration takes the loaded surface's
    # boundary integral at the loaded nodes
    m = block_model(**kw, loading=Loading(loaded=bottom | top | left, prescribed=prescribed, contact=np.zeros(m.n_nodes, bool)))
    s = build_system(m, components=comp)
    run = solve(m, SolveSettings(tolerance=1e-4, ramp_steps=100), system=s)
    assert run.converged
    lam_y = 1.0 - delta / H
    mu, kappa = m.mu[:1], m.kappa[:1]
    lam_x = brentq(lambda lx: first_piola_kirchhoff(np.diag([lx, lam_y])[None], mu, kappa)[0, 0, 0], 0.9, 1.2)
    exact = np.stack([(lam_x - 1.0) * (X[:, 0] - lo[0]), (lam_y - 1.0) * (X[:, 1] - lo[1])], axis=1)
    err = np.linalg.norm(m.node_sf.interpolate(run.nodal) - exact, axis=1)
    F = deformation_gradients(s, run.nodal)
    inner = -m.domain.signed_distance(m.points) > 2.0
    S_exact = second_piola_kirchhoff(np.diag([lam_x, lam_y])[None], mu, kappa)[0]
    S = second_piola_kirchhoff(F[inner], m.mu[inner], m.kappa[inner])
    return err, np.median(F[inner], axis=0), np.median(S, axis=0), lam_x, S_exact


@pytest.mark.slow
def test_uniaxial_compression_on_frictionless_rollers_converges_to_the_closed_form(taichi_f64):
    """Homogeneous plane-strain compression on rollers with two Gauss points per cell, voxels of h / 2: the mean
    error of the approximated displacement falls at order ~1.6 (2, 1, 0.5 mm: 0.212, 0.075, 0.023 mm measured;
    the maximum, at the corners, 0.63, 0.44, 0.26 mm), and at 0.5 mm the interior lateral stretch, S_yy and the
    traction-free S_xx are the closed-form neo-Hookean values. The error is that of the geometry: the smooth
    surface rounds the block's corners over about three voxels, where the rollers end and the exact field does not
    hold (with a Dirichlet boundary the same discretisation is exact: tests/test_patch.py)."""
    errs = []
    for h in LEVELS:
        err, F, S, lam_x, S_exact = _rollers(h, 2)
        errs.append((err.mean(), err.max()))
    errs = np.array(errs)
    order = np.log2(errs[:-1, 0] / errs[1:, 0])
    assert np.all(order >= 1.5), (errs, order)
    assert errs[-1, 0] <= 0.025 and errs[-1, 1] <= 0.28, errs
    assert np.all(errs[1:, 1] < errs[:-1, 1]), errs
    np.testing.assert_allclose(F[0, 0], lam_x, atol=1.5e-3)
    np.testing.assert_allclose(S[1, 1], S_exact[1, 1], rtol=0.01)
    assert abs(S[0, 0]) <= 0.03 * abs(S_exact[1, 1])  # measured 2.5 % (1.7 % with a one-voxel smoothing)


def test_one_integration_point_per_node_is_refused_with_what_to_change():
    """One Gauss point in cells of the node spacing (about one point per node) leaves near-zero-energy nodal modes
    (the block's boundary slid 0.5 mm, whatever the refinement): the model is refused, naming the cell size that
    would do; the default cell size is accepted."""
    from fuzzy_mtled.preprocessing import InputError

    with pytest.raises(InputError, match=r"\[discretisation\] .* per node, fewer than 1.5 in 2D.*cell_size <= "):
        block_model(shape=(24, 20, 0), spacing=1.0, node_spacing=2.0, cell_size=2.0, gauss_per_cell=1, check_quadrature=True)
    m = block_model(shape=(24, 20, 0), spacing=1.0, node_spacing=2.0, gauss_per_cell=1, cell_size=None, check_quadrature=True)
    assert m.n_points >= 1.5 * m.n_nodes


@pytest.mark.slow
def test_the_default_cell_size_is_well_posed_on_a_small_domain_at_a_coarse_spacing():
    """A 40 mm cube (1 mm voxels) at 5 mm nodes: its many surface nodes for its volume leave cells of 5/8 of the node
    spacing at 2.7 integration points per node, fewer than 3 in 3D; the default cells shrink until there are 3, and
    the model is built. The same cell size given is refused, naming the cell size that would do."""
    from fuzzy_mtled.preprocessing import InputError

    m = block_model(shape=(40, 40, 40), spacing=1.0, node_spacing=5.0, cell_size=None, check_quadrature=True)
    assert m.n_points >= 3.0 * m.n_nodes
    with pytest.raises(InputError, match=r"fewer than 3.0 in 3D.*cell_size <= "):
        block_model(shape=(40, 40, 40), spacing=1.0, node_spacing=5.0, cell_size=3.125, check_quadrature=True)


def test_heterogeneous_phantom_converges_within_2000_steps_without_penetrating(taichi_f64):
    """Paper materials (parenchyma 3000/0.49, ventricles 10/0.1, tumour 6000/0.49) on a blurred phantom,
    craniotomy loading, rigid skull: converged in <= 2000 steps, contact nodes stay inside the skull."""
    from tests.models import phantom_model

    m = phantom_model(node_spacing=3.0)
    s = build_system(m)
    run = solve(m, SolveSettings(tolerance=0.01, max_steps=2000), system=s)
    assert run.converged and run.steps <= 2000
    # contact holds approximated positions (boundary faces), not parameters: each patch's mean gap (one constraint
    # per contact node, system.contact_groups), so a face inside a held patch may lie a little beyond the skull
    gap, _ = contact_gaps(s, run.nodal)
    patch = patch_gaps(s, run.nodal)
    assert len(gap) > s.knode.size and patch.max() <= 5e-3 and gap.max() <= 0.05, (patch.max(), gap.max())  # 0.0017, 0.040
    # the loaded surface moved inward by the prescribed amount (approximated displacement), up to what the contact
    # projection moves the parameters of nodes that support both a loaded node and a held face: measured 1.1e-3 mm
    # at one of the 20 loaded nodes, 1e-6 mm or less at most of the rest
    u = m.node_sf.interpolate(run.nodal)
    np.testing.assert_allclose(u[s.bnode], s.ubar, atol=2e-3)
    assert np.median(np.abs(u[s.bnode] - s.ubar)) <= 1e-6


def test_block_pressed_onto_a_curved_wall_slides_without_friction_or_penetration(taichi_f64):
    """A disc segment (flat top, circular bottom = the rigid wall) whose top is pushed down and sideways:
    at equilibrium no contact patch is outside the wall on average by more than 0.015 mm (a face 0.05 mm), the reactions are
    normal to the wall (the internal forces are balanced by multipliers along the wall normals at the
    contact points plus the loaded nodes' reactions), and the block slid along the wall. Converges in a few
    hundred steps (damping changes kicked the constrained equilibrium before beta was held fixed)."""
    from scipy.optimize import lsq_linear
    from scipy.sparse import csr_matrix

    from fuzzy_mtled.preprocessing import DiscretisationSettings, Materials, build_model
    from fuzzy_mtled.preprocessing.image import Image
    from tests.models import uniform_classification

    n, h = 40, 1.0
    x, y = np.meshgrid(np.arange(n) - n / 2 + 0.5, np.arange(n) - n / 2 + 0.5, indexing="ij")
    mask = (x**2 + y**2 <= 15.0**2) & (y <= 6.0)
    im = Image(mask.astype(float), np.full(2, h), np.zeros(2), np.eye(3), "segment")
    mats, settings = Materials([3000.0], [0.45]), DiscretisationSettings(node_spacing=2.0)
    base = build_model(im, mask, uniform_classification(mask), mats, settings)
    X = base.nodes[base.surface]
    top = X[:, 1] > h * np.nonzero(mask.any(axis=0))[0].max()  # the flat top face's nodes: above the last row of voxel centres inside
    load = {"type": "surface-displacements", "points": X[top], "vectors": np.tile([1.5, -1.0], (top.sum(), 1)), "match_distance": 1e-6}
    m = build_model(im, mask, uniform_classification(mask), mats, settings, loading=load)
    s = build_system(m)
    run = solve(m, SolveSettings(tolerance=1e-3, ramp_steps=100), system=s)
    assert run.converged and run.steps <= 1000, run.steps
    gap, nrm = contact_gaps(s, run.nodal)
    patch = patch_gaps(s, run.nodal)
    assert patch.max() <= 0.015 and gap.max() <= 0.05, (patch.max(), gap.max())  # measured 0.0103, 0.013
    # frictionless: the internal forces, pushing outwards, are balanced by the wall's pressure inwards:
    # f = Phi_B^T mu + Phi_K^T (n lambda), lambda >= 0 at the points the wall holds. Fitting the multipliers
    # (mu free, lambda >= 0) to f, normal-only multipliers leave <= 2 % of |f| (1.4 % measured).
    f, _ = internal_forces(s, run.nodal)
    N, d = s.n_nodes, s.dim
    xk = contact_positions(s, run.nodal)
    held = np.flatnonzero(gap > -0.05)  # the Gauss-Seidel sweep leaves held points up to ~0.03 mm inside
    assert len(held) >= 5
    PhiK = csr_matrix((s.kphi, s.kidx, s.kptr), shape=(len(s.kx), N))[held]
    PhiB = csr_matrix((s.bphi, s.bidx, s.bptr), shape=(len(s.bnode), N))
    cols = [PhiK.T.multiply(nrm[held, a]).toarray() for a in range(d)]  # (N, held) per component
    Kn = np.concatenate(cols, axis=0)  # (N d, held): component-major stacking of Phi_K^T n
    Bm = np.kron(np.eye(d), PhiB.T.toarray())  # (N d, B d)
    A = np.concatenate([Bm, Kn], axis=1)
    rhs = f.T.ravel()
    lb = np.concatenate([np.full(Bm.shape[1], -np.inf), np.zeros(len(held))])
    fit = lsq_linear(A, rhs, bounds=(lb, np.inf))
    assert np.linalg.norm(A @ fit.x - rhs) <= 0.02 * np.linalg.norm(rhs)
    # the same fit with tangential multipliers only fails: the wall's reaction is not tangential
    tang = np.stack([-nrm[held, 1], nrm[held, 0]], axis=1)
    Kt = np.concatenate([PhiK.T.multiply(tang[:, a]).toarray() for a in range(d)], axis=0)
    fit_t = lsq_linear(np.concatenate([Bm, Kt], axis=1), rhs)
    assert np.linalg.norm(np.concatenate([Bm, Kt], axis=1) @ fit_t.x - rhs) >= 0.2 * np.linalg.norm(rhs)
    # and the block really slid: the held points moved along the wall, not just into it
    u = xk[held] - s.kx[held]
    ut = np.linalg.norm(u - np.einsum("ij,ij->i", u, nrm[held])[:, None] * nrm[held], axis=1)
    assert ut.mean() > 0.2, ut.mean()


@pytest.mark.slow
def test_converged_contact_state_does_not_depend_on_the_time_step(taichi_f64):
    """The phantom relaxed to 1e-7 mm at the solver's step and at half of it: the contact projection lands near
    the nearest feasible state (projected Gauss-Seidel), so the equilibrium is the same up to where the projection
    lands within the feasible set. Measured 0.0103 mm (max)."""
    import dataclasses

    from tests.models import phantom_model

    m = phantom_model(node_spacing=3.0, cell_size=2.0)
    s = build_system(m)
    u = []
    for f in (1.0, 4.0):
        sf = dataclasses.replace(s, dt=s.dt / np.sqrt(f), lam_max=s.lam_max * f)
        run = solve(m, SolveSettings(tolerance=1e-7, estimate_lambda_max=False), system=sf)
        u.append(m.node_sf.interpolate(run.nodal))
    assert np.abs(u[0] - u[1]).max() <= 0.012, np.abs(u[0] - u[1]).max()


def _demo_relax(tolerance, overrides=()):
    from fuzzy_mtled.app.case import load_case
    from fuzzy_mtled.app.cli import demo_case_path
    from fuzzy_mtled.app.pipeline import prepare

    case, _ = load_case(demo_case_path(), list(overrides))
    m = prepare(case).model
    run = solve(m, SolveSettings(tolerance=tolerance))
    assert run.converged
    return m, run


@pytest.mark.slow
def test_two_integration_points_per_node_relax_fast_and_eq9_holds(taichi_f64):
    """The demo at its cell size (2.2 integration points per node) relaxes to 1e-5 mm in 1000 steps, and its
    default-tolerance result lies within the tolerance of that (eq. 9 is honest). One point per node (cell size =
    node spacing) leaves near-zero-energy nodal patterns (2800 steps to 1e-5 mm, and the spurious boundary modes
    of the block tests): that case is refused before any work."""
    from fuzzy_mtled.preprocessing import InputError

    m, tight = _demo_relax(1e-5)
    assert m.quadrature_warning() is None and m.n_points > 2 * m.n_nodes
    assert tight.steps <= 2500, tight.steps
    _, loose = _demo_relax(0.01)
    err = np.linalg.norm(m.node_sf.interpolate(loose.nodal) - m.node_sf.interpolate(tight.nodal), axis=1)
    assert err.max() <= 0.01, err.max()  # measured 0.0034 mm
    with pytest.raises(InputError, match="fewer than 1.5 in 2D"):
        _demo_relax(1e-5, ["discretisation.cell_size=3.0"])


def _point_strain_operator(m):
    """(Q d d, N d): the small strain at the integration points of nodal parameters, sym(sum_j u_j (x) grad phi_j)."""
    d, Q, N = m.dim, m.n_points, m.n_nodes
    rows = m.sf.rows()
    B = np.zeros((Q, d, d, N, d))
    for a in range(d):
        for b in range(d):
            np.add.at(B, (rows, a, b, m.sf.indices, a), 0.5 * m.sf.grad[:, b])
            np.add.at(B, (rows, a, b, m.sf.indices, b), 0.5 * m.sf.grad[:, a])
    return B.reshape(Q * d * d, N * d)


def test_the_strain_check_passes_smooth_fields_and_flags_patterns_the_points_do_not_strain():
    """strain_sampling_ratio: 1 for a linear field (both rules exact), about 1 for a quadratic one; above the limit
    for the least-strained pattern of a one-point-per-node quadrature (measured 3.8: its strain is at the nodes)."""
    from fuzzy_mtled.taichi_kernels.relax import STRAIN_RATIO_LIMIT, strain_sampling_ratio

    def ratio(m, u):
        return strain_sampling_ratio(m.sf, m.node_sf, m.weights, m.n_nodes, u)

    m = block_model(shape=(15, 10, 0), spacing=2.0, node_spacing=3.0, cell_size=2.0)
    X = m.nodes
    np.testing.assert_allclose(ratio(m, X @ np.array([[0.02, -0.01], [0.015, -0.03]]).T), 1.0, rtol=0, atol=1e-9)
    assert abs(ratio(m, 1e-3 * np.stack([X[:, 0] ** 2, X[:, 0] * X[:, 1]], 1)) - 1.0) <= 0.05
    assert ratio(m, np.broadcast_to([0.3, -0.2], X.shape)) == 1.0  # a translation strains nothing
    one = block_model(shape=(15, 10, 0), spacing=2.0, node_spacing=3.0, cell_size=3.0)
    assert one.n_points <= 1.05 * one.n_nodes
    _, s, Vt = np.linalg.svd(_point_strain_operator(one), full_matrices=False)
    assert s[-3:].max() <= 1e-9 * s[0] < s[-4]  # three rigid motions, then the least-strained pattern
    assert ratio(one, 1e-3 * Vt[-4].reshape(one.n_nodes, 2) / np.abs(Vt[-4]).max()) > 2 * STRAIN_RATIO_LIMIT


def test_the_strain_check_names_where_the_nodes_see_more_strain_than_the_points():
    """strain_excess_node: a linear field with one node's parameters kinked; the node it names lies within one
    node spacing of the kink, inside the block and on its boundary (measured 0-4 mm, 3 mm nodes)."""
    from fuzzy_mtled.taichi_kernels.relax import strain_excess_node

    m = block_model(shape=(15, 10, 0), spacing=2.0, node_spacing=3.0, cell_size=2.0)
    X = m.nodes
    u = X @ np.array([[0.002, -0.001], [0.0015, -0.003]]).T
    for k in range(0, m.n_nodes, 7):
        v = u.copy()
        v[k] += [0.05, -0.03]
        j = strain_excess_node(m.sf, m.node_sf, m.weights, m.n_nodes, v)
        assert np.linalg.norm(X[j] - X[k]) <= 1.5 * 3.0, (k, j)


def test_a_state_over_the_strain_limit_fails_and_writes_nothing(tmp_path, taichi_f64, monkeypatch):
    """The check runs after termination in every run: with the limit below the tiny phantom's own ratio (about 1)
    the run fails as not converged, naming the ratio, and leaves no result file."""
    import fuzzy_mtled.taichi_kernels.relax as relax
    from fuzzy_mtled.app.case import load_case
    from fuzzy_mtled.app.run import run_case
    from tests.phantoms import brain_phantom
    from tests.runner import CASE

    img, _, _ = brain_phantom(shape=(70, 56))
    np.save(tmp_path / "img.npy", img)
    (tmp_path / "case.toml").write_text(CASE)
    case, text = load_case(str(tmp_path / "case.toml"), ["solver.tolerance=0.05"])
    ok = run_case(case, text, str(tmp_path / "ok"), progress=False)
    assert 0.9 <= ok.strain_ratio <= 1.2
    monkeypatch.setattr(relax, "STRAIN_RATIO_LIMIT", 0.5 * ok.strain_ratio)
    with pytest.raises(relax.SolveFailed, match=r"spurious mode: .* the strain sampled at the nodes is .* node at x = \["):
        run_case(case, text, str(tmp_path / "bad"), progress=False)
    assert not (tmp_path / "bad" / "result.h5").exists()
