"""One simulation from a resolved case: prepare, solve, write results and the recording."""
from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass

import numpy as np

from fuzzy_mtled.preprocessing.fields import approximated_at_nodes
from fuzzy_mtled.taichi_kernels.relaxation import load_ramp
from fuzzy_mtled.taichi_kernels.relax import SolveFailed

from . import results
from .outputs import OutputFolder
from .recording import Recorder
from .runtime import generation

OUTPUTS = ("result.h5", "recording.rrd", "displacement.nii.gz", "warped.nii.gz", "transform_itk.nii.gz", "model.vtu")
STAGE_OUTPUTS = ("displacement.nii.gz", "warped.nii.gz")  # a staged case's, per stage in <stage name>/ (NIfTI-like inputs)


def outputs_of(case: dict) -> tuple:
    """The output names of a run of ``case``: OUTPUTS, and a staged case's STAGE_OUTPUTS in a folder per stage."""
    return OUTPUTS + tuple(f"{st['name']}/{n}" for st in case.get("stage", []) for n in STAGE_OUTPUTS)


@dataclass
class RunSummary:
    nodes: int
    integration_points: int
    steps: int
    converged: bool
    peak_displacement_mm: float
    mean_displacement_mm: float
    preprocess_s: float  # s, the image to a model with its solver compiled (api.prepared_case)
    solve_s: float
    wall_s: float
    node_displacement: np.ndarray  # (N, d) mm, approximated
    field: np.ndarray  # (*image shape, d) mm
    nodal: np.ndarray  # (N, d) mm, MLS nodal parameters (evaluate elsewhere with the model's shape functions)
    max_change: np.ndarray  # (steps,) mm, max |u^{n+1} - u^n| per step (paper Figure 10)
    model: object  # the preprocessing Model the run solved
    strain_ratio: float = float("nan")  # relax.strain_sampling_ratio of the result (about 1; > 1.5 fails)


class _Progress:
    """Progress on stderr: a bar on a terminal; in a log (stderr not a terminal) a line every LOG_SECONDS."""

    LOG_SECONDS = 5.0

    def __init__(self, total: int, enabled: bool):
        self.bar = None
        self.log = enabled and not sys.stderr.isatty()
        self.total = total
        self.t0 = self.last = time.perf_counter()
        if enabled and sys.stderr.isatty():
            from rich.console import Console
            from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

            self.bar = Progress(
                TextColumn("relaxing"), BarColumn(), TextColumn("step {task.completed}"), TextColumn("{task.fields[err]}"),
                TimeRemainingColumn(), console=Console(stderr=True), transient=True,
            )
            self.task = self.bar.add_task("relax", total=total, err="")
            self.bar.start()

    def update(self, step: int, est: float, window: float = math.nan):
        """``est`` eq. 9 [mm]; ``window`` the windowed estimate [mm], which decides the stop once eq. 9 holds."""
        err = f"eq. 9 {est:.3g} mm" + (f", windowed {window:.3g} mm" if math.isfinite(window) else "")
        if self.bar is not None:
            self.bar.update(self.task, completed=step, err=err)
        elif self.log and time.perf_counter() - self.last >= self.LOG_SECONDS:
            self.last = time.perf_counter()
            print(f"relaxing: step {step} of at most {self.total}, {err}, {self.last - self.t0:.0f} s", file=sys.stderr, flush=True)

    def close(self):
        if self.bar is not None:
            self.bar.stop()


def as_volume(a: np.ndarray, dim: int) -> np.ndarray:
    """A 2D case's (``dim`` 2) image (X, Y) or in-plane field (X, Y, 2) as the one-slice volume its file holds,
    (X, Y, 1) or (X, Y, 1, 2) (ITK reads such a file as a 2D image, with 2D vectors); a 3D case's unchanged."""
    a = np.asarray(a)
    if dim == 3:
        return a
    return a[:, :, None] if a.ndim == 2 else a[:, :, None, :]


def nifti_displacement(field_in: np.ndarray, removed: np.ndarray, image) -> np.ndarray:
    """The displacement volume a NIfTI output holds: 0 outside the brain (an identity transform for viewers), NaN
    where a resection removed tissue (``removed`` on the canonical grid; ``field_in`` in the input's order)."""
    out = np.nan_to_num(field_in)
    if removed.any():
        gone = as_volume(image.to_input(removed), image.dim)
        out[gone] = np.nan
    return out


def case_inputs(case: dict) -> list:
    """The files a resolved case reads (image, channels, mask, loading CSV): an output must never replace one."""
    img = case["image"]
    stages = [st.get("loading", {}).get("path") or st.get("resection", {}).get("mask") or "" for st in case.get("stage", ())]
    return [img["path"], *img["channels"], img.get("mask") or "", case["loading"].get("path") or "", *stages]


