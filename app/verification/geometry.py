"""The verification cases' true anatomy as smooth curves, and a finite-element mesh that conforms to them.

The image and the mask are samples of this anatomy, as an MRI is of a head: the brain outline, the
ventricles' walls and the tumour are closed curves in the plane (polygons of ``SEGMENT_MM`` chords, fine
enough to stand for the curves: a chord's sagitta is h^2 / (8 R), 0.006 mm at the ventricles' tightest radius
of ~5 mm). The finite-element model is meshed on these curves, so `mtled verify` measures what the image
costs the mesh-free model: the voxelised mask it builds its surface from, the classification of blurred
partial volumes, and its discretisation, together.

Units: mm. Points are (n, 2) arrays in world (RAS) coordinates.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.spatial import Delaunay, cKDTree
from skimage import measure

SEGMENT_MM = 0.5  # mm, chord length of the true curves (the FE mesh's edge length along them)
# mm, Gaussian smoothing of the MNI voxel masks the curves are drawn from: the outline at twice the mesh-free
# surface's own one-voxel smoothing (preprocessing/surface.py), so the two constructions differ
BRAIN_SMOOTHING_MM = 2.0
VENTRICLE_SMOOTHING_MM = 1.0
UPSAMPLE = 4  # the masks are smoothed and contoured on a grid this many times finer than the voxels
# mm: the shortest wavelength kept along the true curves (a truncated Fourier series of each curve by arc length).
# The contour of a smoothed voxel mask still carries that grid's staircase ripple, attenuated, in phase with the
# image the mesh-free model is given, and a true anatomy must not share the image's grid: the MNI mask's flattest
# stretches step once in up to ~15 voxels (1 mm), so wavelengths under 16 mm go. The ventricles' walls, a few voxels
# wide, away from the skull and narrow at their horns (a truncated series would ring there), keep their contour
BRAIN_FOURIER_MM = 16.0
PARTIAL_VOLUME_SAMPLES = 4  # per voxel and axis: the rendered image's partial volumes (cases.make_truth)


def polygon_area(p: np.ndarray) -> float:
    """Signed area [mm^2] of the closed polygon p (n, 2) (first vertex not repeated); > 0 counter-clockwise."""
    q = np.roll(p, -1, axis=0)
    return 0.5 * float(np.sum(p[:, 0] * q[:, 1] - q[:, 0] * p[:, 1]))


def resample_closed(p: np.ndarray, step: float) -> np.ndarray:
    """The closed polygon p (n, 2) resampled at equal arc length, about ``step`` mm apart, counter-clockwise."""
    if polygon_area(p) < 0:
        p = p[::-1]
    q = np.concatenate([p, p[:1]])
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(q, axis=0), axis=1))])
    n = max(int(round(s[-1] / step)), 8)
    t = np.arange(n) * s[-1] / n
    return np.stack([np.interp(t, s, q[:, 0]), np.interp(t, s, q[:, 1])], axis=1)


def circle(centre, radius: float, step: float = SEGMENT_MM) -> np.ndarray:
    """(n, 2) mm: a circle's vertices, counter-clockwise, chords about ``step`` mm."""
    n = max(int(np.ceil(2 * np.pi * radius / step)), 8)
    a = 2 * np.pi * np.arange(n) / n
    return np.asarray(centre, float) + radius * np.stack([np.cos(a), np.sin(a)], axis=1)


def fourier_smooth(p: np.ndarray, cutoff_mm: float) -> np.ndarray:
    """The closed polygon p (n, 2) as the truncated Fourier series of its arc-length parametrisation, keeping the
    harmonics whose wavelength is at least ``cutoff_mm``: a smooth curve, the same whatever grid p was drawn on."""
    q = resample_closed(p, 0.25 * SEGMENT_MM)
    z = np.fft.rfft(q, axis=0)
    length = float(np.sum(np.linalg.norm(np.roll(q, -1, axis=0) - q, axis=1)))
    z[int(np.floor(length / cutoff_mm)) + 1:] = 0.0
    return np.fft.irfft(z, n=len(q), axis=0)


