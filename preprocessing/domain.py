"""The simulation domain: the union of the mask's voxels, and its signed distance field (the skull).

Each mask voxel is a box of size ``spacing`` centred on its voxel centre, so the exact boundary lies on
voxel faces. The signed distance field (negative inside) is sampled at voxel centres and interpolated
(bi/trilinear) elsewhere; it rounds corners by less than a voxel, which is what the skull surface and the
surface normals use.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

PAD = 3  # voxels of outside margin kept around the mask's bounding box in the distance grid


@dataclass(frozen=True)
class Domain:
    mask: np.ndarray  # (*shape,) bool, voxels inside the domain
    spacing: np.ndarray  # (d,) float64 mm
    origin: np.ndarray  # (d,) float64 mm, centre of voxel 0
    sdf: np.ndarray  # (*shape + 2 PAD,) float64 mm, signed distance at (padded) voxel centres, < 0 inside
    sdf_origin: np.ndarray  # (d,) float64 mm, centre of sdf voxel 0 (= origin - PAD * spacing)
    skull: np.ndarray  # same grid as sdf, float64 mm: sdf smoothed (Gaussian, 1 voxel), the rigid skull

    @property
    def dim(self) -> int:
        return self.mask.ndim

    @property
    def voxel_volume(self) -> float:
        """mm^d."""
        return float(np.prod(self.spacing))

    @property
    def volume(self) -> float:
        """Exact area/volume of the voxel union, mm^d."""
        return float(self.mask.sum()) * self.voxel_volume

    def inside_voxels(self) -> np.ndarray:
        """(n, d) float64 mm: centres of the voxels inside, C order."""
        return self.origin + np.argwhere(self.mask) * self.spacing

    def voxel_index(self, x: np.ndarray) -> np.ndarray:
        """(n, d) int64: the voxel whose box holds each point (n, d) mm (on a shared face, the higher index),
        clipped to the grid."""
        idx = np.floor((np.atleast_2d(x) - self.origin) / self.spacing + 0.5).astype(np.int64)
        return np.clip(idx, 0, np.array(self.mask.shape) - 1)

    def contains(self, x: np.ndarray) -> np.ndarray:
        """(n,) bool: points (n, d) mm inside the voxel union (a point on a shared face counts as inside
        when either voxel is)."""
        x = np.atleast_2d(x)
        f = (x - self.origin) / self.spacing + 0.5
        idx = np.floor(f).astype(np.int64)
        shape = np.array(self.mask.shape)
        ok = np.all((idx >= 0) & (idx < shape), axis=1)
        out = np.zeros(len(x), bool)
        out[ok] = self.mask[tuple(idx[ok].T)]
        return out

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


def signed_distance_grid(mask: np.ndarray, spacing: np.ndarray) -> np.ndarray:
    """Signed distance [mm] to the voxel-face boundary at the centres of the padded grid, < 0 inside.

    The Euclidean distance transform measures centre-to-centre distances; the boundary lies half a voxel
    from the nearest centre of the other kind, hence the shift by half the smallest spacing.
    """
    m = np.pad(mask, PAD, constant_values=False)
    half = 0.5 * float(np.min(spacing))
    d_out = ndimage.distance_transform_edt(~m, sampling=spacing)  # outside voxels: distance to inside
    d_in = ndimage.distance_transform_edt(m, sampling=spacing)  # inside voxels: distance to outside
    return np.where(m, -(d_in - half), d_out - half)


def make_domain(mask: np.ndarray, spacing, origin) -> Domain:
    spacing = np.asarray(spacing, dtype=np.float64)
    origin = np.asarray(origin, dtype=np.float64)
    sdf = signed_distance_grid(np.asarray(mask, bool), spacing)
    # The raw distance of a voxelised boundary is staircase-shaped: its gradient flips between axis
    # directions at every step, which makes contact normals chatter. A one-voxel Gaussian keeps linear
    # (flat-wall) distance exact and rounds corners by less than a voxel (DESIGN §2).
    return Domain(
        mask=np.asarray(mask, bool),
        spacing=spacing,
        origin=origin,
        sdf=sdf,
        sdf_origin=origin - PAD * spacing,
        skull=ndimage.gaussian_filter(sdf, 1.0, mode="nearest"),
    )


def boundary_faces(domain: Domain) -> tuple[np.ndarray, np.ndarray]:
    """Centres (n, d) mm and outward unit normals (n, d) of every voxel face between inside and outside."""
    m = np.pad(domain.mask, 1, constant_values=False)
    d = domain.dim
    centres, normals = [], []
    for a in range(d):
        lo = [slice(None)] * d
        hi = [slice(None)] * d
        lo[a] = slice(0, -1)
        hi[a] = slice(1, None)
        a_in, b_in = m[tuple(lo)], m[tuple(hi)]
        for sel, sign in ((a_in & ~b_in, 1.0), (~a_in & b_in, -1.0)):
            idx = np.argwhere(sel).astype(np.float64)  # index in padded-lo coordinates
            idx -= 1.0  # back to unpadded voxel index of the "lo" voxel
            idx[:, a] += 0.5  # the face is half a voxel past the lo voxel's centre
            centres.append(domain.origin + idx * domain.spacing)
            nrm = np.zeros((len(idx), d))
            nrm[:, a] = sign
            normals.append(nrm)
    return np.concatenate(centres), np.concatenate(normals)


def boundary_integral(domain: Domain, field) -> np.ndarray:
    """Surface integral of ``field(x) . n`` over the voxel faces (midpoint rule per face), for checks.

    ``field`` maps (n, d) mm to (n, d); returns the scalar flux. Exact for fields linear in x.
    """
    c, n = boundary_faces(domain)
    area = np.prod(domain.spacing) / domain.spacing[np.argmax(np.abs(n), axis=1)]
    return float(np.sum((field(c) * n).sum(axis=1) * area))