_POOL: dict = {}  # the last run's solver and the Taichi generation it lives in (solver_for)


def solver_for(system, max_steps: int, precision: str):
    """A TLEDSolver for ``system``: the last run's, with the new model loaded, where the layout is the same (a
    sweep over materials or loads, verify's studies), else a new one, the last one closed so that a sweep's
    fields do not pile up. A new solver compiles its kernels (Taichi's offline cache serves only a process's
    first instance; docs/performance.md)."""
    from fuzzy_mtled.taichi_kernels.solver import TLEDSolver

    old = _POOL.pop("solver", None)
    if old is not None and _POOL.pop("generation", None) == generation():
        if old.fits(system, max_steps, precision):
            old.load(system)
            _POOL.update(solver=old, generation=generation())
            return old
        old.close()
    solver = TLEDSolver(system, max_steps, precision)
    _POOL.update(solver=solver, generation=generation())
    return solver


def _solve(case, case_text, folder, opened, rec, bar, t0):
    """The part of :func:`run_case` that runs with the recording open: the opened case's stages solved
    (api.OpenCase.solve), the recording fed as they go, then the outputs published."""
    prepared = opened.prepared
    model = prepared.model
    sol_cfg = case["solver"]
    focus = None
    if model.dim == 3:
        c = model.nodes[model.loading.loaded].mean(axis=0) if model.loading.loaded.any() else model.nodes.mean(axis=0)
        focus = int(np.clip(round((c[2] - model.domain.origin[2]) / model.domain.spacing[2]), 0, model.domain.mask.shape[2] - 1))
    if rec is not None:
        rec.start(prepared.image.data, model.classification, focus)
    log_every = sol_cfg["log_every"]
    state = {"next_log": 0, "offset": 0, "model": model}  # offset: the steps of the stages before (one timeline)
    staged = len(opened.plan()) > 1

    def peak_of(m):
        return float(np.linalg.norm(m.loading.prescribed, axis=1).max()) if m.loading.loaded.any() else None

    def report(solver, first, mc, est, window=math.nan):
        step = state["offset"] + first + len(mc)
        bar.update(step, float(est[-1]) if len(est) else float("nan"), window)
        if rec is None:
            return
        rec.convergence(state["offset"] + first, mc, est)
        m = state["model"]
        if step >= state["next_log"]:
            rec.model(step, m.nodes, approximated_at_nodes(m, solver.displacement()), peak_of(m))
            if m.loading.blade is not None:  # where the load ramp has moved it
                rec.blade(step, m.loading.blade.box(load_ramp(first + len(mc), sol_cfg["ramp_steps"])))
            state["next_log"] = step + log_every
        rec.flush()

    def on_stage(k, name, m, steps_before):
        state["offset"] = steps_before
        state["model"] = m
        if rec is not None and staged:
            rec.stage(k, name)

    t1 = time.perf_counter()
    try:
        sol = opened.solve(report=report, on_stage=on_stage)
    except SolveFailed as exc:
        if rec is not None:  # keep the last state beside the convergence curve
            r, m = exc.result, state["model"]
            rec.model(state["offset"] + r.steps, m.nodes, approximated_at_nodes(m, r.nodal), peak_of(m))
        raise
    t_solve = time.perf_counter() - t1
    last = sol.last
    if rec is not None:
        rec.model(sol.steps, last.model.nodes, last.node_displacement, peak_of(last.model))
        if last.model.loading.blade is not None:
            rec.blade(sol.steps, last.model.loading.blade.box(1.0))
        rec.finish(sol.steps, last.field, last.warped)
    if folder is not None:
        last.run.seconds = time.perf_counter() - t0
        publish(folder, case_text, prepared.image, sol.stages, staged)
    return sol, t_solve


