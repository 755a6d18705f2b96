"""End-to-end CLI on a tiny case: results file, recording read back, warp, sweep (bad inputs: test_reliability)."""
import os

import h5py
import numpy as np
import pytest

from fuzzy_mtled.preprocessing.fields import warp_image
from tests.phantoms import CASE3D, ellipsoid_case
from tests.runner import free_port, mtled, stop, wait_listening

def test_run_writes_results_and_recording(tiny):
    import pyarrow.compute as pc
    import rerun as rr

    out = tiny / "out"
    p = mtled("run", str(tiny / "case.toml"), "--out", str(out), "--set", "solver.tolerance=0.02")
    assert p.returncode == 0, p.stderr
    with h5py.File(out / "result.h5") as f:
        assert f.attrs["converged"] and f.attrs["steps"] > 0
        assert 0.9 <= f.attrs["strain_ratio"] <= 1.2  # relax.strain_sampling_ratio: a smooth result
        assert "tolerance = 0.02" in f.attrs["case"]
        N = f["nodes/position"].shape[0]
        assert f["nodes/displacement"].shape == (N, 2)
        field = f["field/displacement"][()]
        assert field.shape == (70, 56, 2)
        inside = np.isfinite(field[..., 0])
        assert np.isnan(field[~inside]).all() and inside.sum() > 1000
        np.testing.assert_allclose(np.nanmax(np.linalg.norm(field, axis=-1)), 3.0, rtol=0.1)  # the enforced peak
        assert f["classification/membership"].shape == (3, 70, 56)
        mc = f["convergence/max_displacement_change"][()]
        est = f["convergence/estimated_error"][()]
        assert len(mc) == f.attrs["steps"] and (est[-50:] < 0.02).all()
        # the weights sum to the area inside the smooth surface, within a few tenths of a percent of the mask's
        np.testing.assert_allclose(f["integration/weight"][()].sum(), inside.sum(), rtol=5e-3)
    rec = rr.chunk.RrdReader(str(out / "recording.rrd"))
    chunks = rec.stream().filter(content="/convergence/max_displacement_change", is_static=False).to_chunks()
    pairs = []
    for c in chunks:
        b = c.to_record_batch()
        pairs += list(zip(b.column("step").to_pylist(), pc.list_flatten(b.column("Scalars:scalars")).to_pylist()))
    pairs.sort()
    np.testing.assert_allclose([v for _, v in pairs], mc, rtol=1e-12)
    for path in ("/image/preoperative", "/image/membership/tumour", "/image/displacement_magnitude", "/image/warped", "/model/nodes", "/model/displacement"):
        assert rec.stream().filter(content=path).to_chunks(), path
    # the default view's curves: log10 of the same values, and the tolerance as a line over the whole run
    logged = _series(rec, "/convergence/log10/max_displacement_change")
    np.testing.assert_allclose([v for _, v in logged if np.isfinite(v)], np.log10(mc[mc > 0]), rtol=1e-12)
    tol = _series(rec, "/convergence/log10/tolerance")
    assert tol[0][0] == 0 and tol[-1][0] == len(mc) - 1 and np.allclose([v for _, v in tol], np.log10(0.02))
    # the end-of-run images are static: a viewer that opens the recording at step 0 shows them
    for path in ("/image/displacement_magnitude", "/image/warped"):
        assert rec.stream().filter(content=path, is_static=True).to_chunks(), path
    # the 2D model is drawn anterior up, as the image views are: its points are world mm, and a static mirror
    # y -> -y on the entity turns them over on rerun's 2D canvas (whose +y points down)
    last = rec.stream().filter(content="/model/nodes", is_static=False).to_chunks()[-1].to_record_batch()
    shown = np.array(pc.list_flatten(last.column("Points2D:positions")).to_pylist()[-N:])
    with h5py.File(out / "result.h5") as f:
        np.testing.assert_allclose(shown, f["nodes/position"][()], rtol=1e-6)
    mirror = rec.stream().filter(content="/model/nodes", is_static=True).to_chunks()[0].to_record_batch()
    m = np.array(pc.list_flatten(mirror.column("Transform3D:mat3x3")).to_pylist()).reshape(3, 3)
    np.testing.assert_array_equal(np.diag(m), [1.0, -1.0, 1.0])


