"""Patch tests through the whole pipeline (image -> model -> solve -> result.h5) at the default discretisation:
blocks drawn in an image at several orientations to the voxel axes, loaded by a surface-displacement CSV.

* Linear (affine) displacement on the whole surface, no skull: the interior reproduces it exactly, because the
  consistent integration (preprocessing/consistency.py) makes the discrete divergence theorem hold for every
  shape function (measured 2e-10-8e-10 mm at a relaxation tolerance of 1e-7 mm). Without it, 80 x 60 mm blocks
  aligned and at 30 degrees were 0.005 / 0.009 mm off on average, 0.06 / 0.04 mm at most.
* A translation of the whole surface is reproduced to 1e-6 mm (measured 3e-9 and 1e-8 mm).
* Confined compression (top face pushed in, the other faces on the frictionless skull): see the last tests.
"""
import os

import h5py
import numpy as np
import pytest

from fuzzy_mtled.app.case import load_case
from fuzzy_mtled.app.pipeline import prepare
from fuzzy_mtled.app.run import run_case
from fuzzy_mtled.taichi_kernels.relax import SolveFailed
from tests.blocks import Block, outline, rotation, write_block_case

# (dimension, rotation angles [deg], box size [mm], voxel [mm]): axis-aligned, rotated in-plane, about oblique axes
BLOCKS = {
    "2d-aligned": (2, [0.0], [40.0, 30.0], 1.0),
    "2d-30deg": (2, [30.0], [40.0, 30.0], 1.0),
    "2d-52deg": (2, [52.0], [40.0, 30.0], 1.0),
    "3d-oblique": (3, [20.0, 15.0, 10.0], [24.0, 21.0, 18.0], 1.5),
}
AFFINE = {2: np.array([[0.02, -0.01], [0.015, -0.03]]), 3: np.array([[0.02, -0.01, 0.005], [0.01, -0.03, 0.0], [0.0, 0.01, 0.025]])}


def _surface_case(tmp_path, name, field, solver=None):
    """The block ``name`` with ``field`` (n, d) -> (n, d) mm imposed at every surface node (the CSV lists the model's
    own surface nodes, so the loading is the field itself) and no skull. Returns (case path, block)."""
    dim, angles, size, voxel = BLOCKS[name]
    block = Block(size, rotation(dim, angles), 1.0)  # its top-face CSV only makes the model whose surface is listed
    folder = str(tmp_path / name)
    path = write_block_case(folder, block, voxel, solver=solver)
    model = prepare(load_case(path)[0]).model
    X = model.nodes[model.surface]
    names = ["x", "y", "z"][:dim] + ["ux", "uy", "uz"][:dim]
    np.savetxt(os.path.join(folder, "top.csv"), np.concatenate([X, field(X)], axis=1), delimiter=",",
               header=",".join(names), comments="")
    with open(path, "a") as f:
        f.write('\n[contact]\nskull = "none"\n')
    with open(path) as f:
        text = f.read().replace('path = "top.csv"', 'path = "top.csv"\nmatch_distance = 1e-6')
    with open(path, "w") as f:
        f.write(text)
    return path, block


def _run(path, out):
    case, text = load_case(path)
    summary = run_case(case, text, str(out), progress=False)
    with h5py.File(os.path.join(out, "result.h5")) as f:
        X, u = f["nodes/position"][:], f["nodes/displacement"][:]
        converged = bool(f.attrs["converged"])
    return summary, X, u, converged


@pytest.mark.parametrize("name", [n if n.startswith("2d") else pytest.param(n, marks=pytest.mark.slow) for n in BLOCKS])
def test_linear_displacement_on_the_surface_is_reproduced_inside(tmp_path, taichi_f64, name):
    dim = BLOCKS[name][0]
    A = AFFINE[dim]

    def field(x):
        return x @ A.T

    path, _ = _surface_case(tmp_path, name, field, solver={"tolerance": 1e-7})
    summary, X, u, converged = _run(path, tmp_path / f"{name}-out")
    assert converged
    err = np.linalg.norm(u - field(X), axis=1)
    assert err.max() <= 1e-8, (err.mean(), err.max())


@pytest.mark.parametrize("name", ["2d-30deg", pytest.param("3d-oblique", marks=pytest.mark.slow)])
def test_a_translation_of_the_whole_surface_is_reproduced(tmp_path, taichi_f64, name):
    dim = BLOCKS[name][0]
    t = np.array([0.7, -1.2, 0.4])[:dim]
    path, _ = _surface_case(tmp_path, name, lambda x: np.broadcast_to(t, x.shape).copy(), solver={"tolerance": 1e-6})
    _, X, u, converged = _run(path, tmp_path / f"{name}-out")
    assert converged
    np.testing.assert_allclose(u, np.broadcast_to(t, u.shape), atol=1e-6, rtol=0)


