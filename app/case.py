"""Case files (TOML, docs/case-file.md): parsing, defaults, validation and ``--set KEY=VALUE`` overrides.

Every error is an :class:`preprocessing.InputError` naming the file and key at fault.
"""
from __future__ import annotations

import copy
import json
import math
import os
import re
import tomllib

from fuzzy_mtled.preprocessing import InputError
from fuzzy_mtled.preprocessing.model import DiscretisationSettings, Materials
from fuzzy_mtled.taichi_kernels.relax import SolveSettings

PAPER_MATERIALS = {
    "parenchyma": {"E": 3000.0, "nu": 0.49},
    "ventricles": {"E": 10.0, "nu": 0.1},
    "tumour": {"E": 6000.0, "nu": 0.49},
}

# steps a run may ask for: the solver keeps two numbers per step (the convergence curves), 0.16 GB at this limit
MAX_STEPS = 10_000_000

# key -> (type(s), default); None default = optional/absent; REQUIRED must be given
REQUIRED = object()
SCHEMA = {
    "image": {
        "path": (str, REQUIRED),
        "channels": (list, []),
        "spacing": (list, []),
        "origin": (list, []),
        "slice": (dict, None),
        "mask": (str, ""),
        "dataset": (str, ""),
    },
    "classes": {
        "names": (list, ["parenchyma", "ventricles", "tumour"]),
        "init": (list, []),
        "fuzziness": ((int, float), 2.0),
        "fixed": (list, []),  # classes held at their init (semi-supervised FCM)
        "seeds": (dict, {}),  # class -> { centre = [...], radius = ... } (mm) or { mask = "roi.nii.gz" }: its centroid, held
    },
    "materials": {"density": ((int, float), Materials.density), "mixing": (str, Materials.mixing)},  # plus one table per class name
    "discretisation": {  # defaults: preprocessing.model.DiscretisationSettings
        "node_spacing": ((int, float), None),  # absent: preprocessing.model.default_node_spacing (by dimension)
        "cell_size": ((int, float), None),  # absent: preprocessing.model.default_cell_size (follows node_spacing)
        "gauss_per_cell": (int, DiscretisationSettings.gauss_per_cell),
        "dilatation": ((int, float), DiscretisationSettings.dilatation),
        "visibility": (bool, DiscretisationSettings.visibility),
        "material_sampling": (str, DiscretisationSettings.material_sampling),
        "refine_classes": (list, []),  # classes whose neighbourhood gets nodes at half the spacing (off: empty)
        "refine_band": ((int, float), None),  # mm around them; absent: preprocessing.model.default_refine_band
        "surface_smoothing": ((int, float), DiscretisationSettings.surface_smoothing),  # voxels, the mask's Gaussian before its surface is taken
        "surface_fairing": (bool, DiscretisationSettings.surface_fairing),  # the surface faired within the voxels' corridor (preprocessing/fairing.py)
    },
    "loading": {
        "type": (str, REQUIRED),
        "centre": (list, None),
        "radius": ((int, float), 25.0),
        "depth": ((int, float), 5.75),
        "path": (str, None),
        "match_distance": ((int, float), None),
    },
    "contact": {"skull": (str, "rigid")},
    "solver": {  # defaults: taichi_kernels.relax.SolveSettings (arch and log_every: the app's)
        "arch": (str, "cpu"),
        "precision": (str, SolveSettings.precision),
        "tolerance": ((int, float), SolveSettings.tolerance),
        "consecutive": (int, SolveSettings.consecutive),
        "max_steps": (int, SolveSettings.max_steps),
        "ramp_steps": (int, SolveSettings.ramp_steps),
        "log_every": (int, 50),
    },
}


def _type_name(t):
    if isinstance(t, tuple):
        return "number"
    return {str: "string", list: "array", dict: "table", bool: "boolean", int: "integer"}.get(t, t.__name__)


