"""The rerun recording (DESIGN §6): convergence curves, images, node cloud and displacement arrows.

Timeline ``step``. Scalar curves go in bulk (``send_columns``) as the solve reports them; the node
cloud and arrows every ``log_every`` steps; images at the start (preoperative, memberships) and the end
(displacement magnitude, warped). The stream is flushed at each report so a viewer can follow a run.
"""
from __future__ import annotations

import os
import shutil
import uuid

import numpy as np

# rerun's Rust side logs its own failures (a full disk) to stderr, around the one error: line a run ends with;
# the failure reaches Python as an exception (Recorder.flush). A user's own RUST_LOG is kept
os.environ.setdefault("RUST_LOG", "off")

import rerun as rr  # noqa: E402
import rerun.blueprint as rrb  # noqa: E402

from .outputs import OutputError, no_space  # noqa: E402

_TURBO = np.array(
    [[48, 18, 59], [70, 107, 227], [40, 188, 235], [50, 241, 152], [164, 252, 60], [238, 208, 51], [248, 122, 23], [202, 42, 4], [122, 4, 3]],
    dtype=np.float64,
)


def colormap(values: np.ndarray, vmax: float | None = None) -> np.ndarray:
    """(n, 3) uint8 turbo-like colours for values in [0, vmax]."""
    v = np.asarray(values, dtype=np.float64)
    vmax = float(np.nanmax(v)) if vmax is None else vmax
    t = np.clip(np.nan_to_num(v / vmax if vmax > 0 else v * 0), 0, 1) * (len(_TURBO) - 1)
    i = np.minimum(t.astype(int), len(_TURBO) - 2)
    f = (t - i)[:, None]
    return ((1 - f) * _TURBO[i] + f * _TURBO[i + 1]).astype(np.uint8)


def display_slice(volume: np.ndarray, dim: int, index: int | None = None) -> np.ndarray:
    """A 2D array for display: rows = -y (anterior up), columns = x. 3D: the axial slice ``index``."""
    a = volume if dim == 2 else volume[:, :, volume.shape[2] // 2 if index is None else index]
    return np.ascontiguousarray(a.swapaxes(0, 1)[::-1])


def blueprint(prefix: str, dim: int) -> rrb.Blueprint:
    view = rrb.Spatial2DView if dim == 2 else rrb.Spatial3DView
    p = prefix
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.TimeSeriesView(origin=f"/{p}convergence", name="convergence"),
                view(origin=f"/{p}model", name="model"),
            ),
            rrb.Grid(
                rrb.Spatial2DView(origin=f"/{p}image/preoperative", name="preoperative"),
                rrb.Spatial2DView(origin=f"/{p}image/displacement_magnitude", name="|u| [mm]"),
                rrb.Spatial2DView(origin=f"/{p}image/warped", name="warped"),
                rrb.Spatial2DView(origin=f"/{p}image/membership", name="memberships"),
            ),
        ),
        collapse_panels=True,
    )


def sweep_blueprint(prefix: str, dim: int) -> rrb.Blueprint:
    """A sweep's layout: the run under ``prefix`` (the first) as :func:`blueprint`, beside the sweep's summary:
    per-voxel mean and standard deviation of |u| across the converged runs, and each run's peak |u|."""
    one = blueprint(prefix, dim).root_container
    return rrb.Blueprint(
        rrb.Horizontal(
            one,
            rrb.Vertical(
                rrb.Spatial2DView(origin="/sweep/summary/magnitude_mean", name="mean |u| [mm]"),
                rrb.Spatial2DView(origin="/sweep/summary/magnitude_std", name="std |u| [mm]"),
                rrb.BarChartView(origin="/sweep/summary/peak_displacement_mm", name="peak |u| per run [mm]"),
            ),
            column_shares=[3, 1],
        ),
        collapse_panels=True,
    )


# Streams whose file writer died (a full disk). Releasing one, or moving it to another sink, can wait for the
# dead writer for good (rerun 0.41; seen in about one run in four), so they are kept until the process ends, and
# the command line ends without releasing them (app/entry.py)
UNRELEASABLE: list = []


