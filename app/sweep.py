"""``mtled sweep``: a parameter study, every combination of ``--vary`` values or ``--samples`` Monte Carlo draws.

Each run is one :func:`execute` call, in this process or on a Dask worker (``--workers N``: a local cluster;
``--scheduler ADDR``: an existing one), and writes its own ``DIR/<run-id>/`` (result.h5, model.vtu, NIfTI for
NIfTI inputs). This process alone writes the sweep's files, from the runs' result files: ``sweep.csv`` (one
row per run, with its status), ``summary.h5`` (per-voxel mean and standard deviation across the converged
runs; NIfTI too for NIfTI inputs) and ``recording.rrd`` (each run under ``sweep/<run-id>/``). A run whose
``result.h5`` holds the same resolved case is complete and is not run again (resume).
"""
from __future__ import annotations

import contextlib
import itertools
import math
import os
import sys
import threading
import tomllib
import uuid
from dataclasses import dataclass
from types import SimpleNamespace

import numpy as np

from fuzzy_mtled.preprocessing import InputError

from .case import load_case, parse_value
from .outputs import OutputError, OutputFolder
from .results import write_csv
from .run import case_inputs

OUTPUTS = ("sweep.csv", "summary.h5", "recording.rrd", "summary_magnitude_mean.nii.gz", "summary_magnitude_std.nii.gz")


class SweepFailed(RuntimeError):
    """Some runs of a sweep failed (the others completed and are in the sweep's files)."""