def _check_type(where, value, t):
    if t is bool or t == bool:
        ok = isinstance(value, bool)
    elif isinstance(t, tuple):  # numbers: bool is not a number
        ok = isinstance(value, t) and not isinstance(value, bool)
    elif t is int:
        ok = isinstance(value, int) and not isinstance(value, bool)
    else:
        ok = isinstance(value, t)
    if not ok:
        raise InputError(f"{where}: expected a {_type_name(t)}, got {value!r}")


def parse_value(text: str):
    """A ``--set`` value: TOML syntax (numbers, booleans, arrays, quoted strings), else a bare string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def apply_set(raw: dict, assignment: str) -> None:
    """Apply one ``KEY=VALUE`` override (KEY like ``materials.tumour.E`` or ``solver.tolerance``)."""
    if "=" not in assignment:
        raise InputError(f"--set {assignment!r}: expected KEY=VALUE")
    key, text = assignment.split("=", 1)
    parts = key.strip().split(".")
    if len(parts) < 2 or not all(parts):
        raise InputError(f"--set {key!r}: expected SECTION.KEY")
    node = raw
    for p in parts[:-1]:
        node = node.setdefault(p, {})
        if not isinstance(node, dict):
            raise InputError(f"--set {key!r}: {p} is not a table")
    node[parts[-1]] = parse_value(text.strip())


def load_case(path: str, overrides=()) -> tuple[dict, str]:
    """Read, override and validate a case file. Returns (resolved case dict, its TOML text)."""
    try:
        with open(path, "rb") as f:
            text = f.read().decode("utf-8-sig")  # a byte-order mark (some Windows editors write one) is not TOML
    except FileNotFoundError:
        raise InputError(f"{path}: no such case file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: cannot read case file ({exc})") from None
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"{path}: TOML syntax error: {exc}") from None
    if not overrides:
        case = resolve(raw, path)
        return case, dumps(case)
    resolve(raw, path)  # the file alone first: its own faults are blamed on it
    for o in overrides:
        apply_set(raw, o)
    try:
        case = resolve(raw, path)
    except InputError as exc:  # the file was fine, so an override is at fault
        given = "; ".join(f"--set {o}" for o in overrides)
        raise InputError(f"{given}: " + str(exc).removeprefix(f"{path}: ")) from None
    return case, dumps(case)


def _name(key: str) -> str:
    """A key as TOML writes it: bare if it can be, else quoted with escapes (an error message stays one line)."""
    return key if re.fullmatch(r"[A-Za-z0-9_-]+", key) else json.dumps(key)


def _finite(where: str, value) -> None:
    """Refuse inf and nan anywhere (TOML has literals for both): no key of a case means either."""
    if isinstance(value, float) and not math.isfinite(value):
        raise InputError(f"{where} = {value}: must be a finite number")
    if isinstance(value, dict):
        for k, v in value.items():
            _finite(f"{where}{' ' if where.endswith(']') else '.'}{_name(k)}", v)
    elif isinstance(value, list):
        for v in value:
            _finite(where, v)


def resolve(raw: dict, path: str) -> dict:
    """Fill defaults and validate ``raw`` (a parsed case); relative paths become relative to ``path``."""
    raw = copy.deepcopy(raw)
    base = os.path.dirname(os.path.abspath(path))
    for section, body in raw.items():
        _finite(f"{path}: [{_name(section)}]", body)
    for section in raw:
        if section == "stage":
            continue  # [[stage]]: an array of tables (_stages)
        if section not in SCHEMA:
            raise InputError(f"{path}: unknown section [{_name(section)}]")
        if not isinstance(raw[section], dict):
            raise InputError(f"{path}: {section} must be a table")
    case = {}
    names = raw.get("classes", {}).get("names", SCHEMA["classes"]["names"][1])
    if not (isinstance(names, list) and names and all(isinstance(n, str) and n for n in names)):
        raise InputError(f"{path}: [classes] names: expected a non-empty array of strings, got {names!r}")
    if len(set(names)) != len(names):
        raise InputError(f"{path}: [classes] names: duplicate class name in {names}")
    for section, keys in SCHEMA.items():
        given = raw.get(section, {})
        out = {}
        if section == "loading" and "loading" not in raw:
            if "stage" not in raw:
                raise InputError(f"{path}: missing required section [loading]")
            continue  # the first [[stage]]'s loading (_stages)
        for key, value in given.items():
            if key not in keys and not (section == "materials" and key in names):
                raise InputError(f"{path}: unknown key [{section}] {_name(key)}")
        case[section] = _filled(given, keys, path, lambda key, section=section: f"[{section}] {key}")
    # materials per class
    mats = raw.get("materials", {})
    for n in names:
        given_m = mats.get(n)
        m = {**PAPER_MATERIALS.get(n, {}), **given_m} if isinstance(given_m, dict) else given_m if given_m is not None else PAPER_MATERIALS.get(n)
        if m is None:
            raise InputError(f"{path}: [materials] {n}: no material for class '{n}' (give {{ E = ..., nu = ... }})")
        if not isinstance(m, dict) or set(m) - {"E", "nu"} or not {"E", "nu"} <= set(m):
            raise InputError(f"{path}: [materials] {n}: expected {{ E = ..., nu = ... }}, got {m!r}")
        E, nu = m["E"], m["nu"]
        _check_type(f"{path}: [materials] {n}.E", E, (int, float))
        _check_type(f"{path}: [materials] {n}.nu", nu, (int, float))
        case["materials"][n] = {"E": float(E), "nu": float(nu)}
    if "stage" in raw:
        _stages(raw["stage"], case, path, names, base)
    _validate(case, path, names)
    for st in case.get("stage", ()):
        if "loading" in st:
            _check_loading(st["loading"], f"{path}: [[stage]] {st['name']!r} loading")
    # paths relative to the case file
    img = case["image"]
    img["path"] = os.path.normpath(os.path.join(base, img["path"]))
    img["channels"] = [os.path.normpath(os.path.join(base, c)) for c in img["channels"]]
    if img["mask"]:
        img["mask"] = os.path.normpath(os.path.join(base, img["mask"]))
    if case["loading"].get("path"):
        case["loading"]["path"] = os.path.normpath(os.path.join(base, case["loading"]["path"]))
    return case


def _numbers(where, value, n=None):
    if not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in value):
        raise InputError(f"{where}: expected numbers, got {value!r}")
    if n is not None and len(value) not in n:
        raise InputError(f"{where}: expected {' or '.join(map(str, n))} values, got {len(value)}")


def _validate(case, path, names):
    img = case["image"]
    if not all(isinstance(c, str) for c in img["channels"]):
        raise InputError(f"{path}: [image] channels: expected an array of paths")
    for key in ("spacing", "origin"):
        if img[key]:
            _numbers(f"{path}: [image] {key}", img[key], (2, 3))
    if any(v <= 0 for v in img["spacing"]):
        raise InputError(f"{path}: [image] spacing = {img['spacing']}: must be > 0")
    if img.get("slice") is not None:
        s = img["slice"]
        if set(s) != {"axis", "index"} or not all(isinstance(s[k], int) and not isinstance(s[k], bool) for k in s):
            raise InputError(f"{path}: [image] slice: expected {{ axis = <int>, index = <int> }}, got {s!r}")
    cls = case["classes"]
    C = len(names)
    nch = 1 + len(img["channels"])
    init = cls["init"]
    if init:
        flat = [x for row in init for x in (row if isinstance(row, list) else [row])]
        _numbers(f"{path}: [classes] init", flat)
        shape_ok = (nch == 1 and len(init) == C and not any(isinstance(r, list) for r in init)) or (
            len(init) == C and all(isinstance(r, list) and len(r) == nch for r in init)
        )
        if not shape_ok:
            raise InputError(f"{path}: [classes] init: expected {C} centroid(s) of {nch} channel value(s) (one per class in names)")
    for c in cls["fixed"]:
        if c not in names:
            raise InputError(f"{path}: [classes] fixed: {c!r} is not a class in {names}")
    if cls["fixed"] and not init:
        raise InputError(f"{path}: [classes] fixed = {cls['fixed']}: a fixed class is held at its init: give [classes] init")
    for c, seed in cls["seeds"].items():
        where = f"{path}: [classes] seeds {c}"
        if c not in names:
            raise InputError(f"{path}: [classes] seeds: {c!r} is not a class in {names}")
        if not isinstance(seed, dict) or not (set(seed) == {"mask"} or set(seed) == {"centre", "radius"}):
            raise InputError(f"{where}: expected {{ centre = [...], radius = ... }} (mm) or {{ mask = \"roi.nii.gz\" }}, got {seed!r}")
        if "mask" in seed:
            if not isinstance(seed["mask"], str) or not seed["mask"]:
                raise InputError(f"{where}: mask: expected a path")
            seed["mask"] = os.path.normpath(os.path.join(os.path.dirname(os.path.abspath(path)), seed["mask"]))
        else:
            _numbers(f"{where} centre", seed["centre"], (2, 3))
            _numbers(f"{where} radius", [seed["radius"]])
            if not seed["radius"] > 0:
                raise InputError(f"{where}: radius = {seed['radius']}: must be > 0 mm")
    if not cls["fuzziness"] > 1:
        raise InputError(f"{path}: [classes] fuzziness = {cls['fuzziness']}: must be > 1")
    for c in case["discretisation"]["refine_classes"]:
        if c not in names:
            raise InputError(f"{path}: [discretisation] refine_classes: {c!r} is not a class in {names}")
    try:  # the ranges: checked where they are defined
        materials_of(case)
        discretisation_of(case)
    except InputError as exc:
        raise InputError(f"{path}: {exc}") from None
    if "stage" not in case:
        _check_loading(case["loading"], f"{path}: [loading]")
    if case["contact"]["skull"] not in ("rigid", "none"):
        raise InputError(f"{path}: [contact] skull = {case['contact']['skull']!r}: use \"rigid\" or \"none\"")
    sol = case["solver"]
    if sol["arch"] not in ("cpu", "gpu"):
        raise InputError(f"{path}: [solver] arch = {sol['arch']!r}: use \"cpu\" or \"gpu\"")
    if sol["precision"] not in ("f32", "f64"):
        raise InputError(f"{path}: [solver] precision = {sol['precision']!r}: use \"f32\" or \"f64\"")
    if not (math.isfinite(sol["tolerance"]) and sol["tolerance"] > 0):
        raise InputError(f"{path}: [solver] tolerance = {sol['tolerance']}: must be > 0 mm")
    for key in ("consecutive", "max_steps", "log_every"):
        if not sol[key] >= 1:
            raise InputError(f"{path}: [solver] {key} = {sol[key]}: must be >= 1")
    if sol["max_steps"] > MAX_STEPS:
        raise InputError(f"{path}: [solver] max_steps = {sol['max_steps']}: must be <= {MAX_STEPS}")
    if sol["ramp_steps"] < 0:
        raise InputError(f"{path}: [solver] ramp_steps = {sol['ramp_steps']}: must be >= 0")
    if sol["ramp_steps"] >= sol["max_steps"]:
        raise InputError(f"{path}: [solver] ramp_steps = {sol['ramp_steps']}: must be below max_steps = {sol['max_steps']} "
                         "(the load is in full only after the ramp)")


def materials_of(case: dict) -> Materials:
    """A resolved case's ``[materials]`` as build_model takes them (its classes in ``names`` order)."""
    mats, names = case["materials"], case["classes"]["names"]
    return Materials(E=[mats[n]["E"] for n in names], nu=[mats[n]["nu"] for n in names], density=float(mats["density"]),
                     mixing=mats["mixing"], names=tuple(names))


