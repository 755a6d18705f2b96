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


def _cut_domain(d):
    """A 16 mm square (cube) domain of 1 mm voxels with a cut through it: the plane x = 0 for y <= 2 (and |z| <= 3 in
    3D), an edge inside at y = 2 (and the cube's faces beyond |z| = 3)."""
    from dataclasses import replace

    from fuzzy_mtled.preprocessing.blade import Cut

    mask = np.ones((16,) * d, bool)
    dom = make_domain(mask, np.ones(d), np.full(d, -7.5), fairing=False)
    half = np.array([5.0] + ([3.0] if d == 3 else []))
    cut = Cut(centre=np.array([0.0, -3.0] + ([0.0] if d == 3 else [])), frame=np.eye(d), half=half)
    return replace(dom, cuts=(cut,)), cut


@pytest.mark.parametrize("d", [2, 3])
def test_the_diffracted_distance_and_its_gradient(d):
    """Across the cut the weight's distance is the diffraction criterion's ((s1 + s2) / s0)^2 s0 around the cut's
    edge (>= the straight distance, equal where the path grazes the edge), elsewhere the straight one; its gradient
    matches central differences."""
    from fuzzy_mtled.preprocessing.mls import diffracted

    dom, cut = _cut_domain(d)
    rng = np.random.default_rng(0)
    x, xj = rng.uniform(-4, 4, (3000, d)), rng.uniform(-4, 4, (3000, d))
    dist, grad = diffracted(dom, x, xj)
    across = cut.crosses(x, xj)
    straight = np.linalg.norm(x - xj, axis=1)
    np.testing.assert_allclose(dist[~across], straight[~across], rtol=1e-14)
    assert across.sum() > 300 and np.all(dist[across] >= straight[across] * (1 - 1e-12))
    # a pair on either side of the plane, the straight segment through the edge (y = 2): the two agree there
    a, b = np.array([[-1.0, 1.0] + [0.0] * (d - 2)]), np.array([[1.0, 3.0] + [0.0] * (d - 2)])
    np.testing.assert_allclose(diffracted(dom, a, b)[0], np.linalg.norm(a - b), rtol=1e-9)
    e = 1e-6
    for k in range(d):
        step = np.zeros(d)
        step[k] = e
        fd = (diffracted(dom, x + step, xj)[0] - diffracted(dom, x - step, xj)[0]) / (2 * e)
        smooth = np.isfinite(fd) & (cut.crosses(x + step, xj) == cut.crosses(x - step, xj))
        np.testing.assert_allclose(fd[smooth], grad[smooth, k], rtol=0, atol=1e-6)


@pytest.mark.parametrize("d", [2, 3])
def test_shape_functions_beside_a_cut_reproduce_linear_fields_and_stay_continuous_around_its_edge(d):
    """With nodes doubled on the cut's faces, MLS beside the cut is still a partition of unity with linear (and
    gradient) reproduction; around the cut's edge the shape functions are continuous (the diffraction criterion:
    a step along a fine circle about the edge is as small as the step's length allows), while across the cut
    they jump (a node's value on one face does not reach the other)."""
    dom, cut = _cut_domain(d)
    g = np.arange(-7.0, 7.01, 1.0)
    lattice = np.stack(np.meshgrid(*[g] * d, indexing="ij"), -1).reshape(-1, d)
    on = np.abs(lattice[:, 0]) < 1e-9
    inside = cut.crosses(lattice[on] - [[1.0] + [0.0] * (d - 1)], lattice[on] + [[1.0] + [0.0] * (d - 1)])
    plane = lattice[on][inside]
    off = np.eye(d)[0] * 1e-6
    nodes = np.concatenate([lattice[~on], lattice[on][~inside], plane + off, plane - off])
    radii = np.full(len(nodes), 2.2)
    rng = np.random.default_rng(2)
    pts = rng.uniform(-4.0, 4.0, (600, d))
    sf = shape_functions(pts, nodes, radii, domain=dom)
    A = rng.standard_normal((d, d))
    np.testing.assert_allclose(sf.interpolate(nodes @ A.T + 0.3), pts @ A.T + 0.3, rtol=0, atol=1e-9)
    np.testing.assert_allclose(sf.gradient(nodes @ A.T + 0.3), np.broadcast_to(A, (len(pts), d, d)), rtol=0, atol=1e-9)
    # a circle of radius 0.3 mm about the edge point (0, 2, 0), in the plane z = 0.2
    th = np.linspace(-np.pi, np.pi, 3601)
    circle = np.zeros((len(th), d))
    circle[:, 0], circle[:, 1] = 0.3 * np.cos(th), 2.0 + 0.3 * np.sin(th)
    if d == 3:
        circle[:, 2] = 0.2
    M = shape_functions(circle, nodes, radii, domain=dom, gradients=False).matrix(len(nodes)).toarray()
    step = np.abs(np.diff(M, axis=0)).max(axis=1)
    across = np.abs(th[:-1] + np.pi / 2) < 0.01  # where the circle passes through the cut (below the edge)
    assert step[across].max() > 0.05
    assert step[~across].max() < 2e-3, step[~across].max()
