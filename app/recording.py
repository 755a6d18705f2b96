"""The rerun recording (docs/formats.md, Recording): convergence curves, images, node cloud and displacement arrows.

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


def blueprint(prefix: str, dim: int, classes=()) -> rrb.Blueprint:
    """The default layout: convergence (log10, with the tolerance) over the model, beside the images: the
    preoperative one, |u|, the warped one and one view per membership class in ``classes``."""
    view = rrb.Spatial2DView if dim == 2 else rrb.Spatial3DView
    p = prefix
    images = [
        rrb.Spatial2DView(origin=f"/{p}image/preoperative", name="preoperative"),
        rrb.Spatial2DView(origin=f"/{p}image/displacement_magnitude", name="|u| [mm]"),
        rrb.Spatial2DView(origin=f"/{p}image/warped", name="warped"),
    ] + [rrb.Spatial2DView(origin=f"/{p}image/membership/{c}", name=f"membership: {c}") for c in classes]
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.TimeSeriesView(origin=f"/{p}convergence/log10", name="convergence (log10 mm)"),
                view(origin=f"/{p}model", name="model"),
            ),
            rrb.Grid(*images),
        ),
        rrb.TimePanel(state="collapsed"),
        collapse_panels=True,
    )


def sweep_blueprint(prefix: str, dim: int, classes=()) -> rrb.Blueprint:
    """A sweep's layout: the run under ``prefix`` (the first) as :func:`blueprint`, beside the sweep's summary:
    per-voxel mean and standard deviation of |u| across the converged runs, and each run's peak |u|."""
    one = blueprint(prefix, dim, classes).root_container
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


# distinct colours for the convergence series (RGB)
_COLOURS = {"max_displacement_change": [31, 119, 180], "estimated_error": [255, 127, 14], "tolerance": [120, 120, 120]}
_NAMES = {"max_displacement_change": "max |u(n+1) - u(n)| [mm]", "estimated_error": "estimated error (eq. 9) [mm]",
          "tolerance": "tolerance [mm]"}


def classification_markdown(classification) -> str:
    """The classification report (preprocessing.model.Classification.report) as a markdown table."""
    def vals(v):
        return "-" if v is None else ", ".join(f"{x:.4g}" for x in v)
    rows = ["| class | init | centroid | fixed | volume fraction | core voxels | core membership |", "|---|---|---|---|---|---|---|"]
    for r in classification.report():
        rows.append(f"| {r['name']} | {vals(r['init'])} | {vals(r['centroid'])} | {'yes' if r['fixed'] else 'no'} | "
                    f"{100 * r['fraction']:.2f} % | {r['core_voxels']} | {r['core_membership']:.2f} |")
    return "\n".join(rows)