def discretisation_of(case: dict) -> DiscretisationSettings:
    """A resolved case's ``[discretisation]`` as build_model takes it (absent sizes: the model's defaults)."""
    dis, names = case["discretisation"], case["classes"]["names"]
    opt = {k: dis[k] for k in ("node_spacing", "cell_size", "refine_band") if k in dis}
    return DiscretisationSettings(
        **opt, gauss_per_cell=dis["gauss_per_cell"], dilatation=dis["dilatation"], visibility=bool(dis["visibility"]),
        material_sampling=dis["material_sampling"], refine=tuple(names.index(c) for c in dis["refine_classes"]),
        surface_smoothing=dis["surface_smoothing"], surface_fairing=bool(dis["surface_fairing"]))


def _filled(given: dict, keys: dict, prefix: str, label) -> dict:
    """``given`` (a table) type-checked against ``keys`` ({key: (type, default)}) with its defaults filled in; errors
    read "``prefix``: ``label(key)``" (a wrong type) or "``prefix``: missing required key ``label(key)``"."""
    out = {}
    for key, (t, default) in keys.items():
        if key in given:
            _check_type(f"{prefix}: {label(key)}", given[key], t)
            out[key] = given[key]
        elif default is REQUIRED:
            raise InputError(f"{prefix}: missing required key {label(key)}")
        elif default is not None:
            out[key] = copy.deepcopy(default)
    return out


