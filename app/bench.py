"""``mtled bench``: performance figures, written to DIR/bench.json and printed.

Every figure is measured on this machine in the same run as the figures it is compared with: the Taichi
step against the NumPy reference step on the same model, and the step against a bandwidth bound from a
large NumPy copy measured just before and just after that case (in a child process, so that the copy's
buffers stay out of the case's peak memory). No recorder, no progress bar: the solve is timed as the
kernels and the step loop run it.
"""
from __future__ import annotations

import json
import math
import os
import platform
import resource
import statistics
import subprocess
import sys
import time
from importlib import resources

import numpy as np

from fuzzy_mtled.preprocessing.model import default_node_spacing
from fuzzy_mtled.taichi_kernels.relax import solve

from .case import load_case
from .pipeline import prepare
from .run import solver_for
from .runtime import init_taichi, on_gpu, solve_settings

CASES = (
    ("2d-demo", ("app", "data/demo.toml")),
    ("3d-mni", ("app", "data/demo3d.toml")),
)
STAGE_CASES = (  # --stages: the demos in stages (craniotomy, resection, retraction)
    ("2d-stages", ("app", "data/demo_stages.toml")),
    ("3d-stages", ("app", "data/demo3d_stages.toml")),
)
SCALING_SPACINGS = (10.0, 8.0, 6.0, 5.0, 4.0)  # mm, 3D MNI node spacing (cell size in the case's ratio): ~13x in integration points


def _case_path(where):
    """A case file's path: ``where`` is (package, path in it) for the shipped cases, or a path."""
    if isinstance(where, (str, os.PathLike)):
        return os.fspath(where)
    pkg, rel = where
    if pkg == "app":
        return str(resources.files("fuzzy_mtled.app") / rel)
    return os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), pkg, rel)


