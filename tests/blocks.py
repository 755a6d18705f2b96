"""Confined-compression blocks through the whole pipeline: a box drawn in an image at any orientation to the
voxel axes, its top face pushed in by a surface-displacement CSV, every other face on the frictionless rigid
skull. The exact answer is the homogeneous uniaxial strain u = -delta (y' / H) e_y' (block frame: y' from the
bottom face, e_y' its normal), for any material, since a homogeneous F has a diagonal stress in the block frame
and the walls take only normal tractions."""
from __future__ import annotations

import os

import numpy as np
from fuzzy_mtled.preprocessing.model import default_node_spacing


def rotation(dim: int, angles) -> np.ndarray:
    """(d, d) rotation: in 2D by angles[0] [deg]; in 3D by angles (deg) about z, then y, then x."""
    a = np.radians(np.atleast_1d(np.asarray(angles, float)))
    if dim == 2:
        c, s = np.cos(a[0]), np.sin(a[0])
        return np.array([[c, -s], [s, c]])
    a = np.concatenate([a, np.zeros(3 - len(a))])
    cz, sz, cy, sy, cx, sx = np.cos(a[0]), np.sin(a[0]), np.cos(a[1]), np.sin(a[1]), np.cos(a[2]), np.sin(a[2])
    Rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    Rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    return Rx @ Ry @ Rz


class Block:
    """A box of edge lengths ``size`` (d,) mm centred at ``centre``, rotated by ``R`` (columns: the block axes in
    world coordinates), its top face (the last block axis, high side) pushed in by ``delta`` mm."""

    def __init__(self, size, R, delta, centre=None):
        self.size = np.asarray(size, float)
        self.R = np.asarray(R, float)
        self.delta = float(delta)
        self.centre = np.zeros(len(size)) if centre is None else np.asarray(centre, float)

    def local(self, x):
        """(n, d) block-frame coordinates of world points x (n, d), origin at the box's centre."""
        return (np.atleast_2d(x) - self.centre) @ self.R

    def inside(self, x):
        return np.all(np.abs(self.local(x)) <= self.size / 2, axis=1)

    def exact(self, x):
        """(n, d) mm: the exact displacement at reference points x (n, d) mm."""
        h = self.local(x)[:, -1] + self.size[-1] / 2
        return -self.delta * (h / self.size[-1])[:, None] * self.R[:, -1][None, :]

    def faces_near(self, x, distance):
        """(n,) int: how many faces of the box lie within ``distance`` mm of each point."""
        gap = self.size / 2 - np.abs(self.local(x))
        return (gap <= distance).sum(axis=1)

    def loaded_points(self, step, depth):
        """(n, d) mm: a grid of points ``step`` mm apart over the top face and over the strips of the side faces
        within ``depth`` mm of it. A surface node within the loading's match distance of the top face may lie on a
        side face's top strip (or on the rounded edge between): listing the exact field there too makes every
        loaded node take the exact displacement, not the top face's."""
        d = len(self.size)
        half = self.size / 2
        pts = []
        for axis in range(d):  # the top face (axis d-1, high side), then both sides of every other axis
            for side in ((1.0,) if axis == d - 1 else (-1.0, 1.0)):
                axes = [np.arange(-half[a], half[a] + 1e-9, step) for a in range(d) if a != axis]
                grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, d - 1)
                local = np.insert(grid, axis, side * half[axis], axis=1)
                if axis != d - 1:
                    local = local[local[:, -1] >= half[-1] - depth]
                pts.append(local)
        return np.concatenate(pts) @ self.R.T + self.centre


