"""`mtled verify`: the FE reference on its own (mesh conformity, consistent tangent, patch test) and a
CI-sized verification (one case, the coarsest FE mesh) against the measured level and the paper's bar."""
import csv
import os

import numpy as np
import pytest

pytest.importorskip("skfem")

from fuzzy_mtled.app.verification.fe import FEModel, SplineField, conforming_mesh, neo_hookean_energy, neo_hookean_stress_tangent  # noqa: E402


def _blobs(seed=0, n=40):
    rng = np.random.default_rng(seed)
    x, y = np.indices((n, n)) - n / 2 + 0.5
    labels = np.where(x**2 + y**2 < (0.42 * n) ** 2, 1, 0)
    for k in (2, 3):
        c = rng.uniform(-n / 5, n / 5, 2)
        labels[(labels > 0) & ((x - c[0]) ** 2 + (y - c[1]) ** 2 < (n / 9) ** 2)] = k
    return labels


@pytest.mark.parametrize("h_max", [2.0, 8.0])
def test_conforming_mesh_follows_every_label_interface(h_max):
    labels = _blobs()
    spacing, origin = np.array([1.0, 1.0]), np.array([-19.5, -19.5])
    mesh = conforming_mesh(labels, spacing, origin, h_max)
    p = mesh.points[mesh.triangles]  # (m, 3, 2)
    area2 = (p[:, 1, 0] - p[:, 0, 0]) * (p[:, 2, 1] - p[:, 0, 1]) - (p[:, 2, 0] - p[:, 0, 0]) * (p[:, 1, 1] - p[:, 0, 1])
    assert np.all(area2 > 0)  # counter-clockwise, none degenerate
    np.testing.assert_allclose(area2.sum() / 2, (labels > 0).sum(), rtol=0, atol=1e-9)
    # every triangle lies in one tissue: points spread over its interior all see its label
    rng = np.random.default_rng(1)
    for _ in range(5):
        b = rng.dirichlet([1, 1, 1], len(p))
        x = np.einsum("mk,mkd->md", b, p)
        idx = np.floor((x - origin) / spacing + 0.5).astype(int)
        np.testing.assert_array_equal(labels[idx[:, 0], idx[:, 1]], mesh.label)
    if h_max > 2:  # the interior is coarser than the interfaces
        assert len(mesh.triangles) < 0.8 * 2 * (labels > 0).sum()


def _two_tissue_anatomy():
    """An ellipse (the outline) holding a smaller ellipse (a ventricle) and a disc (a tumour)."""
    from fuzzy_mtled.app.verification.geometry import Anatomy, resample_closed

    a = np.linspace(0, 2 * np.pi, 2000, endpoint=False)
    outline = resample_closed(np.stack([30 * np.cos(a), 22 * np.sin(a)], 1), 0.5)
    ventricle = resample_closed(np.stack([-8 + 6 * np.cos(a), 3 * np.sin(a)], 1), 0.5)
    return Anatomy(brain=outline, ventricles=(ventricle,), tumour_centre=np.array([12.0, 4.0]), tumour_radius=5.0)


@pytest.mark.parametrize("h_max, h_curve", [(8.0, 1.0), (4.0, 0.25)])
def test_curve_mesh_follows_every_true_curve(h_max, h_curve):
    """Every triangle lies in one tissue, and the triangles of each tissue fill its curve's polygon exactly."""
    from fuzzy_mtled.app.verification.geometry import chords, curve_mesh, polygon_area

    true = _two_tissue_anatomy()
    mesh = curve_mesh(true, h_max, h_curve)
    p = mesh.points[mesh.triangles]
    area2 = (p[:, 1, 0] - p[:, 0, 0]) * (p[:, 2, 1] - p[:, 0, 1]) - (p[:, 2, 0] - p[:, 0, 0]) * (p[:, 1, 1] - p[:, 0, 1])
    assert np.all(area2 > 0)
    area = np.bincount(mesh.label, weights=area2 / 2, minlength=4)
    outline, ventricle, tumour = (polygon_area(chords(c, h_curve)) for c in true.curves())
    np.testing.assert_allclose(area[1:].sum(), outline, rtol=1e-12)
    np.testing.assert_allclose([area[2], area[3]], [ventricle, tumour], rtol=1e-12)
    rng = np.random.default_rng(0)
    for _ in range(3):  # points spread over each triangle see its label (the true curves, between chords: not tested)
        x = np.einsum("mk,mkd->md", rng.dirichlet([1, 1, 1], len(p)), p)
        far = np.min([np.min(np.linalg.norm(x[:, None] - c[None, ::4], axis=2), axis=1) for c in true.curves()], axis=0) > 1.0
        np.testing.assert_array_equal(true.labels_at(x[far]), mesh.label[far])
    # the chords along the curves: h_curve long (about), the interior coarser
    edge = np.linalg.norm(p[:, 1] - p[:, 0], axis=1)
    assert edge.max() > 2 * h_curve


