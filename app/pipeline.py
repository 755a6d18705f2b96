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

from .case import discretisation_of, materials_of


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


def region_mask(case: dict, image: Image, path: str) -> np.ndarray:
    """(*image shape,) bool: a mask image at ``path`` on the case image's grid (a seed or a resection region)."""
    img = case["image"]
    sl = img.get("slice")
    m = load_image(path, spacing=img["spacing"] or None, origin=img["origin"] or None,
                   slice_axis=sl["axis"] if sl else None, slice_index=sl["index"] if sl else None)
    return check_mask(m.data, image.data.shape, path)


def seed_region(case: dict, image: Image, seed: dict) -> np.ndarray:
    """(*image shape,) bool: a ``[classes] seeds`` entry's voxels, a sphere (world mm) or a mask on the image's grid."""
    if "mask" in seed:
        return region_mask(case, image, seed["mask"])
    centre = np.asarray(seed["centre"], np.float64)
    if len(centre) != image.dim:
        raise InputError(f"[classes] seeds: centre = {seed['centre']}: needs {image.dim} coordinates for this {image.dim}D image")
    x = image.origin + np.indices(image.data.shape).reshape(image.dim, -1).T * image.spacing
    return (np.linalg.norm(x - centre, axis=1) <= float(seed["radius"])).reshape(image.data.shape)


def loading_spec(ld: dict, node_spacing: float, d: int, hold: bool = False) -> dict:
    """A resolved loading table as build_model takes it (a surface-displacement CSV read). ``hold``: all-zero
    displacements are a fixture (a gravity stage follows), not a mistake."""
    if ld["type"] == "surface-displacements":
        pts, vec = read_surface_displacements(ld["path"], d)
        return {
            "type": ld["type"],
            "points": pts,
            "vectors": vec,
            "match_distance": float(ld.get("match_distance") or node_spacing),
            "path": ld["path"],
            "hold": hold,
        }
    if len(ld["centre"]) != d:
        raise InputError(f"[loading] centre = {ld['centre']}: needs {d} coordinates for this {d}D image")
    return dict(ld)


def _build(case: dict, image: Image, mask: np.ndarray, classification, ld: dict, removed=None, intact=None) -> Model:
    """build_model with the case's materials and discretisation, the loading table ``ld``, and for a resected brain
    ``removed`` voxels and the ``intact`` brain's Discretisation."""
    settings = discretisation_of(case)
    spacing = settings.node_spacing or default_node_spacing(image.dim)
    hold = any("gravity" in st or "retraction" in st for st in case.get("stage", ()))
    return build_model(image, mask, classification, materials_of(case), settings,
                       loading=loading_spec(ld, spacing, image.dim, hold=hold), contact=case["contact"]["skull"] == "rigid",
                       removed=removed, intact=intact)


def prepare(case: dict, memberships: np.ndarray | None = None) -> Prepared:
    """Everything up to the solver-ready model (of the first stage, with ``[[stage]]``). ``memberships``
    (C, *image shape), when given, replaces the FCM memberships (e.g. a hard segmentation as one-hot memberships,
    for comparison studies)."""
    image, channels, mask = load_inputs(case)
    cls = case["classes"]
    seeds = {name: seed_region(case, image, seed) for name, seed in cls["seeds"].items()}
    classification = classify(image, channels, mask, cls["names"], cls["init"] or None, m=float(cls["fuzziness"]),
                              fixed=cls["fixed"], seeds=seeds, check=memberships is None)
    if memberships is not None:
        classification = replace(classification, memberships=np.where(mask, np.asarray(memberships, np.float64), 0.0))
    model = _build(case, image, mask, classification, case["loading"])
    return Prepared(image=image, mask=mask, model=model)


def resection_region(case: dict, prepared: Prepared, spec: dict, where: str) -> np.ndarray:
    """(*image shape,) bool: the voxels a resection ``spec`` (a resolved ``resection`` table) names, on the image's grid."""
    from fuzzy_mtled.preprocessing.stages import region_in_ellipsoid, region_of_class

    image = prepared.image
    if "class" in spec:
        return region_of_class(prepared.model.classification.memberships, prepared.model.classification.names,
                               spec["class"], spec["above"])
    if "mask" in spec:
        return region_mask(case, image, spec["mask"])
    kind = "sphere" if "sphere" in spec else "ellipsoid"
    shape = spec[kind]
    if len(shape["centre"]) != image.dim:
        raise InputError(f"{where}: resection: {kind} centre = {shape['centre']}: needs {image.dim} coordinates for this {image.dim}D image")
    radii = [shape["radius"]] * image.dim if kind == "sphere" else shape["radii"]
    return region_in_ellipsoid(image.data.shape, image.spacing, image.origin, shape["centre"], radii)


def with_gravity(model: Model, gravity: dict | None) -> Model:
    """``model`` under a gravity stage's body force (``gravity``: {direction, g}; None: none), a dead load of the
    case's density on every integration point."""
    if gravity is None:
        return model
    from fuzzy_mtled.preprocessing.boundary import body_force

    direction = np.asarray(gravity["direction"], np.float64)
    if len(direction) != model.dim:
        raise InputError(f"gravity: direction = {gravity['direction']}: needs {model.dim} values for this {model.dim}D image")
    acc = gravity["g"] * direction / np.linalg.norm(direction)
    body = body_force(model.sf, model.weights, model.density, acc, model.n_nodes)
    return replace(model, loading=replace(model.loading, body=body))