def _series(rec, entity):
    import pyarrow.compute as pc

    pairs = []
    for c in rec.stream().filter(content=entity, is_static=False).to_chunks():
        b = c.to_record_batch()
        pairs += list(zip(b.column("step").to_pylist(), pc.list_flatten(b.column("Scalars:scalars")).to_pylist()))
    return sorted(pairs)


def test_the_default_blueprint_has_a_view_per_membership_class():
    from fuzzy_mtled.app.recording import blueprint

    names = []
    stack = [blueprint("", 2, ("parenchyma", "ventricles", "tumour")).root_container]
    while stack:
        c = stack.pop()
        names.append(str(getattr(c, "origin", "")))
        stack += list(getattr(c, "contents", []) or [])
    for cls in ("parenchyma", "ventricles", "tumour"):
        assert f"/image/membership/{cls}" in names, names
    assert "/convergence/log10" in names


def test_warp_of_a_translation_reproduces_the_shifted_image():
    x, y = np.meshgrid(np.arange(40.0), np.arange(30.0), indexing="ij")
    img = np.exp(-((x - 18) ** 2 + (y - 14) ** 2) / 30.0)
    spacing = np.array([0.5, 0.5])
    t = np.array([1.5, -1.0])  # mm = 3 and -2 voxels
    field = np.broadcast_to(t, img.shape + (2,))
    warped = warp_image(img, spacing, field)
    expected = np.exp(-((x - 21) ** 2 + (y - 12) ** 2) / 30.0)
    np.testing.assert_allclose(warped[5:-5, 5:-5], expected[5:-5, 5:-5], atol=1e-12)


def test_the_pull_back_of_a_linear_deformation_is_its_inverse():
    """u(X) = A X (mm, a 6 % stretch and shear about the grid's corner): trilinear sampling of a linear field is
    exact, so the pull-back at x is X - x with X = (I + A)^-1 x wherever X lies in the grid. Voxels near the corner move little and stop after a
    few iterations, those far away take more; each stops within its tolerance of the fixed point (measured error
    1e-5 voxel at most)."""
    from fuzzy_mtled.preprocessing.fields import PULLBACK_TOL, pullback_field

    spacing = np.array([0.5, 0.8])
    A = np.array([[0.06, 0.02], [-0.03, 0.05]])
    X = np.stack(np.meshgrid(np.arange(40.0), np.arange(30.0), indexing="ij"), axis=-1) * spacing  # mm
    field = X @ A.T
    back = pullback_field(spacing, field)
    ref = X @ np.linalg.inv(np.eye(2) + A).T  # mm
    inside = np.all((ref >= 0.0) & (ref <= (np.array([39.0, 29.0]) * spacing)), axis=-1)  # no clamping at the border
    assert inside.mean() > 0.9
    np.testing.assert_allclose(back[inside], (ref - X)[inside], rtol=0, atol=PULLBACK_TOL * float(spacing.min()))


def test_set_values_are_parsed_as_toml():
    from fuzzy_mtled.app.case import parse_value

    assert parse_value("3") == 3 and parse_value("0.5") == 0.5 and parse_value("true") is True
    assert parse_value("[1, 2]") == [1, 2] and parse_value("\"f32\"") == "f32" and parse_value("f32") == "f32"


@pytest.mark.slow
def test_sweep_writes_one_row_per_combination(tiny, tmp_path):
    import csv

    out = tmp_path / "sweep"
    p = mtled("sweep", str(tiny / "case.toml"), "--vary", "materials.tumour.E=3000,12000", "--set", "solver.tolerance=0.05",
              "--out", str(out), "--quiet")
    assert p.returncode == 0, p.stderr
    rows = list(csv.DictReader(open(out / "sweep.csv")))
    assert [float(r["materials.tumour.E"]) for r in rows] == [3000.0, 12000.0]
    assert float(rows[0]["peak_difference_mm"]) == 0.0
    # displacement loading: a 4x stiffer tumour changes the field by far less than the 3 mm load
    assert 0.0 < float(rows[1]["peak_difference_mm"]) < 1.0
    assert all(r["converged"] == "True" for r in rows)
    assert (out / "recording.rrd").exists()


