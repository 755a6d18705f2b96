"""The node cloud: surface nodes on the domain boundary plus interior nodes. The nodes form no elements.

Surface nodes are boundary quadrature points of the smooth surface (element midpoints / centroids, so they lie
on it), thinned to the requested spacing, with their elements' normals. Interior nodes are the points
of a regular lattice at the requested spacing lying at least ``0.4 x spacing`` inside the boundary, so no
interior node crowds a surface node.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from .domain import Domain, boundary_points


@dataclass(frozen=True)
class NodeCloud:
    positions: np.ndarray  # (N, d) float64 mm, reference positions
    surface: np.ndarray  # (N,) bool, node lies on the domain boundary
    normals: np.ndarray  # (N, d) float64, unit outward normal (surface nodes; zero for interior nodes)


def thin_points(x: np.ndarray, min_distance: float, priority: np.ndarray | None = None) -> np.ndarray:
    """Indices of a subset of ``x`` (n, d) whose points are pairwise >= ``min_distance`` apart.

    Greedy in order of ``priority`` (lowest first, then index), so the result is deterministic. Works on
    candidate pairs from a k-d tree; the greedy pass touches only conflicting points.
    """
    n = len(x)
    order = np.lexsort((np.arange(n), priority)) if priority is not None else np.arange(n)
    rank = np.empty(n, np.int64)
    rank[order] = np.arange(n)
    pairs = cKDTree(x).query_pairs(min_distance, output_type="ndarray")
    if len(pairs) == 0:
        return np.sort(order)
    # orient each pair so that the first has the better rank
    a, b = pairs[:, 0], pairs[:, 1]
    swap = rank[a] > rank[b]
    a, b = np.where(swap, b, a), np.where(swap, a, b)
    s = np.argsort(rank[a], kind="stable")
    a, b = a[s], b[s]
    removed = np.zeros(n, bool)
    starts = np.searchsorted(rank[a], np.arange(n))
    ends = np.searchsorted(rank[a], np.arange(n), side="right")
    for r in range(n):  # visit points in rank order; only points with conflicts do work
        lo, hi = starts[r], ends[r]
        if lo == hi:
            continue
        i = order[r]
        if removed[i]:
            continue
        removed[b[lo:hi]] = True
    return np.sort(np.flatnonzero(~removed))


def build_node_cloud(domain: Domain, spacing: float) -> NodeCloud:
    """Surface + interior nodes at ``spacing`` [mm]."""
    faces, face_normals = boundary_points(domain)
    keep = thin_points(faces, 0.75 * spacing)
    surf = faces[keep]
    # interior lattice, anchored on the mask's bounding box so the cloud does not depend on image padding
    inside = domain.inside_voxels()
    lo = inside.min(axis=0)
    hi = inside.max(axis=0)
    axes = [np.arange(lo[a], hi[a] + 1e-9, spacing) for a in range(domain.dim)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, domain.dim)
    interior = grid[domain.contains(grid) & (domain.signed_distance(grid) <= -0.4 * spacing)]
    if len(surf):  # interior points closer than half a spacing to a surface node are dropped
        dist, _ = cKDTree(surf).query(interior)
        interior = interior[dist >= 0.5 * spacing]
    positions = np.concatenate([surf, interior])
    surface = np.zeros(len(positions), bool)
    surface[: len(surf)] = True
    normals = np.zeros_like(positions)
    normals[: len(surf)] = face_normals[keep]
    return NodeCloud(positions=positions, surface=surface, normals=normals)


# fine interior nodes closer than this fraction of the coarse spacing to a kept coarse node are dropped, so the
# two lattices do not crowd where they meet
REFINE_MIN_GAP = 0.35


def refine_node_cloud(domain: Domain, spacing: float, region: np.ndarray) -> NodeCloud:
    """The cloud at ``spacing`` [mm] with its interior nodes replaced by those of the cloud at ``spacing / 2``
    inside ``region`` (*mask shape,) bool, a set of voxels (e.g. near a soft tissue): MLS supports there shrink
    with the local spacing, so the field can change over a shorter distance. The surface nodes stay those of
    the coarse cloud (loading and contact sets keep their spacing)."""
    coarse, fine = build_node_cloud(domain, spacing), build_node_cloud(domain, spacing / 2)

    keep = coarse.surface | ~region[tuple(domain.voxel_index(coarse.positions).T)]
    add = fine.positions[~fine.surface & region[tuple(domain.voxel_index(fine.positions).T)]]
    if len(add) and keep.any():
        gap, _ = cKDTree(coarse.positions[keep]).query(add)
        add = add[gap >= REFINE_MIN_GAP * spacing]
    positions = np.concatenate([coarse.positions[keep], add])
    surface = np.concatenate([coarse.surface[keep], np.zeros(len(add), bool)])
    normals = np.concatenate([coarse.normals[keep], np.zeros_like(add)])
    return NodeCloud(positions=positions, surface=surface, normals=normals)