def resolve_loading(table: dict, where: str = "loading", check: bool = True) -> dict:
    """A loading table (a stage's, or one given to the Python API) resolved as the case file's ``[loading]``: unknown
    keys, types, defaults, and (``check``) the keys its type needs and their values (:func:`_check_loading`)."""
    if not isinstance(table, dict):
        raise InputError(f"{where}: expected a table of the [loading] keys")
    for key in table:
        if key not in SCHEMA["loading"]:
            raise InputError(f"{where}: unknown key loading.{_name(key)}")
    ld = _filled(table, SCHEMA["loading"], where, lambda key: f"loading.{key}")
    if check:
        _check_loading(ld, where)
    return ld


def _check_loading(ld: dict, where: str) -> None:
    """Validate a resolved loading table (``[loading]`` or a stage's) in place; ``where`` names it in errors."""
    if ld["type"] == "craniotomy":
        if ld.get("centre") is None:
            raise InputError(f"{where}: centre is required for type = \"craniotomy\"")
        _numbers(f"{where}: centre", ld["centre"], (2, 3))
        if not ld["radius"] > 0:
            raise InputError(f"{where}: radius = {ld['radius']}: must be > 0")
        if not (math.isfinite(ld["depth"]) and ld["depth"] > 0):
            raise InputError(f"{where}: depth = {ld['depth']}: must be > 0 mm (the craniotomy pushes the surface inward)")
        for k in ("path", "match_distance"):
            ld.pop(k, None)
    elif ld["type"] == "surface-displacements":
        if not ld.get("path"):
            raise InputError(f"{where}: path is required for type = \"surface-displacements\"")
        if ld.get("match_distance") is not None and not ld["match_distance"] > 0:
            raise InputError(f"{where}: match_distance = {ld['match_distance']}: must be > 0")
        for k in ("centre", "radius", "depth"):
            ld.pop(k, None)
    else:
        raise InputError(f"{where}: type = {ld['type']!r}: use \"craniotomy\" or \"surface-displacements\"")


