"""The brain surface: a smooth sub-voxel surface of the mask, its boundary quadrature and its signed distance.

Why a surface and not the voxels: a frictionless body pressed against a staircase cannot slide along it (every step
is a wall), and a surface whose normals still wobble with the staircase holds part of the sliding back. The surface
starts as the 0.5 iso-contour of the mask smoothed by a Gaussian of ``sigma`` voxels (default SURFACE_SIGMA; the
case file's ``surface_smoothing``): a polyline in 2D from ``skimage.measure.find_contours`` (resampled to one element
per voxel), a triangle surface in 3D from ``skimage.measure.marching_cubes`` (relaxed to well-shaped triangles on the
contour). That contour keeps a ripple of the staircase: a digitised oblique wall of slope p/q is a staircase of
period q voxels, whose harmonics the smoothing only damps, by exp(-(2 pi sigma / q)^2 / 2), and it rounds convex
corners over about 2 sigma. It is then faired (:mod:`preprocessing.fairing`): moved to the surface of least
curvature variation that keeps every voxel centre on its own side, which has no ripple (digitised circles, ellipses
and spheres come back with normals within 0.007 rad rms; docs/solver.md).

Each segment (triangle) is one boundary quadrature point: its midpoint (centroid), outward unit normal and
length (area). The midpoint rule integrates linear fields exactly on it, so sum_b a_b n_b = 0 and
sum_b a_b x_b . n_b / d is the enclosed volume: the volume and boundary quadratures agree, as the consistent
integration of :mod:`preprocessing.consistency` needs.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

SURFACE_SIGMA = 1.5  # voxels: Gaussian smoothing of the mask before its 0.5 iso-contour is taken (see above)
# voxels: the widest smoothing accepted. Near a concave corner the 0.5 level moves out of the mask by about 0.8
# sigma, and the padded grids the surface and its distance are taken on keep 2-3 voxels around the mask
MAX_SIGMA = 2.0
EXACT_BAND = 3.0  # voxels: within this distance of the surface the signed distance is exact (point-to-element)
EXACT_NEIGHBOURS = 8  # elements (by centroid) searched for the nearest one within the band


@dataclass(frozen=True)
class Surface:
    vertices: np.ndarray  # (V, d) float64 mm
    elements: np.ndarray  # (S, d) int64, vertex ids of each segment (2D) or triangle (3D)
    points: np.ndarray  # (S, d) float64 mm, element midpoints / centroids (the boundary quadrature points)
    normals: np.ndarray  # (S, d) float64, unit outward normals
    weights: np.ndarray  # (S,) float64 mm^(d-1), element lengths / areas
    volume: float  # mm^d, the enclosed area / volume

    @property
    def dim(self) -> int:
        return self.vertices.shape[1]


def smoothed_mask(mask: np.ndarray, pad: int, sigma: float = SURFACE_SIGMA) -> np.ndarray:
    """(*shape + 2 pad,) float64: the mask as 0/1, padded with zeros, smoothed by a Gaussian of ``sigma`` voxels."""
    m = np.pad(np.asarray(mask, np.float64), pad)
    return ndimage.gaussian_filter(m, sigma, mode="constant")


def _orient(points, normals, smooth, origin, spacing):
    """Flip normals (in place) that point into the body: the smoothed mask a quarter voxel along them is above
    0.5. Returns the flip mask."""
    h = 0.25 * float(np.min(spacing))
    probe = ((points + h * normals - origin) / spacing).T
    flip = ndimage.map_coordinates(smooth, probe, order=1, mode="nearest") > 0.5
    normals[flip] *= -1.0
    return flip


def _contours(smooth: np.ndarray, spacing, sorigin, step: float | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The closed 0.5 contours of ``smooth`` (padded 2D grid, voxel 0 at ``sorigin`` mm) as polylines of vertices
    (V, 2) mm, where they cross the grid's edges or, with ``step``, about ``step`` mm apart (equal arc length), segments
    (S, 2) and each segment's contour (S,)."""
    from skimage import measure

    verts, elems = [], []
    n0 = 0
    for c in measure.find_contours(smooth, 0.5):
        if not np.allclose(c[0], c[-1]) or len(c) < 4:
            continue  # the grid is padded: every contour of the mask closes
        x = sorigin + c * spacing
        if step is None:
            x = x[:-1]
        else:
            arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(x, axis=0), axis=1))])
            t = np.arange(max(int(round(arc[-1] / step)), 3)) * arc[-1] / max(int(round(arc[-1] / step)), 3)
            x = np.stack([np.interp(t, arc, x[:, 0]), np.interp(t, arc, x[:, 1])], axis=1)
        n = len(x)
        verts.append(x)
        idx = np.arange(n)
        elems.append(np.stack([idx, np.roll(idx, -1)], axis=1) + n0)
        n0 += n
    comp = np.concatenate([np.full(len(e), i) for i, e in enumerate(elems)])
    return np.concatenate(verts), np.concatenate(elems).astype(np.int64), comp


