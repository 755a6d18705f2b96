"""Loading and boundary node sets (paper §4.1-4.2): enforced craniotomy displacements, contact nodes.

"Displacement - zero traction" loading: surface nodes in the craniotomy area get enforced displacements;
every other surface node is a contact node against the rigid skull (the initial boundary).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from .errors import InputError


# The craniotomy pushes the exposed surface inward along its normal at the scale of the craniotomy, not of
# the voxel staircase: the direction comes from the distance field smoothed over this width [mm]. With the
# skull's one-voxel smoothing, neighbouring voxel faces differ by up to ~20 degrees, which shears the
# surface layer under a 5-7 mm enforced displacement.
LOADING_NORMAL_SIGMA = 3.0


def loading_normals(domain, x: np.ndarray) -> np.ndarray:
    """(n, d) unit outward normals at boundary points x (n, d) mm for the enforced craniotomy displacement."""
    return domain.outward_normal(x, sigma=LOADING_NORMAL_SIGMA)


@dataclass(frozen=True)
class Loading:
    loaded: np.ndarray  # (N,) bool, nodes with an enforced displacement
    prescribed: np.ndarray  # (N, d) float64 mm, final enforced displacement (zero where not loaded)
    contact: np.ndarray  # (N,) bool, surface nodes in frictionless contact with the rigid skull
    centre: np.ndarray | None = None  # (d,) mm, the craniotomy's centre on the surface (parametric craniotomy only)
    # (N, d) float64 mm: the enforced displacement the load ramp starts from (a later stage: the last stage's at
    # these nodes); None: from rest
    initial: np.ndarray | None = None
    # (N, d) float64 Pa mm^(d-1): the nodal body force of gravity (body_force), a dead load; None: none
    body: np.ndarray | None = None
    # a retraction's rigid blade (preprocessing.blade.Blade), held off every contact node, moved by the load ramp
    blade: object | None = None
    skull: bool = True  # the contact nodes are held by the skull too (False: by the blade only, [contact] skull = "none")


def body_force(sf, weights: np.ndarray, density: float, acceleration, n_nodes: int) -> np.ndarray:
    """(N, d) Pa mm^(d-1): the nodal body force of a uniform acceleration, b_j = int phi_j rho a dV, by the model's
    quadrature: sum_q w_q phi_j(x_q) rho a. ``sf``: the shape functions at the integration points, ``weights`` (Q,)
    mm^d, ``density`` kg/m^3, ``acceleration`` (d,) m/s^2. Units: rho a [N/m^3] = 1e-3 Pa/mm. MLS shape functions
    form a partition of unity, so the nodal forces sum to the brain's weight rho a V."""
    a = np.asarray(acceleration, np.float64)
    share = np.bincount(sf.indices, weights=np.repeat(weights, sf.counts()) * sf.phi, minlength=n_nodes)
    return share[:, None] * (density * 1e-3 * a)[None, :]


def craniotomy_profile(s: np.ndarray, radius: float, depth: float) -> np.ndarray:
    """Enforced inward displacement magnitude [mm] at distance ``s`` [mm] from the craniotomy centre:
    depth x (1 + cos(pi s / radius)) / 2 inside the radius (smooth, peak ``depth``), zero outside."""
    s = np.asarray(s, dtype=np.float64)
    return np.where(s < radius, depth * 0.5 * (1.0 + np.cos(np.pi * s / radius)), 0.0)


def craniotomy(nodes, surface, normals, centre, radius: float, depth: float, anchors=None) -> Loading:
    """Parametric craniotomy: surface nodes within ``radius`` [mm] of the craniotomy's centre on the surface move
    along the inward normal by the smooth profile; the rest of the surface is contact.

    The centre on the surface is the point of ``anchors`` (M, d) mm nearest ``centre``; the model passes the
    domain's boundary quadrature points, so the loading does not move with the node spacing (with the surface nodes
    as anchors, the default, it did: verify case 2's centre moved 2.2 mm from 3 mm to 1.5 mm nodes, which at
    the profile's slope of up to depth pi / (2 radius) = 0.46 mm/mm changed the enforced displacements by ~1 mm)."""
    centre = np.asarray(centre, dtype=np.float64)
    if centre.shape != (nodes.shape[1],):
        raise InputError(f"[loading] centre must have {nodes.shape[1]} coordinates, got {centre.tolist()}")
    if not radius > 0:
        raise InputError(f"[loading] radius = {radius}: must be > 0")
    sidx = np.flatnonzero(surface)
    anchors = nodes[sidx] if anchors is None or len(anchors) == 0 else np.asarray(anchors, dtype=np.float64)
    dist, k = cKDTree(anchors).query(centre)
    if dist > radius:
        raise InputError(
            f"[loading] centre = {centre.tolist()} is {dist:.1f} mm from the brain surface (more than radius = {radius} mm)"
        )
    c0 = anchors[k]
    s = np.linalg.norm(nodes[sidx] - c0, axis=1)
    mag = craniotomy_profile(s, radius, depth)
    loaded = np.zeros(len(nodes), bool)
    loaded[sidx[mag > 0]] = True
    prescribed = np.zeros_like(nodes)
    prescribed[sidx] = -normals[sidx] * mag[:, None]
    prescribed[~loaded] = 0.0
    if not loaded.any():
        raise InputError(f"[loading] the craniotomy (radius = {radius} mm) loads no surface node: the nearest lies "
                         f"{s.min():.1f} mm from its centre; increase radius or decrease node_spacing")
    return Loading(loaded=loaded, prescribed=prescribed, contact=surface & ~loaded, centre=c0.copy())


