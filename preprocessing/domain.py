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

from .surface import SURFACE_SIGMA, Surface, build_surface, signed_distance_grid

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