STAGE_ACTIONS = ("loading", "resection", "gravity", "retraction")
STANDARD_GRAVITY = 9.81  # m/s^2
RESECTION_REGIONS = ("class", "sphere", "ellipsoid", "mask")


def _stages(raw_stages, case: dict, path: str, names, base: str) -> None:
    """Resolve ``[[stage]]`` into ``case["stage"]``: a list of {name, and one action: loading | resection}. The first
    stage is a loading (it opens the skull); it is also ``case["loading"]``."""
    if "loading" in case:
        raise InputError(f"{path}: [loading] and [[stage]] both given: put the loading in the first [[stage]]")
    if not (isinstance(raw_stages, list) and raw_stages and all(isinstance(s, dict) for s in raw_stages)):
        raise InputError(f"{path}: stage: expected an array of tables, [[stage]]")
    out, seen = [], set()
    for k, st in enumerate(raw_stages, 1):
        name = st.get("name")
        if not (isinstance(name, str) and name.strip()):
            raise InputError(f"{path}: [[stage]] {k}: name: expected a non-empty string")
        if not re.fullmatch(r"[A-Za-z0-9_][A-Za-z0-9_.-]*", name):
            raise InputError(f"{path}: [[stage]] {k}: name = {json.dumps(name)}: use letters, digits, '_', '-' and '.' "
                             "(it names the stage's output folder)")
        if name in seen:
            raise InputError(f"{path}: [[stage]] {name!r}: a stage of that name is already given")
        seen.add(name)
        where = f"{path}: [[stage]] {name!r}"
        for key in st:
            if key not in ("name",) + STAGE_ACTIONS:
                raise InputError(f"{where}: unknown key {_name(key)}")
        acts = [a for a in st if a != "name"]
        if len(acts) != 1:
            raise InputError(f"{where}: give exactly one action ({', '.join(STAGE_ACTIONS)}), got {acts or 'none'}")
        act = acts[0]
        body = st[act]
        if not isinstance(body, dict):
            raise InputError(f"{where}: {act}: expected a table")
        if act == "loading":  # its keys and types now, its values with the case's (_check_loading, in resolve)
            ld = resolve_loading(body, where, check=False)
            if ld.get("path"):
                ld["path"] = os.path.normpath(os.path.join(base, ld["path"]))
            out.append({"name": name, "loading": ld})
        elif act == "gravity":
            out.append({"name": name, "gravity": _gravity(body, where)})
        elif act == "retraction":
            out.append({"name": name, "retraction": _retraction(body, where)})
        else:
            out.append({"name": name, "resection": _resection(body, where, names, base)})
        if k == 1 and act != "loading":
            raise InputError(f"{where}: the first stage must be a loading (the craniotomy opens the skull first)")
    case["stage"] = out
    case["loading"] = out[0]["loading"]


