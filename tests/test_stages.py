"""Surgery in stages: the case file's [[stage]] array, a resected brain's model (the patch test after removal), and
a staged run from the craniotomy's equilibrium."""
import os

import h5py
import numpy as np
import pytest

from fuzzy_mtled.app.case import load_case
from fuzzy_mtled.preprocessing import InputError
from fuzzy_mtled.preprocessing.image import Image
from fuzzy_mtled.preprocessing.stages import check_removal, region_in_ellipsoid
from tests.models import uniform_classification

DEMO = os.path.join(os.path.dirname(__file__), "..", "app", "data")
STAGES = """
[[stage]]
name = "craniotomy"
loading = { type = "craniotomy", centre = [-60.0, 30.0], radius = 25.0, depth = 5.75 }

[[stage]]
name = "resection"
resection = { class = "tumour", above = 0.5 }
"""


def _demo_case(folder, stages=STAGES, keep_loading=False):
    """The 2D demo case with ``stages`` instead of its [loading] (kept too with ``keep_loading``)."""
    with open(os.path.join(DEMO, "demo.toml")) as f:
        text = f.read()
    text = text.replace('path = "mni_axial_tumour.nii.gz"', f'path = "{os.path.abspath(os.path.join(DEMO, "mni_axial_tumour.nii.gz"))}"')
    if not keep_loading:
        i, j = text.index("[loading]"), text.index("[solver]")
        text = text[:i] + text[j:]
    path = os.path.join(folder, "case.toml")
    with open(path, "w") as f:
        f.write(text + stages)
    return path


def test_stages_resolve_and_survive_the_trip_through_their_own_toml(tmp_path):
    """The first stage's loading is the case's loading; the resolved text reads back to the same case."""
    case, text = load_case(_demo_case(str(tmp_path)))
    assert [s["name"] for s in case["stage"]] == ["craniotomy", "resection"]
    assert case["loading"] == case["stage"][0]["loading"]
    assert case["stage"][1]["resection"] == {"class": "tumour", "above": 0.5}
    again = tmp_path / "again.toml"
    again.write_text(text)
    assert load_case(str(again)) == (case, text)


@pytest.mark.parametrize("stages, message", [
    ('[[stage]]\nname = "r"\nresection = { class = "tumour" }\n', "the first stage must be a loading"),
    (STAGES + '[[stage]]\nname = "resection"\nresection = { class = "tumour" }\n', "a stage of that name is already given"),
    (STAGES + '[[stage]]\nname = "x"\nresection = { class = "csf" }\n', "class 'csf' is not a class"),
    (STAGES + '[[stage]]\nname = "x"\nresection = { class = "tumour", above = 1.5 }\n', "above = 1.5: a membership between 0 and 1"),
    (STAGES + '[[stage]]\nname = "x"\nresection = { sphere = { centre = [0.0, 0.0] } }\n', "expected { centre = [...], radius = ... }"),
    (STAGES + '[[stage]]\nname = "x"\nresection = { sphere = { centre = [0.0, 0.0], radius = 2.0 }, class = "tumour" }\n',
     "give exactly one region"),
    (STAGES + '[[stage]]\nname = "x"\nretraction = { depth = 6.0 }\n', "retraction: centre: required"),
    (STAGES + '[[stage]]\nname = "x"\nretraction = { centre = [0.0, 0.0], normal = [1.0, 0.0], height = 9.0, thickness = 2.0, '
     'depth = 3.0, speed = 1.0 }\n', "retraction: unknown key speed"),
    (STAGES + '[[stage]]\nname = "x"\nretraction = { centre = [0.0, 0.0], normal = [1.0, 0.0], height = 9.0, thickness = 0.0, '
     'depth = 3.0 }\n', "thickness = 0.0: must be a number > 0"),
    (STAGES + '[[stage]]\nname = "x"\nretraction = { centre = [0.0, 0.0], normal = [1.0, 0.0], height = 9.0, thickness = 2.0, '
     'depth = 3.0, cut = 1 }\n', "cut = 1: expected true or false"),
    (STAGES + '[[stage]]\nname = "x"\ngravity = { g = 9.81 }\n', "gravity: direction: required"),
    (STAGES + '[[stage]]\nname = "x"\ngravity = { direction = [0.0, 0.0] }\n', "direction = [0.0, 0.0]: must not be zero"),
    (STAGES + '[[stage]]\nname = "x"\ngravity = { direction = [0.0, -1.0], g = 0.0 }\n', "g = 0.0: must be a number > 0"),
    (STAGES + '[[stage]]\nname = "x"\ngravity = { direction = [0.0, -1.0], density = 1040.0 }\n', "gravity: unknown key density"),
    (STAGES + '[[stage]]\nname = "x"\n', "give exactly one action"),
    (STAGES + '[[stage]]\nname = "../x"\nresection = { class = "tumour" }\n', "it names the stage's output folder"),
])
def test_bad_stages_are_refused_with_one_line_naming_them(tmp_path, stages, message):
    with pytest.raises(InputError, match=None) as err:
        load_case(_demo_case(str(tmp_path), stages))
    assert message in str(err.value) and "\n" not in str(err.value), str(err.value)


def test_a_loading_section_beside_stages_is_refused(tmp_path):
    with pytest.raises(InputError, match=r"\[loading\] and \[\[stage\]\] both given"):
        load_case(_demo_case(str(tmp_path), keep_loading=True))