class Recorder:
    """One recording stream, saved to ``path``; entity paths under ``prefix`` ("" or "sweep/<id>/")."""

    def __init__(self, path: str, dim: int, prefix: str = "", app_id: str = "fuzzy-mtled", stream=None):
        self.prefix = prefix
        self.dim = dim
        self.path = path if stream is None else ""
        self.complete = 0  # bytes of the file after the last successful flush: whole frames only
        self.broken = False
        if stream is None:
            # a recording id of its own: two recordings opened together in a viewer stay two
            self.rec = rr.RecordingStream(app_id, recording_id=str(uuid.uuid4()))
            self.rec.save(path, default_blueprint=blueprint(prefix, dim))
        else:
            self.rec = stream
        self.slice_index = None
        self.rec.log(f"{prefix}convergence/max_displacement_change", rr.SeriesLines(names="max |u(n+1) - u(n)| [mm]"), static=True)
        self.rec.log(f"{prefix}convergence/estimated_error", rr.SeriesLines(names="estimated error (eq. 9) [mm]"), static=True)

    def _img(self, name, volume, depth=False):
        a = display_slice(volume, self.dim, self.slice_index).astype(np.float32)
        if depth:
            self.rec.log(f"{self.prefix}image/{name}", rr.DepthImage(np.nan_to_num(a), meter=1.0, colormap="turbo"))
        else:
            self.rec.log(f"{self.prefix}image/{name}", rr.Image(a))

    def start(self, image: np.ndarray, classification, focus_index: int | None = None):
        self.slice_index = focus_index
        self.rec.set_time("step", sequence=0)
        self._img("preoperative", image)
        for name, u in zip(classification.names, classification.memberships):
            self._img(f"membership/{name}", u)

    def convergence(self, first_step: int, max_change: np.ndarray, estimated_error: np.ndarray):
        steps = np.arange(first_step, first_step + len(max_change))
        idx = [rr.TimeColumn("step", sequence=steps)]
        self.rec.send_columns(f"{self.prefix}convergence/max_displacement_change", indexes=idx, columns=rr.Scalars.columns(scalars=max_change))
        self.rec.send_columns(f"{self.prefix}convergence/estimated_error", indexes=idx, columns=rr.Scalars.columns(scalars=estimated_error))

    def model(self, step: int, nodes: np.ndarray, displacement: np.ndarray, vmax: float | None = None):
        self.rec.set_time("step", sequence=step)
        mag = np.linalg.norm(displacement, axis=1)
        colors = colormap(mag, vmax)
        if self.dim == 2:
            self.rec.log(f"{self.prefix}model/nodes", rr.Points2D(nodes, colors=colors, radii=0.8))
            self.rec.log(f"{self.prefix}model/displacement", rr.Arrows2D(origins=nodes, vectors=displacement, colors=colors))
        else:
            self.rec.log(f"{self.prefix}model/nodes", rr.Points3D(nodes, colors=colors, radii=0.8))
            self.rec.log(f"{self.prefix}model/displacement", rr.Arrows3D(origins=nodes, vectors=displacement, colors=colors))

    def finish(self, step: int, field: np.ndarray | None, warped: np.ndarray | None):
        self.rec.set_time("step", sequence=step)
        if field is not None:
            self._img("displacement_magnitude", np.linalg.norm(field, axis=-1), depth=True)
        if warped is not None:
            self._img("warped", warped)
        self.flush()

    def flush(self):
        """Push what is logged to the file. If the file cannot take it (a full disk), cut it back to its last
        complete frame, so that it stays readable, and raise OutputError; later calls do nothing."""
        if self.broken:
            return
        try:
            self.rec.flush(timeout_sec=10.0)
        except RuntimeError as exc:
            self.broken = True
            UNRELEASABLE.append(self.rec)
            if self.path and os.path.exists(self.path):  # no whole frame at all: no file
                os.truncate(self.path, self.complete) if self.complete else os.remove(self.path)
            full = no_space(exc) or (self.path and shutil.disk_usage(os.path.dirname(os.path.abspath(self.path))).free < 1 << 16)
            why = "no space left on device" if full else str(exc)
            raise OutputError(f"cannot write {self.path or 'the recording'}: {why}; it keeps the steps logged before") from None
        if self.path:
            self.complete = os.path.getsize(self.path)

    def close(self):
        self.flush()
        if not self.broken:
            self.rec.disconnect()
