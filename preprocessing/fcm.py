"""Fuzzy c-means tissue classification (paper eqs. 10-11), vectorised NumPy.

Classes are named by their initial centroids, given in the image's own intensity unit (what a viewer shows), and
the iteration is deterministic, so class k is always the class the case file calls ``names[k]``. FCM works on each
channel scaled robustly inside the mask (its 1st and 99th percentiles to 0 and 1: one noisy voxel does not move the
scale). A class can still lose its identity (it ends nearer another class's initial centroid than its own, or is
left with almost no voxels: a small class among large ones is absorbed, because the large class's partial
memberships outweigh it in the centroid update); :func:`identity_problem` says so, and a class held at a fixed
centroid (semi-supervised FCM: its centroid is not updated) keeps a small tumour a tumour.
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


def fuzzy_c_means(x: np.ndarray, init: np.ndarray, m: float = 2.0, tol: float = 1e-6, max_iter: int = 500,
                  fixed: np.ndarray | None = None) -> FuzzyClasses:
    """Cluster samples ``x`` (n, channels) starting from centroids ``init`` (C, channels).

    Alternates the membership update and the centroid update V_k = sum_j u_jk^m x_j / sum_j u_jk^m until
    the largest centroid move is below ``tol`` (in the unit of ``x``). Classes where ``fixed`` (C,) bool is set keep
    their initial centroid.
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
        if fixed is not None:
            v_new[fixed] = v[fixed]
        moved = np.abs(v_new - v).max()
        v = v_new
        if moved < tol:
            converged = True
            break
    return FuzzyClasses(memberships=memberships_from_centroids(x, v, m), centroids=v, iterations=it, converged=converged)


# percentiles of each channel inside the mask that FCM's working unit maps to 0 and 1
SCALE_PERCENTILES = (1.0, 99.0)


@dataclass(frozen=True)
class IntensityScale:
    """The affine map from image intensities to FCM's working unit, per channel: (v - low) / (high - low)."""
    low: np.ndarray  # (channels,) float64, image units: the SCALE_PERCENTILES[0] percentile inside the mask
    high: np.ndarray  # (channels,) float64, image units: the SCALE_PERCENTILES[1] percentile (> low)

    def forward(self, v: np.ndarray) -> np.ndarray:
        """(..., channels) image units -> working unit."""
        return (np.asarray(v, np.float64) - self.low) / (self.high - self.low)

    def inverse(self, x: np.ndarray) -> np.ndarray:
        """(..., channels) working unit -> image units."""
        return self.low + np.asarray(x, np.float64) * (self.high - self.low)


def intensity_scale(channels: np.ndarray, mask: np.ndarray) -> IntensityScale:
    """The robust scale of ``channels`` (channels, *shape) inside ``mask``: each channel's SCALE_PERCENTILES
    (a channel with no spread between them keeps unit width)."""
    lo, hi = [], []
    for ch in channels:
        a, b = np.percentile(ch[mask], SCALE_PERCENTILES)
        if not b > a:  # a flat channel (or one whose percentiles coincide): its full range, else unit width
            vals = ch[mask]
            a, b = float(vals.min()), float(vals.max())
            b = b if b > a else a + 1.0
        lo.append(float(a))
        hi.append(float(b))
    return IntensityScale(low=np.array(lo), high=np.array(hi))


def normalise_intensities(channels: np.ndarray, mask: np.ndarray, scale: IntensityScale | None = None) -> np.ndarray:
    """The voxels inside ``mask`` of ``channels`` (channels, *shape) in FCM's working unit (``scale``, default
    :func:`intensity_scale`); (n_inside, channels) float64."""
    scale = scale or intensity_scale(channels, mask)
    return scale.forward(np.stack([ch[mask] for ch in channels], axis=1))


def default_init(x: np.ndarray, n_classes: int) -> np.ndarray:
    """Initial centroids spread over the intensity quantiles, class k at quantile (k+1)/(C+1); (C, channels)."""
    q = (np.arange(n_classes) + 1.0) / (n_classes + 1.0)
    return np.quantile(x, q, axis=0).reshape(n_classes, x.shape[1])


# a class whose voxels of largest membership number fewer than this holds almost no volume (identity_problem)
MIN_CLASS_VOXELS = 10


def core(memberships: np.ndarray) -> np.ndarray:
    """(n,) int: the class of largest membership of each sample, memberships (n, C)."""
    return np.argmax(memberships, axis=1)


def _values(v: np.ndarray) -> str:
    return ", ".join(f"{x:.4g}" for x in np.ravel(v)) if np.size(v) > 1 else f"{float(np.ravel(v)[0]):.4g}"


def identity_problem(names, init: np.ndarray, centroids: np.ndarray, memberships: np.ndarray, fixed: np.ndarray,
                     shown_init: np.ndarray | None = None, shown_centroids: np.ndarray | None = None) -> str | None:
    """What is wrong when a class lost the identity its name gives it, or None. A class that is not ``fixed`` and
    ended nearer another class's initial centroid than its own (``init``, ``centroids`` (C, channels) in FCM's
    unit), or any class whose core (the samples where it has the largest of ``memberships`` (n, C)) holds fewer than
    MIN_CLASS_VOXELS voxels. The first such class is named, with its centroids as ``shown_init`` and
    ``shown_centroids`` (default: ``init``, ``centroids``; the caller's image units)."""
    C = len(names)
    shown_init = init if shown_init is None else shown_init
    shown_centroids = centroids if shown_centroids is None else shown_centroids
    own = np.linalg.norm(centroids - init, axis=1)
    for k in range(C):
        if fixed[k] or C == 1:
            continue
        other = np.linalg.norm(init - centroids[k], axis=1)
        other[k] = np.inf
        j = int(np.argmin(other))
        if other[j] < own[k]:
            return (f"class {names[k]!r} ended at {_values(shown_centroids[k])}, nearer the init of {names[j]!r} "
                    f"({_values(shown_init[j])}) than its own ({_values(shown_init[k])}): the classes swapped or merged; "
                    f"give each class's init in the image's intensities (what a viewer shows), or hold it with "
                    f"fixed = [\"{names[k]}\"] or a seed")
    counts = np.bincount(core(memberships), minlength=C)
    for k in range(C):
        if counts[k] < MIN_CLASS_VOXELS:
            return (f"class {names[k]!r} has the largest membership in only {counts[k]} voxel(s): the other classes absorbed "
                    f"it; hold it with fixed = [\"{names[k]}\"] and its init, or with a seed, or leave it out of names")
    return None
