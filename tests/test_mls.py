"""MLS shape functions: partition of unity, linear reproduction, gradients, visibility, errors."""
import numpy as np
import pytest

from fuzzy_mtled.preprocessing import InputError
from fuzzy_mtled.preprocessing.domain import make_domain
from fuzzy_mtled.preprocessing.mls import quartic_spline, shape_functions, support_radii


def jittered_lattice(d, n, h=1.0, jitter=0.3, seed=0):
    rng = np.random.default_rng(seed)
    g = np.stack(np.meshgrid(*[np.arange(n) * h] * d, indexing="ij"), -1).reshape(-1, d)
    return g + rng.uniform(-jitter * h, jitter * h, g.shape)


@pytest.mark.parametrize("d,n", [(2, 24), (3, 11)])
def test_partition_of_unity_and_linear_reproduction(d, n):
    nodes = jittered_lattice(d, n)
    radii = support_radii(nodes, 2.5)
    rng = np.random.default_rng(1)
    pts = rng.uniform(2.0, n - 3.0, (1200, d))
    sf = shape_functions(pts, nodes, radii)
    rows = sf.rows()
    a = np.arange(1, d + 1) * 0.7
    lin = nodes @ a + 0.3
    # values: sum phi = 1, sum phi x_j = x
    np.testing.assert_allclose(np.bincount(rows, sf.phi, len(pts)), 1.0, rtol=0, atol=1e-10)
    np.testing.assert_allclose(sf.interpolate(lin), pts @ a + 0.3, rtol=0, atol=1e-10)
    np.testing.assert_allclose(sf.interpolate(nodes), pts, rtol=0, atol=1e-10)
    # gradients: sum grad phi = 0, sum grad phi x_j = I
    gsum = np.zeros((len(pts), d))
    np.add.at(gsum, rows, sf.grad)
    np.testing.assert_allclose(gsum, 0.0, atol=1e-10)
    np.testing.assert_allclose(sf.gradient(nodes), np.broadcast_to(np.eye(d), (len(pts), d, d)), rtol=0, atol=1e-10)
    A = rng.standard_normal((d, d))  # an affine displacement has the constant gradient A everywhere
    np.testing.assert_allclose(sf.gradient(nodes @ A.T + 0.3), np.broadcast_to(A, (len(pts), d, d)), rtol=0, atol=1e-10)


@pytest.mark.parametrize("d,n", [(2, 16), (3, 8)])
def test_gradients_match_central_differences(d, n):
    nodes = jittered_lattice(d, n, seed=3)
    radii = support_radii(nodes, 2.2)
    pts = np.random.default_rng(4).uniform(2.0, n - 3.0, (40, d))
    sf = shape_functions(pts, nodes, radii)
    G = np.zeros((len(pts), len(nodes), d))
    G[sf.rows(), sf.indices] = sf.grad
    h = 1e-6
    for a in range(d):
        e = np.zeros(d)
        e[a] = h
        fp = shape_functions(pts + e, nodes, radii, gradients=False).matrix(len(nodes)).toarray()
        fm = shape_functions(pts - e, nodes, radii, gradients=False).matrix(len(nodes)).toarray()
        np.testing.assert_allclose((fp - fm) / (2 * h), G[:, :, a], atol=1e-7)


def test_quartic_spline_is_c1_at_the_support_edge():
    w, dw = quartic_spline(np.array([0.0, 1.0 - 1e-9, 1.0, 2.0]))
    np.testing.assert_allclose(w, [1.0, 0.0, 0.0, 0.0], atol=1e-8)
    np.testing.assert_allclose(dw, [0.0, 0.0, 0.0, 0.0], atol=1e-7)


def test_visibility_c_shaped_domain():
    """Two arms of a C separated by a 3-voxel slot: no point takes support from the other arm. (A 2-voxel slot
    closes: the surface's smoothing of 1.5 voxels lifts its middle to 0.505, preprocessing/surface.py.)"""
    mask = np.zeros((40, 30), bool)
    mask[2:38, 2:28] = True
    mask[10:38, 13:16] = False  # the slot: arms x in [2, 13) and [16, 28) below y < 10 are joined
    dom = make_domain(mask, [1.0, 1.0], [0.0, 0.0])
    g = np.stack(np.meshgrid(np.arange(2, 38, 1.5), np.arange(2, 28, 1.5), indexing="ij"), -1).reshape(-1, 2)
    nodes = g[dom.contains(g)]
    radii = support_radii(nodes, 2.5)
    pts = np.stack(np.meshgrid(np.arange(16.0, 36.0, 1.0), np.concatenate([np.arange(3, 12.0), np.arange(16, 27.0)]), indexing="ij"), -1).reshape(-1, 2)
    pts = pts[dom.contains(pts)]
    sf = shape_functions(pts, nodes, radii, domain=dom)
    side_p = pts[sf.rows(), 1] < 14.0
    side_n = nodes[sf.indices, 1] < 14.0
    assert np.all(side_p == side_n)
    # without visibility the slot is bridged (the check above is not vacuous)
    sf0 = shape_functions(pts, nodes, radii)
    assert np.any((pts[sf0.rows(), 1] < 14.0) != (nodes[sf0.indices, 1] < 14.0))
    np.testing.assert_allclose(np.bincount(sf.rows(), sf.phi), 1.0, atol=1e-10)


def test_too_few_supports_is_an_error_naming_the_position():
    nodes = jittered_lattice(2, 6, h=3.0)
    with pytest.raises(InputError, match=r"point at \[100\.0, 100\.0\] mm has 0 supporting nodes"):
        shape_functions(np.array([[100.0, 100.0]]), nodes, support_radii(nodes, 2.0))