def publish(folder, case_text, image, stages, staged: bool, extra=None) -> None:
    """Write a solve's outputs into ``folder``: all result files appear together, or none does
    (outputs.OutputFolder.publish). They keep the input's voxel order and affine (Image.to_input). ``stages``: the
    api.StageResult of each stage (the last one's at the top level); ``staged``: also each stage's own
    (``/stages/<k>``, a folder per stage); ``extra``: more {name: writer(path)}."""
    last = stages[-1]
    model, run, removed = last.model, last.run, last.removed
    writers = dict(extra or {})
    if model.dim == 3 or image.input_affine is not None:  # a volume, or a single-slice NIfTI/NRRD file
        affine = image.output_affine
        fld, wrp, bck = (as_volume(image.to_input(a), model.dim) for a in (last.field, last.warped, last.pullback))
        writers["displacement.nii.gz"] = lambda p: results.write_nifti(p, nifti_displacement(fld, removed, image), affine)
        writers["warped.nii.gz"] = lambda p: results.write_nifti(p, wrp, affine)
        writers["transform_itk.nii.gz"] = lambda p: results.write_itk_displacement(p, bck, affine)
        for st in stages if staged else ():  # each stage's in its own folder
            sf, sw = as_volume(image.to_input(st.field), model.dim), as_volume(image.to_input(st.warped), model.dim)
            writers[f"{st.name}/displacement.nii.gz"] = (
                lambda p, sf=sf, rm=st.removed: results.write_nifti(p, nifti_displacement(sf, rm, image), affine))
            writers[f"{st.name}/warped.nii.gz"] = lambda p, sw=sw: results.write_nifti(p, sw, affine)
    per_stage = None
    if staged:
        per_stage = [dict(name=st.name, model=st.model, run=st.run, removed=st.removed,
                          node_displacement=st.node_displacement, field=st.field, warped=st.warped) for st in stages]
    writers["result.h5"] = lambda p: results.write_results(p, case_text, model, run, last.node_displacement, last.field,
                                                           last.warped, image, per_stage)
    writers["model.vtu"] = lambda p: results.write_vtu(p, model, last.node_displacement, run.nodal)
    folder.publish(writers)


def run_case(case: dict, case_text: str, out_dir: str, progress: bool = True, recorder: Recorder | None = None,
             write: bool = True, memberships: np.ndarray | None = None, record: bool = True,
             threads: int | None = None, connect: str | None = None) -> RunSummary:
    """Run ``case``; writes DIR/result.h5 (+ NIfTI for 3D) and DIR/recording.rrd unless ``write`` is false.

    ``memberships`` (C, *image shape) replaces the fuzzy classification (studies: hard labels as one-hot
    memberships). ``record`` false: no recording of its own (a sweep's worker; the sweep records). ``threads``:
    Taichi's CPU thread count (default: all cores). ``connect``: a rerun+http:// URL the recording also streams
    to while the run solves (a viewer's). Raises InputError (bad input) or SolveFailed (diverged /
    not converged: no result file is written).
    """
    t0 = time.perf_counter()
    if not write:
        return _run(case, case_text, None, progress, recorder, memberships, t0, record, threads, connect)
    folder = OutputFolder(out_dir, outputs_of(case), case_inputs(case))
    with folder.claim():  # checked and locked before any work; released however the run ends
        return _run(case, case_text, folder, progress, recorder, memberships, t0, record, threads, connect)


def _run(case, case_text, folder, progress, recorder, memberships, t0, record=True, threads=None, connect=None) -> RunSummary:
    from .api import prepared_case

    sol_cfg = case["solver"]
    opened = prepared_case(case, case_text, memberships, threads)  # all input validation, then Taichi
    model = opened.prepared.model
    t_pre = time.perf_counter() - t0
    if folder is not None:
        folder.clean()
        # the recording's opening frames (the preoperative image and one per class, float32 slices) and the
        # blueprint's room: recording.Recorder.start
        plane = int(np.prod(opened.image.data.shape[:2]))
        folder.require(4 * plane * (1 + len(model.classification.names)) + (64 << 10))
    own = recorder is None and folder is not None and record
    rec = Recorder(folder.file("recording.rrd"), model.dim, classes=model.classification.names,
                   tolerance=sol_cfg["tolerance"], connect=connect) if own else recorder
    bar = _Progress(sol_cfg["max_steps"], progress)
    try:  # whatever ends the run (failure, Ctrl-C, SIGTERM), the recording is flushed and closed
        sol, t_solve = _solve(case, case_text, folder, opened, rec, bar, t0)
    finally:
        bar.close()
        if rec is not None:
            rec.flush()
            if own:
                rec.close()
    last = sol.last
    model, run, field = last.model, last.run, last.field
    mag = np.linalg.norm(field[model.domain.mask], axis=-1)  # the last stage's brain (a resection's voxels are gone)
    return RunSummary(
        nodes=model.n_nodes,
        integration_points=model.n_points,
        steps=sol.steps,
        converged=run.converged,
        peak_displacement_mm=float(mag.max()),
        mean_displacement_mm=float(mag.mean()),
        preprocess_s=t_pre,
        solve_s=t_solve,
        wall_s=time.perf_counter() - t0,
        node_displacement=last.node_displacement,
        field=field,
        nodal=run.nodal,
        max_change=run.max_change,
        model=model,
        strain_ratio=run.strain_ratio,
    )