@pytest.mark.parametrize("sphere, message", [
    ("centre = [500.0, 500.0], radius = 5.0", "the region holds no voxel of the brain"),
    ("centre = [0.0, 0.0], radius = 500.0", "leaving less than 5 % of it"),
])
def test_a_resection_region_that_misses_or_takes_the_brain_exits_2_before_any_work(tmp_path, capsys, sphere, message):
    from fuzzy_mtled.app.cli import main

    stages = STAGES.replace('resection = { class = "tumour", above = 0.5 }', f"resection = {{ sphere = {{ {sphere} }} }}")
    out = tmp_path / "out"
    assert main(["run", _demo_case(str(tmp_path), stages), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and message in err[0], err
    assert not out.exists() or not os.listdir(out)


def test_a_gravity_direction_of_the_wrong_dimension_exits_2_before_any_work(tmp_path, capsys):
    from fuzzy_mtled.app.cli import main

    stages = STAGES + '[[stage]]\nname = "sag"\ngravity = { direction = [0.0, 0.0, -1.0] }\n'
    out = tmp_path / "out"
    assert main(["run", _demo_case(str(tmp_path), stages), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "needs 2 values for this 2D image" in err[0], err
    assert not out.exists() or not os.listdir(out)


@pytest.mark.parametrize("blade, message", [
    ("centre = [0.0, 0.0], normal = [1.0, 0.0], height = 10.0, thickness = 2.0, depth = 3.0", "the blade starts inside the brain"),
    ("centre = [-200.0, 20.0], normal = [1.0, 0.0], height = 10.0, thickness = 2.0, depth = 3.0", "never reaches the brain"),
    ("centre = [-40.0, 20.0, 0.0], normal = [1.0, 0.0], height = 10.0, thickness = 2.0, depth = 3.0", "needs 2 values for this 2D image"),
    ("centre = [-200.0, 20.0], normal = [1.0, 0.0], height = 1.0, thickness = 2.0, depth = 3.0", "exceeds the blade's height"),
    ("centre = [-200.0, 20.0], normal = [1.0, 0.0], height = 10.0, thickness = 2.0, depth = 3.0, cut = true",
     "cut = true, but the blade does not start in the brain"),
    ("centre = [0.0, 0.0], normal = [1.0, 0.0], height = 10.0, thickness = 2.0, depth = 3.0, cut = true }\n"
     '[[stage]]\nname = "after"\nresection = { class = "tumour"', "the brain is cut by the retraction 'retraction' before it"),
])
def test_a_blade_that_cannot_work_exits_2_before_any_work(tmp_path, capsys, blade, message):
    from fuzzy_mtled.app.cli import main

    stages = STAGES + f'[[stage]]\nname = "retraction"\nretraction = {{ {blade} }}\n'
    out = tmp_path / "out"
    assert main(["run", _demo_case(str(tmp_path), stages), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and message in err[0], err
    assert not out.exists() or not os.listdir(out)


def test_check_removal_counts_only_the_brain():
    mask = np.zeros((10, 10), bool)
    mask[2:8, 2:8] = True
    cut = check_removal(region_in_ellipsoid(mask.shape, (1.0, 1.0), (0.0, 0.0), (5.0, 5.0), (1.5, 1.5)), mask, "here")
    assert cut.sum() == 9 and not (cut & ~mask).any()


def _ellipse_with_a_hole(dim: int, offset: float):
    """(brain, cavity) masks: an ellipse / ellipsoid (1 mm voxels) and a disc / ball of radius 0.12 n inside it,
    ``offset`` voxels off its centre along the diagonal."""
    n = 90 if dim == 2 else 40
    g = np.stack(np.meshgrid(*[np.arange(n)] * dim, indexing="ij"), -1).astype(float)
    c = np.full(dim, n / 2 - 0.3)
    brain = np.sum(((g - c) / (np.array([0.42, 0.36, 0.33][:dim]) * n)) ** 2, -1) <= 1
    return brain, np.sum((g - c - offset) ** 2, -1) <= (0.12 * n) ** 2


@pytest.mark.parametrize("dim", [2, 3])
def test_a_deep_cavity_gets_its_own_surface_beside_the_intact_one(dim):
    """A resection deep inside the brain (INTERIOR_GAP voxels or more from its outside) keeps the intact surface and
    skull and adds the cavity's own faired surface: the outer part is the intact surface to the bit, every voxel
    centre lies on its own side (the distance's sign is the mask without the cavity), the cavity's wall lies on the
    zero level of the interpolated distance, and in 2D the area is the full rebuild's within 0.05 voxel along the wall (the corridor lets a faired
    outline lie anywhere between the voxel centres; measured 0.016). A cavity nearer the outside opens the brain's
    surface: None (the caller builds the domain whole)."""
    from fuzzy_mtled.preprocessing.domain import PAD, make_domain, resected_domain

    brain, cavity = _ellipse_with_a_hole(dim, 1.1)
    intact = make_domain(brain, np.ones(dim), np.zeros(dim))
    loc = resected_domain(intact, cavity)
    s, k = intact.surface, len(intact.surface.elements)
    np.testing.assert_array_equal(loc.surface.vertices[: len(s.vertices)], s.vertices)
    np.testing.assert_array_equal(loc.surface.elements[:k], s.elements)
    assert loc.skull is intact.skull
    np.testing.assert_array_equal(loc.sdf[(slice(PAD, -PAD),) * dim] < 0, brain & ~cavity)
    wall = loc.surface.points[k:]
    # to the interpolation's error across a curved wall (a sphere of 5 voxels: 0.06 voxel)
    np.testing.assert_allclose(loc.signed_distance(wall), 0.0, atol=0.02 if dim == 2 else 0.1)
    # the cavity's normals point into it (out of the tissue)
    centre = np.argwhere(cavity).mean(axis=0)
    assert np.all(np.einsum("sd,sd->s", loc.surface.normals[k:], centre - wall) > 0)
    if dim == 2:
        full = make_domain(brain & ~cavity, np.ones(dim), np.zeros(dim))
        assert abs(loc.volume - full.volume) <= 0.05 * loc.surface.weights[k:].sum(), (loc.volume, full.volume)
    near_brain, near_cavity = _ellipse_with_a_hole(dim, 14.0 if dim == 2 else 6.0)
    assert resected_domain(make_domain(near_brain, np.ones(dim), np.zeros(dim)), near_cavity) is None


def test_a_resected_brain_takes_the_intact_brains_shape_functions_where_nothing_changed(tmp_path):
    """The 2D demo's resection stage: its shape functions at the integration points, the nodes and the boundary
    points, taken from the intact brain's where no node changed within reach, are those computed afresh on its
    cloud, to the bit."""
    from fuzzy_mtled.app import pipeline
    from fuzzy_mtled.preprocessing import mls

    case = load_case(_demo_case(str(tmp_path)))[0]
    prepared = pipeline.prepare(case)
    (_, model, removed), = pipeline.prepare_stages(case, prepared)
    d = model.discretisation
    assert removed.sum() > 100 and len(d.domain.surface.points) > len(prepared.model.domain.surface.points)
    for points, sf, grads in ((d.points, d.sf, True), (d.nodes, d.node_sf, True), (d.boundary_points, d.boundary_sf, False)):
        ref, kept = mls.shape_functions(points, d.nodes, d.radii, domain=d.domain, gradients=grads, drop_singular=True)
        assert len(kept) == len(points)
        np.testing.assert_array_equal(sf.indptr, ref.indptr)
        np.testing.assert_array_equal(sf.indices, ref.indices)
        np.testing.assert_array_equal(sf.phi, ref.phi)
        if grads:
            np.testing.assert_array_equal(sf.grad, ref.grad)


def test_update_shape_functions_keeps_the_rows_out_of_reach_of_every_change():
    """Nodes removed from the middle of a lattice: the points farther than the largest radius from every node gone
    or changed keep their earlier rows (here marked by adding 1 to them), the others are computed afresh; both equal
    the shape functions of the new cloud computed afresh (less the mark)."""
    from dataclasses import replace

    from scipy.spatial import cKDTree

    from fuzzy_mtled.preprocessing import mls

    X0 = np.stack(np.meshgrid(np.arange(20.0), np.arange(20.0), indexing="ij"), -1).reshape(-1, 2)
    r0 = mls.support_radii(X0, 2.0)
    points = np.random.default_rng(0).uniform(0.5, 18.5, (400, 2))
    before = mls.shape_functions(points, X0, r0)
    gone = np.linalg.norm(X0 - [9.3, 9.6], axis=1) < 2.5
    X = X0[~gone]
    r = mls.support_radii(X, 2.0)
    renumber = np.where(gone, -1, np.cumsum(~gone) - 1)
    changed = np.concatenate([X0[gone], X[np.abs(r - r0[~gone]) > 0]])
    marked = replace(before, phi=before.phi + 1.0)
    sf, kept = mls.update_shape_functions(marked, points, renumber, changed, points, X, r, reach=float(r0.max()))
    ref, kref = mls.shape_functions(points, X, r, drop_singular=True)
    np.testing.assert_array_equal(kept, kref)
    np.testing.assert_array_equal(sf.indices, ref.indices)
    far = np.repeat(cKDTree(changed).query(points[kept])[0] > max(r0.max(), r.max()), ref.counts())
    assert 0 < far.sum() < len(far)
    np.testing.assert_allclose(sf.phi[far], ref.phi[far] + 1.0, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(sf.phi[~far], ref.phi[~far])
    np.testing.assert_allclose(sf.grad, ref.grad, rtol=0, atol=1e-12)


def _holed_block(taichi=True):
    """A 40 x 30 mm block (1 mm voxels) with a disc of radius 6 mm resected from its middle, no skull; every remaining
    surface node (the cavity wall's too) loaded with an affine field. Returns (model, field)."""
    from fuzzy_mtled.preprocessing import DiscretisationSettings, Materials, build_model

    mask = np.pad(np.ones((40, 30), bool), 3)
    im = Image(mask.astype(float), np.ones(2), np.zeros(2), np.eye(3), "block")
    hole = region_in_ellipsoid(mask.shape, (1.0, 1.0), (0.0, 0.0), (21.7, 18.3), (6.0, 6.0))
    A = np.array([[0.02, -0.01], [0.015, -0.03]])

    def field(x):
        return x @ A.T

    kw = dict(loading=None, contact=False, removed=hole)
    mats, settings = Materials([3000.0], [0.49]), DiscretisationSettings(node_spacing=1.5, surface_fairing=False)
    base = build_model(im, mask, uniform_classification(mask), mats, settings, **kw)
    X = base.nodes[base.surface]
    kw["loading"] = {"type": "surface-displacements", "points": X, "vectors": field(X), "match_distance": 1e-6}
    return build_model(im, mask, uniform_classification(mask), mats, settings, **kw), field, hole


def test_a_resected_block_reproduces_a_linear_field_imposed_on_all_its_surface(taichi_f64):
    """The patch test after removal: the cavity's wall is part of the surface (its boundary quadrature keeps the
    divergence theorem exact) and supports do not reach across the cavity, so the inside reproduces the field to
    1e-6 mm: the cavity leaves no spurious mode."""
    from fuzzy_mtled.taichi_kernels.relax import SolveSettings, solve

    model, field, hole = _holed_block()
    # no node or integration point in the cavity (its surface lies within a voxel of the disc's outline)
    for x in (model.nodes, model.points):
        assert np.linalg.norm(x - [21.7, 18.3], axis=1).min() > 5.0
    assert model.loading.loaded.sum() == model.surface.sum()
    run = solve(model, SolveSettings(tolerance=1e-8))
    u = model.node_sf.interpolate(run.nodal)
    assert run.converged
    np.testing.assert_allclose(u, field(model.nodes), atol=1e-6, rtol=0)


def test_a_staged_run_resects_the_tumour_from_the_craniotomys_equilibrium(tmp_path, taichi_f64):
    """The 2D demo: craniotomy, then the tumour class (membership > 0.5) removed. Each stage converges within the
    paper's 2000 steps; result.h5 holds both under /stages, the removed voxels, and the last stage in today's paths.
    The resection starts from the craniotomy's equilibrium: the loaded nodes keep their displacement."""
    from fuzzy_mtled.app.cli import main

    out = tmp_path / "out"
    assert main(["run", _demo_case(str(tmp_path)), "--out", str(out)]) == 0
    with h5py.File(out / "result.h5") as f:
        s0, s1 = f["stages/0"], f["stages/1"]
        assert (s0.attrs["name"], s1.attrs["name"]) == ("craniotomy", "resection")
        assert s0.attrs["converged"] and s1.attrs["converged"] and s0.attrs["steps"] <= 2000 and s1.attrs["steps"] <= 2000
        assert not s0["removed"][...].any() and s1["removed"][...].sum() > 100
        np.testing.assert_array_equal(f["nodes/displacement"][...], s1["nodes/displacement"][...])
        # where tissue was removed the field is NaN, elsewhere finite
        fld = s1["field/displacement"][...]
        assert np.isnan(fld[s1["removed"][...]]).all()
        loaded0, loaded1 = s0["nodes/loaded"][...], s1["nodes/loaded"][...]
        assert loaded0.sum() == loaded1.sum()
        u0 = s0["nodes/displacement"][...][loaded0]
        u1 = s1["nodes/displacement"][...][loaded1]
        np.testing.assert_allclose(np.sort(np.linalg.norm(u1, axis=1)), np.sort(np.linalg.norm(u0, axis=1)), atol=1e-3)
        removed = s1["removed"][...]
        # the warped image holds no tissue where the cavity is now (its centre, moved less than its radius)
        c = np.round(np.argwhere(removed).mean(axis=0)).astype(int)
        assert f["field/warped_image"][tuple(c)] == 0.0
    # each stage's NIfTI in its own folder: NaN where tissue was removed, the last stage's also at the top
    import nibabel as nib

    last = np.asarray(nib.load(out / "resection" / "displacement.nii.gz").dataobj)[:, :, 0]
    assert np.isnan(last[removed]).all() and np.isfinite(last[~removed]).all()
    np.testing.assert_array_equal(np.asarray(nib.load(out / "displacement.nii.gz").dataobj)[:, :, 0], last)
    assert np.isfinite(np.asarray(nib.load(out / "craniotomy" / "displacement.nii.gz").dataobj)).all()
    assert (out / "craniotomy" / "warped.nii.gz").exists() and (out / "resection" / "warped.nii.gz").exists()
    # mtled warp --stage: points carried by a stage's field; a stage that does not exist is refused
    pts = tmp_path / "p.csv"
    pts.write_text("x,y\n-40.0,20.0\n")
    moved = {}
    for stage in ("craniotomy", "resection"):
        assert main(["warp", str(out), "--points", str(pts), "--out", str(tmp_path / f"{stage}.csv"), "--stage", stage]) == 0
        moved[stage] = np.loadtxt(tmp_path / f"{stage}.csv", delimiter=",", skiprows=1)
    assert np.linalg.norm(moved["resection"] - moved["craniotomy"]) > 0.01
    assert main(["warp", str(out), "--points", str(pts), "--out", str(tmp_path / "x.csv"), "--stage", "retraction"]) == 2


@pytest.mark.slow
def test_a_resection_agrees_with_fe_of_the_cavity_geometry(tmp_path, taichi_f64):
    """Verify case 1 (1.3 mm nodes): the craniotomy, then its tumour (a 12 mm disc under it) resected, against FE of
    the true anatomy without the tumour (quadratic triangles, 1 mm chords; the cavity's wall free, the outline's
    nodes within the radius loaded). Within the paper's bar, measured 0.035 mm average and 0.15 mm at most (the
    FE's peak 5.850 mm, the mesh-free 5.854); each stage within 2000 steps."""
    from fuzzy_mtled.app.case import load_case as load
    from fuzzy_mtled.app.run import run_case
    from fuzzy_mtled.app.verification import meshfree_at, prepare_case, true_fe_model, without_label
    from fuzzy_mtled.app.verification.cases import CASES, TUMOUR, resection_case_toml
    from fuzzy_mtled.app.verification.geometry import curve_mesh

    spec = CASES[0]
    truth, path = prepare_case(spec, str(tmp_path))
    x = truth.image[truth.mask]
    init = [float(np.median(x[truth.labels[truth.mask] == k])) for k in (2, 1, 3)]  # ventricles, parenchyma, tumour
    staged = tmp_path / "staged.toml"
    staged.write_text(resection_case_toml(spec, truth, init))
    case, text = load(str(staged))
    out = tmp_path / "out"
    run = run_case(case, text, str(out), progress=False)
    with h5py.File(out / "result.h5") as f:
        assert all(f[f"stages/{k}"].attrs["converged"] and f[f"stages/{k}"].attrs["steps"] <= 2000 for k in (0, 1))
    fem = true_fe_model(without_label(curve_mesh(truth.anatomy, 16.0, 1.0), TUMOUR), truth, run, spec, outer_only=True)
    sol = fem.solve()
    d = np.linalg.norm(meshfree_at(run, sol.nodes) - sol.displacement, axis=1)
    assert d.mean() <= 0.05 and d.max() <= 0.6, (d.mean(), d.max())


def test_a_second_loading_stage_ends_where_a_fresh_run_of_that_loading_does(tmp_path, taichi_f64):
    """The demo's craniotomy pushed to 3 mm, then to 5.75 mm in a second stage (the ramp runs from the displacement in
    force): hyperelastic tissue on a frictionless skull ends where one run to 5.75 mm does, within the tolerance
    (measured 0.0005 mm at most; 550 steps for the second stage)."""
    from fuzzy_mtled.app.run import run_case

    two = STAGES.replace("depth = 5.75", "depth = 3.0").replace(
        'resection = { class = "tumour", above = 0.5 }',
        'loading = { type = "craniotomy", centre = [-60.0, 30.0], radius = 25.0, depth = 5.75 }')
    case, text = load_case(_demo_case(str(tmp_path), two))
    staged = run_case(case, text, "", progress=False, write=False)
    (tmp_path / "one").mkdir()
    one, text1 = load_case(_demo_case(str(tmp_path / "one"), STAGES.split("[[stage]]\nname = \"resection\"")[0]))
    fresh = run_case(one, text1, "", progress=False, write=False)
    tol = case["solver"]["tolerance"]
    assert staged.model.n_nodes == fresh.model.n_nodes
    np.testing.assert_allclose(staged.node_displacement, fresh.node_displacement, atol=tol, rtol=0)  # measured 0.0005 mm


def test_a_stage_that_does_not_converge_ends_the_run_with_exit_1_naming_it(tmp_path, capsys):
    """Exit 1, one `error:` line naming the stage, and no result file."""
    from fuzzy_mtled.app.cli import main

    out = tmp_path / "out"
    assert main(["run", _demo_case(str(tmp_path)), "--out", str(out), "--set", "solver.max_steps=300", "--quiet"]) == 1
    err = [line for line in capsys.readouterr().err.splitlines() if line.startswith("error:")]
    assert len(err) == 1 and "stage 'craniotomy'" in err[0], err
    assert not (out / "result.h5").exists()


def _uniaxial_sag(s, H, E, nu, weight):
    """(n,) mm: the exact displacement toward a fixed face of a laterally confined column of height H [mm] under
    its weight ``weight`` = rho g [Pa/mm] pointing at that face, at distance s (n,) mm from it: the first
    Piola-Kirchhoff stress P_ss(lambda) = -weight (H - s) of the model's neo-Hookean in uniaxial strain (a dead
    load on the reference configuration), solved for the stretch lambda(s) and integrated, u(s) = -int_0^s (lambda - 1)."""
    from scipy.integrate import quad
    from scipy.optimize import brentq

    from fuzzy_mtled.preprocessing.materials import bulk_modulus, shear_modulus
    from fuzzy_mtled.taichi_kernels.neohookean import first_piola_kirchhoff

    mu, kappa = np.array([shear_modulus(E, nu)]), np.array([bulk_modulus(E, nu)])

    def stretch(t):
        def residual(lam):
            F = np.diag([1.0, lam])[None]
            return first_piola_kirchhoff(F, mu, kappa)[0, 1, 1] + weight * (H - t)
        return brentq(residual, 0.3, 1.0 + 1e-12, xtol=1e-14)

    return np.array([-quad(lambda t: stretch(t) - 1.0, 0.0, v, epsabs=1e-12)[0] for v in np.atleast_1d(s)])


def test_a_confined_column_sags_under_its_weight_as_the_exact_uniaxial_solution(tmp_path, taichi_f64):
    """A gravity stage: a 20 x 20 mm block (1 mm voxels, the mask's unsmoothed contour, whose corners lose 0.1 % of
    the area) on the frictionless rigid skull, one face held by the first stage, then gravity (9.81 m/s^2,
    1000 kg/m^3) toward that face. The exact answer is uniaxial strain, the column's weight carried by the held face:
    up to 4.6 % strain and 0.48 mm at the free face with E = 3000 Pa, nu = 0.3 (solved above for the model's
    neo-Hookean, not linearised). The far face leaves its wall; the side walls hold the column in and it slides
    along them. Measured 0.0023 mm on average, 0.014 at most (a node at the held face's corner); with E = 1000 Pa
    (14 % strain, 1.39 mm) 0.0062 / 0.043."""
    from fuzzy_mtled.app.cli import main
    from tests.blocks import Block, write_block_case

    E, nu, H, rho, g = 3000.0, 0.3, 20.0, 1000.0, 9.81
    block = Block((20.0, H), np.eye(2), 0.0)
    path = write_block_case(str(tmp_path), block, 1.0, {"surface_smoothing": 0.0}, match_distance=0.25)
    text = open(path).read().replace("tissue = { E = 3000.0, nu = 0.49 }", f"tissue = {{ E = {E}, nu = {nu} }}")
    text = text.replace('[loading]\ntype = "surface-displacements"\npath = "top.csv"\nmatch_distance = 0.25\n', "")
    text += ('\n[[stage]]\nname = "fixed"\nloading = { type = "surface-displacements", path = "top.csv", match_distance = 0.25 }\n'
             '\n[[stage]]\nname = "sag"\ngravity = { direction = [0.0, 1.0], g = 9.81 }\n')
    open(path, "w").write(text)
    weight = rho * g * 1e-3  # Pa/mm

    def exact(x):  # toward the fixed face y = H / 2 (+y), from the distance to it
        return np.stack([np.zeros(len(x)), _uniaxial_sag(H / 2 - x[:, 1], H, E, nu, weight)], axis=1)

    # the fixed face's CSV: zero on the face (the loading holds only the nodes on it: the first stage is at rest)
    pts = np.loadtxt(tmp_path / "top.csv", delimiter=",", skiprows=1)[:, :2]
    pts = pts[pts[:, 1] == H / 2]  # the face alone: the side walls next to it slide
    np.savetxt(tmp_path / "top.csv", np.concatenate([pts, np.zeros_like(pts)], axis=1), delimiter=",", header="x,y,ux,uy", comments="")
    out = tmp_path / "out"
    assert main(["run", path, "--out", str(out), "--quiet"]) == 0
    with h5py.File(out / "result.h5") as f:
        assert f["stages/1"].attrs["name"] == "sag" and f["stages/1"].attrs["converged"]
        X = f["nodes/position"][...]
        u = f["nodes/displacement"][...]
    err = np.linalg.norm(u - exact(X), axis=1)
    assert u[:, 1].max() > 0.45  # the free face moved 0.48 mm
    assert err.mean() <= 0.005 and err.max() <= 0.03, (err.mean(), err.max())


def test_the_nodal_body_force_sums_to_the_weight():
    """b_j = sum_q w_q phi_j(x_q) rho a: MLS is a partition of unity, so the nodal forces sum to rho a V, and their
    first moments to the weight's moment (linear reproduction)."""
    from fuzzy_mtled.preprocessing.boundary import body_force

    model, _, _ = _holed_block()
    a = np.array([0.0, -9.81])
    b = body_force(model.sf, model.weights, 1000.0, a, model.n_nodes)
    V = model.weights.sum()
    np.testing.assert_allclose(b.sum(axis=0), 1000.0 * 1e-3 * a * V, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(b[:, 1] @ model.nodes[:, 0], 1000.0 * 1e-3 * a[1] * (model.weights @ model.points[:, 0]),
                               rtol=1e-9)


def _retraction_block_case(folder, skull="none", depth=2.0, retraction=None):
    """A 40 x 30 mm block (1 mm voxels, unfaired), its bottom face held by the first stage, then a blade (12 mm high,
    2 mm thick, its long side on the top face's middle) pushed ``depth`` mm into it, or the blade ``retraction`` (the
    table's keys). Returns (case path, Block)."""
    from tests.blocks import Block, write_block_case

    block = Block((40.0, 30.0), np.eye(2), 0.0)
    path = write_block_case(str(folder), block, 1.0, match_distance=0.25)
    text = open(path).read()
    text = text.replace('[loading]\ntype = "surface-displacements"\npath = "top.csv"\nmatch_distance = 0.25\n', "")
    text = text.replace("[discretisation]", f'[contact]\nskull = "{skull}"\n\n[discretisation]')
    text += ('\n[[stage]]\nname = "hold"\nloading = { type = "surface-displacements", path = "bottom.csv", match_distance = 0.25 }\n'
             f'\n[[stage]]\nname = "retraction"\nretraction = {{ '
             + (retraction or f'centre = [0.0, 16.0], normal = [0.0, -1.0], height = 12.0, thickness = 2.0, depth = {depth}')
             + ' }\n')
    open(path, "w").write(text)
    xs = np.arange(-20.0, 20.01, 0.5)
    np.savetxt(os.path.join(str(folder), "bottom.csv"), np.c_[xs, np.full_like(xs, -15.0), 0 * xs, 0 * xs], delimiter=",",
               header="x,y,ux,uy", comments="")
    return path, block


@pytest.mark.slow
def test_a_blade_pushed_into_a_block_agrees_with_fe_with_a_rigid_indenter(tmp_path, taichi_f64):
    """A retraction: the blade pushed 2 mm into the top of a block whose bottom face is held (no skull), against FE
    of the same geometry (quadratic triangles on the model's own surface, 0.5 mm chords) with the blade as a rigid
    indenter (penalty contact, the same rounded plate). Within the paper's bar (measured 0.043 mm on average, 0.34
    at most, next to the blade's edge), and the force on the blade within 5 % (measured 3.1 % above the FE's
    6.74e-3 N per mm of thickness); the stage converges in 350 steps."""
    from fuzzy_mtled.app.case import load_case as load
    from fuzzy_mtled.app.cli import main
    from fuzzy_mtled.app.pipeline import prepare
    from fuzzy_mtled.app.verification.fe import FEModel, SplineField
    from fuzzy_mtled.app.verification.geometry import Anatomy, curve_mesh
    from fuzzy_mtled.preprocessing.blade import make_blade
    from tests.blocks import outline

    path, block = _retraction_block_case(tmp_path)
    out = tmp_path / "out"
    assert main(["run", path, "--out", str(out), "--quiet"]) == 0
    with h5py.File(out / "result.h5") as f:
        st = f["stages/1"]
        assert st.attrs["name"] == "retraction" and st.attrs["converged"] and st.attrs["steps"] <= 2000
        X, u = f["nodes/position"][...], f["nodes/displacement"][...]
        force = st["blade/force"][...]
        assert st["blade/force"].attrs["unit"] == "N/mm"
        np.testing.assert_allclose(st["blade/centre"][...], [0.0, 14.0])
    dom = prepare(load(path)[0]).model.domain
    mesh = curve_mesh(Anatomy(brain=outline(dom.surface), ventricles=(), tumour_centre=block.centre, tumour_radius=2.0), 4.0, 0.5)
    fem = FEModel(mesh, [0.0] + [3000.0] * 3, [0.3] + [0.49] * 3, SplineField(np.full_like(dom.skull, -1e3), dom.sdf_origin,
                  dom.spacing), lambda x: np.abs(x[:, 1] + 15.0) < 0.25, np.zeros_like, order=2,
                  blade=make_blade([0.0, 16.0], [0.0, -1.0], 12.0, 2.0, 2.0))
    sol = fem.solve(load_steps=8)
    err = np.linalg.norm(u - fem.interpolate(sol, X), axis=1)
    assert err.mean() <= 0.05 and err.max() <= 0.6, (err.mean(), err.max())
    f_fe = 1e-6 * fem.blade_force(sol)
    assert abs(force[1] / f_fe[1] - 1.0) <= 0.05 and abs(force[0]) <= 0.01 * force[1], (force, f_fe)


@pytest.mark.slow
def test_a_blade_in_a_cut_agrees_with_fe_of_the_block_with_a_slit(tmp_path, taichi_f64):
    """A retraction with ``cut = true``: a 40 x 30 mm block (1 mm voxels, unfaired, no skull), its bottom face held,
    a blade (14 mm high, 2 mm thick) that starts in a cut from the top face down to y = 3 mm and moves 2 mm along its
    normal, against FE of the block with a slit along the cut (quadratic triangles, the slit's nodes doubled,
    geometry.slit_mesh) with the blade as a rigid indenter whose faces start on the slit (Blade.distance's sides).
    Within the paper's bar (measured 0.032 mm on average, 0.20 at most, at the crack's tip), the force on the blade
    within 5 % (measured 4.3 % above the FE's 1.99e-3 N per mm of thickness); the stage converges in 1000 steps."""
    from fuzzy_mtled.app.case import load_case as load
    from fuzzy_mtled.app.run import run_case
    from fuzzy_mtled.app.verification import meshfree_at
    from fuzzy_mtled.app.verification.fe import FEModel, SplineField
    from fuzzy_mtled.app.verification.geometry import slit_mesh
    from tests.blocks import outline

    path, _ = _retraction_block_case(tmp_path, retraction='centre = [0.0, 10.0], normal = [1.0, 0.0], height = 14.0, '
                                                          'thickness = 2.0, depth = 2.0, cut = true')
    case, case_text = load(path)
    run = run_case(case, case_text, str(tmp_path / "out"), progress=False)
    with h5py.File(tmp_path / "out" / "result.h5") as f:
        st = f["stages/1"]
        assert st.attrs["converged"] and st.attrs["steps"] <= 2000
        force = st["blade/force"][...]
    model = run.model
    blade = model.loading.blade
    assert blade.cut and len(model.domain.cuts) == 1 and set(np.unique(model.contact_side).tolist()) == {-1.0, 1.0}
    dom = model.domain
    mesh = slit_mesh(outline(dom.surface), [0.0, 3.0], [0.0, 17.0], blade.frame[0], 0.5, 3.0)
    fem = FEModel(mesh, [0.0, 3000.0], [0.3, 0.49], SplineField(np.full_like(dom.skull, -1e3), dom.sdf_origin, dom.spacing),
                  lambda x: np.abs(x[:, 1] + 15.0) < 0.25, np.zeros_like, order=2, blade=blade)
    sol = fem.solve(load_steps=8)
    # the FE nodes on the slit, each a hair onto its own side of the cut (a point on the plane is behind it)
    x = sol.nodes + 1e-6 * fem.sides(blade)[:, None] * blade.frame[0]
    err = np.linalg.norm(meshfree_at(run, x) - sol.displacement, axis=1)
    assert err.mean() <= 0.05 and err.max() <= 0.6, (err.mean(), err.max())
    f_fe = 1e-6 * fem.blade_force(sol)
    assert abs(force[0] / f_fe[0] - 1.0) <= 0.05, (force, f_fe)
    # the cut opened: behind the blade the back face stays short of it, the front face is pushed by the full 2 mm
    at = lambda p: meshfree_at(run, np.array([p]))[0, 0]
    assert at([1e-6, 9.0]) == pytest.approx(2.0, abs=0.02) and at([-1e-6, 9.0]) < 1.5


@pytest.mark.slow
def test_a_block_compressed_then_resected_agrees_with_fe_of_the_block_with_its_hole(tmp_path, taichi_f64):
    """A 40 x 30 mm block (1 mm voxels, unfaired) compressed by 1.2 mm between clamped top and bottom faces (no
    skull), then a disc of radius 6 mm resected from it, against FE of the block with the hole (quadratic
    triangles on the model's outline, 0.5 mm chords, the circle's triangles left out), loaded alike: an elastic
    body's equilibrium does not depend on the order. Within the paper's bar (measured 0.016 mm on average, 0.18 at
    most); the resected model's cavity is its own surface beside the intact one."""
    from fuzzy_mtled.app.case import load_case as load
    from fuzzy_mtled.app.run import run_case
    from fuzzy_mtled.app.verification import meshfree_at, without_label
    from fuzzy_mtled.app.verification.cases import TUMOUR
    from fuzzy_mtled.app.verification.fe import FEModel, SplineField
    from fuzzy_mtled.app.verification.geometry import Anatomy, curve_mesh
    from tests.blocks import Block, outline, write_block_case

    centre, radius, squeeze = (3.2, -1.7), 6.0, 1.2
    path = write_block_case(str(tmp_path), Block((40.0, 30.0), np.eye(2), 0.0), 1.0, match_distance=0.25)
    text = open(path).read()
    text = text.replace('[loading]\ntype = "surface-displacements"\npath = "top.csv"\nmatch_distance = 0.25\n', "")
    text = text.replace("[discretisation]", '[contact]\nskull = "none"\n\n[discretisation]')
    text += ('\n[[stage]]\nname = "compression"\nloading = { type = "surface-displacements", path = "faces.csv", match_distance = 0.25 }\n'
             f'\n[[stage]]\nname = "resection"\nresection = {{ sphere = {{ centre = [{centre[0]}, {centre[1]}], radius = {radius} }} }}\n')
    open(path, "w").write(text)
    xs = np.arange(-20.0, 20.01, 0.5)
    faces = np.concatenate([np.c_[xs, np.full_like(xs, 15.0), 0 * xs, np.full_like(xs, -squeeze)],
                            np.c_[xs, np.full_like(xs, -15.0), 0 * xs, 0 * xs]])
    np.savetxt(tmp_path / "faces.csv", faces, delimiter=",", header="x,y,ux,uy", comments="")
    case, case_text = load(path)
    run = run_case(case, case_text, str(tmp_path / "out"), progress=False)
    with h5py.File(tmp_path / "out" / "result.h5") as f:
        assert all(f[f"stages/{k}"].attrs["converged"] and f[f"stages/{k}"].attrs["steps"] <= 2000 for k in (0, 1))
    dom = run.model.domain
    assert len(dom.surface.elements) > len(outline(dom.surface))  # two loops: the outline and the cavity's wall
    mesh = without_label(curve_mesh(Anatomy(brain=outline(dom.surface), ventricles=(), tumour_centre=np.array(centre),
                                            tumour_radius=radius), 4.0, 0.5), TUMOUR)
    fem = FEModel(mesh, [0.0] + [3000.0] * 3, [0.3] + [0.49] * 3, SplineField(np.full_like(dom.skull, -1e3), dom.sdf_origin,
                  dom.spacing), lambda x: np.abs(np.abs(x[:, 1]) - 15.0) < 0.25,
                  lambda x: np.where(x[:, 1:2] > 0, [[0.0, -squeeze]], 0.0), order=2)
    sol = fem.solve(load_steps=4)
    d = np.linalg.norm(meshfree_at(run, sol.nodes) - sol.displacement, axis=1)
    assert d.mean() <= 0.05 and d.max() <= 0.6, (d.mean(), d.max())


@pytest.mark.slow
def test_the_stage_demo_retracts_the_cavity_wall_after_the_resection(tmp_path, taichi_f64):
    """`mtled demo --stages`: craniotomy, the tumour resected, then a blade moved 15 mm across the cavity into its
    medial wall. Every stage converges within the paper's 2000 steps; the wall moves away from the blade (measured
    2.0 mm on average within 4 mm of the wall's middle), the brain pushes back on the blade, and the recording draws
    the blade under model/blade."""
    import rerun as rr

    from fuzzy_mtled.app.cli import main

    out = tmp_path / "demo"
    assert main(["demo", "--stages", "--out", str(out), "--quiet"]) == 0
    with h5py.File(out / "result.h5") as f:
        names = [f[f"stages/{k}"].attrs["name"] for k in range(3)]
        assert names == ["craniotomy", "resection", "retraction"]
        assert all(f[f"stages/{k}"].attrs["converged"] and f[f"stages/{k}"].attrs["steps"] <= 2000 for k in range(3))
        X = f["stages/2/nodes/position"][...]
        change = f["stages/2/nodes/displacement"][...] - f["stages/1/nodes/displacement"][...]
        force = f["stages/2/blade/force"][...]
    wall = np.linalg.norm(X - [-26.0, 20.0], axis=1) < 4.0
    assert change[wall, 0].mean() > 1.5 and force[0] < 0.0, (change[wall].mean(axis=0), force)
    rec = rr.chunk.RrdReader(str(out / "recording.rrd"))
    assert rec.stream().filter(content="/model/blade").to_chunks()


def test_a_blade_in_a_cut_meets_each_sides_face_on_the_cut_plane():
    """Blade.distance with sides: a point on the front of the mid-plane meets the blade's front face there (the
    blade's thickness is taken up by the cut), one behind it the back face; as the blade moves along its normal the
    front is pushed by what it moved, the back left behind; without sides the blade is as it is."""
    from fuzzy_mtled.preprocessing.blade import make_blade

    blade = make_blade([0.0, 10.0], [1.0, 0.0], 14.0, 2.0, 2.0, cut=True)
    x = np.array([[0.3, 8.0], [-0.3, 8.0], [0.0, 8.0]])
    side = blade.side(x)
    np.testing.assert_array_equal(side, [1.0, -1.0, -1.0])  # the plane's own points are behind it
    np.testing.assert_allclose(blade.distance(x, 0.0, side)[0], [0.3, 0.3, 0.0], atol=1e-12)
    np.testing.assert_allclose(blade.distance(x, 0.5, side)[0], [-0.7, 1.3, 1.0], atol=1e-12)  # moved 1 mm
    np.testing.assert_allclose(blade.distance(x, 0.0)[0], [-0.7, -0.7, -1.0], atol=1e-12)
    cut = blade.slit()  # the blade's outline in its mid-plane: 14 mm along its height
    assert cut.crosses(np.array([[-1.0, 3.5], [-1.0, 2.5]]), np.array([[1.0, 3.5], [1.0, 2.5]])).tolist() == [True, False]


@pytest.mark.parametrize("d", [2, 3])
def test_a_cut_splits_the_integration_points_whose_volume_it_divides(d):
    """split_points: a point whose cube of volume w the cut's plane passes through becomes one point on each side, at
    the centroid of its part, with its part's volume; the total volume and first moment are kept; a point beyond the
    cut's edge or away from it is kept as it is."""
    from fuzzy_mtled.preprocessing.blade import Cut
    from fuzzy_mtled.preprocessing.model import split_points

    rng = np.random.default_rng(3)
    x = rng.uniform(-3, 3, (400, d))
    w = np.full(len(x), 0.8**d)
    normal = np.eye(d)[0]
    cut = Cut(centre=np.zeros(d), frame=np.eye(d), half=np.full(d - 1, 1.0))
    xs, ws, parent = split_points(x, w, cut)
    np.testing.assert_allclose(ws.sum(), w.sum(), rtol=1e-12)
    np.testing.assert_allclose(ws @ xs, w @ x, rtol=0, atol=1e-9)  # the parts' centroids keep the first moment
    split = np.bincount(parent, minlength=len(x)) == 2
    t = x @ normal
    inside = np.all(np.abs(x[:, 1:]) < 1.0 - 0.4 * np.sqrt(d), axis=1)
    assert np.all(split[(np.abs(t) < 0.3) & inside]) and not np.any(split[np.abs(t) > 0.5 * np.sqrt(d) * 0.8])
    pairs = np.flatnonzero(split)
    for p in pairs[:20]:
        k = np.flatnonzero(parent == p)
        assert set(cut.side(xs[k]).tolist()) == {-1.0, 1.0}
        np.testing.assert_allclose(ws[k[0]] / w[p] + ws[k[1]] / w[p], 1.0)