def smooth_outlines(mask: np.ndarray, spacing, origin, sigma_mm: float, cutoff_mm: float | None = None, min_area: float = 0.0) -> list:
    """The closed 0.5 iso-contours (n_i, 2) mm of ``mask`` (voxel centres at origin + index * spacing) smoothed by
    a Gaussian of ``sigma_mm``, computed on a grid UPSAMPLE times finer, with the wavelengths under ``cutoff_mm`` (if
    given) removed (:func:`fourier_smooth`), resampled at SEGMENT_MM, largest first; contours enclosing less than
    ``min_area`` mm^2 are left out."""
    spacing, origin = np.asarray(spacing, float), np.asarray(origin, float)
    fine = np.kron(np.asarray(mask, float), np.ones((UPSAMPLE, UPSAMPLE)))
    f = np.pad(ndimage.gaussian_filter(fine, sigma_mm * UPSAMPLE / spacing), 1)
    out = []
    for c in measure.find_contours(f, 0.5):
        x = origin + ((c - 1 + 0.5) / UPSAMPLE - 0.5) * spacing  # fine pixel k's centre: voxel (k + 1/2) / UPSAMPLE - 1/2
        if np.linalg.norm(x[0] - x[-1]) < 1e-9 and abs(polygon_area(x[:-1])) >= min_area:
            c = x[:-1] if cutoff_mm is None else fourier_smooth(x[:-1], cutoff_mm)
            out.append(resample_closed(c, SEGMENT_MM))
    return sorted(out, key=lambda p: -abs(polygon_area(p)))


def polygon_distance(x: np.ndarray, poly: np.ndarray, k: int = 8) -> np.ndarray:
    """(n,) mm: the distance from points x (n, 2) to the closed polygon ``poly`` (m, 2), exact: to the segments
    at the ``k`` vertices nearest each point (a polygon of short chords has its nearest segment among them)."""
    x = np.atleast_2d(np.asarray(x, float))
    m = len(poly)
    _, idx = cKDTree(poly).query(x, k=min(k, m))
    idx = idx.reshape(len(x), -1)
    best = np.full(len(x), np.inf)
    for j in (idx, (idx - 1) % m):  # the segments (j, j + 1) and (j - 1, j) at each near vertex
        a, b = poly[j], poly[(j + 1) % m]  # (n, k, 2)
        ab = b - a
        t = np.clip(np.einsum("nkd,nkd->nk", x[:, None] - a, ab) / np.einsum("nkd,nkd->nk", ab, ab), 0.0, 1.0)
        d = np.linalg.norm(x[:, None] - (a + t[..., None] * ab), axis=2)
        best = np.minimum(best, d.min(axis=1))
    return best


