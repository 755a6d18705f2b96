"""Moving least squares shape functions (paper §2.2-2.3, eqs. 1-2), precomputed once.

Linear basis p = [1, x, (y, (z))], quartic spline weight w(r) = 1 - 6 r^2 + 8 r^3 - 3 r^4 with
r = |x - x_j| / R_j and node-based influence radii R_j = dilatation x local nodal spacing, so the shape
functions are continuous (paper §2.2). With the basis shifted to the evaluation point, x0 = x,

    A(x) = sum_j w_j p_j p_j^T,   gamma = A^-1 p(x),   phi_j = gamma^T p_j w_j,
    d gamma = A^-1 (dp - dA gamma),   d phi_j = d gamma^T p_j w_j + gamma^T p_j dw_j,

where p_j = p(x_j) = [1, (x_j - x0) / h]. The shift and scale h keep A well conditioned; they do not
change the shape functions.

Visibility criterion (paper §4.3, Figure 7): node j does not support point x when the segment between
them leaves the domain. A segment counts as leaving when a sample on it lies more than a quarter voxel
outside (interpolated signed distance), which catches every one-voxel gap of the mask.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from .errors import InputError

RCOND_MIN = 1e-9  # smallest acceptable eigenvalue ratio of the (scaled) moment matrix


@dataclass(frozen=True)
class ShapeFunctions:
    """Shape functions at P points in CSR layout: point p is supported by nodes indices[indptr[p]:indptr[p+1]]."""

    indptr: np.ndarray  # (P+1,) int64
    indices: np.ndarray  # (nnz,) int64, node ids, ascending within each point
    phi: np.ndarray  # (nnz,) float64, shape function values [1]
    grad: np.ndarray | None  # (nnz, d) float64 [1/mm], gradients w.r.t. the point position; None if not asked
    # (nnz, d) float64 [1/mm], the test functions' gradients where they differ (consistent integration,
    # preprocessing/consistency.py); None: grad
    test_grad: np.ndarray | None = None

    @property
    def n_points(self) -> int:
        return len(self.indptr) - 1

    def counts(self) -> np.ndarray:
        """(P,) int64: supporting nodes per point."""
        return np.diff(self.indptr)

    def rows(self) -> np.ndarray:
        """(nnz,) int64: the point each entry belongs to."""
        return np.repeat(np.arange(self.n_points), self.counts())

    def interpolate(self, nodal: np.ndarray) -> np.ndarray:
        """u^h at the points, (P, k), from nodal parameters (N, k): sum_j phi_j u_j."""
        nodal = np.asarray(nodal)
        vals = self.phi[:, None] * nodal[self.indices].reshape(len(self.indices), -1)
        out = np.add.reduceat(vals, self.indptr[:-1], axis=0) if len(vals) else np.zeros((0, vals.shape[1]))
        return out.reshape((self.n_points,) + nodal.shape[1:])

    def gradient(self, nodal: np.ndarray) -> np.ndarray:
        """grad u^h at the points, (P, k, d), from nodal parameters (N, k): sum_j u_j (x) grad phi_j (needs
        ``grad``). For a displacement, F = I + gradient(u)."""
        outer = np.asarray(nodal)[self.indices][:, :, None] * self.grad[:, None, :]
        return np.add.reduceat(outer, self.indptr[:-1], axis=0)

    def matrix(self, n_nodes: int):
        """The (P, N) scipy CSR matrix of shape function values."""
        from scipy.sparse import csr_matrix

        return csr_matrix((self.phi, self.indices, self.indptr), shape=(self.n_points, n_nodes))


def quartic_spline(r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Quartic spline weight w(r) = 1 - 6 r^2 + 8 r^3 - 3 r^4 on r in [0, 1] (0 beyond) and dw/dr."""
    r = np.asarray(r, dtype=np.float64)
    inside = r < 1.0
    w = np.where(inside, 1.0 - 6.0 * r**2 + 8.0 * r**3 - 3.0 * r**4, 0.0)
    dw = np.where(inside, -12.0 * r + 24.0 * r**2 - 12.0 * r**3, 0.0)
    return w, dw


