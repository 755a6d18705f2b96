"""Closed-form and contact checks of the full solver (float64, CPU)."""
import numpy as np
import pytest

from app.solve import relax
from taichi_kernels.neohookean import second_piola_kirchhoff
from taichi_kernels.reference import contact_gaps, contact_positions, deformation_gradients, internal_forces
from taichi_kernels.system import build_system
from tests.models import block_model, face_loading


@pytest.mark.xfail(strict=True, reason="known defect: mean error 0.21 mm (boundary nodal parameters zig-zag, the mode the rollers test shows), see README")
def test_confined_compression_reproduces_the_exact_linear_field(taichi_f64):
    """A block in rigid frictionless walls compressed 5% from the top: u = (0, -delta (y - y0) / H)."""
    from taichi_kernels.solver import TLEDSolver

    kw = {"shape": (12, 10, 0), "spacing": 2.0}
    base = block_model(**kw)
    y0, y1 = base.nodes[:, 1].min(), base.nodes[:, 1].max()
    delta = 0.05 * (y1 - y0)
    m = block_model(**kw, loading=face_loading(kw, {(1, 1): [0.0, -delta]}))
    s = build_system(m)
    run = relax(TLEDSolver(s, 20000), 1e-4, 50, 20000, ramp_steps=100)
    assert run.converged
    u = m.node_sf.interpolate(run.nodal)
    exact = np.stack([np.zeros(len(m.nodes)), -delta * (m.nodes[:, 1] - y0) / (y1 - y0)], axis=1)
    err = np.linalg.norm(u - exact, axis=1)
    assert err.mean() <= 0.01, err.mean()
    # stress: uniform F = diag(1, 1 - 0.05) gives the closed-form S_yy at the integration points
    F = deformation_gradients(s, run.nodal)
    lam = 1.0 - delta / (y1 - y0)
    S_exact = second_piola_kirchhoff(np.diag([1.0, lam])[None], m.mu[:1], m.kappa[:1])[0]
    S = second_piola_kirchhoff(F, m.mu, m.kappa)
    inner = -m.domain.signed_distance(m.points) > 4.0
    np.testing.assert_allclose(np.median(S[inner, 1, 1]), S_exact[1, 1], rtol=0.02)


@pytest.mark.xfail(strict=True, reason="known defect: mean error 0.57 mm; with one Gauss point per cell the interior stays unstrained "
                   "(median F = I to 1e-4) while the nodal parameters along the roller faces zig-zag by ~1.5 mm; 2 points "
                   "per cell: 0.06 mm (issue 3, README)")
def test_uniaxial_compression_on_frictionless_rollers_matches_the_closed_form(taichi_f64):
    """Plane strain, rollers on the bottom (u_y = 0) and on the left face (u_x = 0, a symmetry plane), top
    face pushed down 5 % (u_y only), right face free: the homogeneous solution F = diag(lambda_x, 0.95) with
    lambda_x from P_xx = 0. The approximated displacement is that affine field, and S_yy and the lateral
    stretch at the interior integration points are the closed-form neo-Hookean values."""
    from dataclasses import replace

    from scipy.optimize import brentq

    from preprocessing.boundary import Loading
    from taichi_kernels.neohookean import first_piola_kirchhoff
    from taichi_kernels.solver import TLEDSolver

    m = block_model(shape=(12, 10, 0), spacing=2.0, nu=0.45, contact=False)
    lo, hi = m.nodes.min(axis=0), m.nodes.max(axis=0)
    H = hi[1] - lo[1]
    delta = 0.05 * H
    X = m.nodes
    bottom, top = m.surface & (np.abs(X[:, 1] - lo[1]) < 1e-9), m.surface & (np.abs(X[:, 1] - hi[1]) < 1e-9)
    left = m.surface & (np.abs(X[:, 0] - lo[0]) < 1e-9)
    loaded = bottom | top | left
    prescribed = np.zeros_like(X)
    prescribed[top, 1] = -delta
    comp = np.zeros((m.n_nodes, 2), bool)
    comp[bottom | top, 1] = True  # rollers: only the normal component is prescribed
    comp[left, 0] = True
    m = replace(m, loading=Loading(loaded=loaded, prescribed=prescribed, contact=np.zeros(m.n_nodes, bool)))
    s = build_system(m, components=comp)
    run = relax(TLEDSolver(s, 20000), 1e-4, 50, 20000, ramp_steps=100)
    assert run.converged
    lam_y = 1.0 - delta / H
    mu, kappa = m.mu[:1], m.kappa[:1]
    lam_x = brentq(lambda lx: first_piola_kirchhoff(np.diag([lx, lam_y])[None], mu, kappa)[0, 0, 0], 0.9, 1.2)
    exact = np.stack([(lam_x - 1.0) * (X[:, 0] - lo[0]), (lam_y - 1.0) * (X[:, 1] - lo[1])], axis=1)
    u = m.node_sf.interpolate(run.nodal)
    err = np.linalg.norm(u - exact, axis=1)
    assert err.mean() <= 0.01 and err.max() <= 0.05, (err.mean(), err.max())
    F = deformation_gradients(s, run.nodal)
    inner = -m.domain.signed_distance(m.points) > 4.0
    np.testing.assert_allclose(np.median(F[inner, 0, 0]), lam_x, atol=1e-3)
    S_exact = second_piola_kirchhoff(np.diag([lam_x, lam_y])[None], mu, kappa)[0]
    S = second_piola_kirchhoff(F, m.mu, m.kappa)
    np.testing.assert_allclose(np.median(S[inner, 1, 1]), S_exact[1, 1], rtol=0.02)
    assert abs(np.median(S[inner, 0, 0])) <= 0.02 * abs(S_exact[1, 1])  # traction-free right face: S_xx ~ 0


