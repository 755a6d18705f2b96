"""Property-based tests (hypothesis): the case-file parser and the MLS construction either succeed with
correct results or fail with a clear InputError; never anything else."""
import tomllib

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fuzzy_mtled.app.case import SCHEMA, dumps, resolve
from fuzzy_mtled.preprocessing import InputError
from fuzzy_mtled.preprocessing.mls import shape_functions, support_radii

scalars = st.one_of(
    st.booleans(), st.integers(-10**6, 10**6), st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=12), st.sampled_from(["craniotomy", "surface-displacements", "cpu", "gpu", "f32", "f64", "rigid", "none"]),
)
values = st.recursive(scalars, lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner, max_size=3), max_leaves=8)
keys = {s: st.sampled_from(sorted(k) + ["parenchyma", "tumour", "bogus"]) for s, k in SCHEMA.items()}
sections = st.dictionaries(
    st.sampled_from(sorted(SCHEMA) + ["extra"]),
    st.none(),
    min_size=1,
).flatmap(lambda secs: st.fixed_dictionaries({s: st.dictionaries(keys.get(s, st.text(max_size=5)), values, max_size=6) for s in secs}))


def _valid_base():
    return {"image": {"path": "img.npy"}, "loading": {"type": "craniotomy", "centre": [1.0, 2.0]}}


@pytest.mark.slow
@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(sections)
def test_resolve_accepts_or_gives_an_input_error(raw):
    try:
        case = resolve(raw, "/data/case.toml")
    except InputError as exc:
        assert str(exc) and "\n" not in str(exc)
        return
    # a resolved case is complete and survives the trip through its own TOML text unchanged
    assert set(case) == set(SCHEMA)
    assert resolve(tomllib.loads(dumps(case)), "/data/case.toml") == case


# No subnormal numbers: once Taichi is initialised in the process (measured: after ti.init), subnormals flush
# to zero process-wide and Python itself parses "1.1e-308" as 0.0; no case value means one anyway
@settings(max_examples=100, deadline=None)
@given(
    node_spacing=st.floats(0.5, 10.0), dilatation=st.floats(1.0, 4.0), gauss=st.integers(1, 5),
    tolerance=st.floats(1e-6, 1.0), max_steps=st.integers(2, 10**6), depth=st.floats(0.01, 20.0),
    fuzziness=st.floats(1.001, 5.0), precision=st.sampled_from(["f32", "f64"]), E=st.floats(1e-3, 1e7),
    init=st.lists(st.floats(0.0, 1.0, allow_subnormal=False), min_size=3, max_size=3),
)
def test_a_valid_case_survives_the_trip_through_its_own_toml(node_spacing, dilatation, gauss, tolerance, max_steps,
                                                              depth, fuzziness, precision, E, init):
    raw = _valid_base()
    raw["discretisation"] = {"node_spacing": node_spacing, "dilatation": dilatation, "gauss_per_cell": gauss}
    raw["solver"] = {"tolerance": tolerance, "max_steps": max_steps, "ramp_steps": max_steps // 2, "precision": precision}
    raw["loading"]["depth"] = depth
    raw["classes"] = {"fuzziness": fuzziness, "init": init}
    raw["materials"] = {"tumour": {"E": E, "nu": 0.45}}
    case = resolve(raw, "/data/case.toml")  # every value drawn is valid: this must not raise
    assert case["materials"]["tumour"]["E"] == E and case["discretisation"]["node_spacing"] == node_spacing
    assert resolve(tomllib.loads(dumps(case)), "/data/case.toml") == case


@settings(max_examples=200, deadline=None)
@given(
    section=st.sampled_from(["discretisation", "solver", "loading", "classes"]),
    key=st.sampled_from(["node_spacing", "cell_size", "tolerance", "max_steps", "radius", "depth", "fuzziness", "dilatation"]),
    value=scalars,
)
def test_one_override_on_a_valid_case(section, key, value):
    raw = _valid_base()
    raw.setdefault(section, {})[key] = value
    try:
        case = resolve(raw, "/data/case.toml")
    except InputError as exc:
        assert f"{key}" in str(exc) or f"[{section}]" in str(exc), str(exc)
        return
    assert case[section][key] == value


@settings(max_examples=60, deadline=None)
@given(
    d=st.sampled_from([2, 3]),
    n=st.integers(3, 40),
    dilatation=st.floats(1.0, 3.5),
    seed=st.integers(0, 2**31 - 1),
)
def test_random_clouds_give_partition_of_unity_or_a_clear_error(d, n, dilatation, seed):
    rng = np.random.default_rng(seed)
    nodes = rng.uniform(0.0, 10.0, (n, d))
    if rng.random() < 0.3:  # sometimes degenerate: all nodes on a line / in a plane
        nodes[:, -1] = 5.0
    points = rng.uniform(nodes.min(0), nodes.max(0) + 1e-9, (25, d))
    try:
        sf = shape_functions(points, nodes, support_radii(nodes, dilatation))
    except InputError as exc:
        msg = str(exc)
        assert "point at" in msg and ("supporting nodes" in msg or "singular MLS moment matrix" in msg), msg
        return
    ones = np.add.reduceat(sf.phi, sf.indptr[:-1])
    np.testing.assert_allclose(ones, 1.0, atol=1e-8)
    np.testing.assert_allclose(sf.interpolate(nodes), points, atol=1e-7)  # linear reproduction
    gsum = np.add.reduceat(sf.grad, sf.indptr[:-1], axis=0)
    np.testing.assert_allclose(gsum, 0.0, atol=1e-6)
    gx = np.add.reduceat(nodes[sf.indices][:, :, None] * sf.grad[:, None, :], sf.indptr[:-1], axis=0)
    np.testing.assert_allclose(gx, np.broadcast_to(np.eye(d), gx.shape), atol=1e-6)