def _confined(tmp_path, dim, angles, delta, size=None, voxel=1.0, discretisation=None):
    """A block whose top face is pushed in by ``delta`` mm, the other faces on the frictionless skull, at the
    default settings (or those of ``discretisation``, a [discretisation] table): (converged, errors [mm] at the nodes
    at least two voxels from the block's edges)."""
    size = size or ((80.0, 60.0) if dim == 2 else (40.0, 30.0, 30.0))
    block = Block(size, rotation(dim, angles), delta)
    # the CSV lists the exact field on the top face and the side faces' top strips; the nodes within a voxel of
    # them take it, the rest of the surface is on the skull
    path = write_block_case(str(tmp_path / "confined"), block, voxel, discretisation=discretisation, match_distance=voxel)
    _, X, u, converged = _run(path, tmp_path / "confined-out")
    far = block.faces_near(X, 2 * voxel) <= 1
    return converged, np.linalg.norm(u - block.exact(X), axis=1)[far]


@pytest.mark.parametrize("dim, angles", [(2, [0.0]), (2, [30.0]), (2, [52.0]), pytest.param(3, [20.0, 15.0, 10.0], marks=pytest.mark.slow)])
def test_confined_compression_at_small_strain_meets_the_patch_test_bar(tmp_path, taichi_f64, dim, angles):
    """0.5 % strain: 80 x 60 mm, 1 mm voxels, top pushed in 0.3 mm, measured 0.0009 / 0.017, 0.0016 / 0.035 and
    0.0021 / 0.023 mm (mean / max) at 0, 30 and 52 degrees; 40 x 30 x 30 mm, 2 mm voxels, rotated 20 / 15 / 10
    degrees about z, y, x, top pushed in 0.15 mm, 0.0055 / 0.035 mm."""
    converged, err = _confined(tmp_path, dim, angles, 0.3 if dim == 2 else 0.15, voxel=1.0 if dim == 2 else 2.0)
    assert converged and err.mean() <= 0.01 and err.max() <= 0.05, (err.mean(), err.max())


def test_confined_compression_at_five_percent_strain_is_close_to_uniaxial_strain(tmp_path, taichi_f64):
    """The 2D block pushed in 3 mm: measured 0.0072 mm mean and 0.13 mm at most (0.011 / 0.17 at 30 degrees,
    0.014 / 0.19 at 52), the largest next to the bottom corners, where two walls meet: the rounded edges change
    the answer (see the FE comparison below)."""
    converged, err = _confined(tmp_path, 2, [0.0], 3.0)
    assert converged
    assert err.mean() <= 0.013 and err.max() <= 0.15, (err.mean(), err.max())


@pytest.mark.xfail(strict=True, raises=AssertionError, reason="at 5 % strain the block's rounded edges change the "
                   "answer: an FE model of the same surface lies 0.0057 / 0.088 mm from uniaxial strain (docs/solver.md)")
def test_confined_compression_meets_the_patch_test_bar(tmp_path, taichi_f64):
    converged, err = _confined(tmp_path, 2, [0.0], 3.0)
    assert converged and err.mean() <= 0.01 and err.max() <= 0.05, (err.mean(), err.max())


@pytest.mark.slow
def test_oblique_3d_block_in_frictionless_walls_converges(tmp_path, taichi_f64):
    """The 3D block pushed in 1.5 mm (5 % strain), default settings: converged, 0.058 mm mean and
    0.35 mm at most off uniaxial strain (1525 steps)."""
    converged, err = _confined(tmp_path, 3, [20.0, 15.0, 10.0], 1.5, voxel=2.0)
    assert converged
    assert err.mean() <= 0.075 and err.max() <= 0.45, (err.mean(), err.max())


@pytest.mark.slow
def test_a_cube_at_ten_percent_strain_between_flat_walls_is_close_to_uniaxial_strain(tmp_path, taichi_f64):
    """A 40 mm cube (1 mm voxels, unfaired: flat walls) pushed in 4 mm (10 % strain) at 2.5 mm nodes: converged,
    measured 0.088 mm mean and 0.39 mm at most off uniaxial strain (a tetrahedral MTLED code on the box's exact
    faces: 0.0074 / 0.085 mm at the same spacing)."""
    converged, err = _confined(tmp_path, 3, [0.0, 0.0, 0.0], 4.0, size=(40.0, 40.0, 40.0), voxel=1.0,
                               discretisation={"node_spacing": 2.5})
    assert converged and err.mean() <= 0.1 and err.max() <= 0.45, (err.mean(), err.max())


