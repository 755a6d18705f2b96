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


def _cell_points(domain: Domain, corner: np.ndarray, size: float, ref: np.ndarray, refw: np.ndarray, ids: np.ndarray):
    """The points of the cells of edge ``size`` [mm] at ``corner`` (K, d) with the rule (ref, refw) on [0, 1]^d:
    positions (P, d), weights (P,) mm^d, cell ids (P,) (``ids`` per cell) and a (P,) bool marking the points of
    cut cells (whose weights are scaled afterwards)."""
    d = domain.dim
    centre = corner + 0.5 * size
    sdc = domain.signed_distance(centre)
    half_diag = 0.5 * size * np.sqrt(d)
    full = sdc <= -half_diag
    cut = np.flatnonzero(~full & (sdc < half_diag))
    full = np.flatnonzero(full)
    vol_cell = size**d
    # full cells: the Gauss rule
    pos_full = (corner[full][:, None, :] + ref[None] * size).reshape(-1, d)
    w_full = np.tile(refw * vol_cell, len(full))
    cell_full = np.repeat(ids[full], len(ref))
    # cut cells: inside volume from sub-cells, shared by the inside Gauss points
    sub = (np.stack(np.meshgrid(*([np.arange(CUT_SAMPLES)] * d), indexing="ij"), -1).reshape(-1, d) + 0.5) / CUT_SAMPLES
    sub_x = corner[cut][:, None, :] + sub[None] * size  # (cut, S, d)
    sub_in = domain.contains(sub_x.reshape(-1, d)).reshape(len(cut), len(sub))
    frac = sub_in.mean(axis=1)
    gp = corner[cut][:, None, :] + ref[None] * size  # (cut, G, d)
    gp_in = domain.contains(gp.reshape(-1, d)).reshape(len(cut), len(ref))
    gw = gp_in * refw[None]
    has = (frac > 0) & gw.any(axis=1)
    share = np.where(has[:, None], gw / np.maximum(gw.sum(axis=1, keepdims=True), 1e-300), 0.0) * (frac * vol_cell)[:, None]
    pos_cut = gp[gp_in & has[:, None]]
    w_cut = share[gp_in & has[:, None]]
    cell_cut = np.repeat(ids[cut], gp_in.shape[1]).reshape(gp_in.shape)[gp_in & has[:, None]]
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
        cell_cut = np.concatenate([cell_cut, ids[cut[lone]]])
    positions = np.concatenate([pos_full, pos_cut])
    return (positions, np.concatenate([w_full, w_cut]), np.concatenate([cell_full, cell_cut]),
            np.concatenate([np.zeros(len(w_full), bool), np.ones(len(w_cut), bool)]))


def build_integration(domain: Domain, cell_size: float, gauss_per_cell: int = 1, refine: np.ndarray | None = None) -> IntegrationPoints:
    """The background grid's points. ``refine`` (*mask shape,) bool: the voxels where the nodes are at half the
    spacing (:func:`preprocessing.nodes.refine_node_cloud`); a cell whose centre lies in one is split into 2^d
    cells of half the edge, so the points per node stay those of the coarse grid there. Points of a split cell
    keep its cell id."""
    d = domain.dim
    s = domain.surface
    vox = domain.inside_voxels()
    lo = np.minimum(vox.min(axis=0) - 0.5 * domain.spacing, s.vertices.min(axis=0))
    hi = np.maximum(vox.max(axis=0) + 0.5 * domain.spacing, s.vertices.max(axis=0))
    anchor = vox.min(axis=0) - 0.5 * domain.spacing
    anchor = anchor - np.ceil((anchor - lo) / cell_size) * cell_size
    ncell = np.ceil((hi - anchor) / cell_size).astype(np.int64)
    corner = anchor + np.stack(np.unravel_index(np.arange(int(np.prod(ncell))), tuple(ncell)), 1) * cell_size
    ids = np.arange(len(corner))
    split = np.zeros(len(corner), bool)
    if refine is not None and refine.any():
        split = refine[tuple(domain.voxel_index(corner + 0.5 * cell_size).T)]
    ref, refw = _tensor_rule(gauss_per_cell, d)
    parts = [_cell_points(domain, corner[~split], cell_size, ref, refw, ids[~split])]
    if split.any():
        kids = np.stack(np.meshgrid(*([np.arange(2)] * d), indexing="ij"), -1).reshape(-1, d) * (0.5 * cell_size)
        fine = (corner[split][:, None, :] + kids[None]).reshape(-1, d)
        parts.append(_cell_points(domain, fine, 0.5 * cell_size, ref, refw, np.repeat(ids[split], len(kids))))
    positions, weights, cell, is_cut = (np.concatenate(a) for a in zip(*parts))
    w_full, w_cut = weights[~is_cut], weights[is_cut]
    # the cut cells' share scaled so that the weights sum to the enclosed volume
    rest = domain.volume - w_full.sum()
    if w_cut.sum() > 0 and rest > 0:
        weights = np.where(is_cut, weights * (rest / w_cut.sum()), weights)
    cidx = np.clip(np.floor((vox - anchor) / cell_size).astype(np.int64), 0, ncell - 1)
    cell_of_voxel = np.ravel_multi_index(tuple(cidx.T), tuple(ncell))
    return IntegrationPoints(positions=positions, weights=weights, cell=cell.astype(np.int64), cell_of_voxel=cell_of_voxel)
