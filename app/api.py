"""The Python API: a case opened once (image, classification, model, Taichi) and solved for one loading after
another, each solve starting from the last one's equilibrium. ``mtled run`` is one :meth:`OpenCase.solve` and
one :meth:`Result.save`; docs/api.md shows the loop.

    from fuzzy_mtled.app.api import open_case
    m = open_case("case.toml")                             # everything before the first solve
    r = m.solve()                                          # the case's loading (its stages)
    r = m.solve(surface_displacements=(points, vectors))   # a new measurement, from r's equilibrium
    r.save("out/update")
"""
from __future__ import annotations

import os
import time
from dataclasses import dataclass, replace

import numpy as np

from fuzzy_mtled.preprocessing import Image, InputError, Model
from fuzzy_mtled.preprocessing.fields import (VoxelInterpolant, approximated_at_nodes, displacement_field, pullback_field,
                                              voxel_interpolant, warp_image)
from fuzzy_mtled.preprocessing.model import default_node_spacing, with_loading
from fuzzy_mtled.taichi_kernels.relax import Solution, SolveFailed, solve

from .case import dumps, load_case, resolve_loading
from .pipeline import Prepared, loading_spec, prepare, prepare_stages
from .runtime import solve_settings

LOADING_CSV = "surface_displacements.csv"  # a solve's in-memory surface displacements, saved beside its results


@dataclass
class StageResult:
    """One stage's equilibrium: its model, relaxation, the voxels removed up to it, and its fields."""

    name: str | None
    model: Model
    run: Solution
    removed: np.ndarray  # (*image shape,) bool, voxels resected up to this stage
    node_displacement: np.ndarray  # (N, d) float64 mm, approximated at the nodes
    field: np.ndarray  # (*image shape, d) float64 mm, at every voxel centre (0 outside the brain)
    pullback: np.ndarray  # (*image shape, d) float64 mm, deformed voxel centre -> its reference point (the warp's)
    warped: np.ndarray  # (*image shape,) float64, the image in the predicted configuration (0 in a cavity)


@dataclass
class Result:
    """What one solve predicts: its stages' results (one for an unstaged case), the last one's in front."""

    case: dict  # the resolved case this solve answers (its loading)
    case_text: str  # that case as TOML (result.h5's ``case``)
    image: Image
    stages: list  # of StageResult, in order
    seconds: float  # wall time of the solve (all its stages)
    loading_table: np.ndarray | None = None  # (n, 2d) mm: in-memory surface displacements (saved as LOADING_CSV)

    @property
    def last(self) -> StageResult:
        return self.stages[-1]

    @property
    def model(self) -> Model:
        return self.last.model

    @property
    def node_displacement(self) -> np.ndarray:
        """(N, d) mm at the last stage's nodes."""
        return self.last.node_displacement

    @property
    def field(self) -> np.ndarray:
        """(*image shape, d) mm on the image's grid (the last stage)."""
        return self.last.field

    @property
    def warped(self) -> np.ndarray:
        """(*image shape,): the image warped to the predicted configuration (the last stage)."""
        return self.last.warped

    @property
    def converged(self) -> bool:
        return all(st.run.converged for st in self.stages)

    @property
    def steps(self) -> int:
        """Dynamic-relaxation steps over all stages."""
        return sum(st.run.steps for st in self.stages)

    @property
    def convergence(self) -> np.ndarray:
        """(steps,) mm: max |u^{n+1} - u^n| per step, the stages one after another (paper Figure 10)."""
        return np.concatenate([st.run.max_change for st in self.stages])

    def save(self, out_dir: str) -> list[str]:
        """Write the outputs of ``mtled run`` (docs/formats.md) but the recording into ``out_dir``: all appear
        together or none does, and a folder another run is writing is refused (OutputError). A solve with in-memory
        surface displacements also writes them as LOADING_CSV, which the saved case names. Returns the names
        written."""
        from .outputs import OutputFolder
        from .run import OUTPUTS, STAGE_OUTPUTS, case_inputs, publish

        staged = len(self.stages) > 1
        names = [n for n in OUTPUTS if n != "recording.rrd"]
        names += [f"{st.name}/{n}" for st in self.stages for n in STAGE_OUTPUTS] if staged else []
        extra = {}
        case_text = self.case_text
        if self.loading_table is not None:
            names.append(LOADING_CSV)
            d = self.model.dim
            header = ",".join(["x", "y", "z"][:d] + ["ux", "uy", "uz"][:d])
            extra[LOADING_CSV] = lambda p: np.savetxt(p, self.loading_table, delimiter=",", header=header, comments="")
            path = os.path.join(os.path.abspath(out_dir), LOADING_CSV)
            case = _replace_loading(self.case, dict(self.case["loading"], path=path))
            case_text = dumps(case)
        folder = OutputFolder(out_dir, tuple(names), case_inputs(self.case))
        with folder.claim():
            folder.clean()
            self.last.run.seconds = self.seconds
            publish(folder, case_text, self.image, self.stages if staged else self.stages[:1], staged, extra)
        return [n for n in names if os.path.exists(os.path.join(out_dir, n))]


