"""``mtled sweep``: every combination of ``--vary`` values, one CSV row and one recording entry per run."""
from __future__ import annotations

import itertools
import os
import uuid

import numpy as np

from preprocessing import InputError

from .case import load_case, parse_value
from .recording import Recorder
from .results import write_csv
from .outputs import OutputFolder
from .run import case_inputs, run_case


def parse_vary(items):
    out = []
    for it in items:
        if "=" not in it:
            raise InputError(f"--vary {it!r}: expected KEY=V1,V2,...")
        key, vals = it.split("=", 1)
        values = [v.strip() for v in vals.split(",") if v.strip()]
        if not values:
            raise InputError(f"--vary {key}: no values")
        out.append((key.strip(), values))
    return out


def run_sweep(case_path: str, vary, out_dir: str, overrides=(), progress=True):
    axes = parse_vary(vary)
    combos = list(itertools.product(*[v for _, v in axes]))
    resolved = []
    for combo in combos:  # validate every combination before running any
        sets = list(overrides) + [f"{k}={v}" for (k, _), v in zip(axes, combo)]
        resolved.append((combo, *load_case(case_path, sets)))
    folder = OutputFolder(out_dir, ("sweep.csv", "recording.rrd"), [case_path] + case_inputs(resolved[0][1]))
    with folder.claim():  # one run of mtled per folder at a time; checked before any work
        return _sweep(axes, resolved, out_dir, progress)


def _sweep(axes, resolved, out_dir, progress):
    rec = None
    rows = []
    first = None
    for i, (combo, case, text) in enumerate(resolved):
        run_id = f"run{i:03d}"
        if rec is None:
            from .recording import blueprint
            import rerun as rr

            stream = rr.RecordingStream("fuzzy-mtled-sweep", recording_id=str(uuid.uuid4()))  # its own id
            stream.save(os.path.join(out_dir, "recording.rrd"), default_blueprint=blueprint("sweep/run000/", 2))
        rec = Recorder("", 2, prefix=f"sweep/{run_id}/", stream=stream)
        s = run_case(case, text, os.path.join(out_dir, run_id), progress=progress, recorder=rec, write=False)
        u = s.field
        inside = np.all(np.isfinite(u), axis=-1)
        if first is None:
            first = u
        diff = np.linalg.norm(u[inside] - first[inside], axis=-1)
        rows.append(
            {**{k: parse_value(v) for (k, _), v in zip(axes, combo)}, "run": run_id, "steps": s.steps, "converged": s.converged,
             "peak_displacement_mm": s.peak_displacement_mm, "mean_displacement_mm": s.mean_displacement_mm,
             "peak_difference_mm": float(diff.max()), "mean_difference_mm": float(diff.mean())}
        )
        print(f"{run_id}: " + ", ".join(f"{k}={v}" for (k, _), v in zip(axes, combo)) + f": steps {s.steps}, peak {s.peak_displacement_mm:.3f} mm, "
              f"max difference from run000 {diff.max():.3f} mm")
    stream.flush()
    stream.disconnect()
    write_csv(os.path.join(out_dir, "sweep.csv"), rows)
    print(f"wrote {os.path.join(out_dir, 'sweep.csv')} and {os.path.join(out_dir, 'recording.rrd')}")
    return rows
