"""A retractor blade: a rigid plate with rounded edges, moved along a straight path.

The plate is the set of points within ``radius`` (half its thickness) of its core, a segment (2D) or a rectangle
(3D) in the plate's mid-plane: the blade of ``height`` (and in 3D ``width``) mm has a core shorter by the thickness,
so its outline is smooth (C1) and its faces are flat. Its signed distance is the distance to the core minus the
radius, which the solver's contact and the FE reference's penalty both use. Units: mm.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import InputError


@dataclass(frozen=True)
class Blade:
    """A blade at the start of its path (ramp 0) and its motion (ramp 1: moved by ``motion``)."""

    centre: np.ndarray  # (d,) float64 mm, the plate's centre at the start
    frame: np.ndarray  # (d, d) float64, rows: the plate's normal, its height axis, (3D) its width axis; orthonormal
    half: np.ndarray  # (d - 1,) float64 mm, the core's half-extents along the height (and width) axes
    radius: float  # mm, half the plate's thickness
    motion: np.ndarray  # (d,) float64 mm, the displacement along the path over the stage

    @property
    def dim(self) -> int:
        return len(self.centre)

    def centre_at(self, ramp: float) -> np.ndarray:
        """(d,) mm: the plate's centre at load factor ``ramp`` (0 the start, 1 the end of the path)."""
        return self.centre + float(ramp) * self.motion

    def box(self, ramp: float = 1.0) -> np.ndarray:
        """(2^(d-1) d, 2, d) mm: the edges of the plate's bounding box (thickness x height [x width]) at ``ramp``, as
        segments (a drawing of the blade)."""
        d = self.dim
        half = np.concatenate([[self.radius], self.half + self.radius])
        signs = np.array(np.meshgrid(*[[-1.0, 1.0]] * d, indexing="ij")).reshape(d, -1).T  # (2^d, d)
        corners = self.centre_at(ramp) + (signs * half) @ self.frame
        edges = [(i, j) for i in range(len(signs)) for j in range(i + 1, len(signs)) if np.sum(signs[i] != signs[j]) == 1]
        return np.stack([corners[[i, j]] for i, j in edges])

    def distance(self, x: np.ndarray, ramp: float = 1.0):
        """(s, grad s, Hess s) of the signed distance s (n,) mm to the blade's surface at ``ramp`` (< 0 inside), with
        its gradient (n, d) and Hessian (n, d, d) [1/mm] (the core's clamped directions and the normal curve; zero
        Hessian on a flat face)."""
        x = np.atleast_2d(np.asarray(x, np.float64))
        p = (x - self.centre_at(ramp)) @ self.frame.T  # local: normal, height, width
        lim = np.concatenate([[0.0], self.half])
        c = np.clip(p, -lim, lim)  # the nearest point of the core
        r = p - c
        dist = np.linalg.norm(r, axis=1)
        n = r / np.maximum(dist, 1e-12)[:, None]
        free = np.abs(p) < lim  # in-plane directions along which the nearest core point moves with x
        D = np.where(free, 0.0, 1.0)  # the projector on the clamped directions (the normal always)
        H = (np.einsum("na,ab->nab", D, np.eye(self.dim)) - np.einsum("na,nb->nab", n, n)) / np.maximum(dist, 1e-12)[:, None, None]
        g = n @ self.frame
        Hw = np.einsum("ai,nab,bj->nij", self.frame, H, self.frame)
        return dist - self.radius, g, Hw


def make_blade(centre, normal, height: float, thickness: float, depth: float, path=None, width: float | None = None,
               axis=None, where: str = "retraction") -> Blade:
    """The blade of a retraction stage: a plate centred at ``centre`` (d,) mm, its faces normal to ``normal``,
    ``height`` mm along ``axis`` (made perpendicular to the normal; default: in 2D the in-plane perpendicular of the
    normal, in 3D the image axis most perpendicular to it), ``width`` mm along normal x axis (3D; a 2D blade spans
    the slice, and its width is not used), ``thickness`` mm; moved by ``depth`` mm along ``path`` (a direction;
    default the normal)."""
    centre = np.asarray(centre, np.float64)
    d = len(centre)
    nrm = np.asarray(normal, np.float64)
    if nrm.shape != (d,) or not np.linalg.norm(nrm) > 0:
        raise InputError(f"{where}: normal = {list(np.atleast_1d(normal))}: needs {d} values, not all zero, for this {d}D image")
    nrm = nrm / np.linalg.norm(nrm)
    if d == 2:
        ax = np.array([-nrm[1], nrm[0]]) if axis is None else np.asarray(axis, np.float64)
    else:
        if width is None:
            raise InputError(f"{where}: width: required for a 3D blade")
        ax = np.eye(3)[int(np.argmin(np.abs(nrm)))] if axis is None else np.asarray(axis, np.float64)
    if ax.shape != (d,):
        raise InputError(f"{where}: axis: needs {d} values for this {d}D image")
    ax = ax - (ax @ nrm) * nrm
    if not np.linalg.norm(ax) > 1e-9:
        raise InputError(f"{where}: axis is parallel to the normal")
    ax /= np.linalg.norm(ax)
    rows = [nrm, ax] + ([np.cross(nrm, ax)] if d == 3 else [])
    for key, val in (("height", height), ("thickness", thickness), ("depth", depth)) + ((("width", width),) if d == 3 else ()):
        if not (np.isfinite(val) and val > 0):
            raise InputError(f"{where}: {key} = {val}: must be > 0 mm")
    extents = [height] + ([width] if d == 3 else [])
    if min(extents) < thickness:
        raise InputError(f"{where}: thickness = {thickness} mm exceeds the blade's height or width")
    half = np.array([0.5 * (e - thickness) for e in extents])
    way = nrm if path is None else np.asarray(path, np.float64)
    if way.shape != (d,) or not np.linalg.norm(way) > 0:
        raise InputError(f"{where}: path: needs {d} values, not all zero, for this {d}D image")
    return Blade(centre=centre, frame=np.array(rows), half=half, radius=0.5 * float(thickness),
                 motion=float(depth) * way / np.linalg.norm(way))