def test_true_skull_is_the_signed_distance_to_the_outline():
    """The skull's spline of the outline's signed distance: zero on the outline, -r/+r a distance r in/out along
    the normal, with a unit gradient normal to the outline (an ellipse, its normal known in closed form)."""
    from fuzzy_mtled.app.verification.fe import SplineField

    true = _two_tissue_anatomy()
    skull = SplineField(*true.skull_grid())
    a = np.linspace(0.1, 2 * np.pi, 37)
    x = np.stack([30 * np.cos(a), 22 * np.sin(a)], 1)
    n = np.stack([np.cos(a) / 30, np.sin(a) / 22], 1)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    for r in (0.0, -1.0, 1.5):
        g, grad, _ = skull.evaluate(x + r * n)
        np.testing.assert_allclose(g, r, atol=2e-3)  # the 0.5 mm chords' sagitta is < 1.1e-3 mm here
        np.testing.assert_allclose(grad, n, atol=1e-2)


def test_fe_interpolation_takes_points_just_outside_a_chord_to_the_boundary():
    """Points on a curved outline lie a chord's sagitta outside the mesh of its chords: they take the value at
    the nearest boundary point (a linear field is reproduced there); points inside are untouched."""
    from fuzzy_mtled.app.verification.fe import FEModel, SplineField
    from fuzzy_mtled.app.verification.geometry import curve_mesh

    true = _two_tissue_anatomy()
    mesh = curve_mesh(true, 8.0, 2.0)
    far = SplineField(np.full((20, 20), -100.0), [-60.0, -60.0], [8.0, 8.0])
    fem = FEModel(mesh, [0.0, 3000.0, 10.0, 6000.0], [0.3, 0.49, 0.1, 0.49], far, lambda x: np.zeros(len(x), bool), lambda x: 0 * x, order=1)
    a = np.linspace(0.05, 2 * np.pi, 200)
    on = np.stack([30 * np.cos(a), 22 * np.sin(a)], 1)
    moved_to, moved = fem.inside(on)
    assert moved.mean() > 0.5 and np.linalg.norm(moved_to - on, axis=1).max() < 0.05
    inner = 0.9 * on
    np.testing.assert_array_equal(fem.inside(inner)[0], inner)

    class Linear:
        displacement = fem.X @ np.array([[0.01, 0.02], [-0.03, 0.005]]).T

    np.testing.assert_allclose(fem.interpolate(Linear, on), moved_to @ np.array([[0.01, 0.02], [-0.03, 0.005]]).T, atol=1e-12)


def test_fe_stress_and_tangent_are_the_derivatives_of_the_energy():
    rng = np.random.default_rng(0)
    F = np.eye(2)[:, :, None] + 0.2 * rng.standard_normal((2, 2, 7))
    mu, kappa = np.full(7, 1006.7), np.full(7, 5.0e4)
    P, A = neo_hookean_stress_tangent(F, mu, kappa)
    h = 1e-6
    for k in range(2):
        for l in range(2):
            dF = np.zeros_like(F)
            dF[k, l] = h
            dW = (neo_hookean_energy(F + dF, mu, kappa) - neo_hookean_energy(F - dF, mu, kappa)) / (2 * h)
            dP = (neo_hookean_stress_tangent(F + dF, mu, kappa)[0] - neo_hookean_stress_tangent(F - dF, mu, kappa)[0]) / (2 * h)
            np.testing.assert_allclose(dW, P[k, l], rtol=1e-7, atol=1e-6)
            np.testing.assert_allclose(dP, A[:, :, k, l], rtol=1e-6, atol=1e-3)


