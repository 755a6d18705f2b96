"""Constrained fairing: the smoothest surface that keeps every voxel of the mask on its own side.

A digitised smooth outline leaves a staircase; any surface that follows it (the 0.5 contour of the mask, smoothed
or not) keeps a ripple whose wavelength grows as the outline turns towards a grid axis, and whose slope error is what
holds frictionless sliding back. The mask does not say where the outline is, only which side of it each voxel centre
lies on: the true outline lies in the corridor between the inside and the outside centres. Fairing moves a starting
surface (the smoothed mask's contour) along its vertex normals by offsets h to the surface in that corridor whose mean
curvature varies least:

    minimise  E(h) = int |grad_s H|^2 dA     subject to   side_c * d_c(h) >= 0 for every voxel centre c near the surface,

where H is the (d-1)-fold mean curvature and d_c the signed distance of centre c to the surface (side +1 outside,
-1 inside). Circles and spheres have E = 0, so a digitised circle or sphere comes back as one, and the corridor keeps
what the voxels demand (a corner stays within its voxel instead of being rounded over the smoothing width). This is the
minimum-variation criterion of Moreton and Sequin (1992) with the corridor of Whitaker's constrained anti-aliasing
(1998); Whitaker's own flow minimises area, which draws the outline taut between the voxel centres it touches.

Discretisation, on the simplicial surface (segments in 2D, triangles in 3D) with piecewise-linear (P1) functions:
H = n . M^-1 K x at the vertices (K the P1 stiffness of the surface, the cotangent Laplacian in 3D; M its lumped
mass; n the vertex normal), E = H^T K H, and d_c linearised at its closest point (barycentric in its element). With
the operators taken at the current surface the problem is a convex quadratic program in h; it is solved by a
semismooth Newton method on a quadratic penalty of the constraints, in the mixed form (h, H) whose system keeps the
conditioning of one Laplacian instead of the sixth-order operator of h alone, and repeated from the moved surface.
Units: mm.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage, sparse
from scipy.sparse.linalg import splu
from scipy.spatial import cKDTree

BAND = 2.0  # voxels: the voxel centres within this (Euclidean) distance of the other side constrain the surface
OUTER = 2  # linearisations (operators and constraints taken at the moved surface)
REGULARISATION = 1e-10  # weight of |h|^2 (the energy's null space: translations), relative to the energy's diagonal
RHO = 1e-3  # ADMM's penalty, relative to the energy's diagonal
RELAXATION = 1.6  # ADMM's over-relaxation
ADMM_STEPS = 300  # at most
ADMM_TOL = 1e-5  # mm, primal and dual residuals
PENALTY = 1e4  # weight of a constraint's squared violation in the polish, relative to the energy's diagonal
POLISH = 4  # semismooth Newton steps after ADMM, at most
CLOSEST_CANDIDATES = 8  # elements (by centroid) searched for a point's closest point on the surface


@dataclass(frozen=True)
class SurfaceOperators:
    """P1 operators of a simplicial surface (V vertices, S elements) in d dimensions."""
    stiffness: sparse.csr_matrix  # (V, V) P1 stiffness (Laplace-Beltrami) [mm^(d-3)]
    mass: np.ndarray  # (V,) float64 mm^(d-1), lumped (each element's measure shared equally by its vertices)
    gradient: sparse.csr_matrix  # (S d, V) element gradients of a P1 function times sqrt(element measure)
    vertex_normals: np.ndarray  # (V, d) unit, measure-weighted element normals (the elements' orientation)
    element_normals: np.ndarray  # (S, d) unit, from the elements' orientation


def element_measures(X: np.ndarray, S: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(normals (S, d) unit, measures (S,) mm^(d-1)) of the segments / triangles S of vertices X (V, d) mm; the normal
    follows the orientation: (t_y, -t_x) of a segment, (b - a) x (c - a) of a triangle."""
    if X.shape[1] == 2:
        t = X[S[:, 1]] - X[S[:, 0]]
        n = np.stack([t[:, 1], -t[:, 0]], axis=1)
        w = np.linalg.norm(n, axis=1)
    else:
        n = np.cross(X[S[:, 1]] - X[S[:, 0]], X[S[:, 2]] - X[S[:, 0]])
        w = 0.5 * np.linalg.norm(n, axis=1)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300), w