class Recorder:
    """One recording stream, saved to ``path``; entity paths under ``prefix`` ("" or "sweep/<id>/").

    The convergence series are logged as docs/formats.md names them (mm) and, for the default view, as log10 of mm under
    ``convergence/log10/`` beside the tolerance (the viewer's plots have no log axis; on a linear one the first
    steps' millimetres hide the tail that decides convergence). 2D model views draw +y upwards like the image
    views (:func:`display_slice`), by a mirror transform on the model's entities: their data stay world mm. The end-of-run images are static, so a viewer shows them at any time.
    """

    def __init__(self, path: str, dim: int, prefix: str = "", app_id: str = "fuzzy-mtled", stream=None, classes=(),
                 tolerance: float | None = None, connect: str | None = None):
        """``connect``: also stream to the viewer (or gRPC proxy) at that rerun+http:// URL while the run solves."""
        self.prefix = prefix
        self.dim = dim
        self.path = path if stream is None else ""
        self.complete = 0  # bytes of the file after the last successful flush: whole frames only
        self.broken = False
        self.tolerance = tolerance
        if stream is None:
            # a recording id of its own: two recordings opened together in a viewer stay two
            self.rec = rr.RecordingStream(app_id, recording_id=str(uuid.uuid4()))
            if connect:
                self.rec.set_sinks(rr.FileSink(path), rr.GrpcSink(connect), default_blueprint=blueprint(prefix, dim, classes))
            else:
                self.rec.save(path, default_blueprint=blueprint(prefix, dim, classes))
        else:
            self.rec = stream
        self.slice_index = None
        for key in ("max_displacement_change", "estimated_error"):
            self.rec.log(f"{prefix}convergence/{key}", rr.SeriesLines(names=_NAMES[key], colors=[_COLOURS[key]]), static=True)
        for key in _NAMES:
            self.rec.log(f"{prefix}convergence/log10/{key}", rr.SeriesLines(names="log10 " + _NAMES[key], colors=[_COLOURS[key]],
                                                                            widths=1.0 if key == "tolerance" else 2.0), static=True)
        if dim == 3:  # world millimetres are RAS: x right, y anterior, z superior (up)
            self.rec.log(f"{prefix}model", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        else:  # rerun's 2D views draw +y downwards; the image views show anterior up: the same by a mirror, the data in mm
            for name in ("nodes", "displacement", "blade"):
                self.rec.log(f"{prefix}model/{name}", rr.Transform3D(mat3x3=[[1.0, 0, 0], [0, -1.0, 0], [0, 0, 1.0]]), static=True)

    def _img(self, name, volume, depth=False, static=False):
        a = display_slice(volume, self.dim, self.slice_index).astype(np.float32)
        if depth:  # rerun's own colour map and value range: the viewer shows the value under the cursor
            rng = [0.0, float(max(np.nanmax(a), 1e-9))]
            self.rec.log(f"{self.prefix}image/{name}", rr.DepthImage(np.nan_to_num(a), meter=1.0, colormap="turbo", depth_range=rng), static=static)
        else:
            self.rec.log(f"{self.prefix}image/{name}", rr.Image(a), static=static)

    def start(self, image: np.ndarray, classification, focus_index: int | None = None):
        self.slice_index = focus_index
        self.rec.set_time("step", sequence=0)
        self._img("preoperative", image, static=True)
        for name, u in zip(classification.names, classification.memberships):
            self._img(f"membership/{name}", u, static=True)
        if hasattr(classification, "report"):
            self.rec.log(f"{self.prefix}classification/report", rr.TextDocument(classification_markdown(classification),
                                                                                 media_type=rr.MediaType.MARKDOWN), static=True)

    def convergence(self, first_step: int, max_change: np.ndarray, estimated_error: np.ndarray):
        steps = np.arange(first_step, first_step + len(max_change))
        idx = [rr.TimeColumn("step", sequence=steps)]
        series = {"max_displacement_change": np.asarray(max_change, np.float64), "estimated_error": np.asarray(estimated_error, np.float64)}
        for key, v in series.items():
            self.rec.send_columns(f"{self.prefix}convergence/{key}", indexes=idx, columns=rr.Scalars.columns(scalars=v))
            with np.errstate(divide="ignore", invalid="ignore"):
                lg = np.log10(np.where(v > 0, v, np.nan))  # 0 (an exact state) has no logarithm: a gap
            self.rec.send_columns(f"{self.prefix}convergence/log10/{key}", indexes=idx, columns=rr.Scalars.columns(scalars=lg))
        if self.tolerance and len(steps):
            ends = steps[[0, -1]]
            self.rec.send_columns(f"{self.prefix}convergence/log10/tolerance", indexes=[rr.TimeColumn("step", sequence=ends)],
                                  columns=rr.Scalars.columns(scalars=np.full(2, np.log10(self.tolerance))))

    def model(self, step: int, nodes: np.ndarray, displacement: np.ndarray, vmax: float | None = None):
        self.rec.set_time("step", sequence=step)
        mag = np.linalg.norm(displacement, axis=1)
        colors = colormap(mag, vmax)
        if self.dim == 2:  # world mm; drawn anterior up by the mirror logged in __init__
            self.rec.log(f"{self.prefix}model/nodes", rr.Points2D(nodes, colors=colors, radii=0.8))
            self.rec.log(f"{self.prefix}model/displacement", rr.Arrows2D(origins=nodes, vectors=displacement, colors=colors))
        else:
            self.rec.log(f"{self.prefix}model/nodes", rr.Points3D(nodes, colors=colors, radii=0.8))
            self.rec.log(f"{self.prefix}model/displacement", rr.Arrows3D(origins=nodes, vectors=displacement, colors=colors))

    def blade(self, step: int, edges: np.ndarray):
        """A retraction's blade at ``step``: the edges (k, 2, d) mm of its box (Blade.box) under ``model/blade``."""
        self.rec.set_time("step", sequence=step)
        strips = rr.LineStrips2D(edges, colors=[(230, 230, 230)]) if self.dim == 2 else rr.LineStrips3D(edges, colors=[(230, 230, 230)])
        self.rec.log(f"{self.prefix}model/blade", strips)

    def update(self, index: int, field: np.ndarray, warped: np.ndarray, status: str):
        """``mtled serve``'s update ``index`` (from 1): its |u| and warped images and its status, on the timeline
        ``update``."""
        self.rec.set_time("update", sequence=index)
        self._img("displacement_magnitude", np.linalg.norm(field, axis=-1), depth=True)
        self._img("warped", warped)
        self.rec.log(f"{self.prefix}update", rr.TextLog(status))
        self.flush()

    def stage(self, index: int, name: str):
        """A staged run's stage ``index`` (from 0) begins: the timeline ``stage`` and its name under ``stage``."""
        self.rec.set_time("stage", sequence=index)
        self.rec.log(f"{self.prefix}stage", rr.TextLog(f"stage {index}: {name}"))

    def finish(self, step: int, field: np.ndarray | None, warped: np.ndarray | None):
        self.rec.set_time("step", sequence=step)
        if field is not None:
            self._img("displacement_magnitude", np.linalg.norm(field, axis=-1), depth=True, static=True)
        if warped is not None:
            self._img("warped", warped, static=True)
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
