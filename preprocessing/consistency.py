"""Variationally consistent integration: shape function gradients corrected so that the background-cell
quadrature passes the linear patch test exactly (Chen, Hillman & Rüter 2013, "An arbitrary order variationally
consistent integration for Galerkin meshfree methods", IJNME 96).

Why: a Gauss rule on cells that do not follow the MLS supports breaks the divergence theorem for the shape
functions, sum_q w_q grad phi_j(x_q) != integral over the surface of phi_j n. A uniform stress then leaves a
net force on every node, and the body relaxes to a wrong state: in confined compression the wall nodes slid
and the block pulled away from the walls by ~0.1 mm (nu = 0.49 turns a small volumetric error into a large
pressure). The correction restores, for every node j, the discrete integration constraint

    sum_q w_q grad~phi_j(x_q) = sum_b a_b phi_j(x_b) n_b        (b: the surface's quadrature points)

so that a linear displacement field gives exactly the boundary tractions of its uniform stress, and no force
on an interior node.

The same corrected gradients serve the trial and the test functions (the stiffness stays symmetric, which
dynamic relaxation's Rayleigh quotients rely on), so the correction must not spoil the linear reproduction of
the gradient at any point q: with delta_jq = grad~phi_j(x_q) - grad phi_j(x_q), sum_j delta_jq p_j^T = 0 for
p_j = (1, x_j). Each point's correction is therefore (I - P_q) xi over its supports, P_q the orthogonal
projector onto the linear functions of its support nodes, with one vector xi_j per node chosen so that the
constraints hold: sum_q w_q (I - P_q) xi = r, r the constraints' residual. The operator is symmetric positive
semi-definite; its null space holds the linear xi, orthogonal to r exactly when the weights sum to the
volume the surface quadrature encloses (:mod:`preprocessing.integration` makes them). Conjugate gradients
solve it, one right-hand side per gradient component.
"""
from __future__ import annotations

import numpy as np
from scipy.sparse.linalg import LinearOperator, cg

from .mls import ShapeFunctions

CG_RTOL = 1e-10  # relative residual of the constraint solve
CG_MAXITER = 2000


def boundary_moments(boundary_sf: ShapeFunctions, vector_areas: np.ndarray, n_nodes: int) -> np.ndarray:
    """(N, d) mm^(d-1): b_j = sum_b phi_j(x_b) a_b n_b, the surface integral of phi_j n by the boundary rule with
    points x_b (the rows of ``boundary_sf``) and vector areas a_b n_b (``vector_areas`` (S, d))."""
    rows = boundary_sf.rows()
    v = boundary_sf.phi[:, None] * vector_areas[rows]
    return np.stack([np.bincount(boundary_sf.indices, weights=v[:, a], minlength=n_nodes) for a in range(vector_areas.shape[1])], 1)