def surface_operators(X: np.ndarray, S: np.ndarray) -> SurfaceOperators:
    """The P1 operators of the surface S (S, d) int on vertices X (V, d) mm (one code for segments and triangles)."""
    V, d = X.shape
    k = S.shape[1]
    E = np.stack([X[S[:, i]] - X[S[:, 0]] for i in range(1, k)], axis=2)  # (S, d, d-1) edge vectors
    G = np.einsum("sai,saj->sij", E, E)
    normals, measure = element_measures(X, S)
    # gradients of the barycentric coordinates in the element's plane: E G^-1, and -sum of those for vertex 0
    gl = np.einsum("sai,sij->saj", E, np.linalg.inv(G))
    grads = np.concatenate([-gl.sum(axis=2, keepdims=True), gl], axis=2)  # (S, d, k)
    Ke = measure[:, None, None] * np.einsum("sai,saj->sij", grads, grads)
    K = sparse.csr_matrix((Ke.ravel(), (np.repeat(S, k, axis=1).ravel(), np.tile(S, (1, k)).ravel())), shape=(V, V))
    M = np.bincount(S.ravel(), weights=np.repeat(measure / k, k), minlength=V)
    rows = np.arange(len(S))[:, None] * d + np.arange(d)[None, :]  # (S, d)
    R = sparse.csr_matrix(((np.sqrt(measure)[:, None, None] * grads).ravel(),
                           (np.repeat(rows[:, :, None], k, axis=2).ravel(), np.repeat(S[:, None, :], d, axis=1).ravel())),
                          shape=(len(S) * d, V))
    return SurfaceOperators(stiffness=K, mass=M, gradient=R, vertex_normals=vertex_normals(X, S, normals, measure),
                            element_normals=normals)


def vertex_normals(X: np.ndarray, S: np.ndarray, normals: np.ndarray | None = None, measure: np.ndarray | None = None) -> np.ndarray:
    """(V, d) unit: the measure-weighted mean of the element normals at each vertex of the surface S on X (V, d) mm;
    ``normals``, ``measure``: :func:`element_measures` of it, when already computed."""
    if normals is None:
        normals, measure = element_measures(X, S)
    vn = np.zeros(X.shape)
    for i in range(S.shape[1]):
        np.add.at(vn, S[:, i], normals * measure[:, None])
    return vn / np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-300)


def _segment_bary(x, a, b):
    t = b - a
    s = np.clip(np.einsum("ij,ij->i", x - a, t) / np.maximum(np.einsum("ij,ij->i", t, t), 1e-300), 0.0, 1.0)
    return np.stack([1.0 - s, s], axis=1)


def _triangle_bary(x, a, b, c):
    """(n, 3) barycentric coordinates of the closest point of triangles abc to x (all (n, 3))."""
    ab, ac, ax = b - a, c - a, x - a
    d00, d01, d11 = (np.einsum("ij,ij->i", p, q) for p, q in ((ab, ab), (ab, ac), (ac, ac)))
    d20, d21 = np.einsum("ij,ij->i", ax, ab), np.einsum("ij,ij->i", ax, ac)
    den = np.maximum(d00 * d11 - d01 * d01, 1e-300)
    v = (d11 * d20 - d01 * d21) / den
    w = (d00 * d21 - d01 * d20) / den
    out = np.stack([1.0 - v - w, v, w], axis=1)
    off = (out < 0).any(axis=1)
    if off.any():  # the closest point lies on an edge: the best of the three segments
        best = np.full(off.sum(), np.inf)
        corners = (a[off], b[off], c[off])
        for i, j in ((0, 1), (1, 2), (0, 2)):
            s = _segment_bary(x[off], corners[i], corners[j])
            p = s[:, :1] * corners[i] + s[:, 1:] * corners[j]
            dist = np.linalg.norm(x[off] - p, axis=1)
            better = dist < best
            cand = np.zeros((off.sum(), 3))
            cand[:, i], cand[:, j] = s[:, 0], s[:, 1]
            rows = np.flatnonzero(off)[better]
            out[rows] = cand[better]
            best[better] = dist[better]
    return out