def _level(smooth: np.ndarray, spacing, sorigin):
    """The smoothed mask's 0.5 level as a function of points (n, d) mm: (values (n,), gradients (n, d) [1/mm]),
    by cubic spline interpolation."""
    coef = ndimage.spline_filter(smooth, order=3)
    grads = [g / h for g, h in zip(np.gradient(smooth), spacing)]
    gcoef = [ndimage.spline_filter(g, order=3) for g in grads]

    def level(x):
        q = ((x - sorigin) / spacing).T
        val = ndimage.map_coordinates(coef, q, order=3, prefilter=False) - 0.5
        return val, np.stack([ndimage.map_coordinates(c, q, order=3, prefilter=False) for c in gcoef], axis=1)
    return level


def build_surface(mask: np.ndarray, spacing, origin, pad: int = 2, sigma: float = SURFACE_SIGMA, fair: bool = True) -> Surface:
    """The smooth surface of ``mask`` (*shape,) bool with voxel ``spacing`` (d,) mm and voxel 0 at ``origin``: the
    0.5 contour of the mask smoothed by ``sigma`` voxels (in 2D resampled to one element per voxel; in 3D the marching
    cubes' triangles relaxed to a well-shaped mesh on it), then, with ``fair``, moved to the fairest surface that
    keeps every voxel on its side (:mod:`preprocessing.fairing`)."""
    from skimage import measure

    from . import fairing

    spacing = np.asarray(spacing, np.float64)
    origin = np.asarray(origin, np.float64)
    d = mask.ndim
    smooth = smoothed_mask(mask, pad, sigma)
    sorigin = origin - pad * spacing
    if d == 2:
        # the fairing's curvature wants elements of one size: a voxel's, along the contour
        V, S, comp = _contours(smooth, spacing, sorigin, float(np.min(spacing)) if fair else None)
    else:
        V, S, _, _ = measure.marching_cubes(smooth, 0.5, spacing=tuple(spacing))
        V = V.astype(np.float64) + sorigin
        S = S.astype(np.int64)
        V = fairing.relax(V, S, _level(smooth, spacing, sorigin))
    n, w = fairing.element_measures(V, S)
    keep = w > 1e-12 * float(np.max(spacing)) ** (d - 1)
    S, n = S[keep], n[keep]
    P = V[S].mean(axis=1)
    flip = _orient(P, n.copy(), smooth, sorigin, spacing)
    if d == 3:  # marching cubes winds all triangles alike: orient them together, by the majority
        if flip.mean() > 0.5:
            S = S[:, ::-1].copy()
    else:  # a contour winds one way or the other: orient each one, by its majority
        comp = comp[keep]
        turn = np.bincount(comp, weights=flip) > 0.5 * np.bincount(comp)
        S[turn[comp]] = S[turn[comp]][:, ::-1]
    if fair:
        points, side = fairing.corridor(mask, spacing, origin)
        V = fairing.fair(V, S, points, side)
    n, w = fairing.element_measures(V, S)
    P = V[S].mean(axis=1)
    volume = float(np.sum(w * np.einsum("ij,ij->i", P, n)) / d)
    return Surface(vertices=V, elements=S, points=P, normals=n, weights=w, volume=volume)


def _segment_distance(x, a, b):
    """(n,) distance from points x (n, 2) to segments a-b (n, 2)."""
    t = b - a
    s = np.clip(np.einsum("ij,ij->i", x - a, t) / np.maximum(np.einsum("ij,ij->i", t, t), 1e-300), 0.0, 1.0)
    return np.linalg.norm(x - (a + s[:, None] * t), axis=1)