def inside(x: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """(n,) bool: points x (n, 2) inside the closed polygon ``poly``."""
    return measure.points_in_poly(np.atleast_2d(x), poly)


@dataclass(frozen=True)
class Anatomy:
    """The true anatomy of a verification case (labels as in cases.py: 1 parenchyma, 2 ventricles, 3 tumour)."""
    brain: np.ndarray  # (n, 2) mm, the brain outline: a closed counter-clockwise polygon, first vertex not repeated
    ventricles: tuple  # of (m_i, 2) mm closed polygons, the ventricles' walls
    tumour_centre: np.ndarray  # (2,) mm
    tumour_radius: float  # mm

    @property
    def tumour(self) -> np.ndarray:
        return circle(self.tumour_centre, self.tumour_radius)

    def curves(self) -> list:
        """Every closed curve the FE mesh must follow: the outline, the ventricles' walls, the tumour's."""
        return [self.brain, *self.ventricles, self.tumour]

    def labels_at(self, x: np.ndarray) -> np.ndarray:
        """(n,) int64: the true label at points x (n, 2) mm: 0 outside the brain, 3 tumour, 2 ventricles, 1 else."""
        x = np.atleast_2d(np.asarray(x, float))
        lab = np.where(inside(x, self.brain), 1, 0)
        for v in self.ventricles:
            lab[(lab > 0) & inside(x, v)] = 2
        lab[(lab > 0) & (np.linalg.norm(x - self.tumour_centre, axis=1) <= self.tumour_radius)] = 3
        return lab.astype(np.int64)

    def signed_distance(self, x: np.ndarray) -> np.ndarray:
        """(n,) mm: the signed distance to the brain outline (< 0 inside): the rigid skull the brain rests on."""
        d = polygon_distance(x, self.brain)
        return np.where(inside(x, self.brain), -d, d)

    def skull_grid(self, spacing: float = SEGMENT_MM, margin: float = 12.0):
        """(values (nx, ny) mm, origin (2,) mm, spacing (2,) mm): the signed distance sampled on a grid over the
        brain's bounding box plus ``margin``, for the FE model's cubic-spline skull (fe.SplineField)."""
        lo, hi = self.brain.min(axis=0) - margin, self.brain.max(axis=0) + margin
        n = np.ceil((hi - lo) / spacing).astype(int) + 1
        g = np.stack(np.meshgrid(*[lo[a] + spacing * np.arange(n[a]) for a in range(2)], indexing="ij"), -1)
        return self.signed_distance(g.reshape(-1, 2)).reshape(tuple(n)), lo, np.full(2, float(spacing))


def check_separated(anatomy: Anatomy, name: str, min_gap: float = 2 * SEGMENT_MM):
    """ValueError unless the curves keep ``min_gap`` mm apart (the mesh needs room for a layer of triangles
    between them) and every inner curve lies inside the outline."""
    curves = anatomy.curves()
    for i, a in enumerate(curves):
        if i > 0 and not inside(a, anatomy.brain).all():
            raise ValueError(f"{name}: curve {i} leaves the brain")
        for b in curves[i + 1:]:
            if polygon_distance(b, a).min() < min_gap:
                raise ValueError(f"{name}: two tissue interfaces come within {min_gap} mm of each other")


def chords(c: np.ndarray, h: float) -> np.ndarray:
    """The closed polygon c (its chords SEGMENT_MM long) with chords about ``h`` mm long: every k-th vertex for
    h = k SEGMENT_MM (a P2 mesh's chord of 1 mm lies within h^2 / (8 R) = 0.025 mm of a curve of radius 5 mm), or
    each chord split in k for h = SEGMENT_MM / k (the same curve: the polygon is the true geometry)."""
    c = np.asarray(c, float)
    if h >= SEGMENT_MM:
        k = max(int(round(h / SEGMENT_MM)), 1)
        return c[::k] if len(c) >= 8 * k else c
    k = int(round(SEGMENT_MM / h))
    t = np.arange(k)[None, :, None] / k
    return (c[:, None] + t * (np.roll(c, -1, axis=0) - c)[:, None]).reshape(-1, 2)


def curve_mesh(anatomy: Anatomy, h_max: float, h_curve: float = SEGMENT_MM):
    """A triangle mesh of the brain whose edges include every chord of every curve (each triangle in one tissue),
    chords about h_curve long (``chords``), elements coarsening by factors of 2 with the distance from the curves
    up to ``h_max`` [mm].

    The vertices: the curves' vertices, then lattices of spacing h_curve, 2 h_curve, ... each in a band of
    distances from the curves proportional to its spacing. A chord whose diametral circle holds another vertex
    is split at its midpoint until none does; every chord is then a Gabriel edge, hence an edge of the Delaunay
    triangulation, and the mesh conforms without a constrained mesher. Returns a fe.TriMesh."""
    from .fe import TriMesh

    curves = [chords(c, h_curve) for c in anatomy.curves()]
    vertices = np.concatenate(curves)
    tree = cKDTree(vertices)
    lo, hi = anatomy.brain.min(axis=0), anatomy.brain.max(axis=0)
    lattice = []
    s, first = h_curve, True
    while True:
        last = 2 * s > h_max + 1e-9
        axes = [np.arange(lo[a] + 0.5 * s, hi[a], s) for a in range(2)]
        p = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 2)
        d = tree.query(p)[0]
        near = 0.7 * s if first else 1.5 * s
        keep = (d >= near) & ((d < 3 * s) | last)
        p = p[keep]
        lattice.append(p[inside(p, anatomy.brain)])
        if last:
            break
        s, first = 2 * s, False
    interior = np.concatenate(lattice) if lattice else np.zeros((0, 2))
    segments = list(curves)  # per curve, its vertex chain; chords are consecutive vertices (closed)
    for _ in range(20):  # Gabriel splitting
        pts = np.concatenate(segments + [interior])
        tree = cKDTree(pts)
        split_any = False
        for ci, c in enumerate(segments):
            a, b = c, np.roll(c, -1, axis=0)
            mid, r = 0.5 * (a + b), 0.5 * np.linalg.norm(b - a, axis=1)
            # the chord's own end points lie on its diametral circle, not inside it
            crowded = np.array([len(h) > 0 for h in tree.query_ball_point(mid, r * (1 - 1e-6))])
            if crowded.any():
                split_any = True
                out = []
                for i in range(len(c)):
                    out.append(c[i])
                    if crowded[i]:
                        out.append(mid[i])
                segments[ci] = np.array(out)
        if not split_any:
            break
    else:
        raise RuntimeError("curve_mesh: chords still not Gabriel after 20 splittings")
    pts = np.concatenate(segments + [interior])
    tri = Delaunay(pts).simplices
    pc = pts[tri]
    cen = pc.mean(axis=1)
    lab = anatomy.labels_at(cen)
    area2 = (pc[:, 1, 0] - pc[:, 0, 0]) * (pc[:, 2, 1] - pc[:, 0, 1]) - (pc[:, 2, 0] - pc[:, 0, 0]) * (pc[:, 1, 1] - pc[:, 0, 1])
    ok = (lab > 0) & (np.abs(area2) > 1e-12)
    tri, area2, lab = tri[ok], area2[ok], lab[ok]
    tri = np.where((area2 < 0)[:, None], tri[:, [0, 2, 1]], tri)
    # conformity: every chord is an edge, so the triangles cover exactly the outline's area
    edges = set(map(tuple, np.sort(np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]]), axis=1).tolist()))
    offset = 0
    for c in segments:
        i = offset + np.arange(len(c))
        pairs = np.sort(np.stack([i, np.roll(i, -1)], axis=1), axis=1)
        if not all(tuple(e) in edges for e in pairs.tolist()):
            raise RuntimeError("curve_mesh: triangulation does not follow the curves")
        offset += len(c)
    if not np.isclose(np.abs(area2).sum() / 2, polygon_area(segments[0]), rtol=1e-9, atol=0.0):
        raise RuntimeError("curve_mesh: triangles do not cover the brain outline")
    used, inv = np.unique(tri, return_inverse=True)
    return TriMesh(points=pts[used], triangles=inv.reshape(-1, 3).astype(np.int64), label=lab.astype(np.int64))


