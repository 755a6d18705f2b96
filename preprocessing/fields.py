"""Output fields from a solution: MLS displacement at voxel centres and the warped image."""
from __future__ import annotations

import numpy as np
from scipy import ndimage

from .mls import shape_functions


def approximated_at_nodes(model, nodal: np.ndarray) -> np.ndarray:
    """(N, d) mm: the approximated displacement u^h(X_j) = sum_k phi_k(X_j) u_k at the nodes."""
    return model.node_sf.interpolate(nodal)


def displacement_field(model, nodal: np.ndarray) -> np.ndarray:
    """(*image shape, d) mm: u^h at every voxel centre inside the mask, NaN outside."""
    dom = model.domain
    pts = dom.inside_voxels()
    # a mask voxel whose centre lies outside the smooth surface (at a convex corner the surface cuts the staircase
    # by up to a voxel) takes the displacement of the surface point nearest it
    gap = dom.signed_distance(pts)
    out = gap > 0.0
    if out.any():
        pts = pts.copy()
        pts[out] -= (gap[out] + 1e-3 * float(np.min(dom.spacing)))[:, None] * dom.outward_normal(pts[out])
    sf, kept = shape_functions(pts, model.nodes, model.radii, domain=dom, gradients=False, drop_singular=True)
    values = np.empty((len(pts), model.dim))
    values[kept] = sf.interpolate(nodal)
    if len(kept) < len(pts):  # too few visible nodes (a voxel in a corner): its nearest evaluated voxel's value
        from scipy.spatial import cKDTree

        lost = np.setdiff1d(np.arange(len(pts)), kept)
        _, near = cKDTree(pts[kept]).query(pts[lost])
        values[lost] = values[kept][near]
    field = np.full(dom.mask.shape + (model.dim,), np.nan)
    field[dom.mask] = values
    return field


def pullback_field(spacing: np.ndarray, field: np.ndarray, iterations: int = 20) -> np.ndarray:
    """(*shape, d) mm: for every voxel centre x of the deformed configuration, X - x, where X is the reference
    point that the deformation X -> X + u(X) takes to x (the fixed point X = x - u(X), iterated, trilinear
    sampling of u, extended outside the mask by its nearest inside value). ``field`` (*shape, d) mm: u at the
    voxel centres, NaN outside the mask. Exact for translations."""
    d = field.shape[-1]
    shape = field.shape[:-1]
    u = np.array(field, dtype=np.float64)
    inside = np.all(np.isfinite(u), axis=-1)
    if not inside.all():
        _, idx = ndimage.distance_transform_edt(~inside, return_indices=True)
        u = u[tuple(idx)]
    grid = np.indices(shape).astype(np.float64)  # voxel coordinates of x
    comps = [u[..., a] / spacing[a] for a in range(d)]  # displacement in voxel units
    X = grid.copy()
    for _ in range(iterations):
        uX = np.stack([ndimage.map_coordinates(c, X.reshape(d, -1), order=1, mode="nearest").reshape(shape) for c in comps])
        X = grid - uX
    return np.stack([(X[a] - grid[a]) * spacing[a] for a in range(d)], axis=-1)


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