class OpenCase:
    """A case prepared once: its image, classification and models (of every stage), with Taichi started. Each
    :meth:`solve` starts from the last one's equilibrium unless asked not to, and reuses the compiled kernels
    where the model's layout is the same (a new craniotomy depth; the same surface points moved again)."""

    def __init__(self, case: dict, case_text: str, prepared: Prepared, stages: list):
        self.case, self.case_text = case, case_text
        self.prepared = prepared
        self.stages = stages  # the later stages' (name, Model, removed), pipeline.prepare_stages
        self.last: Result | None = None
        self._voxel_cache = {}  # id(discretisation) -> (discretisation, its VoxelInterpolant): _voxels
        self._equilibria = {}  # stage name -> its StageResult in the last solve of the case's own stages
        self._compiled = None  # (Model, System) of the first stage whose solver compile() warmed, until a solve takes it

    def compile(self) -> None:
        """Build the first stage's System and solver and run each of the solver's kernels once (compiled, or loaded
        from Taichi's offline cache): the first solve, and an update of the same layout (a new craniotomy depth, the
        same surface points moved), then compile nothing. :func:`open_case` calls it."""
        from fuzzy_mtled.taichi_kernels.system import build_system

        from .run import solver_for

        settings = solve_settings(self.case["solver"])
        model = self.prepared.model
        system = build_system(model, colour_contact=settings.colour_contact)
        solver_for(system, settings.max_steps, settings.precision).warm_up()
        self._compiled = (model, system)

    @property
    def image(self) -> Image:
        return self.prepared.image

    def plan(self) -> list:
        """The case's stages as (name, Model, removed): the first stage (or the whole unstaged case) first."""
        names = [st["name"] for st in self.case.get("stage", [])] or [None]
        return [(names[0], self.prepared.model, np.zeros(self.prepared.mask.shape, bool))] + list(self.stages)

    def solve(self, surface_displacements=None, loading: dict | None = None, from_rest: bool = False,
              report=None, on_stage=None, stage: str | None = None, blade=None) -> Result:
        """Solve, and keep the equilibrium for the next solve.

        With neither ``surface_displacements`` nor ``loading``: the case's own loading (a staged case: all its
        stages, in order). ``surface_displacements`` = (points (n, d) mm, vectors (n, d) mm), or ``loading`` (a
        ``[loading]`` table: a craniotomy's keys, or a surface-displacement CSV ``path``): that loading on the brain
        of the stage named ``stage`` (default the last; after a resection, the resected brain), in place of the
        case's. The solve starts from the last solve's equilibrium on the same brain (that stage's, when the last
        solve ran the stages), or from rest (``from_rest``, or the first solve; a staged case's first stage always
        from rest). ``blade``: a rigid transform ((d+1, d+1), world mm) of the last retraction stage's blade from
        its start: that stage again with the blade moved there along a straight path (a translation; a transform that
        turns the blade is refused), from the equilibrium of the stage before it. ``report(solver, first, mc, est,
        window)``: the relaxation's progress; ``on_stage(index, name, model, steps_before)``: a stage begins. Raises
        InputError (bad loading) or SolveFailed (a stage did not converge, named)."""
        t0 = time.perf_counter()
        before_stage = None
        if blade is not None:
            if surface_displacements is not None or loading is not None or stage is not None:
                raise InputError("blade: moves the retraction stage's blade; give it alone")
            case, plan, before_stage = self._moved_blade(blade)
            table = None
        elif surface_displacements is not None or loading is not None:
            target = self._stage(stage)
            case, model, table = self._loaded(surface_displacements, loading, target[1])
            plan = [(target[0], model, target[2])]
        elif stage is not None:
            raise InputError("stage: names the brain a new loading (surface_displacements or loading) acts on")
        else:
            case, table = self.case, None
            plan = self.plan()
        prev = None
        if before_stage is not None:  # a moved blade: from the stage before the retraction, as the case runs it
            prev = None if from_rest else self._equilibria.get(before_stage)
        elif self.last is not None and not from_rest:  # the last solve's equilibrium (a new loading: on its brain)
            prev = self.last.last
            if table is not None or case is not self.case:
                prev = next((st for st in reversed(self.last.stages) if st.model.nodes is plan[0][1].nodes), prev)
        staged = len(plan) > 1
        done = []
        for k, (name, m, removed) in enumerate(plan):
            before = done[-1] if done else (prev if prev is not None and prev.model.nodes is m.nodes else None)
            u0 = None
            if before is not None:  # from the equilibrium before; the load ramp starts from the displacement there
                u0 = _transferred(before, m)
                m = replace(m, loading=replace(m.loading, initial=m.node_sf.interpolate(u0)))
            if m.loading.blade is not None:
                _check_blade_start(m, u0, name)
            if on_stage is not None:
                on_stage(k, name, m, sum(st.run.steps for st in done))
            system = None
            if self._compiled is not None and self._compiled[0] is m:  # once: a System is large (the 3D demo's 0.3 GB)
                system, self._compiled = self._compiled[1], None
            run = relax_model(m, case["solver"], report, u0, name if staged else None, system)
            done.append(self._result(name, m, run, removed))
            if table is None and case is self.case:  # the case's own stages: their equilibria, for a moved blade
                self._equilibria[name] = done[-1]
        text = self.case_text if case is self.case else dumps(case)
        sol = Result(case=case, case_text=text, image=self.image, stages=done, seconds=time.perf_counter() - t0,
                       loading_table=table)
        self.last = sol
        return sol

    def _moved_blade(self, transform) -> tuple:
        """(case, plan, name of the stage before) for the last retraction stage with its blade moved by
        ``transform`` from its start."""
        plan = self.plan()
        k = next((i for i in range(len(plan) - 1, 0, -1) if plan[i][1].loading.blade is not None), None)
        if k is None:
            raise InputError("blade: this case has no retraction stage")
        name, m, removed = plan[k]
        bl = m.loading.blade
        d = bl.dim
        T = np.asarray(transform, np.float64)
        if T.shape == (4, 4) and d == 2:  # an OpenIGTLink TRANSFORM is 3D: a 2D case reads its x-y part
            T = T[np.ix_([0, 1, 3], [0, 1, 3])]
        if T.shape != (d + 1, d + 1) or not np.isfinite(T).all():
            raise InputError(f"blade: expected a ({d + 1}, {d + 1}) rigid transform in mm")
        if np.abs(T[:d, :d] - np.eye(d)).max() > 1e-6:
            raise InputError("blade: the transform turns the blade; a retraction moves it along a straight path (a translation)")
        motion = T[:d, d].copy()
        if np.linalg.norm(motion) == 0.0:
            raise InputError("blade: the transform does not move the blade")
        model = replace(m, loading=replace(m.loading, blade=replace(bl, motion=motion)))
        stages = [dict(st) for st in self.case["stage"]]
        st = next(st for st in stages if st["name"] == name)
        st["retraction"] = dict(st["retraction"], path=(motion / np.linalg.norm(motion)).tolist(), depth=float(np.linalg.norm(motion)))
        return dict(self.case, stage=stages), [(name, model, removed)], plan[k - 1][0]

    def _stage(self, name: str | None) -> tuple:
        """The plan's entry (name, Model, removed) of the stage ``name`` (None: the last)."""
        plan = self.plan()
        if name is None:
            return plan[-1]
        names = [n for n, _, _ in plan if n is not None]
        for entry in plan:
            if entry[0] == name:
                return entry
        raise InputError(f"stage = {name!r}: the case's stages are {names}" if names else
                         f"stage = {name!r}: the case has no [[stage]]")

    def _loaded(self, surface_displacements, loading, base: Model):
        """(case, model, table) for a new loading on the brain of the stage model ``base``."""
        if surface_displacements is not None and loading is not None:
            raise InputError("give surface_displacements or loading, not both")
        if base.discretisation is None:
            raise InputError("this model was built without its discretisation: it cannot take a new loading")
        d = base.dim
        node_spacing = float(self.case["discretisation"].get("node_spacing") or default_node_spacing(d))
        table = None
        if surface_displacements is not None:
            pts, vec = (np.asarray(a, np.float64) for a in surface_displacements)
            if pts.ndim != 2 or pts.shape[1] != d or vec.shape != pts.shape:
                raise InputError(f"surface_displacements: expected two (n, {d}) arrays of points and vectors in mm")
            if not (np.isfinite(pts).all() and np.isfinite(vec).all()):
                raise InputError("surface_displacements: non-finite value")
            table = np.concatenate([pts, vec], axis=1)
            spec = {"type": "surface-displacements", "points": pts, "vectors": vec, "match_distance": node_spacing,
                    "path": "surface_displacements"}
            ld = {"type": "surface-displacements", "path": LOADING_CSV}
        else:
            ld = resolve_loading(loading)
            if ld.get("path"):
                ld["path"] = os.path.abspath(ld["path"])
            spec = loading_spec(ld, node_spacing, d)
        model = with_loading(base.discretisation, spec, self.case["contact"]["skull"] == "rigid")
        if base.loading.body is not None:  # a gravity stage's weight stays on the brain
            model = replace(model, loading=replace(model.loading, body=base.loading.body))
        return _replace_loading(self.case, ld), model, table

    def _voxels(self, model: Model) -> VoxelInterpolant:
        """The voxel interpolant of ``model``'s discretisation, computed once per discretisation (a new loading on the
        same brain keeps it: the operating-room loop's updates map to the voxels by one sparse product)."""
        owner = model.discretisation if model.discretisation is not None else model
        if id(owner) not in self._voxel_cache:  # the cache holds the owner: its id is not reused meanwhile
            self._voxel_cache[id(owner)] = (owner, voxel_interpolant(model))
        return self._voxel_cache[id(owner)][1]

    def _result(self, name, model, run, removed) -> StageResult:
        field = displacement_field(model, run.nodal, self._voxels(model))
        sp = self.image.spacing
        back = pullback_field(sp, field)
        warped = warp_image(self.image.data, sp, field, pullback=back, removed=removed)
        return StageResult(name=name, model=model, run=run, removed=removed,
                           node_displacement=approximated_at_nodes(model, run.nodal), field=field, pullback=back,
                           warped=warped)