def local_spacing(nodes: np.ndarray) -> np.ndarray:
    """(N,) mm: mean distance from each node to its 2d nearest neighbours (d the dimension)."""
    d = nodes.shape[1]
    k = min(2 * d, len(nodes) - 1)
    dist, _ = cKDTree(nodes).query(nodes, k=k + 1)
    return dist[:, 1:].mean(axis=1)


def support_radii(nodes: np.ndarray, dilatation: float) -> np.ndarray:
    """(N,) mm: node-based influence radii R_j = dilatation x local nodal spacing."""
    return dilatation * local_spacing(nodes)


def visible(domain, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(n,) bool: the segments a -> b (n, d) mm stay inside the domain (visibility criterion; its cuts are seen
    around, :func:`diffracted`).

    Only segments that could leave are sampled: when |sdf(a)| exceeds the segment length the whole
    segment lies in a ball inside the domain.
    """
    out = np.ones(len(a), bool)
    if len(a) == 0:
        return out
    length = np.linalg.norm(b - a, axis=1)
    test = domain.signed_distance(a) > -length
    if not test.any():
        return out
    ia = np.flatnonzero(test)
    h = 0.5 * float(np.min(domain.spacing))
    tol = 0.5 * h
    nsamp = np.maximum(np.ceil(length[ia] / h).astype(np.int64), 1)
    # samples at (k + 0.5) / n along each segment, flattened
    seg = np.repeat(np.arange(len(ia)), nsamp)
    start = np.cumsum(nsamp) - nsamp
    k = np.arange(len(seg)) - np.repeat(start, nsamp)
    t = (k + 0.5) / np.repeat(nsamp, nsamp)
    pts = a[ia][seg] + t[:, None] * (b[ia][seg] - a[ia][seg])
    outside = domain.signed_distance(pts) > tol
    blocked = np.bincount(seg, weights=outside, minlength=len(ia)) > 0
    out[ia[blocked]] = False
    return out


# the diffraction criterion's exponent (Organ, Fleming, Terry and Belytschko 1996): 2 makes the weight's
# derivative continuous across the line from a node through the cut's edge
DIFFRACTION_EXPONENT = 2


def diffracted(domain, x: np.ndarray, xj: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(d (n,) mm, grad d (n, d)): the distance that the weight of node xj (n, d) mm sees at point x (n, d) mm, and
    its gradient in x, with the domain's cuts (preprocessing.blade.Cut) seen around by the diffraction criterion
    (Organ et al. 1996): where the segment x -> xj passes through a cut, d = ((s1 + s2) / s0)^lambda s0, s1 = |xj - c|,
    s2 = |x - c|, s0 = |x - xj| and c the point of the cut's boundary on the shortest path around it, inside the
    brain (a path around an edge outside it does not count: d = inf); elsewhere d = s0. The weight then falls to
    zero towards the cut's faces and its shape functions stay continuous around the cut's edge, where the
    visibility criterion leaves them discontinuous along the lines from each node through the edge."""
    diff = x - xj
    s0 = np.linalg.norm(diff, axis=1)
    d = s0.copy()
    with np.errstate(invalid="ignore", divide="ignore"):
        grad = np.where(s0[:, None] > 0, diff / s0[:, None], 0.0)
    lam = DIFFRACTION_EXPONENT
    for cut in domain.cuts:
        k = np.flatnonzero(cut.crosses(x, xj))
        if not len(k):
            continue
        path, c = cut.around(x[k], xj[k])  # s1 + s2, and c
        s2v = x[k] - c
        s2 = np.linalg.norm(s2v, axis=1)
        dk = path**lam / s0[k] ** (lam - 1)
        g = (lam * path ** (lam - 1) / s0[k] ** (lam - 1))[:, None] * s2v / np.maximum(s2, 1e-300)[:, None] \
            - ((lam - 1) * path**lam / s0[k] ** lam)[:, None] * grad[k]
        outside = domain.signed_distance(c) > 0.5 * float(np.min(domain.spacing))
        dk[outside] = np.inf
        d[k] = np.maximum(d[k], dk)
        grad[k] = np.where((dk >= d[k])[:, None], g, grad[k])
    return d, grad


def _pairs(points, nodes, radii, tree):
    """Candidate (point, node, distance) triples with distance < R_node, sorted by point then node."""
    rmax = float(radii.max())
    sdm = cKDTree(points).sparse_distance_matrix(tree, rmax, output_type="ndarray")
    i, j, dist = sdm["i"].astype(np.int64), sdm["j"].astype(np.int64), sdm["v"]
    keep = dist < radii[j]
    i, j, dist = i[keep], j[keep], dist[keep]
    order = np.lexsort((j, i))
    return i[order], j[order], dist[order]


def _keep_points(points, i, j, keep):
    """Drop the points where ``keep`` is False, renumbering the pairs (i, j) of the others."""
    new = np.cumsum(keep) - 1
    sel = keep[i]
    return points[keep], new[i[sel]], j[sel]


def _chunk(points, nodes, radii, tree, domain, gradients, min_supports, strict=True):
    d = points.shape[1]
    m = d + 1
    kept = np.arange(len(points))
    if len(points) == 0:
        return np.zeros(1, np.int64), np.zeros(0, np.int64), np.zeros(0), (np.zeros((0, d)) if gradients else None), kept
    i, j, _ = _pairs(points, nodes, radii, tree)
    bent = None  # (distance, its gradient) of each pair, the cuts seen around (diffracted)
    if domain is not None and len(i):
        ok = visible(domain, points[i], nodes[j])
        i, j = i[ok], j[ok]
        if domain.cuts:
            dist, ddx = diffracted(domain, points[i], nodes[j])
            ok = dist < radii[j]
            i, j, bent = i[ok], j[ok], (dist[ok], ddx[ok])
    counts = np.bincount(i, minlength=len(points))
    few = counts < max(min_supports, m)
    if few.any() and strict:
        p = points[np.flatnonzero(few)[0]]
        raise InputError(
            f"point at {np.round(p, 3).tolist()} mm has {counts[few][0]} supporting nodes (needs >= {max(min_supports, m)}): "
            "decrease node_spacing or increase dilatation"
        )
    if few.any():
        if bent is not None:
            bent = (bent[0][~few[i]], bent[1][~few[i]])
        points, i, j = _keep_points(points, i, j, ~few)
        kept, counts = kept[~few], counts[~few]
        if len(points) == 0:
            return _chunk(points, nodes, radii, tree, domain, gradients, min_supports)[:4] + (kept,)
    indptr = np.concatenate([[0], np.cumsum(counts)])
    diff = nodes[j] - points[i]  # x_j - x, (nnz, d)
    dist = np.linalg.norm(diff, axis=1) if bent is None else bent[0]
    R = radii[j]
    w, dwdr = quartic_spline(dist / R)
    h = np.repeat(np.add.reduceat(R, indptr[:-1]) / counts, counts)  # mean support radius of the point
    pj = np.concatenate([np.ones((len(i), 1)), diff / h[:, None]], axis=1)  # (nnz, m)
    outer = pj[:, :, None] * pj[:, None, :]
    A = np.add.reduceat(w[:, None, None] * outer, indptr[:-1], axis=0)  # (P, m, m)
    ev = np.linalg.eigvalsh(A)
    bad = ev[:, 0] < RCOND_MIN * ev[:, -1]
    if bad.any() and strict:
        p = points[np.flatnonzero(bad)[0]]
        raise InputError(
            f"point at {np.round(p, 3).tolist()} mm: singular MLS moment matrix (supports nearly collinear/coplanar): "
            "decrease node_spacing or increase dilatation"
        )
    if bad.any():
        sub = _chunk(points[~bad], nodes, radii, tree, domain, gradients, min_supports, strict=True)
        return sub[:4] + (kept[~bad],)
    Ainv = np.linalg.inv(A)
    gamma = Ainv[:, :, 0]  # A^-1 e1, (P, m)
    gi = gamma[i]
    phi = np.einsum("nm,nm->n", gi, pj) * w
    if not gradients:
        return indptr, j, phi, None, kept
    # dw/dx (derivative w.r.t. the evaluation point): dw/dr * dr/dx, dr/dx = (x - x_j) / (|x - x_j| R_j), or the
    # diffracted distance's gradient over R_j
    if bent is not None:
        dwdx = (dwdr / R)[:, None] * bent[1]
    else:
        with np.errstate(invalid="ignore", divide="ignore"):
            dwdx = np.where(dist[:, None] > 0, (dwdr / (dist * R))[:, None] * (-diff), 0.0)  # (nnz, d)
    dA = np.add.reduceat(dwdx[:, :, None, None] * outer[:, None, :, :], indptr[:-1], axis=0)  # (P, d, m, m)
    dp = np.zeros((len(points), d, m))
    dp[:, np.arange(d), np.arange(1, m)] = 1.0 / h[indptr[:-1]][:, None]
    dgamma = np.einsum("pab,pkb->pka", Ainv, dp - np.einsum("pkab,pb->pka", dA, gamma))  # (P, d, m)
    grad = np.einsum("nkm,nm->nk", dgamma[i], pj) * w[:, None] + np.einsum("nm,nm->n", gi, pj)[:, None] * dwdx
    return indptr, j, phi, grad, kept


def shape_functions(
    points: np.ndarray,
    nodes: np.ndarray,
    radii: np.ndarray,
    domain=None,
    gradients: bool = True,
    min_supports: int = 0,
    chunk_pairs: int = 400_000,
    drop_singular: bool = False,
):
    """MLS shape functions of ``nodes`` (N, d) with radii (N,) at ``points`` (P, d), all mm.

    ``domain`` switches on the visibility criterion. A point with fewer than d + 1 (or ``min_supports``)
    visible supports, or a singular moment matrix, is an :class:`InputError` naming its position; with
    ``drop_singular`` such points are left out instead and the result is ``(ShapeFunctions, kept)``,
    ``kept`` the (P',) int64 indices of the points it holds.
    """
    points = np.atleast_2d(np.asarray(points, dtype=np.float64))
    nodes = np.asarray(nodes, dtype=np.float64)
    radii = np.asarray(radii, dtype=np.float64)
    tree = cKDTree(nodes)
    # chunk the points so the per-pair temporaries stay small
    density = len(nodes) / max(np.prod(np.ptp(nodes, axis=0) + 1e-9), 1e-9)
    per_point = max(1.0, density * (np.pi if nodes.shape[1] == 2 else 4.19) * float(np.mean(radii)) ** nodes.shape[1])
    step = max(1, int(chunk_pairs / per_point))
    parts = [
        _chunk(points[s : s + step], nodes, radii, tree, domain, gradients, min_supports, strict=not drop_singular)
        for s in range(0, len(points), step)
    ]
    kept = np.concatenate([p[4] + s for p, s in zip(parts, range(0, len(points), step))]).astype(np.int64)
    offsets = np.cumsum([0] + [p[0][-1] for p in parts])
    indptr = np.concatenate([[0]] + [p[0][1:] + o for p, o in zip(parts, offsets[:-1])]).astype(np.int64)
    indices = np.concatenate([p[1] for p in parts]).astype(np.int64)
    phi = np.concatenate([p[2] for p in parts])
    grad = np.concatenate([p[3] for p in parts]) if gradients else None
    sf = ShapeFunctions(indptr=indptr, indices=indices, phi=phi, grad=grad)
    return (sf, kept) if drop_singular else sf


def _spans(starts: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """(sum(counts),) int64: starts[i], starts[i] + 1, .., starts[i] + counts[i] - 1, for each i in turn (the entries
    of CSR rows that start at ``starts``)."""
    before = np.cumsum(counts) - counts
    return np.repeat(np.asarray(starts, np.int64) - before, counts) + np.arange(int(np.sum(counts)))


def update_shape_functions(
    previous: ShapeFunctions,
    previous_points: np.ndarray,
    renumber: np.ndarray,
    changed: np.ndarray,
    points: np.ndarray,
    nodes: np.ndarray,
    radii: np.ndarray,
    domain=None,
    gradients: bool = True,
    reach: float = 0.0,
    drop_singular: bool = True,
):
    """:func:`shape_functions` with ``drop_singular`` of ``nodes`` (N, d) and ``radii`` (N,) at ``points`` (P, d), all
    mm, taken from ``previous`` (the shape functions at ``previous_points`` of an earlier cloud) wherever nothing
    they depend on changed, computed afresh elsewhere. ``renumber`` (N_old,) int64: each earlier node's index in
    ``nodes`` (-1: gone); ``changed`` (m, d) mm: where the cloud or the domain changed (the nodes gone, added or
    with a new radius, the removed voxels); ``reach`` mm: how far a change reaches, at least the largest radius of the
    earlier cloud (the new cloud's is taken here). A point's shape functions depend on the nodes within their radii
    of it and on the domain along the segments to them, so a point farther than ``reach`` from every changed place
    keeps its row, its nodes renumbered (in the same order: ``renumber`` is increasing on the nodes kept). Returns
    (ShapeFunctions, kept) as :func:`shape_functions` does with ``drop_singular``; without, a point it cannot
    support is its InputError."""
    points = np.atleast_2d(np.asarray(points, np.float64))
    if np.any(np.diff(renumber[renumber >= 0]) <= 0):
        raise ValueError("renumber must keep the earlier nodes' order")
    reach = max(float(reach), float(np.max(radii)))
    # the earlier row of each point at the same position, if any
    d0, j = cKDTree(previous_points).query(points)
    same = d0 <= 1e-9 * reach
    if len(changed):
        near, _ = cKDTree(np.atleast_2d(changed)).query(points, distance_upper_bound=reach * (1.0 + 1e-9))
        same &= ~np.isfinite(near)
    counts = previous.counts()
    old = j[same]
    # the reused rows must not name a node that is gone (their nodes lie within reach, where nothing changed)
    take = _spans(previous.indptr[old], counts[old])
    ids = renumber[previous.indices[take]]
    if (ids < 0).any():
        raise ValueError("a reused shape function names a node that is gone: 'changed' misses it")
    fresh = np.flatnonzero(~same)
    if drop_singular:
        sf_new, kept_new = shape_functions(points[fresh], nodes, radii, domain=domain, gradients=gradients, drop_singular=True)
    else:
        sf_new = shape_functions(points[fresh], nodes, radii, domain=domain, gradients=gradients)
        kept_new = np.arange(len(fresh))
    # interleave: the reused rows and the fresh ones, in the points' order
    keep = same.copy()
    keep[fresh[kept_new]] = True
    kept = np.flatnonzero(keep)
    n_row = np.zeros(len(points), np.int64)
    n_row[same] = counts[old]
    n_row[fresh[kept_new]] = sf_new.counts()
    indptr = np.concatenate([[0], np.cumsum(n_row[kept])])
    nnz = int(indptr[-1])
    indices = np.empty(nnz, np.int64)
    phi = np.empty(nnz)
    grad = np.empty((nnz, nodes.shape[1])) if gradients else None
    pos_of = np.full(len(points), -1, np.int64)
    pos_of[kept] = np.arange(len(kept))
    dst_old = _spans(indptr[pos_of[same]], counts[old])
    indices[dst_old], phi[dst_old] = ids, previous.phi[take]
    dst_new = _spans(indptr[pos_of[fresh[kept_new]]], sf_new.counts())
    indices[dst_new], phi[dst_new] = sf_new.indices, sf_new.phi
    if gradients:
        grad[dst_old] = previous.grad[take]
        grad[dst_new] = sf_new.grad
    return ShapeFunctions(indptr=indptr, indices=indices, phi=phi, grad=grad), kept
