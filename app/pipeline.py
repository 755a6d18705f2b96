"""Case -> image -> classification -> model: the app's glue around the preprocessing stage (file reading
happens here, numerics in ``preprocessing``)."""
from __future__ import annotations

import csv
from dataclasses import dataclass, replace

import numpy as np
from scipy.spatial import cKDTree

from fuzzy_mtled.preprocessing import Image, InputError, Model, build_model, classify, load_image
from fuzzy_mtled.preprocessing.image import load_channel_like
from fuzzy_mtled.preprocessing.model import default_node_spacing
from fuzzy_mtled.preprocessing.mask import check_mask, compute_mask


@dataclass(frozen=True)
class Prepared:
    image: Image
    mask: np.ndarray  # (*shape,) bool
    model: Model


DUPLICATE_MM = 1e-6  # mm: listed points this close are one point


def read_surface_displacements(path: str, d: int):
    """CSV with header x,y[,z],ux,uy[,uz] in mm -> (points (n, d), vectors (n, d))."""
    want = ["x", "y", "z"][:d] + ["ux", "uy", "uz"][:d]
    try:
        with open(path, newline="") as f:
            rows = list(csv.reader(f))
    except FileNotFoundError:
        raise InputError(f"{path}: no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: cannot read ({exc})") from None
    if not rows:
        raise InputError(f"{path}: empty file")
    header = [h.strip() for h in rows[0]]
    if header != want:
        raise InputError(f"{path}: header {','.join(header)!r} should be {','.join(want)!r} for a {d}D case")
    vals = []
    for ln, r in enumerate(rows[1:], start=2):
        if not r or all(not c.strip() for c in r):
            continue
        if len(r) != len(want):
            raise InputError(f"{path}: line {ln}: expected {len(want)} values, got {len(r)}")
        try:
            v = [float(c) for c in r]
        except ValueError:
            raise InputError(f"{path}: line {ln}: not a number in {r!r}") from None
        if not all(np.isfinite(v)):
            raise InputError(f"{path}: line {ln}: non-finite value")
        vals.append(v)
    if not vals:
        raise InputError(f"{path}: no data rows")
    a = np.asarray(vals)
    lines = np.array([ln for ln, r in enumerate(rows[1:], start=2) if r and any(c.strip() for c in r)])
    for i, j in sorted(cKDTree(a[:, :d]).query_pairs(DUPLICATE_MM)):  # one place, two displacements: refuse
        if not np.allclose(a[i, d:], a[j, d:], rtol=0, atol=DUPLICATE_MM):
            raise InputError(f"{path}: lines {lines[i]} and {lines[j]} give the same point {a[i, :d].tolist()} "
                             f"different displacements ({a[i, d:].tolist()} and {a[j, d:].tolist()} mm)")
    return a[:, :d], a[:, d:]


def load_inputs(case: dict) -> tuple[Image, list, np.ndarray]:
    img = case["image"]
    sl = img.get("slice")
    kw = dict(
        spacing=img["spacing"] or None,
        origin=img["origin"] or None,
        slice_axis=sl["axis"] if sl else None,
        slice_index=sl["index"] if sl else None,
        dataset=img.get("dataset") or None,
    )
    image = load_image(img["path"], **kw)
    channels = [load_channel_like(image, p, **kw) for p in img["channels"]]
    if img["mask"]:
        m = load_image(img["mask"], **kw)
        if m.data.shape == image.data.shape and not (
            np.allclose(m.spacing, image.spacing, atol=1e-4) and np.allclose(m.origin, image.origin, atol=1e-3)
        ):
            raise InputError(f"{img['mask']}: mask voxel grid (spacing/origin) does not match the image's")
        mask = check_mask(m.data, image.data.shape, img["mask"])
    else:
        mask = compute_mask(image.data)
    return image, channels, mask


def seed_region(case: dict, image: Image, seed: dict) -> np.ndarray:
    """(*image shape,) bool: a ``[classes] seeds`` entry's voxels, a sphere (world mm) or a mask on the image's grid."""
    if "mask" in seed:
        img = case["image"]
        sl = img.get("slice")
        m = load_image(seed["mask"], spacing=img["spacing"] or None, origin=img["origin"] or None,
                       slice_axis=sl["axis"] if sl else None, slice_index=sl["index"] if sl else None)
        return check_mask(m.data, image.data.shape, seed["mask"])
    centre = np.asarray(seed["centre"], np.float64)
    if len(centre) != image.dim:
        raise InputError(f"[classes] seeds: centre = {seed['centre']}: needs {image.dim} coordinates for this {image.dim}D image")
    x = image.origin + np.indices(image.data.shape).reshape(image.dim, -1).T * image.spacing
    return (np.linalg.norm(x - centre, axis=1) <= float(seed["radius"])).reshape(image.data.shape)


def prepare(case: dict, memberships: np.ndarray | None = None) -> Prepared:
    """Everything up to the solver-ready model. ``memberships`` (C, *image shape), when given, replaces
    the FCM memberships (e.g. a hard segmentation as one-hot memberships, for comparison studies)."""
    image, channels, mask = load_inputs(case)
    cls = case["classes"]
    seeds = {name: seed_region(case, image, seed) for name, seed in cls["seeds"].items()}
    classification = classify(image, channels, mask, cls["names"], cls["init"] or None, m=float(cls["fuzziness"]),
                              fixed=cls["fixed"], seeds=seeds, check=memberships is None)
    if memberships is not None:
        classification = replace(classification, memberships=np.where(mask, np.asarray(memberships, np.float64), 0.0))
    mats = case["materials"]
    names = cls["names"]
    dis = case["discretisation"]
    ld = dict(case["loading"])
    d = image.dim
    spacing = float(dis.get("node_spacing") or default_node_spacing(d))
    if ld["type"] == "surface-displacements":
        pts, vec = read_surface_displacements(ld["path"], d)
        ld = {
            "type": ld["type"],
            "points": pts,
            "vectors": vec,
            "match_distance": float(ld.get("match_distance") or spacing),
            "path": ld["path"],
        }
    elif len(ld["centre"]) != d:
        raise InputError(f"[loading] centre = {ld['centre']}: needs {d} coordinates for this {d}D image")
    model = build_model(
        image,
        mask,
        classification,
        class_E=[mats[n]["E"] for n in names],
        class_nu=[mats[n]["nu"] for n in names],
        density=float(mats["density"]),
        node_spacing=spacing,
        cell_size=float(dis["cell_size"]) if "cell_size" in dis else None,
        gauss_per_cell=int(dis["gauss_per_cell"]),
        dilatation=float(dis["dilatation"]),
        visibility=bool(dis["visibility"]),
        material_sampling=dis["material_sampling"],
        mixing=mats["mixing"],
        refine=[names.index(c) for c in dis["refine_classes"]],
        refine_band=float(dis["refine_band"]) if "refine_band" in dis else None,
        surface_smoothing=float(dis["surface_smoothing"]),
        surface_fairing=bool(dis["surface_fairing"]),
        loading=ld,
        contact=case["contact"]["skull"] == "rigid",
    )
    return Prepared(image=image, mask=mask, model=model)
