"""``mtled bench``'s bookkeeping on the tiny 2D case: the byte count of the bandwidth bound against the model's
own arrays, and a bench.json whose figures are consistent with each other. No timing is asserted (a
performance figure comes from the bench itself, never from a test)."""
import json

import numpy as np
import pytest

from fuzzy_mtled.app.bench import run_bench, step_bytes, with_bound
from fuzzy_mtled.app.case import load_case
from fuzzy_mtled.app.pipeline import prepare
from fuzzy_mtled.taichi_kernels.system import build_system

KEYS = {"name", "dim", "nodes", "integration_points", "support_pairs", "steps", "converged", "preprocess_s", "compile_s",
        "solve_s", "total_s", "step_s", "numpy_step_s", "bound_step_s", "bytes_per_step", "peak_rss_mb",
        "memory_bandwidth_gb_s", "ready_s", "update_s", "update_steps"}


def test_step_bytes_count_each_input_once(tiny):
    """The bound's bytes, from the system's own arrays: every pair's gradient and node index, every point's two
    weighted moduli and CSR offset (both gradients: trial and test), the three displacement slots and the mass of every node, every contact pair's
    Phi, share and index, every contact point's position, offset and CSR offset; float64 there and in float32
    (the reals halve, the indices do not)."""
    case, _ = load_case(str(tiny / "case.toml"), [])
    s = build_system(prepare(case).model)
    d, N, Q = s.dim, s.n_nodes, s.n_points
    reals64 = (s.grad.size + s.tgrad.size + 2 * Q + 3 * N * d + s.mass.size + s.kphi.size + s.kcoef.size + s.kx.size + s.koff.size)
    ints = s.idx.size + (s.ptr.size - 1) + s.kidx.size + (s.kptr.size - 1)
    assert s.grad.shape == (len(s.idx), d) and s.kx.shape == (len(s.koff), d)
    assert step_bytes(s, 8) == 8 * reals64 + 4 * ints
    assert step_bytes(s, 4) == 4 * reals64 + 4 * ints


def test_bound_takes_the_highest_bandwidth_around_the_case():
    r = with_bound({"bytes_per_step": 3_000_000}, (20e9, 30e9))
    assert r["memory_bandwidth_gb_s"] == pytest.approx(30.0, rel=1e-15)
    assert r["bound_step_s"] == pytest.approx(1e-4, rel=1e-15)


@pytest.mark.slow
def test_bench_report_is_consistent(tiny, tmp_path, taichi_f64):
    report = run_bench(str(tmp_path), "cpu", "f64", scaling_spacings=(), cases=(("tiny", tiny / "case.toml"),))
    on_disk = json.loads((tmp_path / "bench.json").read_text())
    assert on_disk == json.loads(json.dumps(report))
    assert not list(tmp_path.glob(".*partial"))
    (c,) = on_disk["cases"]
    assert KEYS <= set(c)
    assert c["name"] == "tiny" and c["dim"] == 2 and c["converged"]
    assert c["bound_step_s"] == pytest.approx(c["bytes_per_step"] / (1e9 * c["memory_bandwidth_gb_s"]), rel=1e-12)
    assert on_disk["machine"]["memory_bandwidth_gb_s"] == pytest.approx(c["memory_bandwidth_gb_s"], rel=1e-12)
    assert np.isfinite([c[k] for k in KEYS - {"name", "converged"}]).all()
    assert "scaling" not in on_disk
    # ready: the image to compiled kernels, the whole run but its solve; the warm update (a 10 % deeper craniotomy
    # from the cold solve's equilibrium) needs fewer steps than the cold solve
    assert c["ready_s"] == pytest.approx(c["total_s"] - c["solve_s"], rel=1e-12)
    assert c["update"] == "craniotomy depth x 1.1" and 0 < c["update_steps"] < c["steps"], (c["update_steps"], c["steps"])