def _triangle_distance(p, a, b, c):
    """(n,) distance from points p (n, 3) to triangles abc (n, 3 each): the closest point by Voronoi region of
    the triangle (Ericson, Real-Time Collision Detection, 5.1.5), vectorised."""
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = np.einsum("ij,ij->i", ab, ap), np.einsum("ij,ij->i", ac, ap)
    bp = p - b
    d3, d4 = np.einsum("ij,ij->i", ab, bp), np.einsum("ij,ij->i", ac, bp)
    cp = p - c
    d5, d6 = np.einsum("ij,ij->i", ab, cp), np.einsum("ij,ij->i", ac, cp)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
    denom = np.where(np.abs(va + vb + vc) > 0, va + vb + vc, 1e-300)
    v, w = vb / denom, vc / denom
    q = a + v[:, None] * ab + w[:, None] * ac  # interior of the face
    with np.errstate(invalid="ignore", divide="ignore"):
        cases = [
            ((d1 <= 0) & (d2 <= 0), a),
            ((d3 >= 0) & (d4 <= d3), b),
            ((d6 >= 0) & (d5 <= d6), c),
            ((vc <= 0) & (d1 >= 0) & (d3 <= 0), a + (d1 / np.where(d1 - d3 != 0, d1 - d3, 1e-300))[:, None] * ab),
            ((vb <= 0) & (d2 >= 0) & (d6 <= 0), a + (d2 / np.where(d2 - d6 != 0, d2 - d6, 1e-300))[:, None] * ac),
            ((va <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0),
             b + ((d4 - d3) / np.where((d4 - d3) + (d5 - d6) != 0, (d4 - d3) + (d5 - d6), 1e-300))[:, None] * (c - b)),
        ]
    done = np.zeros(len(p), bool)
    for cond, point in cases:
        sel = cond & ~done
        q[sel] = point[sel]
        done |= sel
    return np.linalg.norm(p - q, axis=1)


def distance_to_surface(surface: Surface, x: np.ndarray, spacing) -> np.ndarray:
    """(n,) mm: unsigned distance from points x (n, d) mm to the surface. Exact (nearest element among the
    EXACT_NEIGHBOURS nearest by centroid) within EXACT_BAND voxels; beyond, the distance to the nearest element
    centroid (off by at most half an element, a voxel or less, where no contact point ever goes)."""
    x = np.atleast_2d(x)
    tree = cKDTree(surface.points)
    # every core: a grid point far outside the brain searches many leaves (the 3D demo's 1.3 M grid points: 15.8 s on
    # one core of this 2-core VM, 9.1 s on both); the result does not depend on the number of workers
    d0, _ = tree.query(x, k=1, workers=-1)
    band = np.flatnonzero(d0 < EXACT_BAND * float(np.max(spacing)))
    out = d0.copy()
    if len(band):
        k = min(EXACT_NEIGHBOURS, len(surface.points))
        _, nb = tree.query(x[band], k=k)
        nb = nb.reshape(len(band), k)
        xs = np.repeat(x[band], k, axis=0)
        e = surface.elements[nb.ravel()]
        V = surface.vertices
        if surface.dim == 2:
            dist = _segment_distance(xs, V[e[:, 0]], V[e[:, 1]])
        else:
            dist = _triangle_distance(xs, V[e[:, 0]], V[e[:, 1]], V[e[:, 2]])
        out[band] = dist.reshape(len(band), k).min(axis=1)
    return out


def signed_distance_grid(mask: np.ndarray, spacing, origin, surface: Surface, pad: int,
                         sigma: float = SURFACE_SIGMA, faired: bool = True) -> np.ndarray:
    """(*shape + 2 pad,) mm: signed distance to ``surface`` at the padded grid's voxel centres, < 0 inside. The sign
    is the side of the surface: for a faired surface the mask itself (the fairing keeps every voxel on its side), for
    the smoothed mask's contour (``sigma`` voxels) the smoothed mask's side of 0.5."""
    spacing = np.asarray(spacing, np.float64)
    inside = np.pad(np.asarray(mask, bool), pad) if faired else smoothed_mask(mask, pad, sigma) > 0.5
    grid = np.indices(inside.shape).reshape(mask.ndim, -1).T * spacing + (np.asarray(origin) - pad * spacing)
    dist = distance_to_surface(surface, grid, spacing).reshape(inside.shape)
    return np.where(inside, -dist, dist)
