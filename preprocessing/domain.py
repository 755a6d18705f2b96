"""The simulation domain: the region inside the mask's smooth surface (:mod:`preprocessing.surface`), and its
signed distance field (the skull).

The signed distance to the surface (negative inside) is sampled at voxel centres and interpolated
(bi/trilinear) elsewhere: it is what the skull, the inside test, the visibility criterion and the surface
normals use. The mask's voxels stay the image-side view of the domain: the output field is given at their
centres and the memberships are read from them.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from .surface import SURFACE_SIGMA, Surface, build_surface, distance_to_surface, signed_distance_grid, smoothed_mask

PAD = 3  # voxels of outside margin kept around the mask's bounding box in the distance grid


@dataclass(frozen=True)
class Domain:
    mask: np.ndarray  # (*shape,) bool, voxels inside the domain
    spacing: np.ndarray  # (d,) float64 mm
    origin: np.ndarray  # (d,) float64 mm, centre of voxel 0
    sdf: np.ndarray  # (*shape + 2 PAD,) float64 mm, signed distance at (padded) voxel centres, < 0 inside
    sdf_origin: np.ndarray  # (d,) float64 mm, centre of sdf voxel 0 (= origin - PAD * spacing)
    skull: np.ndarray  # same grid as sdf, float64 mm: the rigid skull's signed distance (the initial surface)
    surface: Surface  # the smooth brain surface and its boundary quadrature
    # cuts through the brain (preprocessing.blade.Cut: a retraction's blade that starts in one), seen around by the
    # MLS supports (mls.diffracted); the signed distance does not see them
    cuts: tuple = ()

    @property
    def dim(self) -> int:
        return self.mask.ndim

    @property
    def voxel_volume(self) -> float:
        """mm^d."""
        return float(np.prod(self.spacing))

    @property
    def volume(self) -> float:
        """Area/volume enclosed by the surface, mm^d."""
        return self.surface.volume

    def inside_voxels(self) -> np.ndarray:
        """(n, d) float64 mm: centres of the voxels inside, C order."""
        return self.origin + np.argwhere(self.mask) * self.spacing

    def voxel_index(self, x: np.ndarray) -> np.ndarray:
        """(n, d) int64: the voxel whose box holds each point (n, d) mm (on a shared face, the higher index),
        clipped to the grid."""
        idx = np.floor((np.atleast_2d(x) - self.origin) / self.spacing + 0.5).astype(np.int64)
        return np.clip(idx, 0, np.array(self.mask.shape) - 1)

    def contains(self, x: np.ndarray) -> np.ndarray:
        """(n,) bool: points (n, d) mm inside the surface (interpolated signed distance <= 0)."""
        return self.signed_distance(x) <= 0.0

    def signed_distance(self, x: np.ndarray) -> np.ndarray:
        """(n,) float64 mm: interpolated signed distance (negative inside) at points (n, d) mm."""
        g = ((np.atleast_2d(x) - self.sdf_origin) / self.spacing).T
        return ndimage.map_coordinates(self.sdf, g, order=1, mode="nearest")

    def skull_distance(self, x: np.ndarray) -> np.ndarray:
        """(n,) float64 mm: interpolated smoothed signed distance (the contact surface) at points (n, d) mm."""
        g = ((np.atleast_2d(x) - self.sdf_origin) / self.spacing).T
        return ndimage.map_coordinates(self.skull, g, order=1, mode="nearest")

    def outward_normal(self, x: np.ndarray, sigma: float | None = None) -> np.ndarray:
        """(n, d) unit outward normals at points (n, d) mm, from the gradient of the smoothed distance field
        (the skull's; or, with ``sigma`` [mm], of the raw distance smoothed by a Gaussian of that width)."""
        g = ((np.atleast_2d(x) - self.sdf_origin) / self.spacing).T
        field = self.skull if sigma is None else ndimage.gaussian_filter(self.sdf, sigma / self.spacing, mode="nearest")
        grads = np.gradient(field, *self.spacing)
        n = np.stack([ndimage.map_coordinates(gr, g, order=1, mode="nearest") for gr in grads], axis=1)
        return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def make_domain(mask: np.ndarray, spacing, origin, smoothing: float = SURFACE_SIGMA, fairing: bool = True) -> Domain:
    """The domain inside the smooth surface of ``mask`` (*shape,) bool, voxel ``spacing`` (d,) mm, voxel 0 at
    ``origin`` (d,) mm: the mask smoothed by ``smoothing`` voxels, its iso-contour taken and, with ``fairing``, faired
    (:func:`preprocessing.surface.build_surface`)."""
    spacing = np.asarray(spacing, dtype=np.float64)
    origin = np.asarray(origin, dtype=np.float64)
    mask = np.asarray(mask, bool)
    surface = build_surface(mask, spacing, origin, sigma=smoothing, fair=fairing)
    sdf = signed_distance_grid(mask, spacing, origin, surface, PAD, sigma=smoothing, faired=fairing)
    # the skull is the initial surface itself: its distance is smooth near it (no staircase to smooth away)
    return Domain(mask=mask, spacing=spacing, origin=origin, sdf=sdf, sdf_origin=origin - PAD * spacing, skull=sdf,
                  surface=surface)


# voxels: a cavity whose voxels all lie at least this far (Euclidean, voxel centre to the nearest voxel outside the
# brain) inside the brain gets its own surface beside the intact one (resected_domain). Fairing constrains a surface
# by the voxel centres within fairing.BAND voxels of its other side, so two surfaces this far apart share none, and
# the smoothing's 0.5 level moves by under 0.02 voxel at that distance (erfc(gap / sigma) for sigma 1.5)
INTERIOR_GAP = 5.0


def resected_domain(intact: Domain, removed: np.ndarray, smoothing: float = SURFACE_SIGMA, fairing: bool = True) -> Domain | None:
    """The domain of ``intact`` without the voxels ``removed`` (*mask shape,) bool, when they lie INTERIOR_GAP voxels
    or more inside it: the intact surface and the cavity's own smooth surface (its normals into the cavity, out of
    the tissue), the signed distance the larger of the intact one and the cavity's negated, the skull the intact
    one's. Only the cavity's surface and distance are computed. None when the cavity comes nearer the brain's
    outside (it opens the brain's surface: build the domain whole, :func:`make_domain`)."""
    cavity = np.asarray(removed, bool) & intact.mask
    if not cavity.any():
        return None
    # voxels to the nearest voxel outside the brain (the grid's border counts as outside)
    depth = ndimage.distance_transform_edt(np.pad(intact.mask, 1))[(slice(1, -1),) * intact.dim]
    if depth[cavity].min() < INTERIOR_GAP:
        return None
    sp = intact.spacing
    idx = np.argwhere(cavity)
    lo, hi = idx.min(axis=0) - 1, idx.max(axis=0) + 2  # within the mask's grid: the cavity is deep inside it
    box = tuple(slice(a, b) for a, b in zip(lo, hi))
    cs = build_surface(cavity[box], sp, intact.origin + lo * sp, sigma=smoothing, fair=fairing)
    s = intact.surface
    surface = Surface(vertices=np.concatenate([s.vertices, cs.vertices]),
                      elements=np.concatenate([s.elements, cs.elements[:, ::-1] + len(s.vertices)]),
                      points=np.concatenate([s.points, cs.points]), normals=np.concatenate([s.normals, -cs.normals]),
                      weights=np.concatenate([s.weights, cs.weights]), volume=s.volume - cs.volume)
    # the cavity's signed distance (< 0 in the cavity) where it can decide: inside the intact brain
    inside = intact.sdf < 0.0
    grid = np.argwhere(inside) * sp + intact.sdf_origin
    if fairing:  # the fairing keeps every voxel on its side: the sign is the cavity's mask
        in_cavity = np.pad(cavity, PAD)[inside]
    else:
        in_cavity = smoothed_mask(cavity, PAD, smoothing)[inside] > 0.5
    dist = distance_to_surface(cs, grid, sp)
    sdf = intact.sdf.copy()
    sdf[inside] = np.maximum(sdf[inside], np.where(in_cavity, dist, -dist))
    return Domain(mask=intact.mask & ~cavity, spacing=sp, origin=intact.origin, sdf=sdf, sdf_origin=intact.sdf_origin,
                  skull=intact.skull, surface=surface)


def boundary_points(domain: Domain) -> tuple[np.ndarray, np.ndarray]:
    """The boundary quadrature points (n, d) mm and their outward unit normals (n, d): the surface elements'
    midpoints / centroids."""
    return domain.surface.points, domain.surface.normals


def boundary_integral(domain: Domain, field) -> float:
    """Surface integral of ``field(x) . n`` over the surface (midpoint rule per element), for checks.

    ``field`` maps (n, d) mm to (n, d); returns the scalar flux. Exact for fields linear in x.
    """
    s = domain.surface
    return float(np.sum((field(s.points) * s.normals).sum(axis=1) * s.weights))
