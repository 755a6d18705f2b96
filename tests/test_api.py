"""The Python API: a case opened once and solved again, warm; the documented example runs."""
import os
import re

import numpy as np
import pytest

from fuzzy_mtled.preprocessing import InputError

DOC = os.path.join(os.path.dirname(__file__), "..", "docs", "api.md")


def test_the_documented_example_runs_and_saves_the_outputs_of_a_run(tmp_path, monkeypatch, taichi_f64):
    """docs/api.md's example as written: its second solve starts warm and its folder holds a run's outputs with the
    in-memory surface displacements, which the saved case names (result.h5 reads back through the case file)."""
    import h5py

    from fuzzy_mtled.app.case import load_case

    code = re.search(r"```python\n(.*?)```", open(DOC).read(), re.S).group(1)
    monkeypatch.chdir(tmp_path)
    scope = {}
    exec(compile(code, DOC, "exec"), scope)
    r, r2 = scope["r"], scope["r2"]
    assert r.converged and r2.converged and r2.steps < r.steps
    out = tmp_path / "out" / "api-example"
    assert {"result.h5", "model.vtu", "displacement.nii.gz", "surface_displacements.csv"} <= set(os.listdir(out))
    with h5py.File(out / "result.h5") as f:
        text = f.attrs["case"]
        np.testing.assert_array_equal(f["nodes/displacement"][...], r2.node_displacement)
    (tmp_path / "again.toml").write_text(text)
    case, _ = load_case(str(tmp_path / "again.toml"))
    assert case["loading"]["path"] == str(out / "surface_displacements.csv")


def test_a_warm_solve_equals_a_solve_from_rest_and_takes_fewer_steps(taichi_f64):
    """The demo's craniotomy 10 % deeper (the same loaded nodes: the kernels of the first solve), from the first
    solve's equilibrium and from rest, both to 0.001 mm: the same answer within 0.005 mm, the warm one in fewer
    steps (measured 0.00008 mm; 650 against 725 steps; at the default tolerance 375 against 600, 0.012 mm apart).
    open_case compiled the solver that all three solves run on, and its warm-up left nothing behind: the first solve
    is bitwise a solve on a System built afresh."""
    from fuzzy_mtled.app import run
    from fuzzy_mtled.app.api import demo_case, open_case, relax_model

    m = open_case(demo_case(), ["solver.tolerance=0.001"])
    compiled = run._POOL["solver"]
    assert compiled.step_index == 0 and not compiled.hist.to_numpy().any()
    first = m.solve()
    np.testing.assert_array_equal(first.last.run.nodal, relax_model(m.prepared.model, m.case["solver"]).nodal)
    deeper = dict(m.case["loading"], depth=1.1 * m.case["loading"]["depth"])
    warm = m.solve(loading=deeper)
    cold = m.solve(loading=deeper, from_rest=True)
    assert run._POOL["solver"] is compiled
    assert warm.converged and cold.converged and warm.steps < cold.steps
    assert np.abs(warm.node_displacement - cold.node_displacement).max() <= 0.005
    assert np.linalg.norm(warm.node_displacement, axis=1).max() > 1.05 * np.linalg.norm(first.node_displacement, axis=1).max()


def test_a_new_loading_goes_on_the_brain_of_the_stage_it_names(tmp_path, taichi_f64):
    """A staged case (the 2D demo: craniotomy, then the tumour resected): ``stage="craniotomy"`` puts a deeper
    craniotomy on the intact brain, from that stage's equilibrium (fewer steps than from rest, the same answer
    within the tolerance); without ``stage``, on the last stage's, the resected brain. An unknown stage, or a stage
    without a new loading, is one line naming it."""
    from fuzzy_mtled.app.api import open_case
    from tests.test_stages import _demo_case

    m = open_case(_demo_case(str(tmp_path)))
    staged = m.solve()
    intact, resected = staged.stages[0].model, staged.stages[1].model
    deeper = dict(m.case["stage"][0]["loading"], depth=1.1 * m.case["stage"][0]["loading"]["depth"])
    warm = m.solve(loading=deeper, stage="craniotomy")
    assert warm.model.nodes is intact.nodes and not warm.last.removed.any()
    cold = m.solve(loading=deeper, stage="craniotomy", from_rest=True)
    assert warm.converged and cold.converged and warm.steps < cold.steps
    assert np.abs(warm.node_displacement - cold.node_displacement).max() <= 0.02
    last = m.solve(loading=deeper)
    assert last.model.nodes is resected.nodes and last.last.removed.sum() == staged.last.removed.sum() > 0
    for kwargs, message in ((dict(loading=deeper, stage="closure"), "stage = 'closure': the case's stages are ['craniotomy', 'resection']"),
                            (dict(stage="craniotomy"), "stage: names the brain a new loading")):
        with pytest.raises(InputError) as err:
            m.solve(**kwargs)
        assert message in str(err.value), str(err.value)


