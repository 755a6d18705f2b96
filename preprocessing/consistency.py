"""Variationally consistent integration: test-function gradients corrected so that the background-cell quadrature
passes the linear patch test exactly (Chen, Hillman & Rüter 2013, "An arbitrary order variationally consistent
integration for Galerkin meshfree methods", IJNME 96; its Petrov-Galerkin form).

Why: a Gauss rule on cells that do not follow the MLS supports breaks the divergence theorem for the shape
functions, sum_q w_q grad phi_j(x_q) != the surface integral of phi_j n. A uniform stress then leaves a net force
on nodes that should carry none, and a linear field is not an equilibrium: with the whole surface of a block
moved linearly, the cell rule alone leaves the inside 0.005-0.009 mm off on average and 0.04-0.06 mm at most. The test functions'
gradients get one constant vector per node over its support,

    grad~phi_j(x_q) = grad phi_j(x_q) + xi_j,   xi_j = (b_j - sum_q w_q grad phi_j(x_q)) / sum_q w_q,

(the sums over the points node j supports, b_j = sum_b phi_j(x_b) a_b n_b the boundary rule's integral of
phi_j n), which makes the discrete integration constraint sum_q w_q grad~phi_j(x_q) = b_j hold for every node.
The trial functions keep their gradients, so F of a linear displacement stays exact; its uniform stress then
gives every node exactly the boundary traction b_j P, nothing inside. The stiffness is not symmetric (the
correction is small: a few percent of the gradients at the boundary).
"""
from __future__ import annotations

import numpy as np

from .mls import ShapeFunctions


def boundary_moments(boundary_sf: ShapeFunctions, vector_areas: np.ndarray, n_nodes: int) -> np.ndarray:
    """(N, d) mm^(d-1): b_j = sum_b phi_j(x_b) a_b n_b, the surface integral of phi_j n by the boundary rule with
    points x_b (the rows of ``boundary_sf``) and vector areas a_b n_b (``vector_areas`` (S, d))."""
    rows = boundary_sf.rows()
    v = boundary_sf.phi[:, None] * vector_areas[rows]
    return np.stack([np.bincount(boundary_sf.indices, weights=v[:, a], minlength=n_nodes) for a in range(vector_areas.shape[1])], 1)


def volume_moments(sf: ShapeFunctions, weights: np.ndarray, n_nodes: int) -> np.ndarray:
    """(N, d) mm^(d-1): sum_q w_q grad phi_j(x_q)."""
    rows = sf.rows()
    v = weights[rows][:, None] * sf.grad
    return np.stack([np.bincount(sf.indices, weights=v[:, a], minlength=n_nodes) for a in range(v.shape[1])], 1)


def lumped_boundary(points: np.ndarray, vector_areas: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """(M, d) mm^(d-1): the boundary rule with points ``points`` (S, d) mm and vector areas ``vector_areas`` (S, d)
    moved onto the points ``targets`` (M, d) mm (the loaded nodes), keeping its zeroth and first moments,
    sum a n and sum x (x) a n: each element's vector area goes to its nearest target, then the least change that
    restores the moments.

    Why: on the loaded surface the reactions act through the essential BCs' rows of Phi, at the loaded nodes. A
    uniform stress's traction there is balanced exactly when the consistency condition integrates that part of
    the surface with the loaded nodes as its points."""
    from scipy.spatial import cKDTree

    M, d = targets.shape
    if len(points) == 0 or M == 0:
        return np.zeros((M, d))
    _, near = cKDTree(targets).query(points)
    A0 = np.zeros((M, d))
    np.add.at(A0, near, vector_areas)
    centre = targets.mean(axis=0)
    C = np.concatenate([np.ones((1, M)), (targets - centre).T], axis=0)  # (d + 1, M)
    # einsum's loop, not a BLAS product: BLAS splits the long sum over the surface by its thread count
    s = np.concatenate([vector_areas.sum(axis=0)[None], np.einsum("ni,nj->ij", points - centre, vector_areas)], axis=0)  # (d + 1, d)
    return A0 + np.linalg.pinv(C) @ (s - C @ A0)


def consistent_test_gradients(sf: ShapeFunctions, weights: np.ndarray, n_nodes: int, boundary: list) -> ShapeFunctions:
    """``sf`` with ``test_grad`` set: the corrected test-function gradients (nnz, d) [1/mm] of the module's text.
    ``weights`` (Q,) mm^d the volume quadrature, ``boundary`` the boundary rule as a list of (shape functions at
    its points, vector areas (S, d) mm^(d-1)) parts."""
    from dataclasses import replace

    b = sum(boundary_moments(bsf, va, n_nodes) for bsf, va in boundary)
    r = b - volume_moments(sf, weights, n_nodes)
    support = np.bincount(sf.indices, weights=weights[sf.rows()], minlength=n_nodes)
    xi = r / np.maximum(support, 1e-300)[:, None]
    return replace(sf, test_grad=sf.grad + xi[sf.indices])