def _replace_loading(case: dict, ld: dict) -> dict:
    """``case`` whose loading (a staged case: the last loading stage's) is ``ld``."""
    case = dict(case, loading=ld)
    if "stage" in case:
        stages = [dict(s) for s in case["stage"]]
        for s in reversed(stages):
            if "loading" in s:
                s["loading"] = ld
                break
        case["stage"] = stages
    return case


def _check_blade_start(model: Model, u0, name) -> None:
    """InputError when a retraction's blade starts inside the brain as the stages before left it (prepare_stages
    checks the preoperative brain; the stages before move it). A blade in a cut meets each side's face on the cut's
    plane (Blade.distance's side): the tissue may not have crossed it."""
    pts = model.contact_points
    x = pts if u0 is None else pts + model.contact_sf.interpolate(u0)
    s, _, _ = model.loading.blade.distance(x, 0.0, model.contact_side)
    tol = 0.5 * float(np.min(model.domain.spacing))
    if (s < -tol).any():
        raise InputError(f"[[stage]] {name!r}: retraction: the blade starts inside the brain as the stages before leave it "
                         f"(at {np.round(x[int(np.argmin(s))], 2).tolist()} mm, {-float(s.min()):.2f} mm deep): move its centre")


def _transferred(before: StageResult, model: Model) -> np.ndarray:
    """(N, d): ``before``'s equilibrium as nodal parameters of ``model`` (the same nodes: as they are)."""
    from fuzzy_mtled.preprocessing.stages import transfer_state

    if model.nodes is before.model.nodes:
        return before.run.nodal.copy()
    return transfer_state(before.model, before.run.nodal, model)