# listed points per surface node in the fit of its displacement (surface_displacements): enough to span a face
# of the surface in 3D (and both faces at an edge) with some to spare
FIT_NEIGHBOURS = {2: 6, 3: 12}
# a direction in which the listed points spread less than this fraction of their widest spread is not fitted:
# points on a flat face say nothing of the displacement's change along its normal (a curved one's do, and are fitted)
FIT_SPREAD = 1e-3


def linear_fit(x: np.ndarray, points: np.ndarray, vectors: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """(n, d) mm: the displacement at ``x`` (n, d) mm by a weighted linear least-squares fit (moving least squares,
    weights 1 / distance^2) to each point's ``points`` (n, k, d) mm, ``vectors`` (n, k, d) mm at distances ``dist``
    (n, k) mm. Exact for a linear field in the directions the points span, and at a listed point; in the others
    (a flat face's normal, a single line of points) the field is taken constant. Why not inverse-distance weighting:
    it is exact only for a constant, so a linear field listed along a face is off by up to its gradient times the
    distance to the nearest listed point."""
    n, k, d = points.shape
    X = points - x[:, None, :]
    h = np.maximum(dist.max(axis=1), 1e-9)[:, None, None]  # mm: the neighbourhood's size (a single listed point: any)
    Xc = (points - points.mean(axis=1, keepdims=True)) / h
    _, sv, Vt = np.linalg.svd(Xc, full_matrices=False)  # the points' spread: sv (n, min(k, d)), directions Vt
    keep = sv > FIT_SPREAD * np.maximum(sv[:, :1], 1e-300)
    keep &= sv[:, :1] > 1e-9  # all the points at one place: a constant
    T = Vt * keep[:, :, None]  # (n, r, d) the spanned directions, the others zeroed
    A = np.concatenate([np.ones((n, k, 1)), np.einsum("nkd,nrd->nkr", X / h, T)], axis=2)  # (n, k, 1 + r)
    sw = 1.0 / np.maximum(dist, 1e-9 * h[:, :, 0])  # sqrt of the weights 1 / d^2
    coef = np.linalg.pinv(A * sw[:, :, None], rcond=1e-13) @ (vectors * sw[:, :, None])  # (n, 1 + r, d)
    return coef[:, 0, :]


def surface_displacements(nodes, surface, points, vectors, match_distance: float, path: str = "surface displacements",
                          hold: bool = False) -> Loading:
    """Measured surface displacements: every surface node whose nearest listed point is within
    ``match_distance`` [mm] is loaded, with the displacement fitted to its nearest listed points
    (:func:`linear_fit`; exact for a linear field and at a listed point). Other surface nodes are contact nodes.
    All-zero displacements move nothing and are refused, unless ``hold``: a fixture that a later stage's body force
    loads."""
    points = np.asarray(points, dtype=np.float64)
    vectors = np.asarray(vectors, dtype=np.float64)
    d = nodes.shape[1]
    if points.ndim != 2 or points.shape[1] != d or vectors.shape != points.shape:
        raise InputError(f"{path}: expected columns for {d} coordinates and {d} displacement components")
    if len(points) == 0:
        raise InputError(f"{path}: no points")
    sidx = np.flatnonzero(surface)
    k = min(FIT_NEIGHBOURS[d], len(points))
    dist, idx = cKDTree(points).query(nodes[sidx], k=k)
    dist, idx = dist.reshape(len(sidx), k), idx.reshape(len(sidx), k)
    hit = dist[:, 0] <= match_distance
    if not hit.any():
        raise InputError(f"{path}: no listed point is within match_distance = {match_distance} mm of a surface node")
    u = linear_fit(nodes[sidx[hit]], points[idx[hit]], vectors[idx[hit]], dist[hit])
    loaded = np.zeros(len(nodes), bool)
    loaded[sidx[hit]] = True
    prescribed = np.zeros_like(nodes)
    prescribed[sidx[hit]] = u
    if not hold and not np.abs(u).max() > 0:
        raise InputError(f"{path}: every listed displacement is zero: the loading moves nothing (it may hold the surface "
                         "only for a later gravity stage)")
    return Loading(loaded=loaded, prescribed=prescribed, contact=surface & ~loaded)


def nearest_in(points: np.ndarray, x: np.ndarray, surface: np.ndarray, nodes: np.ndarray) -> np.ndarray:
    """(K,) bool over the boundary quadrature points ``points`` (K, d) mm (the smooth surface's element
    midpoints / centroids): those whose nearest surface node (``x`` (N, d) mm, ``surface`` (N,) bool) is one of
    ``nodes`` (N,) bool. With the contact nodes these are the contact points: the skull holds the approximated
    position of every one of them, not only of the contact nodes (between nodes a node spacing apart the
    approximated surface would otherwise bulge through the skull); with the loaded nodes, the loaded surface."""
    if not np.any(nodes) or not np.any(surface) or len(points) == 0:
        return np.zeros(len(points), bool)
    return np.asarray(nodes)[nearest_surface_node(points, x, surface)]


def nearest_surface_node(points: np.ndarray, x: np.ndarray, surface: np.ndarray) -> np.ndarray:
    """(K,) int: the index (into ``x`` (N, d) mm) of the surface node (``surface`` (N,) bool) nearest each of
    ``points`` (K, d) mm."""
    surf = np.flatnonzero(surface)
    _, near = cKDTree(x[surf]).query(points)
    return surf[np.asarray(near, np.int64)]