def retraction_blade(spec: dict, prepared: Prepared, brain: np.ndarray, where: str):
    """The Blade of a resolved ``retraction`` table, checked against the brain as it is (``brain``: its voxels): it
    may not start inside the brain, and its path must reach it; a blade in a cut (``cut = true``) must start in it."""
    from fuzzy_mtled.preprocessing.blade import make_blade

    image = prepared.image
    d = image.dim
    for key in ("centre", "normal", "path", "axis"):
        if key in spec and len(spec[key]) != d:
            raise InputError(f"{where}: retraction: {key} = {spec[key]}: needs {d} values for this {d}D image")
    blade = make_blade(spec["centre"], spec["normal"], spec["height"], spec["thickness"], spec["depth"],
                       path=spec.get("path"), width=spec.get("width"), axis=spec.get("axis"),
                       where=f"{where}: retraction", cut=spec.get("cut", False))
    x = image.origin + np.argwhere(brain) * image.spacing
    tol = 0.5 * float(np.min(image.spacing))
    if blade.cut:  # the cut must pass through the brain's voxels
        fx, _ = blade.slit().faces(tol)
        idx = np.floor((fx - image.origin) / image.spacing + 0.5).astype(np.int64)
        ok = np.all((idx >= 0) & (idx < brain.shape), axis=1)
        if not brain[tuple(idx[ok].T)].any():
            raise InputError(f"{where}: retraction: cut = true, but the blade does not start in the brain: move its centre "
                             "into the brain, or leave the cut out")
        return blade
    inside = blade.distance(x, 0.0)[0] < -tol
    if inside.any():
        raise InputError(f"{where}: retraction: the blade starts inside the brain ({int(inside.sum())} voxels, e.g. at "
                         f"{np.round(x[np.flatnonzero(inside)[0]], 2).tolist()} mm): start it in a cavity or outside the brain")
    if not (blade.distance(x, 1.0)[0] < 0.0).any():
        raise InputError(f"{where}: retraction: the blade's path (depth {np.linalg.norm(blade.motion):g} mm) never reaches the brain")
    return blade


def prepare_stages(case: dict, prepared: Prepared) -> list:
    """The models of ``case``'s stages after the first, each with its cumulative removed voxels: a list of
    (name, Model, removed (*image shape,) bool). A resection builds the brain without its voxels, held by the intact
    brain's skull, under the loading in force; a loading the new loading on the brain as it is; gravity the brain as
    it is under its weight, which every later stage keeps. Every region and direction is checked (InputError) before
    any model is built."""
    from fuzzy_mtled.preprocessing.stages import check_removal

    stages = case.get("stage", [])[1:]
    removed = np.zeros(prepared.mask.shape, bool)
    plans, ld, gravity, cut_by = [], case["loading"], None, None
    for st in stages:  # regions first: bad input is refused before the work
        where = f"[[stage]] {st['name']!r}"
        blade = None
        if "resection" in st and cut_by is not None:
            raise InputError(f"{where}: resection: the brain is cut by the retraction {cut_by!r} before it; resect before "
                             "the cut")
        if "resection" in st:
            cut = check_removal(resection_region(case, prepared, st["resection"], where), prepared.mask & ~removed, where)
            removed = removed | cut
        elif "retraction" in st:
            blade = retraction_blade(st["retraction"], prepared, prepared.mask & ~removed, where)
            cut_by = st["name"] if blade.cut else cut_by
        elif "gravity" in st:
            gravity = st["gravity"]
            if len(gravity["direction"]) != prepared.image.dim:
                raise InputError(f"{where}: gravity: direction = {gravity['direction']}: needs {prepared.image.dim} "
                                 f"values for this {prepared.image.dim}D image")
        else:
            ld = st["loading"]
        plans.append((st["name"], removed.copy(), ld, gravity, "gravity" in st, blade))
    from fuzzy_mtled.preprocessing.model import cut_discretisation, loading_on, with_loading

    out = []
    base = last = prepared.model
    cut = False  # an earlier retraction cut the brain: later stages keep its discretisation
    for name, rem, ld, grav, same_brain, blade in plans:
        if same_brain:  # the brain and its loading as they are: the model of the stage before, now under its weight
            model = with_gravity(last, grav)
        elif blade is not None:  # the brain as it is, every surface node not loaded held off the blade
            disc, ld_now = last.discretisation, last.loading
            if blade.cut:  # the brain divided along the blade's outline, where the blade starts
                settings = discretisation_of(case)
                try:
                    disc, old = cut_discretisation(disc, blade.slit(), settings.dilatation, settings.time_step_safety)
                except InputError as e:
                    raise InputError(f"[[stage]] {name!r}: {e}") from None
                ld_now = loading_on(ld_now, old, disc, last.discretisation)
                cut = True
            held = replace(ld_now, contact=disc.surface & ~ld_now.loaded, blade=blade, initial=None,
                           skull=case["contact"]["skull"] == "rigid")
            model = with_loading(disc, held)
        elif cut:  # a new loading on the brain as the cut left it
            spacing = discretisation_of(case).node_spacing or default_node_spacing(prepared.image.dim)
            model = with_gravity(with_loading(last.discretisation, loading_spec(ld, spacing, prepared.image.dim, hold=True),
                                              case["contact"]["skull"] == "rigid"), grav)
        else:
            model = with_gravity(_build(case, prepared.image, prepared.mask, base.classification, ld,
                                        removed=rem if rem.any() else None, intact=base.discretisation if rem.any() else None), grav)
        out.append((name, model, rem))
        last = model
    return out