def relax_model(model: Model, sol_cfg: dict, report=None, u0=None, name=None, system=None) -> Solution:
    """One solve of ``model`` (from nodal parameters ``u0``, or rest; relax.solve) with the case's ``[solver]``
    values, on the last solver where its layout fits (no compilation) or a new one. A failure of a named stage
    says which."""
    from .run import solver_for

    try:
        return solve(model, solve_settings(sol_cfg), u0=u0, progress=report, solver_for=solver_for, system=system)
    except SolveFailed as exc:
        if name is not None:
            raise SolveFailed(f"stage {name!r}: {exc}", exc.result) from None
        raise


def demo_case(three_d: bool = False, stages: bool = False) -> str:
    """The path of an embedded demo case (``mtled demo``'s: 2D, ``three_d``, in ``stages``)."""
    from .cli import demo_case_path

    return demo_case_path(three_d, stages)


def open_case(path: str, overrides=(), memberships: np.ndarray | None = None, threads: int | None = None) -> OpenCase:
    """Read and prepare the case file ``path`` (``overrides``: ``section.key=value`` strings, as ``--set``), start
    Taichi and compile the first stage's solver (:meth:`OpenCase.compile`): everything before the first solve.
    ``memberships`` (C, *image shape) replaces the fuzzy classification. Raises InputError naming what is wrong."""
    case, text = load_case(path, overrides)
    return prepared_case(case, text, memberships, threads)


def prepared_case(case: dict, case_text: str, memberships=None, threads=None) -> OpenCase:
    """:func:`open_case` from a resolved case (load_case's)."""
    from .runtime import init_taichi

    prepared = prepare(case, memberships)  # all input validation happens here, before Taichi starts
    stages = prepare_stages(case, prepared)
    init_taichi(case["solver"]["arch"], case["solver"]["precision"], threads=threads)
    opened = OpenCase(case, case_text, prepared, stages)
    opened.compile()
    return opened