@pytest.mark.slow
@pytest.mark.xfail(strict=True, raises=SolveFailed, reason="the faired surface of a box bends its walls within their "
                   "voxels, and at 10 % strain an integration point next to a top corner inverts (docs/solver.md)")
def test_a_cube_at_ten_percent_strain_in_its_faired_skull_converges(tmp_path, taichi_f64):
    converged, err = _confined(tmp_path, 3, [0.0, 0.0, 0.0], 4.0, size=(40.0, 40.0, 40.0), voxel=1.0,
                               discretisation={"node_spacing": 2.5, "surface_fairing": True})
    assert converged and err.mean() <= 0.1 and err.max() <= 0.45, (err.mean(), err.max())




@pytest.mark.slow
def test_confined_compression_agrees_with_fe_on_the_same_smooth_surface(tmp_path, taichi_f64):
    """The 80 x 60 mm block pushed in 3 mm (5 % strain) against a finite-element model of the same geometry: quadratic
    triangles meshed on the model's own smooth surface (chords 0.5 mm), that surface's distance as the skull, the
    same exact field on the loaded nodes. The rounded corners make the geometry's answer differ from uniaxial strain
    (the FE model: 0.0057 mm mean, 0.088 mm at most); the mesh-free model (2D defaults: 1.5 mm nodes) lies
    0.0052 / 0.054 mm from it."""
    from scipy.spatial import cKDTree

    from fuzzy_mtled.app.verification.fe import FEModel, SplineField
    from fuzzy_mtled.app.verification.geometry import Anatomy, curve_mesh

    voxel = 1.0
    block = Block((80.0, 60.0), rotation(2, [0.0]), 3.0)
    path = write_block_case(str(tmp_path / "confined"), block, voxel, match_distance=voxel)
    model = prepare(load_case(path)[0]).model
    _, X, u, converged = _run(path, tmp_path / "confined-out")
    assert converged
    dom = model.domain
    mesh = curve_mesh(Anatomy(brain=outline(dom.surface), ventricles=(), tumour_centre=block.centre, tumour_radius=2.0), 4.0, 0.5)
    tree = cKDTree(block.loaded_points(0.5 * voxel, 2 * voxel))
    fem = FEModel(mesh, [0.0] + [3000.0] * 3, [0.3] + [0.49] * 3, SplineField(dom.skull, dom.sdf_origin, dom.spacing),
                  lambda x: tree.query(x)[0] <= voxel, block.exact, order=2)
    u_fe = fem.interpolate(fem.solve(), X)
    far = block.faces_near(X, 2 * voxel) <= 1
    err = np.linalg.norm(u - u_fe, axis=1)[far]
    assert err.mean() <= 0.01 and err.max() <= 0.1, (err.mean(), err.max())


def _rotation(tmp_path, dim, radius, voxel):
    """The disc / ball of :func:`tests.blocks.write_rotation_case` turned by 3 degrees at the default settings:
    (converged, errors [mm] of the nodes' displacement against the rotation)."""
    from tests.blocks import write_rotation_case

    path, centre, R = write_rotation_case(str(tmp_path / "turned"), dim, radius, voxel, 3.0)
    _, X, u, converged = _run(path, tmp_path / "turned-out")
    return converged, np.linalg.norm(u - (X - centre) @ (R - np.eye(dim)).T, axis=1)


def test_a_disc_turned_in_its_own_skull_turns_rigidly(tmp_path, taichi_f64):
    """A disc of radius 40 mm (1 mm voxels) whose surface cap (60 degrees) is turned by 3 degrees (2.1 mm at the
    rim): the exact answer is that rotation everywhere, the rest of the surface sliding along the skull. Within
    0.01 mm on average and 0.1 mm at most (measured 0.0046 / 0.012 mm at the 2D defaults; with the smoothed mask's contour as the surface
    and skull, unfaired, 0.069 / 0.24 mm: the staircase's ripple holds the sliding back)."""
    converged, err = _rotation(tmp_path, 2, 40.0, 1.0)
    assert converged and err.mean() <= 0.01 and err.max() <= 0.1, (err.mean(), err.max())


@pytest.mark.slow
def test_a_ball_turned_in_its_own_skull_turns_rigidly(tmp_path, taichi_f64):
    """A ball of radius 30 mm (2 mm voxels, 3 mm nodes) whose cap is turned by 3 degrees about z: within 0.01 mm on
    average and 0.1 mm at most (measured 0.0055 / 0.012 mm; unfaired 0.019 / 0.15 mm)."""
    converged, err = _rotation(tmp_path, 3, 30.0, 2.0)
    assert converged and err.mean() <= 0.01 and err.max() <= 0.1, (err.mean(), err.max())