def memory_bandwidth(n_bytes: int = 1 << 28, repeats: int = 5) -> float:
    """Bytes/s of a large NumPy copy (read + write counted), best of ``repeats``."""
    a = np.ones(n_bytes // 8)
    b = np.empty_like(a)
    best = math.inf
    for _ in range(repeats):
        t = time.perf_counter()
        np.copyto(b, a)
        best = min(best, time.perf_counter() - t)
    return 2.0 * a.nbytes / best


def sample_bandwidth() -> float:
    """:func:`memory_bandwidth` [bytes/s] in a fresh Python process: its two 256 MB buffers would otherwise
    set this process's peak RSS. Why per case: on a shared VM the copy bandwidth drifts by 20-30 % within an
    hour."""
    code = "import fuzzy_mtled.app.bench as b; print(repr(b.memory_bandwidth()))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=120,
                         cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    return float(out.stdout.strip().splitlines()[-1])


def step_bytes(system, real_bytes: int) -> int:
    """The fewest bytes one relaxation step must move: every input read once, the new state written once.

    Per support pair: the trial and test gradients (2 d reals) and the node index (4 B). Per integration point: w mu and w kappa
    (2 reals, the solver's weighted moduli) and the CSR offset (4 B). Per node: u^n and u^{n-1} read,
    u^{n+1} written (3 d reals) and the mass (1 real). Per contact pair: Phi and the correction share
    (2 reals) and the node index (4 B); per contact point: its position and allowed offset (d + 1 reals)
    and the CSR offset (4 B): with every boundary face held, contact rows are comparable to the volume's.
    Not counted: the chunks' force buffers (CPU) or the stress buffer and gather lists (GPU), the
    essential-BC rows (loaded-node-sized), the distance grid, and caches (a perfectly fused kernel could
    avoid them)."""
    d, nnz, Q, N = system.dim, len(system.idx), system.n_points, system.n_nodes
    K, nnzK = len(system.kx), len(system.kidx)
    volume = nnz * (2 * d * real_bytes + 4) + Q * (2 * real_bytes + 4) + N * (3 * d * real_bytes + real_bytes)
    return volume + nnzK * (2 * real_bytes + 4) + K * ((d + 1) * real_bytes + 4)


def _sync():
    import taichi as ti

    ti.sync()


def _median_step(solver, n: int) -> float:
    """Median wall time of ``n`` individually synchronised steps (loaded, mid-relaxation state)."""
    times = []
    for _ in range(n):
        t = time.perf_counter()
        solver.step(0.99, 0.5 * solver.sys.dt**2, 1.0)
        _sync()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: KiB


def bench_case(name: str, case: dict, numpy_repeats: int = 3, case_text: str = "") -> dict:
    """One case's figures; the bandwidth bound is filled in by :func:`with_bound` once the bandwidth measured
    around the case is known. ``ready_s``: from the image to a model whose kernels are compiled (preprocessing and
    the first launches); ``update_s``: the operating-room loop's answer to new data (:func:`warm_update`)."""
    from fuzzy_mtled.taichi_kernels import reference
    from fuzzy_mtled.taichi_kernels.system import build_system

    sol = case["solver"]
    t0 = time.perf_counter()
    prepared = prepare(case)
    model = prepared.model
    system = build_system(model, colour_contact=on_gpu())
    preprocess_s = time.perf_counter() - t0
    t1 = time.perf_counter()
    solver = solver_for(system, sol["max_steps"], sol["precision"])  # the pool's: the warm update reuses it
    solver.warm_up()  # compile (or load from the offline cache) every kernel the loop calls, as open_case does
    _sync()
    first_s = time.perf_counter() - t1
    # step_s: the median over the solve's own steps, each synchronised (a few microseconds each, on the CPU a
    # no-op): the contact work of a step depends on the state, so steps of a synthetic state (``_median_step``,
    # kept for the scaling rows) are not those the solve takes. The loop hands the solver its steps in blocks
    # (up to the next adaptation or check, <= 10 steps; one launch for a fully serial model): each step of a
    # block counts at the block's time per step
    step_times = []
    inner = solver.advance

    def timed_advance(alpha, beta, ramps):
        t = time.perf_counter()
        inner(alpha, beta, ramps)
        _sync()
        step_times.extend([(time.perf_counter() - t) / len(ramps)] * len(ramps))

    solver.advance = timed_advance
    try:
        run = solve(model, solve_settings(sol), system=system, solver_for=lambda *_: solver)
    finally:
        del solver.advance
    solve_s = run.seconds
    step_s = statistics.median(step_times)
    compile_s = max(first_s - step_s, 0.0)
    real_bytes = 8 if sol["precision"] == "f64" else 4
    u = run.nodal
    numpy_times = []
    for _ in range(numpy_repeats):
        t = time.perf_counter()
        reference.relaxation_step(system, u, u, 0.99, 0.5 * system.dt**2, 1.0)
        numpy_times.append(time.perf_counter() - t)
    update = warm_update(case, case_text, prepared, run)
    solver.close()
    nbytes = step_bytes(system, real_bytes)
    return {
        "name": name,
        "dim": model.dim,
        "nodes": model.n_nodes,
        "integration_points": model.n_points,
        "support_pairs": int(len(system.idx)),
        "steps": run.steps,
        "converged": bool(run.converged),
        "preprocess_s": preprocess_s,
        "compile_s": compile_s,
        "solve_s": solve_s,
        "total_s": preprocess_s + first_s + solve_s,
        "step_s": step_s,
        "numpy_step_s": statistics.median(numpy_times),
        "bytes_per_step": nbytes,
        "ready_s": preprocess_s + first_s,
        "update_s": update["seconds"] if update else math.nan,
        "update_steps": update["steps"] if update else 0,
        "update": update["what"] if update else "",
        "peak_rss_mb": _peak_rss_mb(),
    }


UPDATE_DEPTH = 1.1  # the warm update: the craniotomy 10 % deeper


def warm_update(case: dict, case_text: str, prepared, run) -> dict | None:
    """The operating-room loop's answer to new data as ``OpenCase.solve`` gives it (the API's and ``mtled serve``'s
    path): the case's craniotomy UPDATE_DEPTH times deeper, from the cold solve ``run``'s equilibrium, on the same
    compiled solver (the same layout: the pool's solver takes the new model), the field and the warped image
    included. None for a case without a craniotomy or a cold solve that did not converge."""
    from .api import OpenCase, Result

    ld = case["loading"]
    if ld.get("type") != "craniotomy" or case.get("stage") or not run.converged:
        return None
    opened = OpenCase(case, case_text, prepared, [])
    first = opened._result(None, prepared.model, run, np.zeros(prepared.mask.shape, bool))
    opened.last = Result(case=case, case_text=case_text, image=prepared.image, stages=[first], seconds=run.seconds)
    t = time.perf_counter()
    res = opened.solve(loading=dict(ld, depth=UPDATE_DEPTH * ld["depth"]))
    return {"seconds": time.perf_counter() - t, "steps": res.steps, "what": f"craniotomy depth x {UPDATE_DEPTH}"}


def bench_stages(name: str, case: dict, case_text: str) -> dict:
    """A case in stages through the API's path (``OpenCase.solve``, as ``mtled run``): the first stage's model and its
    solve, the later stages' models (built once, before the first solve: pipeline.prepare_stages) and each stage's
    solve from the equilibrium before. ``cost_ratio`` per later stage: its model's build (the stages' build shared by
    them, a resection's dominating it) plus its solve, over the first stage's solve."""
    from .api import OpenCase
    from .pipeline import prepare_stages

    t0 = time.perf_counter()
    prepared = prepare(case)
    first_build_s = time.perf_counter() - t0
    t1 = time.perf_counter()
    later = prepare_stages(case, prepared)
    stages_build_s = time.perf_counter() - t1
    opened = OpenCase(case, case_text, prepared, later)
    res = opened.solve()
    first = res.stages[0].run.seconds
    rows = [{"name": st.name, "nodes": st.model.n_nodes, "steps": st.run.steps, "solve_s": st.run.seconds,
             "converged": bool(st.run.converged)} for st in res.stages]
    for r in rows[1:]:
        r["cost_ratio"] = (stages_build_s + r["solve_s"]) / first
    return {"name": name, "dim": prepared.model.dim, "first_build_s": first_build_s, "stages_build_s": stages_build_s,
            "total_s": time.perf_counter() - t0, "stages": rows, "peak_rss_mb": _peak_rss_mb()}


def _stages_line(c: dict) -> str:
    parts = [f"{s['name']} {s['steps']} steps {s['solve_s']:.2f} s"
             + (f" (build + solve {s['cost_ratio']:.2f} x the first's solve)" if "cost_ratio" in s else "") for s in c["stages"]]
    return (f"{c['name']}: first model {c['first_build_s']:.2f} s, later models {c['stages_build_s']:.2f} s; "
            + "; ".join(parts) + f"; total {c['total_s']:.2f} s")


def with_bound(record: dict, samples) -> dict:
    """``record`` with ``memory_bandwidth_gb_s`` (the highest of the copy bandwidths ``samples`` [bytes/s]
    measured just before and after the case: the smallest bound, the hardest to reach) and ``bound_step_s``
    = bytes_per_step over it."""
    bandwidth = max(samples)
    return dict(record, memory_bandwidth_gb_s=bandwidth / 1e9, bound_step_s=record["bytes_per_step"] / bandwidth)


def scaling(case: dict, spacings=SCALING_SPACINGS, timed_steps: int = 20) -> list[dict]:
    """Median step time of the 3D case at several node spacings, cell size in the case's own ratio to it."""
    from fuzzy_mtled.taichi_kernels.solver import TLEDSolver
    from fuzzy_mtled.taichi_kernels.system import build_system

    dis = case["discretisation"]
    ratio = dis["cell_size"] / dis.get("node_spacing", default_node_spacing(3)) if "cell_size" in dis else None
    rows = []
    for h in spacings:
        c = dict(case, discretisation=dict(dis, node_spacing=h, **({"cell_size": ratio * h} if ratio else {})))
        system = build_system(prepare(c).model, colour_contact=on_gpu())
        solver = TLEDSolver(system, timed_steps + 2, c["solver"]["precision"])
        solver.step(0.99, 0.5 * system.dt**2, 1.0)
        _sync()
        rows.append({"node_spacing": h, "integration_points": system.n_points, "support_pairs": int(len(system.idx)),
                     "step_s": _median_step(solver, timed_steps)})
        solver.close()
    return rows


def machine(arch_used: str, bandwidth: float) -> dict:
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            names = [ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name")]
        cpu = names[0] if names else cpu
    except OSError:
        pass
    info = {"cpu": cpu, "cores": os.cpu_count(), "arch": arch_used, "memory_bandwidth_gb_s": bandwidth / 1e9,
            "python": platform.python_version(), "platform": platform.platform()}
    if arch_used not in ("x64", "arm64"):
        try:
            import subprocess

            out = subprocess.run(["nvidia-smi", "--query-gpu=name", "--format=csv,noheader"], capture_output=True, text=True, timeout=10)
            info["gpu"] = out.stdout.strip() or None
        except (OSError, subprocess.SubprocessError):
            info["gpu"] = None
    return info


def run_bench(out_dir: str, arch: str = "cpu", precision: str = "f64", scaling_spacings=SCALING_SPACINGS, cases=CASES,
              stage_cases=()) -> dict:
    """Bench ``cases`` (name, case file) and, after them, ``stage_cases`` (:func:`bench_stages`); write DIR/bench.json."""
    import taichi as ti

    used = init_taichi(arch, precision)
    results = []
    mni = None
    before = sample_bandwidth()
    for name, where in cases:
        path = _case_path(where)
        case, text = load_case(path, [f'solver.arch="{arch}"', f'solver.precision="{precision}"'])
        if name.startswith("3d"):
            mni = case
        record = bench_case(name, case, case_text=text)
        after = sample_bandwidth()  # also the next case's "before"
        results.append(with_bound(record, (before, after)))
        before = after
        print(_line(results[-1]), flush=True)
    bandwidth = max(c["memory_bandwidth_gb_s"] for c in results) * 1e9 if results else before
    report = {"cases": results, "machine": machine(used, bandwidth), "taichi": ".".join(map(str, ti.__version__)),
              "precision": precision}
    if stage_cases:
        report["stages"] = []
        for name, where in stage_cases:
            case, text = load_case(_case_path(where), [f'solver.arch="{arch}"', f'solver.precision="{precision}"'])
            report["stages"].append(bench_stages(name, case, text))
            print(_stages_line(report["stages"][-1]), flush=True)
    if mni is not None and scaling_spacings:
        rows = scaling(mni, scaling_spacings)
        q = np.log([r["integration_points"] for r in rows])
        t = np.log([r["step_s"] for r in rows])
        report["scaling"] = rows
        report["scaling_exponent"] = float(np.polyfit(q, t, 1)[0])
    os.makedirs(out_dir, exist_ok=True)
    tmp = os.path.join(out_dir, ".bench.json.partial")
    with open(tmp, "w") as f:
        json.dump(report, f, indent=2)
    os.replace(tmp, os.path.join(out_dir, "bench.json"))
    print(summary(report))
    return report


def _line(c: dict) -> str:
    update = f", update {c['update_s']:.2f} s ({c['update_steps']} steps, {c['update']})" if c.get("update") else ""
    return (f"{c['name']}: {c['nodes']} nodes, {c['integration_points']} points, {c['steps']} steps "
            f"(converged {c['converged']}), solve {c['solve_s']:.2f} s, total {c['total_s']:.2f} s, ready {c['ready_s']:.2f} s"
            + update)


def summary(r: dict) -> str:
    m = r["machine"]
    lines = [f"machine: {m['cpu']}, {m['cores']} cores, arch {m['arch']}" + (f", GPU {m['gpu']}" if m.get("gpu") else "")
             + f", copy bandwidth up to {m['memory_bandwidth_gb_s']:.1f} GB/s, {r['precision']}"]
    hdr = f"{'case':8} {'nodes':>7} {'points':>7} {'steps':>6} {'prep s':>7} {'compile s':>9} {'solve s':>8} {'total s':>8} " \
          f"{'step ms':>8} {'numpy/step':>10} {'GB/s':>5} {'bound/step':>10} {'RSS MB':>7} {'ready s':>7} {'update s':>8}"
    lines.append(hdr)
    for c in r["cases"]:
        lines.append(
            f"{c['name']:8} {c['nodes']:7d} {c['integration_points']:7d} {c['steps']:6d} {c['preprocess_s']:7.2f} {c['compile_s']:9.2f} "
            f"{c['solve_s']:8.2f} {c['total_s']:8.2f} {1e3 * c['step_s']:8.3f} {c['numpy_step_s'] / c['step_s']:9.1f}x "
            f"{c['memory_bandwidth_gb_s']:5.1f} {c['bound_step_s'] / c['step_s']:10.0%} {c['peak_rss_mb']:7.0f} "
            f"{c['ready_s']:7.2f} {c['update_s']:8.2f}"
        )
    lines += [_stages_line(c) for c in r.get("stages", ())]
    if "scaling" in r:
        pts = ", ".join(f"{s['integration_points']}: {1e3 * s['step_s']:.2f} ms" for s in r["scaling"])
        lines.append(f"scaling (points: step): {pts}; exponent {r['scaling_exponent']:.2f}")
    return "\n".join(lines)