def test_fe_patch_test_reproduces_a_homogeneous_finite_deformation():
    """Boundary displaced by (F - I) X with F = [[1.02, 0.03], [0, 0.95]], skull out of reach: the P2
    solution is that affine field everywhere, and the strain energy is W(F) x area."""
    labels = np.zeros((14, 10), int)
    labels[2:12, 2:8] = 1
    F = np.array([[1.02, 0.03], [0.0, 0.95]])
    far = SplineField(np.full((20, 20), -100.0), [-10.0, -10.0], [1.0, 1.0])
    mesh = conforming_mesh(labels, [1.0, 1.0], [0.0, 0.0], 4.0)
    fem = FEModel(mesh, [0.0, 3000.0], [0.3, 0.49], far, lambda x: np.ones(len(x), bool), lambda x: x @ (F - np.eye(2)).T)
    sol = fem.solve(load_steps=2)
    np.testing.assert_allclose(sol.displacement, sol.nodes @ (F - np.eye(2)).T, atol=1e-9)
    mu, kappa = 3000.0 / (2 * 1.49), 3000.0 / (3 * (1 - 0.98))
    np.testing.assert_allclose(sol.strain_energy, neo_hookean_energy(F, mu, kappa) * 60.0, rtol=1e-9)
    np.testing.assert_allclose(fem.area_change(sol, 2), [0.0, (np.linalg.det(F) - 1.0) * 60.0], rtol=1e-9, atol=1e-12)
    # the field between the nodes, evaluated in chunks (memory) as in one call
    x = np.stack(np.meshgrid(np.linspace(2.5, 11.0, 7), np.linspace(2.5, 7.0, 5), indexing="ij"), -1).reshape(-1, 2)
    np.testing.assert_allclose(fem.interpolate(sol, x, chunk=4), x @ (F - np.eye(2)).T, atol=1e-9)
    np.testing.assert_array_equal(fem.interpolate(sol, x, chunk=4), fem.interpolate(sol, x, chunk=len(x)))


@pytest.fixture(scope="module")
def ci_verify(tmp_path_factory):
    from fuzzy_mtled.app.runtime import init_taichi
    from fuzzy_mtled.app.verification import run_verify
    from fuzzy_mtled.app.verification.cases import CASES

    init_taichi("cpu", "f64")
    out = str(tmp_path_factory.mktemp("verify"))
    results = run_verify(out, (CASES[0],), h_max=16.0, max_levels=1, studies=False, log=lambda *a: None)
    return out, results[0]


@pytest.mark.slow
def test_ci_verify_case_converges_and_agrees_with_the_fe_model(ci_verify):
    """Case 1 (5.75 mm craniotomy over a left frontal tumour, soft ventricles nearby) at the verify default
    (1.3 mm nodes, 1 mm cells, FCM fuzziness 1.5), against the FE model of the true smooth anatomy (1 mm chords):
    the mesh-free model converges within the paper's 2000 steps, the FE model holds every contact node on the
    skull, and the differences stay at the level measured when this test was written (0.038 mm average, 0.33 mm
    maximum, 1450 steps; docs/verification.md)."""
    out, r = ci_verify
    assert r.run.converged and r.run.steps <= 1800, r.run.steps
    assert r.fe_solution.max_penetration <= 1e-3
    assert r.diff.mean() <= 0.045 and r.diff.max() <= 0.4, (r.diff.mean(), r.diff.max())
    # the peak enforced displacement reaches both models (the craniotomy's centre is a point of the mesh-free
    # model's surface, not an FE node: measured 5.79 mm for 5.75)
    assert np.linalg.norm(r.fe_solution.displacement, axis=1).max() == pytest.approx(r.spec.depth, rel=0.01)
    for name in ("verify.md", "table1.csv", "table2.csv", "figure9.png", "figure10.png", "recording.rrd"):
        assert os.path.getsize(os.path.join(out, name)) > 0, name
    with open(os.path.join(out, "table2.csv")) as f:
        row = next(csv.DictReader(f))
    assert float(row["mean_difference_mm"]) == pytest.approx(r.diff.mean(), abs=1e-4)
    assert float(row["sliding_ratio"]) == pytest.approx(r.sliding["meshfree"] / r.sliding["fe"], abs=1e-3)


