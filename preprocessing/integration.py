"""The uniform background integration grid (paper §2.1, Figure 3). It does not conform to the geometry.

Cells of edge ``cell_size`` tile the domain's bounding box, anchored on its lowest voxel face. Each voxel
is attributed to the cell containing its centre; a cell's share of the domain is the volume of its voxels.

* A **full cell** (every voxel it contains is inside, and every Gauss point lies inside) gets the
  tensor-product Gauss rule with ``gauss_per_cell`` points per axis, weights scaled to its voxel volume.
* A **boundary cell** (cut by the boundary) would lose the volume of its Gauss points that fall outside;
  instead it gets one point at the centroid of its inside voxels (or at its inside voxel nearest that
  centroid, when the centroid falls outside) carrying the whole inside volume.

So no point lies outside the domain, the weights sum to the exact area/volume of the voxel union, and
first moments (integrals of linear fields) are exact too when the cells are aligned with the voxels
(``cell_size`` a multiple of the spacing); otherwise both are exact up to the voxel attribution.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .domain import Domain


@dataclass(frozen=True)
class IntegrationPoints:
    positions: np.ndarray  # (Q, d) float64 mm
    weights: np.ndarray  # (Q,) float64 mm^d, quadrature weight (area in 2D, volume in 3D)
    cell: np.ndarray  # (Q,) int64, index of the background cell the point belongs to
    cell_of_voxel: np.ndarray  # (n_inside_voxels,) int64, cell of each inside voxel (C order of the mask)


def gauss_legendre(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Points in [-1, 1] and weights (summing to 2) of the n-point Gauss-Legendre rule."""
    return np.polynomial.legendre.leggauss(n)


def build_integration(domain: Domain, cell_size: float, gauss_per_cell: int = 1) -> IntegrationPoints:
    d = domain.dim
    vox = domain.inside_voxels()
    anchor = vox.min(axis=0) - 0.5 * domain.spacing
    ncell = np.floor((vox.max(axis=0) + 0.5 * domain.spacing - anchor) / cell_size).astype(np.int64) + 1
    cidx = np.floor((vox - anchor) / cell_size).astype(np.int64)
    flat = np.ravel_multi_index(tuple(cidx.T), tuple(ncell))
    # every image voxel (inside or not) in the bounding box, to tell full from cut cells
    shape = np.array(domain.mask.shape)
    lo_i = np.floor((anchor - domain.origin) / domain.spacing + 0.5).astype(np.int64)
    hi_i = np.minimum(lo_i + np.ceil(ncell * cell_size / domain.spacing).astype(np.int64) + 1, shape)
    lo_i = np.maximum(lo_i, 0)
    box = np.stack(np.meshgrid(*[np.arange(lo_i[a], hi_i[a]) for a in range(d)], indexing="ij"), -1).reshape(-1, d)
    bx = domain.origin + box * domain.spacing
    bc = np.floor((bx - anchor) / cell_size).astype(np.int64)
    okb = np.all((bc >= 0) & (bc < ncell), axis=1)
    total = np.bincount(np.ravel_multi_index(tuple(bc[okb].T), tuple(ncell)), minlength=int(np.prod(ncell)))
    count = np.bincount(flat, minlength=int(np.prod(ncell)))
    cells = np.flatnonzero(count)
    vol = count[cells] * domain.voxel_volume
    # Gauss points of every occupied cell
    g, gw = gauss_legendre(gauss_per_cell)
    ref = np.stack(np.meshgrid(*([g] * d), indexing="ij"), -1).reshape(-1, d)  # (G, d) in [-1,1]^d
    refw = np.prod(np.stack(np.meshgrid(*([gw] * d), indexing="ij"), -1).reshape(-1, d), axis=1) / 2.0**d
    corner = anchor + np.stack(np.unravel_index(cells, tuple(ncell)), 1) * cell_size
    gp = corner[:, None, :] + (ref[None, :, :] + 1.0) * 0.5 * cell_size  # (cells, G, d)
    gp_in = domain.contains(gp.reshape(-1, d)).reshape(len(cells), -1)
    full = (count[cells] == total[cells]) & gp_in.all(axis=1)
    pos_full = gp[full].reshape(-1, d)
    w_full = (vol[full][:, None] * refw[None, :]).reshape(-1)
    cell_full = np.repeat(cells[full], len(ref))
    # boundary cells: one point at the centroid of the inside voxels
    cut = cells[~full]
    csum = np.zeros((len(count), d))
    np.add.at(csum, flat, vox)
    centroid = csum[cut] / count[cut][:, None]
    bad = ~domain.contains(centroid)
    if bad.any():
        order = np.argsort(flat, kind="stable")
        starts = np.searchsorted(flat[order], cut[bad])
        ends = np.searchsorted(flat[order], cut[bad], side="right")
        for k, (s, e, c) in enumerate(zip(starts, ends, centroid[bad])):
            members = vox[order[s:e]]
            centroid[np.flatnonzero(bad)[k]] = members[np.argmin(((members - c) ** 2).sum(1))]
    positions = np.concatenate([pos_full, centroid])
    weights = np.concatenate([w_full, count[cut] * domain.voxel_volume])
    cell = np.concatenate([cell_full, cut])
    return IntegrationPoints(positions=positions, weights=weights, cell=cell, cell_of_voxel=flat)