@dataclass(frozen=True)
class Distribution:
    """One ``--sample`` distribution: ``uniform:a:b``, ``normal:mean:sd`` or ``lognormal:median:sigma``
    (``sigma`` of the natural logarithm: 0.3 is about +-30 %)."""

    kind: str
    a: float
    b: float

    def draw(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """(n,) float64 draws, in the unit of the key they set."""
        if self.kind == "uniform":
            return rng.uniform(self.a, self.b, n)
        if self.kind == "normal":
            return rng.normal(self.a, self.b, n)
        return self.a * np.exp(self.b * rng.standard_normal(n))


@dataclass(frozen=True)
class Run:
    """One run of a sweep."""

    run_id: str  # "run000", ...: its folder and its entity prefix sweep/<run-id>/
    values: tuple  # ((key, value text), ...): what this run sets
    sets: tuple  # every --set override of the run, the sweep's own first
    text: str  # the resolved case (TOML): a complete run's result.h5 holds the same text


def _split(item: str, flag: str) -> tuple[str, str]:
    if "=" not in item:
        raise InputError(f"{flag} {item!r}: expected KEY=" + ("V1,V2,..." if flag == "--vary" else "DIST"))
    key, rest = item.split("=", 1)
    return key.strip(), rest.strip()


def parse_vary(items) -> list:
    """``--vary KEY=V1,V2,...`` -> [(key, [value text, ...])]."""
    out = []
    for it in items:
        key, vals = _split(it, "--vary")
        values = [v.strip() for v in vals.split(",") if v.strip()]
        if not values:
            raise InputError(f"--vary {key}: no values")
        out.append((key, values))
    return out


def parse_sample(items) -> list:
    """``--sample KEY=DIST`` -> [(key, Distribution)]."""
    out = []
    for it in items:
        key, spec = _split(it, "--sample")
        kind, *args = spec.split(":")
        shape = {"uniform": "uniform:a:b", "normal": "normal:mean:sd", "lognormal": "lognormal:median:sigma"}
        if kind not in shape:
            raise InputError(f"--sample {key}={spec}: unknown distribution {kind!r} (expected {', '.join(shape.values())})")
        try:
            a, b = (float(x) for x in args)
        except ValueError:
            raise InputError(f"--sample {key}={spec}: expected {shape[kind]} with two numbers") from None
        if not (math.isfinite(a) and math.isfinite(b)):
            raise InputError(f"--sample {key}={spec}: the parameters must be finite")
        if kind == "uniform" and not a < b:
            raise InputError(f"--sample {key}={spec}: uniform needs a < b")
        if kind != "uniform" and b <= 0:
            raise InputError(f"--sample {key}={spec}: the spread must be > 0")
        if kind == "lognormal" and a <= 0:
            raise InputError(f"--sample {key}={spec}: the median must be > 0")
        out.append((key, Distribution(kind, a, b)))
    return out


def plan(case_path: str, vary=(), sample=(), samples: int | None = None, seed: int = 0, overrides=()) -> list[Run]:
    """Every run of the sweep, each case resolved (so that a bad value is refused before any run starts).

    ``--vary`` gives a grid (every combination); ``--sample`` draws ``samples`` runs from the distributions with
    NumPy's default generator seeded with ``seed`` (one column per key, in the order given): the same
    arguments give the same runs.
    """
    if bool(vary) == bool(sample):
        raise InputError("give --vary (a grid) or --sample (Monte Carlo draws), not both" if vary else
                         "nothing to sweep: give --vary KEY=V1,V2,... or --sample KEY=DIST --samples N")
    if sample:
        if not samples or samples < 1:
            raise InputError("--sample needs --samples N (N >= 1)")
        dists = parse_sample(sample)
        rng = np.random.default_rng(seed)
        draws = [d.draw(rng, samples) for _, d in dists]
        combos = [tuple(repr(float(col[i])) for col in draws) for i in range(samples)]
        keys = [k for k, _ in dists]
    else:
        if samples is not None:
            raise InputError("--samples goes with --sample, not --vary")
        axes = parse_vary(vary)
        combos = list(itertools.product(*[v for _, v in axes]))
        keys = [k for k, _ in axes]
    runs = []
    for i, combo in enumerate(combos):
        values = tuple(zip(keys, combo))
        sets = tuple(overrides) + tuple(f"{k}={v}" for k, v in values)
        _, text = load_case(case_path, list(sets))
        runs.append(Run(f"run{i:03d}", values, sets, text))
    return runs


# Taichi's state is per process: runs sharing a worker process (a worker started with several threads) take
# turns
_RUN_LOCK = threading.Lock()


def execute(case_path: str, sets, run_dir: str, threads: int | None = None) -> dict:
    """One run of a sweep into ``run_dir``, in whichever process runs it (this one or a Dask worker).

    Returns {"status": "converged" | "failed" | "error", "error": message or "", "steps": int or -1}: a failed
    run is reported, never raised, so that the sweep goes on. ``threads``: Taichi's CPU thread count in this
    process (a local cluster's share of the cores).
    """
    from .run import run_case
    from fuzzy_mtled.taichi_kernels.relax import SolveFailed

    with _RUN_LOCK:
        try:
            case, text = load_case(case_path, list(sets))
            s = run_case(case, text, run_dir, progress=False, record=False, threads=threads)
            return {"status": "converged", "error": "", "steps": int(s.steps)}
        except SolveFailed as exc:
            return {"status": "failed", "error": str(exc), "steps": int(exc.result.steps)}
        except (InputError, OutputError) as exc:
            return {"status": "error", "error": str(exc), "steps": -1}


def complete(run: Run, run_dir: str) -> bool:
    """Whether ``run_dir`` holds this run's result: a result.h5 of the same resolved case (resume)."""
    import h5py

    path = os.path.join(run_dir, "result.h5")
    if not os.path.isfile(path):
        return False
    try:
        with h5py.File(path, "r") as f:
            return f.attrs.get("case") == run.text and bool(f.attrs.get("converged"))
    except OSError:  # not an HDF5 file (cut short by a crash): run it again
        return False


@contextlib.contextmanager
def _dask(workers: int | None, scheduler: str | None):
    """A Dask client: on an existing scheduler, or on a local cluster of ``workers`` processes (spawned, one
    thread each; Taichi gets an equal share of the cores in each). Yields (client, Taichi threads per run)."""
    try:
        import dask
        from distributed import Client, LocalCluster
    except ImportError:
        raise InputError("--workers/--scheduler need the dask and distributed packages (pip install 'dask[distributed]')") from None
    import logging

    if scheduler:
        try:
            client = Client(scheduler, timeout="20s")
        except (OSError, TimeoutError, ValueError) as exc:
            raise InputError(f"--scheduler {scheduler}: cannot connect ({exc})".splitlines()[0]) from None
        with client:
            yield client, None
        return
    threads = max(1, (os.cpu_count() or 1) // workers)
    with dask.config.set({"distributed.worker.multiprocessing-method": "spawn",
                          "distributed.scheduler.allowed-failures": 3}):
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None,
                               silence_logs=logging.CRITICAL)
        with cluster, Client(cluster) as client:
            yield client, threads


def _outcomes(runs, case_path, out_dir, todo, dask):
    """Yield (run, outcome) as the runs in ``todo`` finish, in whatever order they finish. ``dask``: (client,
    Taichi threads per run) or None (one after the other in this process)."""
    if dask is None:
        for run in runs:
            if run.run_id in todo:
                yield run, execute(case_path, run.sets, os.path.join(out_dir, run.run_id))
        return
    from distributed import as_completed

    client, threads = dask
    futures = {}
    for run in runs:
        if run.run_id in todo:
            # pure=False: a run's task is never taken from a cache; a task whose worker dies is rerun elsewhere
            f = client.submit(execute, os.path.abspath(case_path), run.sets, os.path.abspath(os.path.join(out_dir, run.run_id)),
                              threads, key=f"mtled-{run.run_id}-{uuid.uuid4().hex[:8]}", pure=False)
            futures[f] = run
    for f in as_completed(futures):
        run = futures[f]
        try:
            yield run, f.result()
        except Exception as exc:  # the task's workers died (KilledWorker) more often than Dask retries
            yield run, {"status": "error", "error": f"{type(exc).__name__}: {exc}".splitlines()[0], "steps": -1}


def run_sweep(case_path: str, vary=(), out_dir: str = "out/sweep", overrides=(), progress=True, sample=(),
              samples: int | None = None, seed: int = 0, workers: int | None = None, scheduler: str | None = None) -> list:
    """The whole sweep; returns sweep.csv's rows. Raises SweepFailed (after writing everything) if a run failed."""
    if workers is not None and workers < 1:
        raise InputError(f"--workers {workers}: must be >= 1")
    runs = plan(case_path, vary, sample, samples, seed, overrides)
    case0, _ = load_case(case_path, list(runs[0].sets))
    folder = OutputFolder(out_dir, OUTPUTS, [case_path] + case_inputs(case0))
    with folder.claim():  # one run of mtled per folder at a time; checked before any work
        todo = [r for r in runs if not complete(r, os.path.join(out_dir, r.run_id))]
        # the cluster before anything is removed: a scheduler that cannot be reached leaves the folder as it was
        with (_dask(workers, scheduler) if (workers or scheduler) and todo else contextlib.nullcontext()) as dask:
            folder.clean()  # the sweep's own files; the runs' folders stay (resume)
            if len(todo) < len(runs) and progress:
                print(f"{len(runs) - len(todo)} of {len(runs)} runs already complete in {out_dir}: not run again", file=sys.stderr)
            return _sweep(runs, {r.run_id for r in todo}, case_path, case0, out_dir, progress, dask)


def _sweep(runs, todo, case_path, case0, out_dir, progress, dask):
    outcome = {r.run_id: {"status": "converged", "error": "", "steps": None} for r in runs if r.run_id not in todo}
    log = _SweepRecording(os.path.join(out_dir, "recording.rrd"), case0, out_dir)
    try:
        for run in runs:  # the complete ones first: their results are there
            if run.run_id in outcome:
                log.run(run)
        for run, res in _outcomes(runs, case_path, out_dir, todo, dask):
            outcome[run.run_id] = res
            if res["status"] == "converged":
                log.run(run)
            if progress:
                what = "converged" if res["status"] == "converged" else f"{res['status']}: {res['error']}"
                print(f"{run.run_id}: " + ", ".join(f"{k}={v}" for k, v in run.values) + f": {what}", file=sys.stderr)
        rows, summary = _rows_and_summary(runs, outcome, out_dir)
        write_csv(os.path.join(out_dir, "sweep.csv"), rows)
        if summary is not None:
            _write_summary(out_dir, summary, runs, rows)
            log.summary(summary, rows)
    finally:
        log.close()
    print(f"wrote {os.path.join(out_dir, 'sweep.csv')}, summary.h5 and recording.rrd")
    failed = [r for r in rows if r["status"] != "converged"]
    if failed:
        why = {}  # runs that failed for the same reason named together
        for r in failed:
            why.setdefault(f"{r['status']}: {r['error']}", []).append(r["run"])
        raise SweepFailed(f"{len(failed)} of {len(rows)} runs did not complete: "
                          + "; ".join(f"{', '.join(ids)} ({msg})" for msg, ids in why.items()))
    return rows


def _read(run_dir: str) -> dict:
    import h5py

    with h5py.File(os.path.join(run_dir, "result.h5"), "r") as f:
        return {"steps": int(f.attrs["steps"]), "converged": bool(f.attrs["converged"]),
                "field": f["field/displacement"][()], "affine": f["field"].attrs["affine"], "axes": f["field"].attrs["axes"]}


class _Moments:
    """Per-voxel mean and population standard deviation over runs added one at a time (Welford's update:
    one field in memory at a time, whatever the number of runs)."""

    def __init__(self):
        self.n = 0
        self.mean = self.m2 = None

    def add(self, x: np.ndarray):
        self.n += 1
        if self.mean is None:
            self.mean, self.m2 = x.astype(np.float64).copy(), np.zeros_like(x, dtype=np.float64)
            return
        delta = x - self.mean
        self.mean += delta / self.n
        self.m2 += delta * (x - self.mean)

    def std(self) -> np.ndarray:
        return np.sqrt(self.m2 / self.n)


def _rows_and_summary(runs, outcome, out_dir):
    """sweep.csv's rows in run order, and the moments over the converged runs (None if none converged): from
    the result files, so a serial sweep, a Dask sweep and a resumed one give the same table."""
    rows = []
    first = None
    disp, mag = _Moments(), _Moments()
    peaks = {}
    meta = None
    for run in runs:
        res = outcome[run.run_id]
        row = {**{k: parse_value(v) for k, v in run.values}, "run": run.run_id, "status": res["status"],
               "error": res["error"], "steps": res["steps"] if res["steps"] is not None else -1, "converged": False,
               "peak_displacement_mm": math.nan, "mean_displacement_mm": math.nan,
               "peak_difference_mm": math.nan, "mean_difference_mm": math.nan}
        if res["status"] == "converged":
            r = _read(os.path.join(out_dir, run.run_id))
            u = r["field"]
            inside = np.all(np.isfinite(u), axis=-1)
            m = np.linalg.norm(u, axis=-1)
            if first is None:
                first = u
            diff = np.linalg.norm(u[inside] - first[inside], axis=-1)
            row.update(steps=r["steps"], converged=r["converged"], peak_displacement_mm=float(m[inside].max()),
                       mean_displacement_mm=float(m[inside].mean()), peak_difference_mm=float(diff.max()),
                       mean_difference_mm=float(diff.mean()))
            disp.add(u)
            mag.add(m)
            peaks[run.run_id] = row["peak_displacement_mm"]
            meta = r
        rows.append(row)
    if meta is None:
        return rows, None
    summary = SimpleNamespace(n=disp.n, displacement_mean=disp.mean, displacement_std=disp.std(),
                              magnitude_mean=mag.mean, magnitude_std=mag.std(), affine=meta["affine"], axes=meta["axes"])
    return rows, summary


def _write_summary(out_dir, s, runs, rows):
    """summary.h5 (and, for NIfTI inputs in 3D, the magnitude's mean and std as NIfTI), written atomically."""
    import h5py

    from . import results

    def write(p):
        with h5py.File(p, "w") as f:
            f.attrs["runs"] = len(rows)
            f.attrs["converged_runs"] = int(s.n)
            f.attrs["version"] = results.VERSION
            g = f.create_group("runs")
            g["id"] = np.array([r["run"] for r in rows], dtype=h5py.string_dtype())
            g["converged"] = np.array([r["status"] == "converged" for r in rows])
            g["peak_displacement_mm"] = np.array([r["peak_displacement_mm"] for r in rows], dtype=np.float64)
            g["peak_displacement_mm"].attrs["unit"] = "mm"
            for k, _ in runs[0].values:
                g[f"parameters/{k}"] = np.array([parse_value(dict(r.values)[k]) for r in runs], dtype=np.float64)
            for name, data in (("displacement/mean", s.displacement_mean), ("displacement/std", s.displacement_std),
                               ("magnitude/mean", s.magnitude_mean), ("magnitude/std", s.magnitude_std)):
                d = f.create_dataset(name, data=data, compression="gzip")
                d.attrs["unit"] = "mm"
            for grp in ("displacement", "magnitude"):
                f[grp].attrs["affine"] = s.affine
                f[grp].attrs["axes"] = s.axes
                f[grp].attrs["runs"] = int(s.n)  # the converged runs the moments are over (population std)

    writers = {"summary.h5": write}
    if s.magnitude_mean.ndim == 3:  # as a 3D run writes its displacement.nii.gz
        writers["summary_magnitude_mean.nii.gz"] = lambda p: results.write_nifti(p, np.nan_to_num(s.magnitude_mean), s.affine)
        writers["summary_magnitude_std.nii.gz"] = lambda p: results.write_nifti(p, np.nan_to_num(s.magnitude_std), s.affine)
    OutputFolder(out_dir, list(writers)).publish(writers)


class _SweepRecording:
    """One recording for the whole sweep, written by the coordinating process from each run's result.h5:
    the run's views under ``sweep/<run-id>/`` and the summary under ``sweep/summary/``."""

    def __init__(self, path: str, case: dict, out_dir: str):
        import rerun as rr

        from .pipeline import load_inputs
        from .recording import sweep_blueprint

        self.out_dir = out_dir
        self.image = load_inputs(case)[0]  # the preoperative image, canonical grid (the runs' frame)
        self.dim = self.image.dim
        self.stream = rr.RecordingStream("fuzzy-mtled-sweep", recording_id=str(uuid.uuid4()))  # its own id
        self.stream.save(path, default_blueprint=sweep_blueprint("sweep/run000/", self.dim, case["classes"]["names"]))

    def run(self, run: Run):
        import h5py

        from .recording import Recorder

        im = self.image
        with h5py.File(os.path.join(self.out_dir, run.run_id, "result.h5"), "r") as f:
            steps = int(f.attrs["steps"])
            mc, est = f["convergence/max_displacement_change"][()], f["convergence/estimated_error"][()]
            nodes, u_nodes = f["nodes/position"][()], f["nodes/displacement"][()]
            loaded = f["nodes/loaded"][()]
            names = [n.decode() if isinstance(n, bytes) else str(n) for n in f["classification/membership"].attrs["classes"]]
            memberships = np.stack([im.from_input(m) for m in f["classification/membership"][()]])
            field = im.from_input(f["field/displacement"][()])
            warped = im.from_input(f["field/warped_image"][()])
        focus = None
        if self.dim == 3:
            c = nodes[loaded].mean(axis=0) if loaded.any() else nodes.mean(axis=0)
            focus = int(np.clip(round((c[2] - im.origin[2]) / im.spacing[2]), 0, im.data.shape[2] - 1))
        rec = Recorder("", self.dim, prefix=f"sweep/{run.run_id}/", stream=self.stream, tolerance=tomllib.loads(run.text)["solver"]["tolerance"])
        rec.start(im.data, SimpleNamespace(names=names, memberships=memberships), focus)
        rec.convergence(0, mc, est)
        rec.model(steps, nodes, u_nodes)
        rec.finish(steps, field, warped)
        self.focus = focus

    def summary(self, s, rows):
        import rerun as rr

        from .recording import display_slice

        im = self.image
        self.stream.set_time("step", sequence=0)
        for name, a in (("magnitude_mean", s.magnitude_mean), ("magnitude_std", s.magnitude_std)):
            sl = display_slice(np.nan_to_num(im.from_input(a)), self.dim, getattr(self, "focus", None)).astype(np.float32)
            self.stream.log(f"sweep/summary/{name}", rr.DepthImage(sl, meter=1.0, colormap="turbo"))
        peaks = np.nan_to_num(np.array([r["peak_displacement_mm"] for r in rows], dtype=np.float64))
        self.stream.log("sweep/summary/peak_displacement_mm", rr.BarChart(peaks))
        self.stream.flush(timeout_sec=10.0)

    def close(self):
        self.stream.flush(timeout_sec=10.0)
        self.stream.disconnect()