def test_heterogeneous_phantom_converges_within_2000_steps_without_penetrating(taichi_f64):
    """Paper materials (parenchyma 3000/0.49, ventricles 10/0.1, tumour 6000/0.49) on a blurred phantom,
    craniotomy loading, rigid skull: converged in <= 2000 steps, contact nodes stay inside the skull."""
    from taichi_kernels.solver import TLEDSolver
    from tests.test_preprocessing import phantom_model

    m = phantom_model(node_spacing=3.0, cell_size=3.0)
    s = build_system(m)
    run = relax(TLEDSolver(s, 5000), 0.01, 50, 2000)
    assert run.converged and run.steps <= 2000
    gap, _ = contact_gaps(s, run.nodal)  # contact holds approximated positions (boundary faces), not parameters
    assert len(gap) > s.knode.size and gap.max() <= 1e-3, gap.max()
    # the loaded surface moved inward by the prescribed amount (approximated displacement)
    u = m.node_sf.interpolate(run.nodal)
    np.testing.assert_allclose(u[s.bnode], s.ubar, atol=1e-6)


def test_block_pressed_onto_a_curved_wall_slides_without_friction_or_penetration(taichi_f64):
    """A disc segment (flat top, circular bottom = the rigid wall) whose top is pushed down and sideways:
    at equilibrium no contact point (boundary face) is outside the wall (<= 1e-3 mm), the reactions are
    normal to the wall (the internal forces are balanced by multipliers along the wall normals at the
    contact points plus the loaded nodes' reactions), and the block slid along the wall. Converges in a few
    hundred steps (damping changes kicked the constrained equilibrium before beta was held fixed)."""
    from scipy.optimize import lsq_linear
    from scipy.sparse import csr_matrix

    from preprocessing import build_model
    from preprocessing.image import Image
    from taichi_kernels.solver import TLEDSolver
    from tests.models import uniform_classification

    n, h = 40, 1.0
    x, y = np.meshgrid(np.arange(n) - n / 2 + 0.5, np.arange(n) - n / 2 + 0.5, indexing="ij")
    mask = (x**2 + y**2 <= 15.0**2) & (y <= 6.0)
    im = Image(mask.astype(float), np.full(2, h), np.zeros(2), np.eye(3), "segment")
    base = build_model(im, mask, uniform_classification(mask), [3000.0], [0.45], 1000.0, 2.0, 2.0, 1, 2.0, True)
    X = base.nodes[base.surface]
    top = np.abs(X[:, 1] - X[:, 1].max()) < 1e-9
    load = {"type": "surface-displacements", "points": X[top], "vectors": np.tile([1.5, -1.0], (top.sum(), 1)), "match_distance": 1e-6}
    m = build_model(im, mask, uniform_classification(mask), [3000.0], [0.45], 1000.0, 2.0, 2.0, 1, 2.0, True, loading=load)
    s = build_system(m)
    run = relax(TLEDSolver(s, 20000), 1e-3, 50, 20000, ramp_steps=100)
    assert run.converged and run.steps <= 1000, run.steps
    gap, nrm = contact_gaps(s, run.nodal)
    assert gap.max() <= 1e-3, gap.max()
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