def slit_mesh(polygon: np.ndarray, tip, end, normal, h_near: float, h_far: float, label: int = 1):
    """A triangle mesh of the closed polygon (n, 2) mm (counter-clockwise) cut along the straight slit from ``tip``
    (inside) towards ``end``, up to where it meets the polygon: the slit's vertices but the tip are doubled, the
    triangles on the side ``normal`` points to (Cut.side's front) taking the copies, so the slit's two faces are
    boundary edges of their own. Edges about ``h_near`` mm near the slit,
    growing to ``h_far`` away from it (Triangle, through meshpy, a quality constrained Delaunay triangulation with the
    polygon and the slit as segments). Returns a fe.TriMesh, every triangle ``label``."""
    from meshpy.triangle import MeshInfo, build

    from .fe import TriMesh

    poly = np.asarray(polygon, float)
    tip, end = np.asarray(tip, float), np.asarray(end, float)
    # where the slit meets the outline: the crossing with a polygon edge nearest the tip, put into the polygon
    a, b = poly, np.roll(poly, -1, axis=0)
    d, e = end - tip, b - a
    den = d[0] * e[:, 1] - d[1] * e[:, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        s = ((a[:, 0] - tip[0]) * e[:, 1] - (a[:, 1] - tip[1]) * e[:, 0]) / den
        t = ((a[:, 0] - tip[0]) * d[1] - (a[:, 1] - tip[1]) * d[0]) / den
    hit = np.flatnonzero((np.abs(den) > 1e-12) & (s > 0) & (s <= 1) & (t >= 0) & (t < 1))
    if not len(hit):
        raise ValueError("slit_mesh: the slit does not reach the polygon")
    k = hit[np.argmin(s[hit])]
    mouth = tip + s[k] * d
    poly = np.insert(poly, k + 1, mouth, axis=0)
    m = k + 1  # the mouth's index in the polygon
    n_seg = max(int(np.ceil(np.linalg.norm(mouth - tip) / h_near)), 1)
    inner = tip + np.outer(np.arange(n_seg) / n_seg, mouth - tip)  # tip, ..., the last vertex before the mouth
    P = len(poly)
    pts = np.concatenate([poly, inner])
    facets = [(i, (i + 1) % P) for i in range(P)] + [(P + i, P + i + 1) for i in range(n_seg - 1)] + [(P + n_seg - 1, m)]
    info = MeshInfo()
    info.set_points(pts.tolist())
    info.set_facets(facets)
    u = (mouth - tip) / np.linalg.norm(mouth - tip)

    def size(x):  # mm: the wanted edge length at x, by its distance from the slit
        r = x - tip
        along = np.clip(r @ u, 0.0, np.linalg.norm(mouth - tip))
        return float(np.clip(h_near + 0.25 * np.linalg.norm(r - along * u), h_near, h_far))

    def refine(vertices, area):
        c = np.mean(np.asarray(vertices, float), axis=0)
        return bool(area > 0.43 * size(c) ** 2)

    mesh = build(info, refinement_func=refine, min_angle=28.0, allow_boundary_steiner=False)
    X = np.asarray(mesh.points, float)
    T = np.asarray(mesh.elements, np.int64)
    # the slit's vertices (the mouth and the inner ones but the tip, with any Triangle put on it), doubled for the
    # front's triangles
    normal = np.asarray(normal, float) / np.linalg.norm(normal)
    r = X - tip
    along = r @ u
    on = np.flatnonzero((np.abs(r @ normal) <= 1e-9 * h_far) & (along > 1e-9 * h_far) & (along <= np.linalg.norm(mouth - tip) * (1 + 1e-9)))
    front = (X[T].mean(axis=1) - tip) @ normal > 0.0
    copy = np.full(len(X), -1, np.int64)
    copy[on] = len(X) + np.arange(len(on))
    Tf = T[front]
    Tf = np.where(copy[Tf] >= 0, copy[Tf], Tf)
    T = T.copy()
    T[front] = Tf
    X = np.concatenate([X, X[on]])
    cross = (X[T[:, 1], 0] - X[T[:, 0], 0]) * (X[T[:, 2], 1] - X[T[:, 0], 1]) - (X[T[:, 2], 0] - X[T[:, 0], 0]) * (X[T[:, 1], 1] - X[T[:, 0], 1])
    T = np.where((cross < 0)[:, None], T[:, [0, 2, 1]], T)
    return TriMesh(points=X, triangles=T, label=np.full(len(T), label, np.int64))
