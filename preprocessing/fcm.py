"""Fuzzy c-means tissue classification (paper eqs. 10-11), vectorised NumPy.

Classes are named by their initial centroids, and the iteration is deterministic, so class k is always
the class the case file calls ``names[k]``: labels never swap between images.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class FuzzyClasses:
    memberships: np.ndarray  # (n, C) float64, u_jk in [0, 1], rows sum to 1
    centroids: np.ndarray  # (C, channels) float64, in the (normalised) intensity unit of the input
    iterations: int  # iterations run
    converged: bool  # centroid change fell below the tolerance


def memberships_from_centroids(x: np.ndarray, v: np.ndarray, m: float) -> np.ndarray:
    """u_jk = 1 / sum_l (d_jk / d_jl)^(2/(m-1)), the FCM membership update; (n, C) float64.

    A sample that coincides with a centroid gets membership 1 there (the limit of the formula).
    """
    d2 = ((x[:, None, :] - v[None, :, :]) ** 2).sum(axis=2)  # (n, C) squared distances
    p = 1.0 / (m - 1.0)
    zero = d2 <= 1e-300
    # in logarithms, shifted by each row's largest term: d^(-2p) under- or overflows for a fuzziness near 1
    # (m = 1.001: p = 1000), where the memberships tend to the hard nearest-centroid labels
    with np.errstate(divide="ignore"):
        log_inv = np.where(zero, -np.inf, -p * np.log(np.where(zero, 1.0, d2)))
    top = log_inv.max(axis=1, keepdims=True)
    inv = np.exp(log_inv - np.where(np.isfinite(top), top, 0.0))
    u = inv / np.maximum(inv.sum(axis=1, keepdims=True), 1e-300)
    hit = zero.any(axis=1)
    if hit.any():
        u[hit] = zero[hit] / zero[hit].sum(axis=1, keepdims=True)
    return u


def fuzzy_c_means(x: np.ndarray, init: np.ndarray, m: float = 2.0, tol: float = 1e-6, max_iter: int = 500) -> FuzzyClasses:
    """Cluster samples ``x`` (n, channels) starting from centroids ``init`` (C, channels).

    Alternates the membership update and the centroid update V_k = sum_j u_jk^m x_j / sum_j u_jk^m until
    the largest centroid move is below ``tol`` (in the unit of ``x``).
    """
    x = np.asarray(x, dtype=np.float64)
    if x.ndim == 1:
        x = x[:, None]
    v = np.asarray(init, dtype=np.float64).reshape(-1, x.shape[1]).copy()
    converged = False
    it = 0
    for it in range(1, max_iter + 1):
        u = memberships_from_centroids(x, v, m)
        um = u**m
        # the weighted sums by NumPy's own (pairwise) summation, not um.T @ x: a multi-threaded BLAS splits that
        # product's long inner dimension by thread count, and the memberships then differ in the last bits
        # between processes with different thread counts (a Dask worker and the serial sweep)
        v_new = (um[:, :, None] * x[:, None, :]).sum(axis=0) / np.maximum(um.sum(axis=0)[:, None], 1e-300)
        moved = np.abs(v_new - v).max()
        v = v_new
        if moved < tol:
            converged = True
            break
    return FuzzyClasses(memberships=memberships_from_centroids(x, v, m), centroids=v, iterations=it, converged=converged)


def normalise_intensities(channels: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Each channel scaled so that its range inside the mask is [0, 1]; (n_inside, channels) float64.

    The case file's ``init`` centroids are in this unit.
    """
    cols = []
    for ch in channels:
        vals = ch[mask]
        lo, hi = vals.min(), vals.max()
        cols.append((vals - lo) / (hi - lo if hi > lo else 1.0))
    return np.stack(cols, axis=1)


def default_init(x: np.ndarray, n_classes: int) -> np.ndarray:
    """Initial centroids spread over the intensity quantiles, class k at quantile (k+1)/(C+1); (C, channels)."""
    q = (np.arange(n_classes) + 1.0) / (n_classes + 1.0)
    return np.quantile(x, q, axis=0).reshape(n_classes, x.shape[1])
