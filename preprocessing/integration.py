"""The uniform background integration grid (paper §2.1, Figure 3). It does not conform to the geometry.

Cells of edge ``cell_size`` tile the domain's bounding box, anchored on its lowest voxel face. Every cell gets
the tensor-product Gauss rule with ``gauss_per_cell`` points per axis; a point outside the smooth surface is
dropped.

* A **full cell** (its centre deeper inside than half its diagonal, so the whole cell is inside: the signed
  distance is 1-Lipschitz) keeps its Gauss points and weights.
* A **cut cell** carries its inside volume, measured on CUT_SAMPLES^d sub-cells (the fraction whose centres lie
  inside), shared among its inside Gauss points in proportion to their Gauss weights; a cut cell with inside
  volume but no inside Gauss point gets one point at the centroid of its inside sub-cells (or the inside
  sub-cell centre nearest it, when the centroid falls outside).

The cut cells' weights are then scaled together so that the weights sum to the volume the surface encloses
exactly: the consistent integration (:mod:`preprocessing.consistency`) needs the volume and boundary
quadratures to agree.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .domain import Domain

CUT_SAMPLES = 6  # sub-cells per axis measuring a cut cell's inside volume


@dataclass(frozen=True)
class IntegrationPoints:
    positions: np.ndarray  # (Q, d) float64 mm
    weights: np.ndarray  # (Q,) float64 mm^d, quadrature weight (area in 2D, volume in 3D)
    cell: np.ndarray  # (Q,) int64, index of the background cell the point belongs to
    cell_of_voxel: np.ndarray  # (n_inside_voxels,) int64, cell of each inside voxel (C order of the mask)


def gauss_legendre(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Points in [-1, 1] and weights (summing to 2) of the n-point Gauss-Legendre rule."""
    return np.polynomial.legendre.leggauss(n)


def _tensor_rule(n: int, d: int) -> tuple[np.ndarray, np.ndarray]:
    """(G, d) points in [0, 1]^d and (G,) weights summing to 1: the n-point Gauss rule per axis."""
    g, gw = gauss_legendre(n)
    ref = (np.stack(np.meshgrid(*([g] * d), indexing="ij"), -1).reshape(-1, d) + 1.0) / 2.0
    w = np.prod(np.stack(np.meshgrid(*([gw] * d), indexing="ij"), -1).reshape(-1, d), axis=1) / 2.0**d
    return ref, w


def build_integration(domain: Domain, cell_size: float, gauss_per_cell: int = 1) -> IntegrationPoints:
    d = domain.dim
    s = domain.surface
    vox = domain.inside_voxels()
    lo = np.minimum(vox.min(axis=0) - 0.5 * domain.spacing, s.vertices.min(axis=0))
    hi = np.maximum(vox.max(axis=0) + 0.5 * domain.spacing, s.vertices.max(axis=0))
    anchor = vox.min(axis=0) - 0.5 * domain.spacing
    anchor = anchor - np.ceil((anchor - lo) / cell_size) * cell_size
    ncell = np.ceil((hi - anchor) / cell_size).astype(np.int64)
    corner = anchor + np.stack(np.unravel_index(np.arange(int(np.prod(ncell))), tuple(ncell)), 1) * cell_size
    centre = corner + 0.5 * cell_size
    sdc = domain.signed_distance(centre)
    half_diag = 0.5 * cell_size * np.sqrt(d)
    full = sdc <= -half_diag
    cut = np.flatnonzero(~full & (sdc < half_diag))
    full = np.flatnonzero(full)
    ref, refw = _tensor_rule(gauss_per_cell, d)
    vol_cell = cell_size**d
    # full cells: the Gauss rule
    pos_full = (corner[full][:, None, :] + ref[None] * cell_size).reshape(-1, d)
    w_full = np.tile(refw * vol_cell, len(full))
    cell_full = np.repeat(full, len(ref))
    # cut cells: inside volume from sub-cells, shared by the inside Gauss points
    sub = (np.stack(np.meshgrid(*([np.arange(CUT_SAMPLES)] * d), indexing="ij"), -1).reshape(-1, d) + 0.5) / CUT_SAMPLES
    sub_x = corner[cut][:, None, :] + sub[None] * cell_size  # (cut, S, d)
    sub_in = domain.contains(sub_x.reshape(-1, d)).reshape(len(cut), -1)
    frac = sub_in.mean(axis=1)
    gp = corner[cut][:, None, :] + ref[None] * cell_size  # (cut, G, d)
    gp_in = domain.contains(gp.reshape(-1, d)).reshape(len(cut), -1)
    gw = gp_in * refw[None]
    has = (frac > 0) & gw.any(axis=1)
    share = np.where(has[:, None], gw / np.maximum(gw.sum(axis=1, keepdims=True), 1e-300), 0.0) * (frac * vol_cell)[:, None]
    pos_cut = gp[gp_in & has[:, None]]
    w_cut = share[gp_in & has[:, None]]
    cell_cut = np.repeat(cut, gp_in.shape[1]).reshape(gp_in.shape)[gp_in & has[:, None]]
    lone = np.flatnonzero((frac > 0) & ~has)  # inside volume but no inside Gauss point: one point at the centroid
    if len(lone):
        cnt = sub_in[lone].sum(axis=1)
        cen = np.einsum("ks,ksd->kd", sub_in[lone], sub_x[lone]) / cnt[:, None]
        bad = ~domain.contains(cen)
        for k in np.flatnonzero(bad):
            members = sub_x[lone[k]][sub_in[lone[k]]]
            cen[k] = members[np.argmin(((members - cen[k]) ** 2).sum(axis=1))]
        pos_cut = np.concatenate([pos_cut, cen])
        w_cut = np.concatenate([w_cut, frac[lone] * vol_cell])
        cell_cut = np.concatenate([cell_cut, cut[lone]])
    # the cut cells' share scaled so that the weights sum to the enclosed volume
    rest = domain.volume - w_full.sum()
    if w_cut.sum() > 0 and rest > 0:
        w_cut = w_cut * (rest / w_cut.sum())
    positions = np.concatenate([pos_full, pos_cut])
    weights = np.concatenate([w_full, w_cut])
    cell = np.concatenate([cell_full, cell_cut]).astype(np.int64)
    cidx = np.clip(np.floor((vox - anchor) / cell_size).astype(np.int64), 0, ncell - 1)
    cell_of_voxel = np.ravel_multi_index(tuple(cidx.T), tuple(ncell))
    return IntegrationPoints(positions=positions, weights=weights, cell=cell, cell_of_voxel=cell_of_voxel)
