"""``mtled warp``: a run's predicted deformation applied to other data of the preoperative space.

* An image (NIfTI, any grid, e.g. a 1 mm label map beside a 2 mm run): each output voxel centre y of the image's
  own grid takes the image's value at y + d(y), d the pull-back (``preprocessing.fields.pullback_field``)
  interpolated from the run's grid: linear, or nearest for label maps, which keep their values and dtype.
  The output has the image's affine, voxel order and header.
* Points (a CSV of landmarks or fibre-tract points, mm, the input's world frame): each moves to x + u(x), u the
  forward displacement interpolated from the run's voxel field (extended outside the brain by its nearest value).
"""
from __future__ import annotations

import csv
import os

import h5py
import numpy as np
from scipy import ndimage

from fuzzy_mtled.preprocessing import InputError
from fuzzy_mtled.preprocessing.fields import pullback_field

from .results import save_nifti, write_csv


def _run_field(run_dir: str, stage: str | None = None):
    """(field (*shape, d) mm in the run's input voxel order, NaN outside the brain; affine (d+1, d+1)), of the stage
    named ``stage`` of a staged run (default: the last, the top-level field)."""
    path = os.path.join(run_dir, "result.h5")
    if not os.path.isfile(path):
        raise InputError(f"{run_dir}: no result.h5 (a run's output folder is needed)")
    try:
        with h5py.File(path, "r") as f:
            field = f["field/displacement"][()] if stage is None else _stage_field(f, path, stage)
            affine = np.asarray(f["field"].attrs["affine"], dtype=np.float64)
    except KeyError as exc:
        raise InputError(f"{path}: no {exc.args[0] if exc.args else 'field'} (written by an older mtled?)") from None
    except OSError as exc:
        raise InputError(f"{path}: cannot read ({exc})") from None
    d = field.shape[-1]
    if affine.shape == (4, 4) and d == 2:  # a 2D NIfTI's own affine: its third axis is the singleton
        affine = affine[np.ix_([0, 1, 3], [0, 1, 3])]
    R = affine[:d, :d]
    if np.abs(R - np.diag(np.diag(R))).max() > 1e-9 * np.abs(np.diag(R)).max():
        raise InputError(f"{path}: /field affine is not axis-aligned")
    return field, affine


def _stage_field(f, path: str, stage: str) -> np.ndarray:
    """The displacement field of the stage named ``stage`` in an open result.h5 (InputError naming the stages)."""
    names = {f[f"stages/{k}"].attrs["name"]: k for k in f["stages"]} if "stages" in f else {}
    if stage not in names:
        have = ", ".join(names) if names else "none: not a staged run"
        raise InputError(f"{path}: --stage {stage}: no such stage (stages: {have})")
    return f[f"stages/{names[stage]}/field/displacement"][()]


def _extended(field: np.ndarray) -> np.ndarray:
    """The field with every NaN voxel (outside the brain) given its nearest inside voxel's value."""
    inside = np.all(np.isfinite(field), axis=-1)
    if inside.all():
        return field
    _, idx = ndimage.distance_transform_edt(~inside, return_indices=True)
    return field[tuple(idx)]


def _sample(grid_values: np.ndarray, affine: np.ndarray, x: np.ndarray, order: int = 1) -> np.ndarray:
    """Values (n, k) of the (*shape, k) array on the grid of ``affine`` at world points ``x`` (n, d) mm."""
    d = x.shape[1]
    c = (np.linalg.inv(affine) @ np.concatenate([x, np.ones((len(x), 1))], axis=1).T)[:d]
    return np.stack([ndimage.map_coordinates(grid_values[..., k], c, order=order, mode="nearest")
                     for k in range(grid_values.shape[-1])], axis=1)


def warp_image_file(run_dir: str, image_path: str, out_path: str, labels: bool = False, stage: str | None = None) -> None:
    """Write ``image_path`` (NIfTI in the preoperative space) deformed by the run in ``run_dir`` (its stage ``stage``)
    to ``out_path``."""
    import nibabel as nib

    field, affine = _run_field(run_dir, stage)
    d = field.shape[-1]
    if not image_path.lower().endswith((".nii", ".nii.gz")) or not os.path.isfile(image_path):
        raise InputError(f"{image_path}: no such NIfTI image")
    try:
        img = nib.load(image_path)
        data = np.asarray(img.dataobj)
    except Exception as exc:
        raise InputError(f"{image_path}: cannot read NIfTI image ({type(exc).__name__})") from None
    if data.ndim != d and not (d == 2 and data.ndim == 3 and data.shape[2] == 1):
        raise InputError(f"{image_path}: a {data.ndim}D image for a {d}D run")
    plane = data.reshape(data.shape[:2]) if d == 2 else data
    A = np.asarray(img.affine, dtype=np.float64)
    A = A[np.ix_([0, 1, 3], [0, 1, 3])] if d == 2 else A
    spacing = np.diag(affine)[:d]  # signed: a flipped axis runs toward -x
    back = pullback_field(spacing, field)
    y = np.indices(plane.shape).reshape(d, -1).T.astype(np.float64)
    y = (A @ np.concatenate([y, np.ones((len(y), 1))], axis=1).T)[:d].T  # the image's voxel centres, world mm
    X = y + _sample(back, affine, y)
    c = (np.linalg.inv(A) @ np.concatenate([X, np.ones((len(X), 1))], axis=1).T)[:d]
    values = ndimage.map_coordinates(plane.astype(np.float64), c, order=0 if labels else 1, mode="nearest")
    out = values.reshape(plane.shape)
    out = out.astype(data.dtype if labels else np.float32).reshape(data.shape)
    hdr = img.header.copy()
    hdr.set_data_dtype(out.dtype)
    if not labels:
        hdr["scl_slope"], hdr["scl_inter"] = np.nan, np.nan  # values as computed, not rescaled
    save_nifti(nib.Nifti1Image(out, img.affine, hdr), out_path)


def warp_points_file(run_dir: str, points_path: str, out_path: str, stage: str | None = None) -> int:
    """Move the points of ``points_path`` (CSV, header x,y[,z], mm; other columns carried along) by the run's
    displacement (of its stage ``stage``); writes ``out_path`` with the same columns. Returns the number of points."""
    field, affine = _run_field(run_dir, stage)
    d = field.shape[-1]
    axes = ["x", "y", "z"][:d]
    try:
        with open(points_path, newline="", encoding="utf-8-sig") as f:
            rows = list(csv.DictReader(f))
    except FileNotFoundError:
        raise InputError(f"{points_path}: no such file") from None
    if not rows or any(a not in rows[0] for a in axes):
        raise InputError(f"{points_path}: expected a header with columns {','.join(axes)} and at least one row")
    try:
        x = np.array([[float(r[a]) for a in axes] for r in rows])
    except (TypeError, ValueError):
        raise InputError(f"{points_path}: a coordinate is not a number") from None
    if not np.all(np.isfinite(x)):
        raise InputError(f"{points_path}: non-finite coordinate")
    moved = x + _sample(_extended(field), affine, x)
    for r, m in zip(rows, moved):
        r.update({a: repr(float(v)) for a, v in zip(axes, m)})
    write_csv(out_path, rows)
    return len(rows)