RETRACTION_KEYS = {"centre": True, "normal": True, "height": True, "thickness": True, "depth": True, "path": False,
                   "axis": False, "width": False, "cut": False}  # key: required


def _retraction(body: dict, where: str) -> dict:
    """A retraction's blade, validated in form (its geometry against the image: pipeline.prepare_stages): centre,
    normal, path, axis (2 or 3 numbers), height, thickness, depth, width (numbers > 0, mm), cut (a bool: the blade
    starts in a cut along its mid-plane)."""
    for key in body:
        if key not in RETRACTION_KEYS:
            raise InputError(f"{where}: retraction: unknown key {_name(key)}")
    for key, required in RETRACTION_KEYS.items():
        if required and key not in body:
            raise InputError(f"{where}: retraction: {key}: required")
    out = {}
    for key in ("centre", "normal", "path", "axis"):
        if key in body:
            if not isinstance(body[key], list):
                raise InputError(f"{where}: retraction: {key}: expected an array of 2 or 3 numbers")
            _numbers(f"{where}: retraction: {key}", body[key], (2, 3))
            out[key] = [float(v) for v in body[key]]
    for key in ("height", "thickness", "depth", "width"):
        if key in body:
            v = body[key]
            if not (isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v > 0):
                raise InputError(f"{where}: retraction: {key} = {v!r}: must be a number > 0 (mm)")
            out[key] = float(v)
    if "cut" in body:
        if not isinstance(body["cut"], bool):
            raise InputError(f"{where}: retraction: cut = {body['cut']!r}: expected true or false")
        if body["cut"]:
            out["cut"] = True
    return out


