"""Closed-form and contact checks of the full solver (float64, CPU)."""
import numpy as np
import pytest

from app.solve import relax
from taichi_kernels.neohookean import second_piola_kirchhoff
from taichi_kernels.reference import deformation_gradients
from taichi_kernels.system import build_system
from tests.models import block_model, face_loading


@pytest.mark.xfail(strict=True, reason="known defect: mean error 0.22 mm (bottom layer sags, boundary nodal parameters zig-zag); contact acts on MLS nodal parameters, see issue 3 note")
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


def test_heterogeneous_phantom_converges_within_2000_steps_without_penetrating(taichi_f64):
    """Paper materials (parenchyma 3000/0.49, ventricles 10/0.1, tumour 6000/0.49) on a blurred phantom,
    craniotomy loading, rigid skull: converged in <= 2000 steps, contact nodes stay inside the skull."""
    from taichi_kernels.solver import TLEDSolver
    from tests.test_preprocessing import phantom_model

    m = phantom_model(node_spacing=3.0, cell_size=3.0)
    s = build_system(m)
    run = relax(TLEDSolver(s, 5000), 0.01, 50, 2000)
    assert run.converged and run.steps <= 2000
    k = s.knode
    gap = m.domain.skull_distance(m.nodes[k] + run.nodal[k]) - s.koff
    assert gap.max() <= 1e-3
    # the loaded surface moved inward by the prescribed amount (approximated displacement)
    u = m.node_sf.interpolate(run.nodal)
    np.testing.assert_allclose(u[s.bnode], s.ubar, atol=1e-6)
