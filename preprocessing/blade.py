"""A retractor blade: a rigid plate with rounded edges, moved along a straight path.

The plate is the set of points within ``radius`` (half its thickness) of its core, a segment (2D) or a rectangle
(3D) in the plate's mid-plane: the blade of ``height`` (and in 3D ``width``) mm has a core shorter by the thickness,
so its outline is smooth (C1) and its faces are flat. Its signed distance is the distance to the core minus the
radius, which the solver's contact and the FE reference's penalty both use. Units: mm.

A blade may start in a cut (``Blade.cut``): the brain is divided along the plate's outline in its mid-plane (a
:class:`Cut`: no support reaches through it, mls.diffracted), and the blade's thickness is taken up by the cut: the tissue on
each side of the mid-plane meets the blade's face on its own side, which starts on the mid-plane (``side`` in
:meth:`Blade.distance`). The blade then opens the cut as it moves; the tissue is not pushed apart by inserting it.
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
    cut: bool = False  # the blade starts in a cut along its outline in its mid-plane (slit)

    def slit(self) -> "Cut":
        """The cut a blade that starts in one opens: its outline in its mid-plane at the start of its path."""
        return Cut(centre=self.centre.copy(), frame=self.frame.copy(), half=self.half + self.radius)

    def side(self, x: np.ndarray) -> np.ndarray:
        """(n,) float64: the side of the blade's mid-plane at the start each point x (n, d) mm lies on: +1 along
        the normal, -1 on the plane or behind it (the cut's convention, :meth:`Cut.side`)."""
        return self.slit().side(x)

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

    def distance(self, x: np.ndarray, ramp: float = 1.0, side: np.ndarray | None = None):
        """(s, grad s, Hess s) of the signed distance s (n,) mm to the blade's surface at ``ramp`` (< 0 inside), with
        its gradient (n, d) and Hessian (n, d, d) [1/mm] (the core's clamped directions and the normal curve; zero
        Hessian on a flat face). ``side`` (n,) in {-1, 0, 1}: for a blade in a cut, the side of the cut each point
        lies on (:meth:`side`); the point meets the blade moved back by its radius along ``side`` x normal, whose
        face on that side starts on the mid-plane (0: the blade as it is)."""
        x = np.atleast_2d(np.asarray(x, np.float64))
        p = (x - self.centre_at(ramp)) @ self.frame.T  # local: normal, height, width
        if side is not None:
            p[:, 0] += np.asarray(side, np.float64) * self.radius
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


@dataclass(frozen=True)
class Cut:
    """A flat cut through the brain: the rectangle (3D; a segment in 2D) of half-extents ``half`` about ``centre``
    in the plane normal to ``frame[0]``. Tissue on its two sides is separated where it lies: a node's weight sees a
    point across it only around its edge (the diffraction criterion, mls.diffracted). Units: mm."""

    centre: np.ndarray  # (d,) float64 mm
    frame: np.ndarray  # (d, d) float64, rows: the plane's normal, then its in-plane axes; orthonormal
    half: np.ndarray  # (d - 1,) float64 mm, half-extents along the in-plane axes

    def side(self, x: np.ndarray) -> np.ndarray:
        """(n,) float64: +1 for points x (n, d) mm in front of the plane (along the normal), -1 on it or behind: a
        point on the plane belongs to the back, so every point is on exactly one side."""
        t = (np.atleast_2d(np.asarray(x, np.float64)) - self.centre) @ self.frame[0]
        return np.where(t > 0.0, 1.0, -1.0)

    def crosses(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """(n,) bool: the segments a -> b (n, d) mm pass through the cut: their ends lie on different sides
        (:meth:`side`) and they meet the plane inside the rectangle (its edge included)."""
        a, b = np.atleast_2d(a), np.atleast_2d(b)
        ta, tb = (a - self.centre) @ self.frame[0], (b - self.centre) @ self.frame[0]
        out = (ta > 0.0) != (tb > 0.0)
        if not out.any():
            return out
        i = np.flatnonzero(out)
        s = ta[i] / (ta[i] - tb[i])  # where the segment meets the plane (the sides differ: ta != tb)
        hit = a[i] + s[:, None] * (b[i] - a[i])
        inplane = (hit - self.centre) @ self.frame[1:].T
        out[i] = np.all(np.abs(inplane) <= self.half * (1.0 + 1e-12), axis=1)
        return out

    def edges(self) -> tuple[np.ndarray, np.ndarray]:
        """(p, q) (e, d) mm: the ends of the segments that bound the cut: its two end points (as segments of no
        length) in 2D, the rectangle's four sides in 3D."""
        e = self.frame[1:] * self.half[:, None]  # the half-extent vectors
        if len(e) == 1:
            ends = np.stack([self.centre - e[0], self.centre + e[0]])
            return ends, ends.copy()
        corners = self.centre + np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], float) @ e
        return corners, np.roll(corners, -1, axis=0)

    def around(self, a: np.ndarray, b: np.ndarray, iterations: int = 40) -> tuple[np.ndarray, np.ndarray]:
        """(length (n,) mm, corner (n, d) mm): the shortest path from a to b (n, d) mm that passes around the cut,
        through a point of its boundary (:meth:`edges`), and that point: the minimum of |a - c| + |c - b| over each
        edge (convex along it: golden-section search), then over the edges."""
        a, b = np.atleast_2d(a), np.atleast_2d(b)
        best, corner = np.full(len(a), np.inf), np.zeros_like(a)
        g = (np.sqrt(5.0) - 1.0) / 2.0
        for p, q in zip(*self.edges()):
            def f(s):
                c = p + s[:, None] * (q - p)
                return np.linalg.norm(a - c, axis=1) + np.linalg.norm(c - b, axis=1)
            lo, hi = np.zeros(len(a)), np.ones(len(a))
            if np.any(p != q):
                for _ in range(iterations):
                    m1, m2 = hi - g * (hi - lo), lo + g * (hi - lo)
                    left = f(m1) < f(m2)
                    hi, lo = np.where(left, m2, hi), np.where(left, lo, m1)
            s = 0.5 * (lo + hi)
            length = f(s)
            better = length < best
            best = np.where(better, length, best)
            corner[better] = (p + s[:, None] * (q - p))[better]
        return best, corner

    def faces(self, h: float) -> tuple[np.ndarray, np.ndarray]:
        """(x (m, d) mm, area (m,) mm^(d-1)): the midpoints of a lattice of cells about ``h`` mm across covering the
        rectangle, on the plane, and each cell's length (2D) or area (3D)."""
        n = np.maximum(np.ceil(2.0 * self.half / h).astype(np.int64), 1)
        axes = [(np.arange(k) + 0.5) / k * 2.0 * e - e for k, e in zip(n, self.half)]
        uv = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, len(self.half))
        return self.centre + uv @ self.frame[1:], np.full(len(uv), float(np.prod(2.0 * self.half / n)))


def make_blade(centre, normal, height: float, thickness: float, depth: float, path=None, width: float | None = None,
               axis=None, where: str = "retraction", cut: bool = False) -> Blade:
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
                 motion=float(depth) * way / np.linalg.norm(way), cut=bool(cut))
