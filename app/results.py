"""Results file (docs/formats.md, HDF5) and NIfTI outputs, written atomically (temporary name, then rename)."""
from __future__ import annotations

import io
import os

import h5py
import numpy as np

try:  # one source: the distribution's metadata (pyproject.toml)
    from importlib.metadata import PackageNotFoundError, version

    VERSION = version("fuzzy-mtled")
except PackageNotFoundError:  # run from a source tree that was never installed
    VERSION = "unknown"


def _tmp(path):
    return os.path.join(os.path.dirname(path) or ".", "." + os.path.basename(path) + ".partial")


def write_csv(path: str, rows: list) -> None:
    """Rows (dicts with the same keys) as a CSV table with a header, written atomically; nothing if empty."""
    import csv

    if not rows:
        return
    tmp = _tmp(path)
    with open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    os.replace(tmp, path)


def write_text(path: str, text: str) -> None:
    """A text file, written atomically."""
    tmp = _tmp(path)
    with open(tmp, "w") as f:
        f.write(text)
    os.replace(tmp, path)


def blade_size(blade) -> np.ndarray:
    """(d,) mm: a blade's thickness, height and (3D) width, along its frame's rows."""
    return np.concatenate([[2 * blade.radius], 2 * blade.half + 2 * blade.radius])


def write_results(path: str, case_text: str, model, run, node_displacement, field, warped, image=None, stages=None) -> None:
    """Write result.h5; ``run`` is a taichi_kernels.relax.Solution; ``field``, ``warped`` and the memberships on the
    canonical grid, written in the voxel order of ``image`` (a preprocessing Image: its ``to_input``), whose
    affine and axes ``/field`` carries. ``stages``: per stage a dict of ``name``, ``model``, ``run``, ``removed``
    (*image shape,) bool (the voxels resected up to it), ``node_displacement`` and ``field``, written to
    ``/stages/<k>/`` (docs/formats.md); the top-level datasets are the last stage's. The file is built in memory and written in one
    piece: HDF5 meeting a full disk mid-file raised from its flush and crashed the process on close."""
    tmp = _tmp(path)
    buf = io.BytesIO()
    try:
        with h5py.File(buf, "w") as f:
            f.attrs["case"] = case_text
            f.attrs["converged"] = bool(run.converged)
            f.attrs["steps"] = int(run.steps)
            f.attrs["wall_seconds"] = float(run.seconds)
            f.attrs["version"] = VERSION
            f.attrs["strain_ratio"] = float(run.strain_ratio)  # relax.strain_sampling_ratio of the result

            def ds(name, data, unit):
                d = f.create_dataset(name, data=data, compression="gzip" if np.asarray(data).size > 4096 else None)
                d.attrs["unit"] = unit
                return d

            ds("nodes/position", model.nodes, "mm")
            ds("nodes/displacement", node_displacement, "mm")
            ds("nodes/loaded", model.loading.loaded, "1")
            ds("nodes/contact", model.loading.contact, "1")
            ds("integration/position", model.points, "mm")
            ds("integration/weight", model.weights, f"mm^{model.dim}")
            ds("integration/E", model.E, "Pa")
            ds("integration/nu", model.nu, "1")
            own = (lambda a, lead=0: a) if image is None else image.to_input
            m = ds("classification/membership", own(model.classification.memberships, lead=1), "1")
            m.attrs["classes"] = np.array(model.classification.names, dtype=h5py.string_dtype())
            write_classification_report(f, model.classification, model.dim)
            ds("field/displacement", own(field), "mm")
            ds("field/warped_image", own(warped), "image intensity")
            if image is not None:
                f["field"].attrs["affine"] = image.output_affine  # voxel index -> world mm, the input's own
                f["field"].attrs["axes"] = image.axes  # the input's voxel axes, kept
            ds("convergence/max_displacement_change", run.max_change, "mm")
            ds("convergence/estimated_error", run.estimated_error, "mm")
            for k, st in enumerate(stages or ()):
                g = f"stages/{k}"
                ds(f"{g}/nodes/position", st["model"].nodes, "mm")
                ds(f"{g}/nodes/displacement", st["node_displacement"], "mm")
                ds(f"{g}/nodes/loaded", st["model"].loading.loaded, "1")
                ds(f"{g}/nodes/contact", st["model"].loading.contact, "1")
                ds(f"{g}/field/displacement", own(st["field"]), "mm")
                ds(f"{g}/removed", own(st["removed"]), "1")
                ds(f"{g}/convergence/max_displacement_change", st["run"].max_change, "mm")
                ds(f"{g}/convergence/estimated_error", st["run"].estimated_error, "mm")
                blade = st["model"].loading.blade
                if blade is not None:  # a retraction: its blade at the end of the path, and the brain's force on it
                    d = st["model"].dim
                    ds(f"{g}/blade/centre", blade.centre_at(1.0), "mm")
                    ds(f"{g}/blade/frame", blade.frame, "1")
                    ds(f"{g}/blade/size", blade_size(blade), "mm")
                    ds(f"{g}/blade/force", 1e-6 * st["run"].blade_force, "N" if d == 3 else "N/mm")
                f[g].attrs["name"] = st["name"]
                f[g].attrs["converged"] = bool(st["run"].converged)
                f[g].attrs["steps"] = int(st["run"].steps)
        with open(tmp, "wb") as out:
            out.write(buf.getbuffer())
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def write_classification_report(f, classification, dim: int) -> None:
    """``/classification/report``: per class (in the order of ``names``) its initial and final centroids (image
    intensity units, one column per channel), whether it was held fixed, its volume (the sum of its memberships, mm^d)
    and share of the brain, its core's voxel count (voxels where it has the largest membership) and mean membership."""
    rows = classification.report()
    g = f.create_group("classification/report")
    names = [r["name"].encode() for r in rows]
    g.create_dataset("names", data=np.array(names, dtype=h5py.string_dtype("utf-8", max(len(n) for n in names))))
    for key, unit in (("init", "image intensity"), ("centroid", "image intensity")):
        if all(r[key] is not None for r in rows):
            g.create_dataset(key, data=np.array([r[key] for r in rows], np.float64)).attrs["unit"] = unit
    for key, dtype, unit in (("fixed", bool, "1"), ("volume", np.float64, f"mm^{dim}"), ("fraction", np.float64, "1"),
                             ("core_voxels", np.int64, "1"), ("core_membership", np.float64, "1")):
        g.create_dataset(key, data=np.array([r[key] for r in rows], dtype)).attrs["unit"] = unit