@pytest.mark.slow
def test_ci_verify_boundary_slides_along_the_skull_as_far_as_an_fe_model_on_the_same_skull(ci_verify):
    """The mean tangential displacement along the skull (outside the craniotomy) is within 5 % of an FE model's that
    rests on the same skull, the one meshed on the voxel union of the mask (measured 0.264 against 0.268 mm), and 15 %
    beyond the true-geometry FE model's (measured 1.15 x): the faired skull is smoother than the true outline below
    the voxel size (docs/verification.md). The voxel-union FE model lies 0.045 mm (average) / 0.22 mm (maximum) from
    the true-geometry FE model, about as far as the mesh-free model."""
    out, r = ci_verify
    sl = r.sliding
    assert sl["fe"] > 0.1  # mm: the craniotomy makes the brain slide
    assert abs(sl["meshfree"] / sl["fe_voxel"] - 1.0) <= 0.05, sl
    assert 1.0 <= sl["meshfree"] / sl["fe"] <= 1.2, sl
    assert 0.01 < r.fe_voxel_difference[0] < 0.06, r.fe_voxel_difference
    assert "FE on the voxel union" in open(os.path.join(out, "verify.md")).read()


@pytest.mark.slow
def test_ci_verify_area_budget_shows_where_the_models_differ(ci_verify):
    """The craniotomy pushes the same area into both models (the skull holds the rest of the surface), and
    with nu = 0.49 tissue the FE model's 10 Pa ventricles take most of it (0.77: 117 of 152 mm^2). The mesh-free
    ventricles take nearly as much (0.96 of the FE model's when this test was written; 0.80 at 3 mm nodes with
    the true labels, whose 6 mm supports span the narrow ventricles)."""
    from fuzzy_mtled.app.verification.cases import VENTRICLES

    out, r = ci_verify
    fe, mf = r.area_change["fe"], r.area_change["meshfree"]
    assert fe.sum() < -100.0  # mm^2: 5.75 mm deep over a 25 mm radius pushes in about 150 mm^2
    np.testing.assert_allclose(mf.sum(), fe.sum(), rtol=0.05)
    assert fe[VENTRICLES] / fe.sum() > 0.7
    assert 0.85 < mf[VENTRICLES] / fe[VENTRICLES] < 1.05, (mf, fe)
    with open(os.path.join(out, "budget.csv")) as f:
        row = next(csv.DictReader(f))
    assert float(row["fe_ventricles_mm2"]) == pytest.approx(fe[VENTRICLES], abs=0.05)