def write_block_case(folder, block: Block, spacing: float, discretisation: dict | None = None,
                     solver: dict | None = None, match_distance: float | None = None) -> str:
    """The block as an .npy image (intensity 1 inside, a little texture so the classification has contrast),
    its top-face CSV and a case file in ``folder``; one tissue class. Returns the case file's path.

    The surface is the smoothed mask's contour, unfaired (``surface_fairing = false`` unless ``discretisation`` says
    otherwise): the faired surface of a box's mask is not a box (near a corner its faces move within their voxels,
    docs/solver.md), and the exact answers here need flat faces."""
    discretisation = {"surface_fairing": False, **(discretisation or {})}
    d = len(block.size)
    half = np.abs(block.R) @ (block.size / 2) + 4 * spacing  # the box's world bounding box plus a margin
    # an even number of voxels a side: the voxel centres lie at half-integer multiples of the spacing from the centre,
    # so a face at a whole multiple (an axis-aligned box of whole voxels) lies between two rows of centres, where
    # the mask's smooth surface puts it
    n = 2 * np.ceil(half / spacing).astype(int) + 2
    origin = block.centre - (n - 1) / 2 * spacing
    grids = np.meshgrid(*[origin[a] + spacing * np.arange(n[a]) for a in range(d)], indexing="ij")
    x = np.stack(grids, -1).reshape(-1, d)
    inside = block.inside(x).reshape(tuple(n))
    rng = np.random.default_rng(0)
    image = np.where(inside, 1.0 + 0.05 * rng.standard_normal(inside.shape), 0.0)
    os.makedirs(folder, exist_ok=True)
    np.save(os.path.join(folder, "block.npy"), image)
    np.save(os.path.join(folder, "mask.npy"), inside.astype(np.uint8))
    depth = match_distance if match_distance is not None else discretisation.get("node_spacing", default_node_spacing(d))
    pts = block.loaded_points(0.5 * spacing, depth + spacing)
    vec = block.exact(pts)
    names = ["x", "y", "z"][:d] + ["ux", "uy", "uz"][:d]
    np.savetxt(os.path.join(folder, "top.csv"), np.concatenate([pts, vec], axis=1), delimiter=",",
               header=",".join(names), comments="")

    def toml(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        return repr(v) if not isinstance(v, (list, tuple)) else "[" + ", ".join(map(repr, v)) + "]"

    lines = ["[image]", 'path = "block.npy"', 'mask = "mask.npy"', f"spacing = {toml([spacing] * d)}",
             f"origin = {toml(origin.tolist())}", "", "[classes]", 'names = ["tissue"]', "init = [1.0]", "",
             "[materials]", "tissue = { E = 3000.0, nu = 0.49 }", "", "[loading]", 'type = "surface-displacements"',
             'path = "top.csv"']
    if match_distance is not None:
        lines.append(f"match_distance = {match_distance!r}")
    for name, table in (("discretisation", discretisation), ("solver", solver)):
        if table:
            lines += ["", f"[{name}]"] + [f"{k} = {toml(v)}" for k, v in table.items()]
    path = os.path.join(folder, "case.toml")
    with open(path, "w") as f:
        f.write("\n".join(lines) + "\n")
    return path


def write_rotation_case(folder, dim: int, radius: float, spacing: float, angle: float, patch: float = 30.0):
    """A uniform disc (2D) or ball (3D) of ``radius`` mm drawn at ``spacing`` mm voxels (centre off the voxel grid), in
    a skull of its own shape, a cap of its surface (``patch`` degrees about the top, +y) listed with the displacement of
    a rigid rotation by ``angle`` degrees about its centre (in 3D about the z axis). The exact answer is that rotation
    everywhere: it is stress free, and it moves the surface along itself. Returns (case path, centre (d,), R (d, d))."""
    n = 2 * int(np.ceil(radius / spacing)) + 10
    centre = np.full(dim, 0.3 * spacing)
    origin = -(n - 1) / 2 * spacing * np.ones(dim)
    grids = np.meshgrid(*[origin[a] + spacing * np.arange(n) for a in range(dim)], indexing="ij")
    x = np.stack(grids, -1).reshape(-1, dim)
    inside = (np.linalg.norm(x - centre, axis=1) <= radius).reshape((n,) * dim)
    rng = np.random.default_rng(0)
    image = np.where(inside, 1.0 + 0.05 * rng.standard_normal(inside.shape), 0.0)
    os.makedirs(folder, exist_ok=True)
    np.save(os.path.join(folder, "ball.npy"), image)
    np.save(os.path.join(folder, "mask.npy"), inside.astype(np.uint8))
    R = rotation(dim, [angle])
    # the listed points: the true sphere's cap within ``patch`` degrees of +y, about half a voxel apart
    step = 0.5 * spacing / radius
    if dim == 2:
        t = np.arange(-np.radians(patch), np.radians(patch) + 1e-12, step)
        unit = np.stack([np.sin(t), np.cos(t)], axis=1)
    else:
        g = np.arange(-np.sin(np.radians(patch)), np.sin(np.radians(patch)) + 1e-12, step)
        a, b = np.meshgrid(g, g, indexing="ij")
        keep = a**2 + b**2 <= np.sin(np.radians(patch)) ** 2
        unit = np.stack([a[keep], np.sqrt(1 - a[keep] ** 2 - b[keep] ** 2), b[keep]], axis=1)
    pts = centre + radius * unit
    vec = (pts - centre) @ (R - np.eye(dim)).T
    names = ["x", "y", "z"][:dim] + ["ux", "uy", "uz"][:dim]
    np.savetxt(os.path.join(folder, "cap.csv"), np.concatenate([pts, vec], axis=1), delimiter=",",
               header=",".join(names), comments="")
    lines = ["[image]", 'path = "ball.npy"', 'mask = "mask.npy"', f"spacing = {[spacing] * dim!r}",
             f"origin = {origin.tolist()!r}", "", "[classes]", 'names = ["tissue"]', "init = [1.0]", "",
             "[materials]", "tissue = { E = 3000.0, nu = 0.49 }", "", "[loading]", 'type = "surface-displacements"',
             'path = "cap.csv"']
    path = os.path.join(folder, "case.toml")
    with open(path, "w") as f:
        f.write("\n".join(lines) + "\n")
    return path, centre, R


def outline(surface) -> np.ndarray:
    """(n, 2) mm: a 2D model's smooth surface (closed segments) as a counter-clockwise polygon."""
    nxt = {int(a): int(b) for a, b in surface.elements}
    first = int(surface.elements[0, 0])
    chain, cur = [first], nxt[first]
    while cur != first:
        chain.append(cur)
        cur = nxt[cur]
    poly = surface.vertices[chain]
    area = 0.5 * np.sum(poly[:, 0] * np.roll(poly[:, 1], -1) - np.roll(poly[:, 0], -1) * poly[:, 1])
    return poly if area > 0 else poly[::-1]