def save_nifti(img, path: str) -> None:
    """A nibabel image saved atomically (a temporary name that keeps the extension nibabel goes by, then rename)."""
    import nibabel as nib

    tmp = _tmp(path)
    if tmp.endswith(".gz.partial"):
        tmp = tmp[: -len(".gz.partial")] + ".partial.nii.gz"
    try:
        nib.save(img, tmp)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def write_nifti(path: str, data: np.ndarray, affine: np.ndarray) -> None:
    """A 3D NIfTI (vector images as 4D with the components last) with the input's axis-aligned affine."""
    import nibabel as nib

    img = nib.Nifti1Image(np.asarray(data, dtype=np.float32), affine)
    if data.ndim == 4:
        img.header.set_intent("vector")
    save_nifti(img, path)


def write_itk_displacement(path: str, pullback: np.ndarray, affine: np.ndarray) -> None:
    """``transform_itk.nii.gz``: the deformation as an ITK displacement-field transform, for SimpleITK's
    ``DisplacementFieldTransform``, ANTs' ``antsApplyTransforms`` and 3D Slicer (a grid transform).

    ITK resamples an image by pulling values back: the output at a point y is the input at y + d(y). So d is the
    pull-back from the predicted intraoperative configuration to the preoperative one (``pullback`` (*shape, 3)
    mm, :func:`preprocessing.fields.pullback_field`, in the voxel order of ``affine``), and resampling the
    preoperative image with it gives ``warped.nii.gz``. ITK's vectors are in LPS (x and y negated from the RAS of
    NIfTI's world), stored as a 5D NIfTI (x, y, z, 1, 3) with the vector intent, as ITK writes them; a 2D case's
    (x, y, 1, 1, 2), which ITK reads as a 2D transform for the one-slice image."""
    import nibabel as nib

    d = np.asarray(pullback, dtype=np.float64)
    d = d * np.array([-1.0, -1.0, 1.0])[: d.shape[-1]]  # RAS -> LPS (a 2D case's in-plane vectors: x and y)
    img = nib.Nifti1Image(d[:, :, :, None, :].astype(np.float32), affine)
    img.header.set_intent("vector")
    img.set_qform(affine, code=1)
    img.set_sform(affine, code=1)
    save_nifti(img, path)


def write_vtu(path: str, model, node_displacement: np.ndarray, nodal: np.ndarray) -> None:
    """``model.vtu`` (VTK XML unstructured grid, for ParaView): the nodes and the integration points as vertex
    cells, in world mm (z = 0 in 2D). Point data: ``kind`` (0 node, 1 integration point); at the nodes
    ``displacement`` (3 components, mm, the approximated values), ``loaded`` and ``contact`` (0/1); at the
    integration points ``E`` [Pa], ``nu``, ``J`` (det F of the result) and ``membership_<class>``. An array is NaN
    where it does not apply (ParaView leaves those points blank)."""
    import meshio

    N, Q, d = model.n_nodes, model.n_points, model.dim
    pad = (lambda a: np.concatenate([a, np.zeros((len(a), 3 - d))], axis=1)) if d < 3 else (lambda a: a)
    xyz = np.concatenate([pad(model.nodes), pad(model.points)])
    F = np.eye(d)[None] + model.sf.gradient(nodal)
    on_nodes = lambda a: np.concatenate([np.asarray(a, np.float64), np.full((Q,) + np.shape(a)[1:], np.nan)])
    on_points = lambda a: np.concatenate([np.full((N,) + np.shape(a)[1:], np.nan), np.asarray(a, np.float64)])
    data = {
        "kind": np.concatenate([np.zeros(N), np.ones(Q)]),
        "displacement": on_nodes(pad(node_displacement)),
        "loaded": on_nodes(model.loading.loaded.astype(float)),
        "contact": on_nodes(model.loading.contact.astype(float)),
        "E": on_points(model.E),
        "nu": on_points(model.nu),
        "J": on_points(np.linalg.det(F)),
    }
    if model.point_memberships is not None:
        for c, name in enumerate(model.classification.names):
            data[f"membership_{name}"] = on_points(model.point_memberships[:, c])
    mesh = meshio.Mesh(xyz, [("vertex", np.arange(N + Q).reshape(-1, 1))], point_data=data)
    tmp = os.path.join(os.path.dirname(path) or ".", ".partial.tmp." + os.path.basename(path))
    try:
        mesh.write(tmp, file_format="vtu")
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)