@pytest.mark.slow
def test_with_the_true_labels_the_meshfree_model_converges_to_the_fe_model(ci_verify):
    """Classification removed (one-hot memberships from the true labels at the voxel centres): halving the node
    spacing from 3 to 1.5 mm cuts the difference from the true-geometry FE model by two thirds (measured 0.113 ->
    0.038 mm average, 0.78 -> 0.36 mm maximum, against the coarsest FE mesh), and the mesh-free ventricles collapse
    nearly as far as the FE ones (0.80 -> 0.96 of their area change; 1.2 mm nodes: 0.033 / 0.38 mm, 0.97)."""
    from fuzzy_mtled.app.case import load_case
    from fuzzy_mtled.app.run import run_case
    from fuzzy_mtled.app.verification import meshfree_area_change, meshfree_at
    from fuzzy_mtled.app.verification.cases import PARENCHYMA, TUMOUR, VENTRICLES

    out, r = ci_verify
    onehot = np.stack([r.truth.labels == k for k in (VENTRICLES, PARENCHYMA, TUMOUR)]).astype(np.float64)
    mean, top, share = [], [], []
    for h in (3.0, 1.5):
        case, text = load_case(os.path.join(out, r.spec.name, "case.toml"),
                               [f"discretisation.node_spacing={h}", f"discretisation.cell_size={2 * h / 3:.4f}"])
        run = run_case(case, text, "", progress=False, write=False, memberships=onehot)
        assert run.converged and run.steps <= 2000, run.steps
        d = np.linalg.norm(meshfree_at(run, r.fe_solution.nodes) - r.fe_solution.displacement, axis=1)
        mean.append(d.mean())
        top.append(d.max())
        share.append(meshfree_area_change(run, r.truth)[VENTRICLES] / r.area_change["fe"][VENTRICLES])
    assert mean[1] <= 0.5 * mean[0] and mean[1] <= 0.05, mean
    assert top[1] <= 0.45, top
    assert share[1] > share[0] and share[1] > 0.9, share
    # the termination is honest at 1.5 mm: the default-tolerance result lies within the tolerance of a
    # 1e-5 mm one. Eq. 9 alone stopped at 1433 steps, 0.016 mm away (a slow sliding mode it does not see);
    # with the windowed check it stopped at 1750 steps, 0.005 mm away, and with the Ritz damping at 1550 steps,
    # 0.006 mm away (taichi_kernels/relax.py).
    from fuzzy_mtled.taichi_kernels.relax import SolveSettings, solve

    tol = case["solver"]["tolerance"]
    tight = solve(run.model, SolveSettings(tolerance=1e-5, ramp_steps=case["solver"]["ramp_steps"]))
    sf = run.model.node_sf
    assert np.abs(sf.interpolate(run.nodal) - sf.interpolate(tight.nodal)).max() <= tol


@pytest.mark.slow
def test_at_the_2d_default_discretisation_the_case_meets_the_papers_bar(ci_verify):
    """Case 1 with its node spacing and cell size taken out of the case file (the 2D defaults: 1.5 mm nodes, 1 mm
    cells) against the coarsest FE mesh: within the paper's bar and 2000 steps (measured 0.041 / 0.37 mm, 1275
    steps; at 2 mm nodes 0.054 / 0.41, docs/verification.md)."""
    from fuzzy_mtled.app.case import load_case
    from fuzzy_mtled.app.run import run_case
    from fuzzy_mtled.app.verification import meshfree_at

    out, r = ci_verify
    case, text = load_case(os.path.join(out, r.spec.name, "case.toml"))
    for key in ("node_spacing", "cell_size"):
        del case["discretisation"][key]
    run = run_case(case, text, "", progress=False, write=False)
    d = np.linalg.norm(meshfree_at(run, r.fe_solution.nodes) - r.fe_solution.displacement, axis=1)
    assert run.converged and run.steps <= 2000, run.steps
    assert d.mean() <= 0.05 and d.max() <= 0.6, (d.mean(), d.max())


@pytest.mark.slow
def test_ci_verify_case_meets_the_papers_bar(ci_verify):
    """The paper's Table II bar (average <= 0.05 mm, maximum <= 0.6 mm over every FE node of the true-geometry
    FE model) and its 2000 steps."""
    _, r = ci_verify
    assert r.run.steps <= 2000
    assert r.diff.mean() <= 0.05 and r.diff.max() <= 0.6


@pytest.mark.parametrize("argv, message", [
    (["verify", "--case", "case9"], "--case 'case9': choose from case1, case2, case3, case4"),
    (["verify", "--h-max", "0"], "--h-max 0.0: must be > 0 mm"),
    (["verify", "--fe-levels", "0"], "--fe-levels 0: must be >= 1"),
    (["verify", "--set", "discretisation.node_spacing=1.2"], "--set needs --no-studies (the studies vary the default discretisation)"),
    (["verify", "--no-studies", "--set", "discretisation.node_spacing=-1"], "--set discretisation.node_spacing=-1: [discretisation] node_spacing = -1: must be > 0"),
])
def test_verify_bad_options_exit_2_with_one_error_line(argv, message, tmp_path, capsys):
    from fuzzy_mtled.app.cli import main

    assert main(argv + ["--out", str(tmp_path / "v")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"error: {message}"]
    assert not (tmp_path / "v").exists()