@pytest.mark.slow
def test_3d_run_writes_nifti_in_the_input_space(tmp_path, taichi_f64, capsys):
    """A small 3D ellipsoid brain (2 mm voxels, shifted origin): converges, the approximated peak equals the
    enforced one, and the NIfTI outputs carry the input affine and the same field as result.h5; the default cell
    size (5/8 of the node spacing in 3D) needs no warning. A cell of 3/4 of the node spacing (~2.2 points per
    node, enough in 2D but not in 3D) is refused with exit 2 before any work."""
    import nibabel as nib

    from fuzzy_mtled.app.cli import main

    n, affine = ellipsoid_case(tmp_path)
    out = tmp_path / "out"
    assert main(["run", str(tmp_path / "case.toml"), "--out", str(out), "--quiet"]) == 0
    assert capsys.readouterr().err.strip() == ""
    assert main(["run", str(tmp_path / "case.toml"), "--out", str(tmp_path / "coarse"), "--quiet",
                 "--set", "discretisation.cell_size=3.0"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and "fewer than 3.0 in 3D" in err[0], err
    assert not (tmp_path / "coarse" / "result.h5").exists()
    disp = nib.load(str(out / "displacement.nii.gz"))
    warped = nib.load(str(out / "warped.nii.gz"))
    np.testing.assert_allclose(disp.affine, affine)
    np.testing.assert_allclose(warped.affine, affine)
    assert disp.shape == n + (3,) and warped.shape == n
    with h5py.File(out / "result.h5") as f:
        field = f["field/displacement"][()]
        u = f["nodes/displacement"][()]
        loaded = f["nodes/loaded"][()]
    np.testing.assert_allclose(np.asarray(disp.dataobj), np.nan_to_num(field).astype(np.float32))
    # approximated = enforced at the peak loaded node (at the rim the last contact sweep moves the loaded nodes
    # that support held faces slightly); the craniotomy's centre is the boundary-face centre nearest the given
    # one, so the peak enforced displacement is the depth up to the profile at that face's nearest node
    from fuzzy_mtled.app.case import load_case
    from fuzzy_mtled.app.pipeline import prepare

    case, _ = load_case(str(tmp_path / "case.toml"))
    enforced = prepare(case, None).model.loading.prescribed[loaded]
    k = np.argmax(np.linalg.norm(enforced, axis=1))
    np.testing.assert_allclose(u[loaded][k], enforced[k], rtol=0, atol=1e-5)  # mm (measured 1.6e-6 mm)
    assert 0.9 * 2.0 < np.linalg.norm(enforced[k]) <= 2.0  # 1.87 mm measured: no node on the centre
    assert np.nanmax(np.linalg.norm(field, axis=-1)) <= 2.0 * 1.05


@pytest.mark.slow
def test_float32_agrees_with_float64_within_1e_3_of_the_peak(tmp_path):
    """The demo case in float32 (forces in float32, state in float64) against float64, both at the default
    tolerance: the approximated nodal displacements differ by <= 1e-3 of the peak."""
    from fuzzy_mtled.app.cli import demo_case_path

    disp = {}
    for fp in ("f64", "f32"):
        out = tmp_path / fp
        r = mtled("run", demo_case_path(), "--out", str(out), "--quiet", "--set", f'solver.precision="{fp}"')
        assert r.returncode == 0, r.stderr
        with h5py.File(out / "result.h5") as h:
            assert h.attrs["converged"]
            disp[fp] = h["/nodes/displacement"][()]
    peak = np.linalg.norm(disp["f64"], axis=1).max()
    diff = np.linalg.norm(disp["f32"] - disp["f64"], axis=1).max()
    assert peak > 5.0 and diff <= 1e-3 * peak, (diff, peak)


def test_runs_of_one_layout_share_a_solver_and_others_free_it(taichi_f64):
    """app/run.py's solver_for (sweeps, verify's studies): a model of the same layout (another modulus) runs on the
    last run's solver, no compilation; another layout gets a new solver and the old one's fields are freed."""
    from fuzzy_mtled.app.run import solver_for
    from fuzzy_mtled.taichi_kernels.system import build_system
    from tests.models import block_model

    soft, stiff = (build_system(block_model(shape=(12, 8, 0), E=E)) for E in (3000.0, 9000.0))
    first = solver_for(soft, 50, "f64")
    assert solver_for(stiff, 50, "f64") is first and first.sys is stiff
    other = solver_for(build_system(block_model(shape=(12, 8, 0), node_spacing=3.0)), 50, "f64")
    assert other is not first and first._tree is None  # closed
    assert solver_for(soft, 60, "f64") is not other  # max_steps sizes the history: a new solver


def test_progress_in_a_log_is_a_line_every_few_seconds(capsys, monkeypatch):
    """stderr not a terminal (a log, a batch job): a line per LOG_SECONDS with the step and both estimates."""
    from fuzzy_mtled.app.run import _Progress

    monkeypatch.setattr(_Progress, "LOG_SECONDS", 0.0)
    bar = _Progress(20000, True)
    bar.update(1200, 0.0123, 0.009)
    bar.close()
    quiet = _Progress(20000, False)
    quiet.update(1300, 0.01)
    quiet.close()
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("relaxing: step 1200 of at most 20000, eq. 9 0.0123 mm, windowed 0.009 mm"), lines


def test_version_is_the_distribution_s(capsys):
    from importlib.metadata import version

    from fuzzy_mtled.app.cli import main

    with pytest.raises(SystemExit) as e:
        main(["--version"])
    assert e.value.code == 0 and capsys.readouterr().out.strip() == f"mtled {version('fuzzy-mtled')}"


def test_the_embedded_cases_resolve_from_the_package():
    """`mtled demo` and `mtled demo --3d` read their case files and images from the installed package's data."""
    from fuzzy_mtled.app.case import load_case
    from fuzzy_mtled.app.cli import demo_case_path

    for three_d in (False, True):
        case, _ = load_case(demo_case_path(three_d))
        assert os.path.isfile(case["image"]["path"]) and os.path.dirname(case["image"]["path"]) == os.path.dirname(demo_case_path(three_d))
        staged, _ = load_case(demo_case_path(three_d, stages=True))  # `mtled demo --stages`: the same case in stages
        assert [s["name"] for s in staged["stage"]] == ["craniotomy", "resection", "retraction"]
        assert staged["loading"] == case["loading"] and staged["image"] == case["image"]
    assert load_case(demo_case_path(True))[0]["discretisation"]["node_spacing"] == 4.0


def test_the_discretisation_defaults_follow_the_dimension_unless_given():
    """node_spacing, cell_size and refine_band absent from a case stay absent from the resolved case: the model
    builder gives them by dimension (1.5 mm nodes in 2D, 3 mm in 3D; cells 2/3 and 5/8 of that; the band the coarse
    supports' radius). Given, they are kept."""
    from fuzzy_mtled.app.case import load_case
    from fuzzy_mtled.app.cli import demo_case_path
    from fuzzy_mtled.preprocessing.model import default_cell_size, default_node_spacing, default_refine_band

    dis = load_case(demo_case_path(False), ["discretisation.dilatation=1.8"])[0]["discretisation"]
    assert not {"cell_size", "refine_band"} & set(dis)
    assert (default_node_spacing(2), default_node_spacing(3)) == (1.5, 3.0)
    assert default_cell_size(2, 1.5) == pytest.approx(1.0) and default_cell_size(3, 4.0) == pytest.approx(2.5)
    assert default_refine_band(2.5, 1.8) == pytest.approx(4.5, rel=1e-12)
    assert load_case(demo_case_path(False), ["discretisation.refine_band=7.0"])[0]["discretisation"]["refine_band"] == 7.0


def _ellipsoid(folder, las: bool):
    """The small 3D brain of the 3D test (24 x 22 x 20 voxels of 2 mm), stored RAS or LAS (x flipped, as scanners
    often write it): the same image in world space. Returns the case path and the affine."""
    import nibabel as nib

    n = (24, 22, 20)
    x, y, z = np.meshgrid(*[(np.arange(k) - (k - 1) / 2) / k for k in n], indexing="ij")
    inside = (x / 0.45) ** 2 + (y / 0.42) ** 2 + (z / 0.4) ** 2 <= 1
    img = np.where(inside, np.where((x / 0.1) ** 2 + (y / 0.2) ** 2 + (z / 0.15) ** 2 <= 1, 0.1, 0.5), 0.0)
    img = img + 0.01 * np.random.default_rng(2).standard_normal(n) * inside
    affine = np.diag([2.0, 2.0, 2.0, 1.0])
    affine[:3, 3] = [-23.0, -21.0, -19.0]
    if las:  # voxel i holds what the RAS file holds at n - 1 - i; the affine maps it to the same world point
        img = img[::-1]
        affine = affine @ np.array([[-1.0, 0, 0, n[0] - 1], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
    folder.mkdir()
    nib.save(nib.Nifti1Image(img.astype(np.float32), affine), str(folder / "vol.nii.gz"))
    (folder / "case.toml").write_text(CASE3D.format(cx=23.0, cy=0.0, cz=0.0))
    return folder / "case.toml", affine


@pytest.mark.slow
def test_outputs_keep_the_input_s_voxel_order_and_affine(tmp_path, taichi_f64):
    """An LAS input gives LAS outputs: displacement.nii.gz, warped.nii.gz and result.h5's /field carry the input's
    affine and its voxel order, and hold the RAS input's results mirrored back, voxel for voxel (the model, in
    world space, is the same)."""
    import nibabel as nib

    from fuzzy_mtled.app.cli import main

    out = {}
    for las in (False, True):
        case, affine = _ellipsoid(tmp_path / ("las" if las else "ras"), las)
        o = case.parent / "out"
        assert main(["run", str(case), "--out", str(o), "--quiet"]) == 0
        disp, warped = nib.load(str(o / "displacement.nii.gz")), nib.load(str(o / "warped.nii.gz"))
        np.testing.assert_allclose(disp.affine, affine)
        np.testing.assert_allclose(warped.affine, affine)
        with h5py.File(o / "result.h5") as f:
            field = f["field/displacement"][()]
            np.testing.assert_allclose(f["field"].attrs["affine"], affine)
            assert f["field"].attrs["axes"] == ("LAS" if las else "RAS")
            membership = f["classification/membership"][()]
        np.testing.assert_array_equal(np.asarray(disp.dataobj), np.nan_to_num(field).astype(np.float32))
        out[las] = field, np.asarray(warped.dataobj), membership
    f_ras, w_ras, m_ras = out[False]
    f_las, w_las, m_las = out[True]
    np.testing.assert_allclose(f_las, f_ras[::-1], rtol=0, atol=1e-9)  # mm, world vectors: only the voxels moved
    np.testing.assert_allclose(w_las, w_ras[::-1], rtol=0, atol=1e-5)
    np.testing.assert_allclose(m_las, m_ras[:, ::-1], rtol=0, atol=1e-9)


def test_the_itk_transform_resamples_the_preoperative_image_to_warped(tmp_path, taichi_f64):
    """transform_itk.nii.gz read by SimpleITK as a DisplacementFieldTransform: resampling the preoperative image
    with it gives warped.nii.gz, and it takes a node's predicted position back to the node (an LAS input, so the
    axis order, the affine and the RAS -> LPS sign flip all count)."""
    sitk = pytest.importorskip("SimpleITK")
    import nibabel as nib

    from fuzzy_mtled.app.cli import main

    case, affine = _ellipsoid(tmp_path / "las", True)
    out = case.parent / "out"
    assert main(["run", str(case), "--out", str(out), "--quiet"]) == 0
    field = sitk.ReadImage(str(out / "transform_itk.nii.gz"), sitk.sitkVectorFloat64)
    assert field.GetDimension() == 3 and field.GetNumberOfComponentsPerPixel() == 3
    transform = sitk.DisplacementFieldTransform(field)
    pre = sitk.ReadImage(str(case.parent / "vol.nii.gz"), sitk.sitkFloat64)
    resampled = sitk.GetArrayFromImage(sitk.Resample(pre, pre, transform, sitk.sitkLinear, 0.0)).transpose(2, 1, 0)
    warped = np.asarray(nib.load(str(out / "warped.nii.gz")).dataobj, dtype=np.float64)
    inner = (slice(1, -1),) * 3  # the image's outer voxels: ITK's default value against our nearest-voxel edge
    np.testing.assert_allclose(resampled[inner], warped[inner], rtol=0, atol=1e-4)  # intensities 0-0.5
    with h5py.File(out / "result.h5") as f:
        X, u = f["nodes/position"][()], f["nodes/displacement"][()]
        surface = f["nodes/loaded"][()] | f["nodes/contact"][()]
    lps = np.array([-1.0, -1.0, 1.0])
    # interior nodes moved by more than half a millimetre (at the surface the voxel field is extended outward
    # from the mask by nearest values, and a 2 mm grid resolves the craniotomy's rim coarsely)
    moved = (np.linalg.norm(u, axis=1) > 0.5) & ~surface
    assert moved.sum() >= 5
    back = np.array([transform.TransformPoint(tuple(p)) for p in (X[moved] + u[moved]) * lps]) * lps
    err = np.linalg.norm(back - X[moved], axis=1)
    # mm, for displacements up to ~2.2 mm: the pull-back sampled at 2 mm voxel centres and interpolated
    # (measured 0.036 median, 0.11 max)
    assert np.median(err) <= 0.05 and err.max() <= 0.15, (np.median(err), err.max())
    ras = np.array([transform.TransformPoint(tuple(p)) for p in X[moved] + u[moved]])  # the points taken as LPS
    # read as LPS without the sign flip, the same points land 18x farther off (measured): the test tells them apart
    assert np.median(np.linalg.norm(ras - X[moved], axis=1)) > 5 * np.median(err)


@pytest.mark.slow
def test_a_2d_nifti_case_gets_nifti_outputs_and_a_2d_itk_transform(tmp_path):
    """A 2D case stored as a one-slice NIfTI (LAS: x flipped) gets displacement.nii.gz, warped.nii.gz and
    transform_itk.nii.gz with the input's affine and voxel order; ITK reads the transform as 2D, and resampling
    the image's slice with it gives warped.nii.gz."""
    sitk = pytest.importorskip("SimpleITK")
    import nibabel as nib

    from tests.phantoms import brain_phantom
    from tests.runner import CASE

    img, _, _ = brain_phantom(shape=(70, 56))
    affine = np.array([[-1.0, 0, 0, 69.0], [0, 1, 0, 0], [0, 0, 1, 5.0], [0, 0, 0, 1]])  # world x = 69 - i
    nib.save(nib.Nifti1Image(img[::-1, :, None].astype(np.float32), affine), str(tmp_path / "slice.nii.gz"))
    (tmp_path / "case.toml").write_text(CASE.replace('path = "img.npy"\nspacing = [1.0, 1.0]', 'path = "slice.nii.gz"'))
    out = tmp_path / "out"
    p = mtled("run", str(tmp_path / "case.toml"), "--out", str(out), "--quiet", "--set", "solver.tolerance=0.02")
    assert p.returncode == 0, p.stderr
    disp, warped = nib.load(str(out / "displacement.nii.gz")), nib.load(str(out / "warped.nii.gz"))
    assert disp.shape == (70, 56, 1, 2) and warped.shape == (70, 56, 1)
    for f in (disp, warped, nib.load(str(out / "transform_itk.nii.gz"))):
        np.testing.assert_allclose(f.affine, affine)
    with h5py.File(out / "result.h5") as f:
        field = f["field/displacement"][()]
    np.testing.assert_allclose(np.asarray(disp.dataobj)[:, :, 0], np.nan_to_num(field).astype(np.float32))
    field_itk = sitk.ReadImage(str(out / "transform_itk.nii.gz"), sitk.sitkVectorFloat64)
    assert field_itk.GetDimension() == 2 and field_itk.GetNumberOfComponentsPerPixel() == 2
    pre = sitk.ReadImage(str(tmp_path / "slice.nii.gz"), sitk.sitkFloat64)[:, :, 0]
    resampled = sitk.GetArrayFromImage(sitk.Resample(pre, pre, sitk.DisplacementFieldTransform(field_itk), sitk.sitkLinear, 0.0)).T
    w = np.asarray(warped.dataobj, np.float64)[:, :, 0]
    np.testing.assert_allclose(resampled[1:-1, 1:-1], w[1:-1, 1:-1], rtol=0, atol=1e-4)  # intensities 0-1
    assert np.abs(w - img[::-1]).max() > 0.1  # the image did move


def test_warp_carries_images_labels_and_points_into_the_predicted_configuration(tmp_path, taichi_f64, capsys):
    """`mtled warp` on a 3D run (an LAS input): the preoperative image comes out as warped.nii.gz; a label map
    keeps its values and dtype; node positions move to where the run moved them."""
    import nibabel as nib

    from fuzzy_mtled.app.cli import main

    case, affine = _ellipsoid(tmp_path / "las", True)
    run = case.parent / "out"
    assert main(["run", str(case), "--out", str(run), "--quiet"]) == 0
    assert main(["warp", str(run), str(case.parent / "vol.nii.gz"), "--out", str(tmp_path / "w.nii.gz")]) == 0
    ours = np.asarray(nib.load(str(tmp_path / "w.nii.gz")).dataobj, dtype=np.float64)
    warped = np.asarray(nib.load(str(run / "warped.nii.gz")).dataobj, dtype=np.float64)
    np.testing.assert_allclose(ours, warped, rtol=0, atol=1e-5)
    vol = np.asarray(nib.load(str(case.parent / "vol.nii.gz")).dataobj)
    labels = (vol > 0.3).astype(np.int16) + 2 * (vol > 0.05) * (vol < 0.3)  # 0 outside, 1 parenchyma, 2 ventricles
    nib.save(nib.Nifti1Image(labels.astype(np.int16), affine), str(tmp_path / "labels.nii.gz"))
    assert main(["warp", str(run), str(tmp_path / "labels.nii.gz"), "--out", str(tmp_path / "wl.nii.gz"), "--labels"]) == 0
    wl = nib.load(str(tmp_path / "wl.nii.gz"))
    assert wl.get_data_dtype() == np.int16 and set(np.unique(np.asarray(wl.dataobj))) <= {0, 1, 2}
    np.testing.assert_allclose(wl.affine, affine)
    assert 0 < (np.asarray(wl.dataobj) != labels).sum() < 0.2 * labels.size  # moved near the craniotomy only
    with h5py.File(run / "result.h5") as f:
        X, u = f["nodes/position"][()], f["nodes/displacement"][()]
        surface = f["nodes/loaded"][()] | f["nodes/contact"][()]
    inner = ~surface
    with open(tmp_path / "pts.csv", "w") as fh:
        fh.write("name,x,y,z\n" + "".join(f"n{i},{a},{b},{c}\n" for i, (a, b, c) in enumerate(X[inner])))
    assert main(["warp", str(run), "--points", str(tmp_path / "pts.csv"), "--out", str(tmp_path / "moved.csv")]) == 0
    moved = np.loadtxt(tmp_path / "moved.csv", delimiter=",", skiprows=1, usecols=(1, 2, 3))
    err = np.linalg.norm(moved - (X[inner] + u[inner]), axis=1)
    assert np.median(err) <= 0.02 and err.max() <= 0.15, (np.median(err), err.max())  # the voxel field interpolated
    capsys.readouterr()
    assert main(["warp", str(run), "--out", str(tmp_path / "x.csv")]) == 2
    assert "give an IMAGE or --points" in capsys.readouterr().err


def test_view_without_a_display_says_what_to_do(tmp_path, capsys, monkeypatch):
    from fuzzy_mtled.app.cli import main

    (tmp_path / "r.rrd").write_bytes(b"")
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setattr("sys.platform", "linux")
    assert main(["view", str(tmp_path / "r.rrd")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no display" in err[0] and f"mtled view {tmp_path / 'r.rrd'} --web" in err[0], err


@pytest.mark.slow
def test_model_vtu_holds_the_nodes_and_integration_points(tiny, tmp_path):
    """model.vtu read back with meshio: every node with its approximated displacement and flags, every
    integration point with E, nu, J and its memberships, as in result.h5."""
    import meshio

    out = tmp_path / "out"
    p = mtled("run", str(tiny / "case.toml"), "--out", str(out), "--quiet", "--set", "solver.tolerance=0.05")
    assert p.returncode == 0, p.stderr
    mesh = meshio.read(out / "model.vtu")
    with h5py.File(out / "result.h5") as f:
        X, u, loaded = f["nodes/position"][()], f["nodes/displacement"][()], f["nodes/loaded"][()]
        xq, E = f["integration/position"][()], f["integration/E"][()]
    N, Q = len(X), len(xq)
    kind = mesh.point_data["kind"]
    assert (kind == 0).sum() == N and (kind == 1).sum() == Q
    np.testing.assert_allclose(mesh.points[:N, :2], X)
    np.testing.assert_allclose(mesh.points[N:, :2], xq)
    np.testing.assert_allclose(mesh.points[:, 2], 0.0)  # 2D: z = 0
    np.testing.assert_allclose(mesh.point_data["displacement"][:N, :2], u)
    np.testing.assert_array_equal(mesh.point_data["loaded"][:N] == 1, loaded)
    np.testing.assert_allclose(mesh.point_data["E"][N:], E)
    J = mesh.point_data["J"][N:]
    assert np.all(J > 0) and abs(np.median(J) - 1.0) < 0.02  # nearly incompressible parenchyma (soft ventricles shrink)
    m = [mesh.point_data[f"membership_{c}"][N:] for c in ("parenchyma", "ventricles", "tumour")]
    np.testing.assert_allclose(np.sum(m, axis=0), 1.0, atol=1e-9)
    assert np.isnan(mesh.point_data["E"][:N]).all() and np.isnan(mesh.point_data["displacement"][N:]).all()


@pytest.mark.slow
def test_a_run_streams_live_to_a_viewer_and_still_writes_its_recording(tiny, tmp_path):
    """`mtled run --connect URL`: a rerun server (here `rerun --save`, which writes what it receives) gets the
    convergence curves while the run solves, and the run's own recording.rrd is written as without it. With
    nothing listening the run is refused before any work."""
    import signal
    import subprocess

    import rerun as rr

    from tests.runner import mtled_env

    port = free_port()
    got = tmp_path / "received.rrd"
    from fuzzy_mtled.app.cli import _rerun_cli

    server = subprocess.Popen(_rerun_cli() + ["--port", str(port), "--save", str(got)],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=mtled_env())
    try:
        assert wait_listening(port, server), "the rerun server did not start"
        out = tmp_path / "live"
        p = mtled("run", str(tiny / "case.toml"), "--out", str(out), "--quiet", "--set", "solver.tolerance=0.05",
                  "--connect", f"rerun+http://127.0.0.1:{port}/proxy")
        assert p.returncode == 0, p.stderr
    finally:
        stop(server, signal.SIGINT)
    steps = {}
    for path in (got, out / "recording.rrd"):
        mc = _series(rr.chunk.RrdReader(str(path)), "/convergence/max_displacement_change")
        steps[path.name] = [s for s, _ in mc]
    with h5py.File(out / "result.h5") as f:
        n = int(f.attrs["steps"])
    assert steps["recording.rrd"] == list(range(n)) and steps["received.rrd"] == list(range(n))
    p = mtled("run", str(tiny / "case.toml"), "--out", str(tmp_path / "nobody"), "--connect", f"rerun+http://127.0.0.1:{free_port()}/proxy")
    err = p.stderr.strip().splitlines()
    assert p.returncode == 2 and len(err) == 1 and "no viewer listening" in err[0], p.stderr
    assert not (tmp_path / "nobody").exists()


@pytest.mark.slow
def test_view_web_serves_the_recording_on_loopback(tiny, tmp_path):
    """`mtled view FILE --web --port P`: prints the viewer's address on 127.0.0.1 and serves the web viewer there."""
    import signal
    import subprocess
    import sys
    import urllib.request

    from tests.runner import mtled_env

    rec = tiny / "out" / "recording.rrd"
    if not rec.exists():
        assert mtled("run", str(tiny / "case.toml"), "--out", str(tiny / "out"), "--quiet").returncode == 0
    port = free_port()
    p = subprocess.Popen([sys.executable, "-m", "fuzzy_mtled.app", "view", str(rec), "--web", "--port", str(port)],
                         stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, env=mtled_env())
    try:
        line = p.stdout.readline()
        assert f"http://127.0.0.1:{port}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{port + 1}%2Fproxy" in line, line
        assert wait_listening(port, p)
        page = urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=10).read().decode()
        assert "rerun" in page.lower()
    finally:
        stop(p, signal.SIGTERM)  # as a service manager stops it: the server goes with it
    assert p.returncode == 0
    import socket
    import time

    deadline = time.time() + 10
    while time.time() < deadline:  # the server's port is free again: nothing left running
        try:
            socket.create_connection(("127.0.0.1", port), timeout=1).close()
            time.sleep(0.2)
        except OSError:
            break
    else:
        raise AssertionError(f"something still serves on port {port} after mtled view ended")