def lumped_boundary(points: np.ndarray, vector_areas: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """(M, d) mm^(d-1): the boundary rule with points ``points`` (S, d) mm and vector areas ``vector_areas`` (S, d)
    moved onto the points ``targets`` (M, d) mm (the loaded nodes), keeping its zeroth and first moments,
    sum a n and sum x (x) a n: each element's vector area goes to its nearest target, then the least change that
    restores the moments.

    Why: on the loaded surface the reactions act through the essential BCs' rows of Phi, at the loaded nodes. A
    uniform stress's traction there is then balanced exactly when the consistency condition integrates that
    part of the surface with the loaded nodes as its points; keeping the moments keeps the volume and boundary
    rules in agreement (linear exactness)."""
    from scipy.spatial import cKDTree

    M, d = targets.shape
    if len(points) == 0 or M == 0:
        return np.zeros((M, d))
    _, near = cKDTree(targets).query(points)
    A0 = np.zeros((M, d))
    np.add.at(A0, near, vector_areas)
    centre = targets.mean(axis=0)
    C = np.concatenate([np.ones((1, M)), (targets - centre).T], axis=0)  # (d + 1, M)
    s = np.concatenate([vector_areas.sum(axis=0)[None], (points - centre).T @ vector_areas], axis=0)  # (d + 1, d)
    return A0 + np.linalg.pinv(C) @ (s - C @ A0)


def volume_moments(sf: ShapeFunctions, weights: np.ndarray, n_nodes: int) -> np.ndarray:
    """(N, d) mm^(d-1): sum_q w_q grad phi_j(x_q)."""
    rows = sf.rows()
    v = weights[rows][:, None] * sf.grad
    return np.stack([np.bincount(sf.indices, weights=v[:, a], minlength=n_nodes) for a in range(sf.grad.shape[1])], 1)


class _Projector:
    """Per point q: the orthogonal projector P_q onto the linear functions of its support nodes, as
    P_q v = G_q (G_q^T G_q)^-1 G_q^T v, G_q the rows p_j = (1, (x_j - x_q) / h_q)."""

    def __init__(self, sf: ShapeFunctions, points: np.ndarray, nodes: np.ndarray):
        self.sf = sf
        self.rows = sf.rows()
        diff = nodes[sf.indices] - points[self.rows]
        h = np.maximum(np.add.reduceat(np.linalg.norm(diff, axis=1), sf.indptr[:-1]) / np.maximum(sf.counts(), 1), 1e-12)
        self.G = np.concatenate([np.ones((len(diff), 1)), diff / h[self.rows][:, None]], axis=1)  # (nnz, m)
        GtG = np.add.reduceat(self.G[:, :, None] * self.G[:, None, :], sf.indptr[:-1], axis=0)  # (Q, m, m)
        self.H = np.einsum("nab,nb->na", np.linalg.pinv(GtG)[self.rows], self.G)  # rows of (G^T G)^-1 G^T, (nnz, m)

    def residual_part(self, xi: np.ndarray) -> np.ndarray:
        """(nnz, k): ((I - P_q) xi)_j for every pair (q, j), xi (N, k)."""
        xs = xi[self.sf.indices]  # (nnz, k)
        t = np.add.reduceat(self.H[:, :, None] * xs[:, None, :], self.sf.indptr[:-1], axis=0)  # (Q, m, k)
        return xs - np.einsum("nm,nmk->nk", self.G, t[self.rows])


def consistent_gradients(sf: ShapeFunctions, points: np.ndarray, weights: np.ndarray, nodes: np.ndarray,
                         boundary: list) -> tuple[ShapeFunctions, float]:
    """(shape functions with corrected gradients, relative constraint residual left): see the module's text.
    ``points`` (Q, d) mm and ``weights`` (Q,) mm^d the volume quadrature, ``nodes`` (N, d) mm, ``boundary`` the
    boundary rule as a list of (shape functions at its points, vector areas (S, d) mm^(d-1)) parts."""
    N, d = nodes.shape
    b = sum(boundary_moments(bsf, va, N) for bsf, va in boundary)
    r = b - volume_moments(sf, weights, N)
    proj = _Projector(sf, points, nodes)
    rows = proj.rows

    def apply(xi):
        v = weights[rows][:, None] * proj.residual_part(xi)
        return np.stack([np.bincount(sf.indices, weights=v[:, a], minlength=N) for a in range(v.shape[1])], 1)

    # Jacobi preconditioner: the operator's diagonal, sum_q w_q (1 - (P_q)_jj)
    pjj = np.einsum("nm,nm->n", proj.G, proj.H)
    diag = np.bincount(sf.indices, weights=weights[rows] * (1.0 - pjj), minlength=N)
    dinv = np.where(diag > 1e-14 * diag.max(), 1.0 / np.maximum(diag, 1e-300), 0.0)
    A = LinearOperator((N, N), matvec=lambda x: apply(x.reshape(N, 1)).ravel(), dtype=np.float64)
    M = LinearOperator((N, N), matvec=lambda x: dinv * x, dtype=np.float64)
    # r's part along the null space's linear fields (the quadratures' mismatch, if any) cannot be corrected
    L = np.concatenate([np.ones((N, 1)), nodes - nodes.mean(axis=0)], axis=1)
    r_fit = r - L @ np.linalg.lstsq(L, r, rcond=None)[0]
    xi = np.zeros((N, d))
    scale = max(float(np.abs(b).max()), 1e-300)
    for a in range(d):
        if np.abs(r_fit[:, a]).max() <= 1e-14 * scale:
            continue
        xi[:, a], _ = cg(A, r_fit[:, a], rtol=CG_RTOL, maxiter=CG_MAXITER, M=M)
    grad = sf.grad + proj.residual_part(xi)
    out = ShapeFunctions(indptr=sf.indptr, indices=sf.indices, phi=sf.phi, grad=grad)
    left = float(np.abs(b - volume_moments(out, weights, N)).max()) / scale
    return out, left
