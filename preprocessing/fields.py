"""Output fields from a solution: MLS displacement at voxel centres and the warped image."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from .mls import ShapeFunctions, shape_functions


def approximated_at_nodes(model, nodal: np.ndarray) -> np.ndarray:
    """(N, d) mm: the approximated displacement u^h(X_j) = sum_k phi_k(X_j) u_k at the nodes."""
    return model.node_sf.interpolate(nodal)


@dataclass(frozen=True)
class VoxelInterpolant:
    """The MLS approximation at a model's voxel centres inside its mask (:func:`voxel_interpolant`): it depends on the
    nodes, their supports and the surface only, so every solution on one discretisation (an operating-room loop's
    updates) maps to the voxels by one sparse product."""

    sf: ShapeFunctions  # at the evaluated voxel centres (values only)
    kept: np.ndarray  # (k,) int64, the mask's voxels (in mask order) evaluated
    lost: np.ndarray  # (m,) int64, the mask's voxels with too few visible nodes (a voxel in a corner)
    near: np.ndarray  # (m,) int64, each lost voxel's nearest evaluated voxel (an index into kept)
    n_voxels: int  # voxels inside the mask


def voxel_interpolant(model) -> VoxelInterpolant:
    """The shape functions of ``model`` at every voxel centre inside its mask. A mask voxel whose centre lies outside
    the smooth surface (at a convex corner the surface cuts the staircase by up to a voxel) is evaluated at the
    surface point nearest it; one with too few visible nodes takes its nearest evaluated voxel's value."""
    dom = model.domain
    pts = dom.inside_voxels()
    gap = dom.signed_distance(pts)
    out = gap > 0.0
    if out.any():
        pts = pts.copy()
        pts[out] -= (gap[out] + 1e-3 * float(np.min(dom.spacing)))[:, None] * dom.outward_normal(pts[out])
    sf, kept = shape_functions(pts, model.nodes, model.radii, domain=dom, gradients=False, drop_singular=True)
    kept = np.asarray(kept, np.int64)
    lost = np.setdiff1d(np.arange(len(pts)), kept)
    near = cKDTree(pts[kept]).query(pts[lost])[1].astype(np.int64) if len(lost) else np.zeros(0, np.int64)
    return VoxelInterpolant(sf=sf, kept=kept, lost=lost, near=near, n_voxels=len(pts))


def displacement_field(model, nodal: np.ndarray, voxels: VoxelInterpolant | None = None) -> np.ndarray:
    """(*image shape, d) mm: u^h at every voxel centre inside the mask, NaN outside. ``voxels``: the model's
    :func:`voxel_interpolant`, when already computed."""
    vi = voxel_interpolant(model) if voxels is None else voxels
    values = np.empty((vi.n_voxels, model.dim))
    values[vi.kept] = vi.sf.interpolate(nodal)
    values[vi.lost] = values[vi.kept][vi.near]
    dom = model.domain
    field = np.full(dom.mask.shape + (model.dim,), np.nan)
    field[dom.mask] = values
    return field


# voxels: a voxel's pull-back is converged when its fixed-point iteration moves it by less than this
PULLBACK_TOL = 1e-4


def pullback_field(spacing: np.ndarray, field: np.ndarray, iterations: int = 20, tol: float = PULLBACK_TOL) -> np.ndarray:
    """(*shape, d) mm: for every voxel centre x of the deformed configuration, X - x, where X is the reference
    point that the deformation X -> X + u(X) takes to x (the fixed point X = x - u(X), iterated, trilinear
    sampling of u, extended outside the mask by its nearest inside value). ``field`` (*shape, d) mm: u at the
    voxel centres, NaN outside the mask. Exact for translations.

    Each voxel's iteration is its own (X depends on x alone), so a voxel stops once an iteration moves it by less
    than ``tol`` voxels, and the others go on, up to ``iterations``: most of an update's voxels do not move, or
    converge in a few iterations, and outside the mask, where the craniotomy draws the surface in, the extended
    field need not make a contraction."""
    d = field.shape[-1]
    shape = field.shape[:-1]
    u = np.array(field, dtype=np.float64)
    inside = np.all(np.isfinite(u), axis=-1)
    if not inside.all():
        _, idx = ndimage.distance_transform_edt(~inside, return_indices=True)
        u = u[tuple(idx)]
    grid = np.indices(shape).astype(np.float64).reshape(d, -1)  # voxel coordinates of x
    comps = [u[..., a] / spacing[a] for a in range(d)]  # displacement in voxel units
    X = grid.copy()
    active = np.arange(grid.shape[1])
    for _ in range(iterations):
        new = grid[:, active] - np.stack([ndimage.map_coordinates(c, X[:, active], order=1, mode="nearest") for c in comps])
        moved = np.abs(new - X[:, active]).max(axis=0)
        X[:, active] = new
        active = active[moved >= tol]
        if not len(active):
            break
    return np.stack([(X[a] - grid[a]).reshape(shape) * spacing[a] for a in range(d)], axis=-1)


def warp_image(image: np.ndarray, spacing: np.ndarray, field: np.ndarray, iterations: int = 20,
               pullback: np.ndarray | None = None, removed: np.ndarray | None = None) -> np.ndarray:
    """The preoperative image resampled into the deformed configuration: at each voxel centre x, the image at
    x + :func:`pullback_field` (linear interpolation); ``pullback``: that field, if already computed. ``removed``
    (*shape,) bool: resected voxels; a voxel whose reference point falls in one is 0 (the cavity holds no tissue)."""
    d = image.ndim
    back = pullback_field(spacing, field, iterations) if pullback is None else pullback
    X = np.indices(image.shape).astype(np.float64) + np.stack([back[..., a] / spacing[a] for a in range(d)])
    out = ndimage.map_coordinates(image.astype(np.float64), X.reshape(d, -1), order=1, mode="nearest").reshape(image.shape)
    if removed is not None and removed.any():
        idx = np.clip(np.rint(X).astype(np.int64), 0, np.array(image.shape).reshape((d,) + (1,) * d) - 1)
        out[removed[tuple(idx)]] = 0.0
    return out