def closest_points(x: np.ndarray, X: np.ndarray, S: np.ndarray, tree: cKDTree | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(element (n,) int, barycentric (n, d)): the closest point of the surface (X, S) to each of x (n, d) mm, among the
    CLOSEST_CANDIDATES elements whose centroids are nearest."""
    d = X.shape[1]
    tree = tree or cKDTree(X[S].mean(axis=1))
    k = min(CLOSEST_CANDIDATES, len(S))
    _, nb = tree.query(x, k=k)
    nb = nb.reshape(len(x), k)
    best = np.full(len(x), np.inf)
    elem = np.zeros(len(x), np.int64)
    bary = np.zeros((len(x), d))
    for j in range(k):
        e = nb[:, j]
        P = X[S[e]]  # (n, d, d)
        b = _segment_bary(x, P[:, 0], P[:, 1]) if d == 2 else _triangle_bary(x, P[:, 0], P[:, 1], P[:, 2])
        dist = np.linalg.norm(x - np.einsum("nk,nkd->nd", b, P), axis=1)
        better = dist < best
        best[better], elem[better], bary[better] = dist[better], e[better], b[better]
    return elem, bary


def corridor(mask: np.ndarray, spacing, origin, band: float = BAND) -> tuple[np.ndarray, np.ndarray]:
    """The voxel centres that constrain the surface: (points (n, d) mm, side (n,) +1 outside / -1 inside), every
    centre within ``band`` voxels (Euclidean, in voxel units) of a centre on the other side of the mask."""
    spacing = np.asarray(spacing, np.float64)
    m = np.pad(np.asarray(mask, bool), int(np.ceil(band)) + 1)
    near = (ndimage.distance_transform_edt(m) <= band) & m | (ndimage.distance_transform_edt(~m) <= band) & ~m
    idx = np.argwhere(near)
    side = np.where(m[tuple(idx.T)], -1.0, 1.0)
    points = np.asarray(origin, np.float64) + (idx - (int(np.ceil(band)) + 1)) * spacing
    return points, side


def _constraint_rows(points, X, S, ops):
    """(G (n, V) sparse, g (n,) mm): the signed distance of each point to the surface moved by offsets h along the
    vertex normals is g - G h, to first order (each point at its closest point, barycentric in its element)."""
    d = X.shape[1]
    e, b = closest_points(points, X, S)
    ne = ops.element_normals[e]
    g = np.einsum("nd,nd->n", points - np.einsum("nk,nkd->nd", b, X[S[e]]), ne)
    w = b * np.einsum("nkd,nd->nk", ops.vertex_normals[S[e]], ne)
    G = sparse.csr_matrix((w.ravel(), (np.repeat(np.arange(len(points)), d), S[e].ravel())), shape=(len(points), len(X)))
    return G, g


def _curvature_operator(X, ops):
    """(L (V, V) sparse, c (V,)): the vertex curvature H = n . M^-1 K x of the surface moved by offsets h along the
    vertex normals is c + L h (K, M, n taken at X)."""
    V, d = X.shape
    K, vn = ops.stiffness, ops.vertex_normals
    KX = K @ X  # (V, d)
    c = np.einsum("vd,vd->v", vn, KX) / ops.mass
    # (K (h n))_v . n_v / M_v = sum_j K_vj h_j (n_j . n_v) / M_v
    Kc = K.tocoo()
    L = sparse.csr_matrix((Kc.data * np.einsum("kd,kd->k", vn[Kc.row], vn[Kc.col]) / ops.mass[Kc.row], (Kc.row, Kc.col)),
                          shape=(V, V))
    return L, c


def dissection_order(X: np.ndarray, A: sparse.csr_matrix, leaf: int = 64) -> np.ndarray:
    """(V,) int: a nested-dissection ordering of the unknowns at vertices X (V, d) with the symmetric sparsity pattern
    ``A`` (V, V): the vertices are split at the median of their widest coordinate, the left vertices that touch the
    right ones form the separator, numbered after both halves, recursively. A surface's factor then fills like a
    planar graph's (docs/performance.md: the factor's fill against SuperLU's own column ordering)."""
    A = sparse.csr_matrix(A, copy=True)
    A.data[:] = 1.0
    parts = []

    def split(idx):
        P = X[idx]
        axis = int(np.argmax(np.ptp(P, axis=0))) if len(idx) else 0
        left = P[:, axis] <= np.median(P[:, axis]) if len(idx) else np.zeros(0, bool)
        if len(idx) <= leaf or left.all() or not left.any():
            parts.append(idx)
            return
        sep = left & (A[idx][:, idx] @ (~left).astype(np.float64) > 0)
        split(idx[left & ~sep])
        split(idx[~left])
        parts.append(idx[sep])

    split(np.arange(len(X)))
    return np.concatenate(parts)


class _Factor:
    """Solves with one SPD matrix by a factorisation in nested-dissection order, without pivoting."""

    def __init__(self, A: sparse.csr_matrix, order: np.ndarray):
        self.order, self.inverse = order, np.argsort(order)
        self.lu = splu(A[order][:, order].tocsc(), permc_spec="NATURAL", diag_pivot_thresh=0.0, options={"SymmetricMode": True})

    def solve(self, b: np.ndarray) -> np.ndarray:
        return self.lu.solve(b[self.order])[self.inverse]


def _offsets(X, ops, G, g, side, polish: bool = True):
    """The offsets h (V,) mm that minimise the energy c + L h |-> (c + L h)^T K (c + L h) subject to side (G h - g) <= 0.

    ADMM on the constraint rows (one factorisation; Boyd et al. 2011, with over-relaxation), at most ADMM_STEPS
    iterations, approaches the active set; with ``polish``, semismooth Newton on a quadratic penalty of the violations
    (at most POLISH steps, each step's length by exact line search on that convex piecewise-quadratic objective)
    pushes the violated constraints back. Neither runs to convergence on the demos' surfaces (docs/solver.md)."""
    V = len(X)
    K, M = ops.stiffness, ops.mass
    L, c = _curvature_operator(X, ops)
    LK = (L.T @ K).tocsr()
    B = (LK @ L).tocsr()
    scale = float(B.diagonal().mean())  # the energy's diagonal in h
    m = REGULARISATION * scale * M
    B = (B + sparse.diags(m)).tocsr()
    q = -(LK @ c)
    SG = (sparse.diags(side) @ G).tocsr()
    sg = side * g
    GtG = (SG.T @ SG).tocsr()
    rho = RHO * scale / max(float(GtG.diagonal().mean()), 1e-300)
    A = (B + rho * GtG).tocsr()
    order = dissection_order(X, A)
    factor = _Factor(A, order)
    h = np.zeros(V)
    z = np.minimum(SG @ h, sg)
    u = np.zeros(len(sg))
    for _ in range(ADMM_STEPS):
        h = factor.solve(q + rho * (SG.T @ (z - u)))
        Gh = SG @ h
        zr = RELAXATION * Gh + (1.0 - RELAXATION) * z
        z_new = np.minimum(zr + u, sg)
        u += zr - z_new
        converged = max(float(np.abs(Gh - z_new).max()), float(np.abs(z_new - z).max())) < ADMM_TOL
        z = z_new
        if converged:
            break
    w = PENALTY * scale
    v = SG @ h - sg
    for _ in range(POLISH if polish else 0):
        active = v > 0
        Ga = SG[active]
        step = _Factor((B + w * (Ga.T @ Ga)).tocsr(), order).solve(q + w * (Ga.T @ sg[active])) - h
        dv = SG @ step
        t = _exact_step(c + L @ h, L @ step, K, m, h, step, v, dv, w)
        h += t * step
        v += t * dv
        if abs(t - 1.0) < 1e-9 and np.array_equal(v > 0, active):
            break
    return h


def _exact_step(H, dH, K, m, h, dh, v, dv, w, t_max: float = 2.0) -> float:
    """The step t in [0, t_max] that minimises the convex piecewise-quadratic objective along h + t dh,
    1/2 |H + t dH|_K^2 + 1/2 |h + t dh|_m^2 + w/2 sum max(0, v + t dv)^2, by bisection on its derivative."""
    a = float(dH @ (K @ H)) + float(dh @ (m * h))
    b = float(dH @ (K @ dH)) + float(dh @ (m * dh))

    def slope(t):
        return a + b * t + w * float(dv @ np.maximum(v + t * dv, 0.0))

    if slope(0.0) >= 0.0:
        return 0.0
    if slope(t_max) <= 0.0:
        return t_max
    lo, hi = 0.0, t_max
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if slope(mid) > 0.0 else (mid, hi)
    return 0.5 * (lo + hi)


def fair(X: np.ndarray, S: np.ndarray, points: np.ndarray, side: np.ndarray, outer: int = OUTER) -> np.ndarray:
    """(V, d) mm: the vertices X (V, d) mm of the surface S (S, d) int (oriented: normals outward) moved along their
    normals to the surface of least curvature variation that keeps ``points`` (n, d) mm on their ``side`` (+1 outside,
    -1 inside), :func:`corridor`'s voxel centres. Only the last linearisation is polished: an earlier one places the
    next one's operators, and its polish moved the 3D demo's surface by 0.006 mm at most for four factorisations."""
    X = np.asarray(X, np.float64).copy()
    for k in range(outer):
        ops = surface_operators(X, S)
        G, g = _constraint_rows(points, X, S, ops)
        X += _offsets(X, ops, G, g, side, polish=k == outer - 1)[:, None] * ops.vertex_normals
    return X


def relax(X: np.ndarray, S: np.ndarray, level, iterations: int = 10) -> np.ndarray:
    """(V, d) mm: the vertices X moved tangentially half-way to their neighbours' mean ``iterations`` times, each time
    returned to the surface ``level(x) = 0`` (``level`` maps (n, d) mm to (values (n,), gradients (n, d))) by two
    Newton steps along the gradient. Marching cubes leaves slivers wherever the surface passes near a grid point;
    the fairing's curvature (n . M^-1 K x) is accurate only on a mesh of well-shaped elements."""
    V = len(X)
    k = S.shape[1]
    a = np.concatenate([S[:, i] for i in range(k) for j in range(k) if i != j])
    b = np.concatenate([S[:, j] for i in range(k) for j in range(k) if i != j])
    A = sparse.csr_matrix((np.ones(len(a)), (a, b)), shape=(V, V))
    A.data[:] = 1.0  # an edge shared by two elements counts once
    deg = np.asarray(A.sum(axis=1)).ravel()
    X = np.asarray(X, np.float64).copy()
    for _ in range(iterations):
        n = vertex_normals(X, S)
        dx = (A @ X) / deg[:, None] - X
        X += 0.5 * (dx - np.einsum("vd,vd->v", dx, n)[:, None] * n)
        for _ in range(2):
            f, grad = level(X)
            X -= (f / np.maximum(np.einsum("vd,vd->v", grad, grad), 1e-300))[:, None] * grad
    return X