def test_a_moved_blade_solves_the_retraction_stage_again_from_the_stage_before(taichi_f64):
    """The 2D stage demo (craniotomy, resection, a blade moved 15 mm into the cavity's wall): ``blade`` = the
    retraction's own motion as a transform gives the staged run's answer (from the resection's equilibrium, the same
    blade path); 2 mm further pushes the wall further and the blade harder. A transform that turns the blade, or a
    case without a retraction, is one line naming it."""
    from fuzzy_mtled.app.api import demo_case, open_case

    m = open_case(demo_case(stages=True))
    staged = m.solve()
    motion = staged.last.model.loading.blade.motion
    T = np.eye(3)
    T[:2, 2] = motion
    again = m.solve(blade=T)
    assert again.converged and again.model.loading.blade is not None
    np.testing.assert_allclose(again.node_displacement, staged.node_displacement, rtol=0, atol=0.01)
    T[:2, 2] = motion * (17.0 / 15.0)
    further = m.solve(blade=T)
    assert further.converged
    assert np.linalg.norm(further.last.run.blade_force) > 1.1 * np.linalg.norm(staged.last.run.blade_force)
    assert further.case["stage"][2]["retraction"]["depth"] == pytest.approx(17.0)
    turned = np.eye(3)
    turned[:2, :2] = [[0.0, -1.0], [1.0, 0.0]]
    for path, kwargs, message in ((None, dict(blade=turned), "the transform turns the blade"),
                                  (demo_case(), dict(blade=np.eye(3)), "this case has no retraction stage")):
        with pytest.raises(InputError) as err:
            (m if path is None else open_case(path)).solve(**kwargs)
        assert message in str(err.value), str(err.value)


@pytest.mark.parametrize("kwargs, message", [
    (dict(surface_displacements=(np.zeros((3, 3)), np.zeros((3, 3)))), "expected two (n, 2) arrays"),
    (dict(surface_displacements=(np.zeros((3, 2)), np.full((3, 2), np.nan))), "non-finite value"),
    (dict(loading={"type": "craniotomy", "depth": 2.0}), "centre is required"),
    (dict(loading={"type": "craniotomy", "centre": [0.0, 0.0], "speed": 1.0}), "unknown key loading.speed"),
    (dict(loading={"type": "craniotomy"}, surface_displacements=(np.zeros((1, 2)), np.ones((1, 2)))), "not both"),
])
def test_a_bad_loading_raises_one_line_naming_it(kwargs, message, taichi_f64):
    from fuzzy_mtled.app.api import demo_case, open_case

    m = open_case(demo_case())
    with pytest.raises(InputError) as err:
        m.solve(**kwargs)
    assert message in str(err.value) and "\n" not in str(err.value), str(err.value)


def test_a_warm_start_ramps_its_load_at_the_rate_of_a_load_from_rest():
    """relax.ramp_length: from rest the whole ramp; from a displacement in force, the ramp times the largest change
    over the largest enforced displacement (a 10 % deeper craniotomy: a tenth; the same loading: none); a blade's
    path always the whole ramp."""
    from types import SimpleNamespace

    from fuzzy_mtled.taichi_kernels.relax import ramp_length

    ubar = np.array([[0.0, -5.0], [1.0, -4.0]])

    def system(ubar0, blade=None):
        return SimpleNamespace(ubar=1.1 * ubar, ubar0=ubar0, blade=blade)

    assert ramp_length(system(np.zeros_like(ubar)), 200) == 200
    assert ramp_length(system(ubar), 200) == int(np.ceil(200 * 0.5 / 5.5))  # |change| 0.5 of the largest 5.5 mm
    assert ramp_length(SimpleNamespace(ubar=ubar, ubar0=ubar, blade=None), 200) == 0
    assert ramp_length(system(ubar, blade=object()), 200) == 200