def _gravity(body: dict, where: str) -> dict:
    """A gravity stage's body force, validated: {direction (2 or 3 numbers, not all zero; world axes), g > 0 m/s^2}."""
    extra = set(body) - {"direction", "g"}
    if extra:
        raise InputError(f"{where}: gravity: unknown key {_name(sorted(extra)[0])}")
    if "direction" not in body:
        raise InputError(f"{where}: gravity: direction: required (the way down in the image's world axes, e.g. [0, 0, -1])")
    if not isinstance(body["direction"], list):
        raise InputError(f"{where}: gravity: direction: expected an array of 2 or 3 numbers")
    _numbers(f"{where}: gravity: direction", body["direction"], (2, 3))
    direction = [float(v) for v in body["direction"]]
    if not math.hypot(*direction) > 0:
        raise InputError(f"{where}: gravity: direction = {body['direction']}: must not be zero")
    g = body.get("g", STANDARD_GRAVITY)
    if not (isinstance(g, (int, float)) and not isinstance(g, bool) and math.isfinite(g) and g > 0):
        raise InputError(f"{where}: gravity: g = {g!r}: must be a number > 0 (m/s^2)")
    return {"direction": direction, "g": float(g)}


def _resection(body: dict, where: str, names, base: str) -> dict:
    """A resection's region, validated: {class, above} | {sphere = {centre, radius}} | {ellipsoid = {centre, radii}} |
    {mask} (a path, made absolute)."""
    given = [k for k in body if k in RESECTION_REGIONS]
    if len(given) != 1:
        raise InputError(f"{where}: resection: give exactly one region of {', '.join(RESECTION_REGIONS)}, got {given or 'none'}")
    kind = given[0]
    extra = set(body) - {kind} - ({"above"} if kind == "class" else set())
    if extra:
        raise InputError(f"{where}: resection: unknown key {_name(sorted(extra)[0])}")
    if kind == "class":
        if body["class"] not in names:
            raise InputError(f"{where}: resection: class {body['class']!r} is not a class in {list(names)}")
        above = body.get("above", 0.5)
        if not (isinstance(above, (int, float)) and not isinstance(above, bool) and 0.0 < above < 1.0):
            raise InputError(f"{where}: resection: above = {above!r}: a membership between 0 and 1")
        return {"class": body["class"], "above": float(above)}
    if kind == "mask":
        if not (isinstance(body["mask"], str) and body["mask"]):
            raise InputError(f"{where}: resection: mask: expected a path")
        return {"mask": os.path.normpath(os.path.join(base, body["mask"]))}
    shape = body[kind]
    size_key = "radius" if kind == "sphere" else "radii"
    if not (isinstance(shape, dict) and set(shape) == {"centre", size_key}):
        raise InputError(f"{where}: resection: {kind}: expected {{ centre = [...], {size_key} = {'...' if kind == 'sphere' else '[...]'} }}")
    _numbers(f"{where}: resection: {kind} centre", shape["centre"], (2, 3))
    size = [shape[size_key]] if kind == "sphere" else shape[size_key]
    _numbers(f"{where}: resection: {kind} {size_key}", size, (1,) if kind == "sphere" else (len(shape["centre"]),))
    if not all(v > 0 for v in size):
        raise InputError(f"{where}: resection: {kind} {size_key} = {shape[size_key]}: must be > 0 mm")
    return {kind: {"centre": [float(v) for v in shape["centre"]], size_key: shape[size_key] if kind == "sphere" else [float(v) for v in size]}}


def dumps(case: dict) -> str:
    """The resolved case as TOML text (for the results file's ``case`` attribute)."""
    lines = []
    for section, body in case.items():
        if section == "loading" and "stage" in case:
            continue  # the first stage's, written there
        if section == "stage":
            for st in body:
                lines += ["[[stage]]"] + [f"{_key(k)} = {_toml(v)}" for k, v in st.items()] + [""]
            continue
        lines.append(f"[{section}]")
        for k, v in body.items():
            lines.append(f"{_key(k)} = {_toml(v)}")
        lines.append("")
    return "\n".join(lines)


def _key(k):
    return k if k.replace("_", "").replace("-", "").isalnum() else f'"{k}"'


def _toml(v):
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, list):
        return "[" + ", ".join(_toml(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{_key(k)} = {_toml(x)}" for k, x in v.items()) + " }"
    raise TypeError(v)
