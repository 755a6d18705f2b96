"""`mtled verify`: the fuzzy mesh-free model against a finite-element model of the true geometry and labels
(paper §5: Tables I and II, Figures 9 and 10), plus the studies that explain the numbers.

Per case (``cases.CASES``): render the image from a known anatomy of smooth curves (geometry.py), run the
mesh-free model through the normal pipeline (``run_case``, so DIR/<case>/ holds the usual result.h5 and
recording.rrd), solve the FE model meshed on the true curves with h-refinement until the strain energy changes
by < 1 % (Table I), and compare the two displacements at every FE node (Table II), with the tangential sliding
of the boundary along the skull in both. An FE model on the voxel union of the mask (the staircase a
segmentation gives) is solved too, and its difference from the true-geometry FE model reported: what meshing a
segmentation costs. Writes DIR/verify.md (all tables), table1.csv, table2.csv, budget.csv, studies.csv,
figure9.png, figure10.png and recording.rrd.
"""
from __future__ import annotations

import os
import time
from dataclasses import dataclass, field, replace

import numpy as np

from fuzzy_mtled.preprocessing import InputError
from fuzzy_mtled.preprocessing.boundary import craniotomy_profile, loading_normals
from fuzzy_mtled.preprocessing.mls import shape_functions

from . import cases as vc
from .fe import FEModel, SplineField, TriMesh, conforming_mesh
from .geometry import SEGMENT_MM, curve_mesh

J_PER_M = 1e-6  # Pa mm^2 per mm of thickness -> J per metre of thickness (the unit of the paper's Table I)
OUTER_MM = 0.05  # mm: an FE boundary node this close to the true skull lies on the outline (a cavity's wall lies mm inside)
E_LABEL = np.array([0.0, 3000.0, 10.0, 6000.0])  # Pa, by label (outside, parenchyma, ventricles, tumour)
NU_LABEL = np.array([0.3, 0.49, 0.1, 0.49])
SHARP_PSF_MM = 0.5  # mm, the image-blur study's point-spread function (the cases use vc.PSF_SIGMA_MM)
# mm, the FE mesh's chord length along the true curves at the first refinement level (halved at each level):
# every second vertex of the true polygons, which lie within 0.025 mm of a 5 mm radius (geometry.chords)
FE_CURVE_MM = 2 * SEGMENT_MM


@dataclass
class CaseResult:
    spec: vc.CaseSpec
    truth: vc.Truth
    run: object  # app.run.RunSummary of the mesh-free model
    fe_levels: list = field(default_factory=list)  # [(h_max mm, h_curve mm, elements, nodes, energy J/m, s, Newton its, penetration mm)]
    fe: object = None  # the finest FEModel
    fe_solution: object = None
    diff: np.ndarray = None  # (n_fe_nodes,) mm, |u_meshfree - u_fe| at every FE node
    fe_field: np.ndarray = None  # (nx, ny, 2) mm, the FE displacement at voxel centres, NaN outside
    diff_map: np.ndarray = None  # (nx, ny) mm, |u_meshfree - u_FE| at voxel centres, NaN outside
    area_mean: float = None  # mm, mean of diff_map over the voxels (area-weighted)
    fe_coarse_error: tuple = None  # (mean, max) mm, coarsest FE level against the finest, at its nodes
    area_change: dict = None  # {"fe", "meshfree"}: (4,) mm^2 per label (outside, parenchyma, ventricles, tumour), see area_budget
    sliding: dict = None  # {"fe", "meshfree", "fe_voxel"}: mm, mean |u . t| along the skull (boundary_sliding)
    fe_voxel: tuple = None  # (FEModel, FESolution) on the voxel union of the mask
    fe_voxel_difference: tuple = None  # (mean, max) mm, |u_fe_voxel - u_fe| at the voxel centres


def meshfree_at(run, x: np.ndarray) -> np.ndarray:
    """(n, 2) mm: the mesh-free displacement at points x (n, 2), from its MLS approximation (paper §2.3).

    Points within half a voxel of the boundary are evaluated without the visibility criterion but for the
    domain's cuts: from a convex staircase corner a segment to most nodes leaves the voxel union, so too few nodes
    stay visible for a regular moment matrix; so close to the boundary no concave feature lies between point and
    node. A point on a cut's plane is on its back (Cut.side)."""
    m = run.model
    x = np.asarray(x, dtype=np.float64)
    edge = m.domain.signed_distance(x) > -0.5 * float(np.min(m.domain.spacing))
    u = np.zeros((len(x), m.dim))
    # the cuts alone: a distance field that puts every segment inside
    cuts_only = replace(m.domain, sdf=np.full_like(m.domain.sdf, -1e30)) if m.domain.cuts else None
    for sel, dom in ((~edge, m.domain), (edge, cuts_only)):
        if sel.any():
            u[sel] = shape_functions(x[sel], m.nodes, m.radii, domain=dom, gradients=False).interpolate(run.nodal)
    return u


def meshfree_area_change(run, truth: vc.Truth) -> np.ndarray:
    """(4,) mm^2 per true label: sum_q w_q (J_q - 1) over the integration points in that label (the true anatomy
    at the point; 0: points of the mesh-free domain outside the true outline), J_q = det(I + grad u^h)."""
    m = run.model
    F = np.eye(m.dim) + m.sf.gradient(run.nodal)
    label = truth.anatomy.labels_at(m.points)
    return np.bincount(label, weights=m.weights * (np.linalg.det(F) - 1.0), minlength=4)


def area_budget(res: CaseResult) -> dict:
    """Where the area that the craniotomy pushes in goes, in both models: integral of J - 1 per true label
    [mm^2 per mm of thickness]. Parenchyma and tumour are nearly incompressible (nu = 0.49) and the skull
    holds the rest of the surface, so the soft ventricles should take most of it; a model whose ventricles
    cannot collapse as far compresses the parenchyma instead, and its displacements differ around them."""
    return {"fe": res.fe.area_change(res.fe_solution, 4), "meshfree": meshfree_area_change(res.run, res.truth)}


def fe_model(mesh: TriMesh, run, spec: vc.CaseSpec, order: int = 2, E=E_LABEL, nu=NU_LABEL, skull: SplineField | None = None,
             outer_only: bool = False) -> FEModel:
    """The FE model of a case on ``mesh``. The enforced craniotomy displacement is the mesh-free model's field,
    the same function of position (its centre, profile and normal directions), evaluated at the FE model's
    boundary nodes within the radius: the two models get the same loading data, as both would from a measured
    craniotomy. ``skull``: the rigid skull (default: the mesh-free model's, for a mesh of the voxel union).
    ``outer_only``: only the boundary nodes on the skull (within OUTER_MM) are loaded, not a cavity's wall."""
    model = run.model
    dom = model.domain
    c0 = model.loading.centre  # the craniotomy's centre on the surface (its quadrature points: the same for every node spacing)
    if skull is None:
        skull = SplineField(dom.skull, dom.sdf_origin, dom.spacing)

    def loaded(x):
        near = np.linalg.norm(x - c0, axis=1) < spec.radius
        return near & (skull(x) > -OUTER_MM) if outer_only else near

    def prescribe(x):
        s = np.linalg.norm(x - c0, axis=1)
        return -loading_normals(dom, x) * craniotomy_profile(s, spec.radius, spec.depth)[:, None]

    return FEModel(mesh, E, nu, skull, loaded, prescribe, order=order)


def true_skull(truth: vc.Truth) -> SplineField:
    """The rigid skull of the true geometry: the signed distance to the true brain outline (a cubic spline)."""
    return SplineField(*truth.anatomy.skull_grid())


def true_fe_model(mesh: TriMesh, truth: vc.Truth, run, spec: vc.CaseSpec, order: int = 2, E=E_LABEL, nu=NU_LABEL,
                  outer_only: bool = False) -> FEModel:
    """The FE model of a case on a ``mesh`` of the true anatomy (geometry.curve_mesh), on the true skull (the
    outline), loaded as ``fe_model``."""
    return fe_model(mesh, run, spec, order=order, E=E, nu=nu, skull=true_skull(truth), outer_only=outer_only)


def drop_label(points: np.ndarray, cells: np.ndarray, labels: np.ndarray, label: int) -> tuple:
    """(points, cells, labels) of a mesh (vertices (n, d), cells (m, k) int, labels (m,)) without its cells of
    ``label`` (a resected tissue: the cavity's wall becomes boundary), its vertices renumbered."""
    keep = labels != label
    kept = cells[keep]
    used = np.unique(kept)
    inv = np.full(len(points), -1, np.int64)
    inv[used] = np.arange(len(used))
    return points[used], inv[kept], labels[keep]


def without_label(mesh: TriMesh, label: int) -> TriMesh:
    """``mesh`` without its triangles of ``label`` (:func:`drop_label`)."""
    points, triangles, labels = drop_label(mesh.points, mesh.triangles, mesh.label, label)
    return TriMesh(points=points, triangles=triangles, label=labels)


def solve_fe(res: CaseResult, h_max: float, max_levels: int, energy_tol: float = 0.01, min_levels: int = 2, log=print):
    """Table I: h-refinement of the FE mesh of the true anatomy (chords FE_CURVE_MM along the curves and
    elements up to h_max inside, both halved at each level) until the strain energy changes by less than
    ``energy_tol`` (at least ``min_levels`` meshes, so the table shows a sequence)."""
    prev = None
    first = None
    for level in range(max_levels):
        h, hc = h_max / 2**level, FE_CURVE_MM / 2**level
        mesh = curve_mesh(res.truth.anatomy, h, hc)
        t0 = time.perf_counter()
        fem = true_fe_model(mesh, res.truth, res.run, res.spec)
        sol = fem.solve()
        dt = time.perf_counter() - t0
        W = sol.strain_energy * J_PER_M
        res.fe_levels.append((h, hc, len(mesh.triangles), len(sol.nodes), W, dt, sol.newton_iterations, sol.max_penetration))
        log(f"  FE h_max {h:g} mm, chords {hc:g} mm: {len(mesh.triangles)} quadratic triangles, {len(sol.nodes)} nodes, "
            f"strain energy {W:.5f} J/m, {sol.load_steps} load steps, {sol.newton_iterations} Newton iterations, {dt:.1f} s")
        if first is None:
            first = (fem, sol)
        res.fe, res.fe_solution = fem, sol
        if prev is not None and abs(W - prev) < energy_tol * abs(W) and level + 1 >= min_levels:
            break
        prev = W
    if first[0] is not res.fe:  # the FE model's own discretisation error: coarsest level vs finest
        e = np.linalg.norm(first[1].displacement - res.fe.interpolate(res.fe_solution, first[1].nodes), axis=1)
        res.fe_coarse_error = (float(e.mean()), float(e.max()))


def solve_voxel_fe(res: CaseResult, h_max: float, log=print):
    """The FE model on the voxel union of the mask (edges along the voxel faces, fe.conforming_mesh), and its
    difference from the true-geometry FE model at the voxel centres: what a segmentation's staircase costs."""
    t0 = time.perf_counter()
    mesh = conforming_mesh(res.truth.labels, res.truth.spacing, res.truth.origin, h_max)
    fem = fe_model(mesh, res.run, res.spec)
    sol = fem.solve()
    res.fe_voxel = (fem, sol)
    vox = res.truth.origin + np.argwhere(res.truth.mask) * res.truth.spacing
    d = np.linalg.norm(fem.interpolate(sol, vox) - res.fe.interpolate(res.fe_solution, vox), axis=1)
    res.fe_voxel_difference = (float(d.mean()), float(d.max()))
    log(f"  FE on the voxel union (h_max {h_max:g} mm, {len(mesh.triangles)} triangles, {time.perf_counter() - t0:.1f} s) against "
        f"the true geometry's, at the voxel centres: average {d.mean():.4f} mm, maximum {d.max():.4f} mm")


def boundary_sliding(res: CaseResult) -> dict:
    """Mean tangential displacement |u . t| [mm] along the skull (the boundary outside the craniotomy) in each model:
    at the true-geometry FE model's contact nodes for it and for the mesh-free model, at the voxel-union FE model's
    own contact nodes for that one; t is the true outline's tangent (from the true skull's gradient)."""
    skull = res.fe.skull  # the true outline's (true_fe_model)

    def tangent(x):
        n = skull.evaluate(x)[1]
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        return np.stack([-n[:, 1], n[:, 0]], axis=1)

    fe, sol = res.fe, res.fe_solution
    x = fe.X[fe.contact]
    t = tangent(x)
    out = {"fe": float(np.mean(np.abs(np.sum(sol.displacement[fe.contact] * t, axis=1)))),
           "meshfree": float(np.mean(np.abs(np.sum(meshfree_at(res.run, x) * t, axis=1))))}
    if res.fe_voxel is not None:
        vf, vs = res.fe_voxel
        xv = vf.X[vf.contact]
        out["fe_voxel"] = float(np.mean(np.abs(np.sum(vs.displacement[vf.contact] * tangent(xv), axis=1))))
    return out


def compare(res: CaseResult):
    """Table II: |u_meshfree - u_fe| at every FE node (all lie in the domain), and the Figure 9 map."""
    sol = res.fe_solution
    res.diff = np.linalg.norm(meshfree_at(res.run, sol.nodes) - sol.displacement, axis=1)
    m = res.truth.mask
    vox = res.truth.origin + np.argwhere(m) * res.truth.spacing
    dmap = np.full(m.shape, np.nan)
    fe_field = np.full(m.shape + (2,), np.nan)
    fe_field[m] = res.fe.interpolate(sol, vox)
    dmap[m] = np.linalg.norm(res.run.field[m] - fe_field[m], axis=1)
    res.fe_field, res.diff_map = fe_field, dmap
    res.area_mean = float(np.nanmean(dmap))  # area-weighted: the FE nodes crowd at interfaces
    res.area_change = area_budget(res)
    res.sliding = boundary_sliding(res)


def prepare_case(spec: vc.CaseSpec, case_dir: str, psf_sigma_mm: float = vc.PSF_SIGMA_MM):
    """Write DIR/<case>/{image,mask,labels}.nii.gz and case.toml; return (truth, case path)."""
    from ..results import write_nifti

    truth = vc.make_truth(spec, psf_sigma_mm=psf_sigma_mm)
    os.makedirs(case_dir, exist_ok=True)
    write_nifti(os.path.join(case_dir, "image.nii.gz"), truth.image, truth.affine)
    write_nifti(os.path.join(case_dir, "mask.nii.gz"), truth.mask.astype(np.float32), truth.affine)
    write_nifti(os.path.join(case_dir, "labels.nii.gz"), truth.labels.astype(np.float32), truth.affine)
    x = truth.image[truth.mask]
    lab = truth.labels[truth.mask]
    init = [float(np.median(x[lab == k])) for k in (vc.VENTRICLES, vc.PARENCHYMA, vc.TUMOUR)]
    path = os.path.join(case_dir, "case.toml")
    with open(path, "w") as f:
        f.write(vc.case_toml(spec, truth, init))
    return truth, path


def run_meshfree(case_path: str, case_dir: str, overrides=(), write=True, memberships=None):
    """The case at ``case_path`` with ``overrides``; ``memberships`` (C, *image shape) replaces the FCM's."""
    from ..case import load_case
    from ..run import run_case

    case, text = load_case(case_path, list(overrides))
    return run_case(case, text, case_dir, progress=False, write=write, memberships=memberships)


def run_verify(out: str, specs=vc.CASES, h_max: float = 16.0, max_levels: int = 3, studies: bool = True, log=print,
               overrides=(), voxel_fe: bool = True) -> list:
    """Tables I and II (and the studies) for ``specs``; ``overrides`` (KEY=VALUE) change the mesh-free cases."""
    os.makedirs(out, exist_ok=True)
    results = []
    for spec in specs:
        cdir = os.path.join(out, spec.name)
        truth, path = prepare_case(spec, cdir)
        t0 = time.perf_counter()
        run = run_meshfree(path, cdir, overrides)
        log(f"{spec.name}: mesh-free {run.nodes} nodes, {run.integration_points} integration points, {run.steps} steps, "
            f"converged {run.converged}, {time.perf_counter() - t0:.1f} s")
        res = CaseResult(spec=spec, truth=truth, run=run)
        solve_fe(res, h_max, max_levels, log=log)
        if voxel_fe:
            solve_voxel_fe(res, h_max, log=log)
        compare(res)
        sl = res.sliding
        log(f"  difference at {len(res.diff)} FE nodes: average {res.diff.mean():.4f} mm, maximum {res.diff.max():.4f} mm "
            f"(area-weighted average {res.area_mean:.4f} mm); sliding along the skull: FE {sl['fe']:.3f} mm, "
            f"mesh-free {sl['meshfree']:.3f} mm ({sl['meshfree'] / sl['fe']:.2f} x)"
            + (f", FE on the voxel union {sl['fe_voxel']:.3f} mm" if "fe_voxel" in sl else ""))
        results.append(res)
    study_rows = run_studies(results[0], out, log) if studies else []
    from .report import write_reports

    write_reports(out, results, study_rows)
    return results


def run_studies(res: CaseResult, out: str, log=print) -> list:
    """Mesh-free convergence in node spacing, cell size, dilatation and Gauss points per cell, and fuzzy
    against hard materials, all on the first case against its finest FE solution."""
    from fuzzy_mtled.taichi_kernels.relax import SolveFailed

    path = os.path.join(out, res.spec.name, "case.toml")
    sol = res.fe_solution
    rows = []

    def record(study, value, run, fe=None):
        fe_sol = sol if fe is None else fe[1]
        d = np.linalg.norm(meshfree_at(run, fe_sol.nodes) - fe_sol.displacement, axis=1)
        # the share of the FE ventricles' area loss that the mesh-free ventricles take (area_budget)
        fe_dA = (res.area_change["fe"] if fe is None else fe[0].area_change(fe_sol, 4))[vc.VENTRICLES]
        share = meshfree_area_change(run, res.truth)[vc.VENTRICLES] / fe_dA
        rows.append(dict(study=study, value=value, nodes=run.nodes, integration_points=run.integration_points, steps=run.steps,
                         mean_mm=round(float(d.mean()), 4), max_mm=round(float(d.max()), 4),
                         ventricle_area_change_vs_fe=round(float(share), 3)))
        log(f"  study {study} = {value}: {run.nodes} nodes, {run.steps} steps, average {d.mean():.4f} mm, maximum {d.max():.4f} mm, "
            f"ventricle area change {share:.2f} x the FE model's")

    def run_with(overrides=(), memberships=None):
        return run_meshfree(path, "", overrides, write=False, memberships=memberships)

    record("default", "fuzzy materials", res.run)
    def spacing(h, cell):
        return [f"discretisation.node_spacing={h}", f"discretisation.cell_size={cell}"]

    coarse = spacing(3.0, 2.0)  # the default 3 mm nodes (cells of 2 mm: ~2 points per node)
    grid = [  # (study, overrides per value)
        ("resolution", {f"{h} (cell {c})": spacing(h, c) for h, c in ((4.0, 2.6667), (3.0, 2.0), (2.0, 1.3333), (1.5, 1.0), (1.2, 1.0))}),
        # one point per node: rank-poor (docs/solver.md, Quadrature); capped, it ran all of 20 000 steps
        ("cell_size", {"1.3 (one point per node)": ["discretisation.cell_size=1.3", "solver.max_steps=5000"]}),
        ("cell_size at 3 mm nodes", {v: coarse[:1] + [f"discretisation.cell_size={v}"] for v in ("3.0", "1.5")}),
        ("dilatation", {v: [f"discretisation.dilatation={v}"] for v in ("1.8", "2.5")}),
        ("gauss_per_cell", {"2": ["discretisation.gauss_per_cell=2"]}),
        ("fuzziness", {"2 (the usual)": ["classes.fuzziness=2.0"], "2 (the usual), node spacing 3 mm": ["classes.fuzziness=2.0"] + coarse}),
    ]
    for study, values in grid:
        for v, overrides in values.items():
            try:
                run = run_with(overrides)
            except (SolveFailed, InputError) as exc:  # a discretisation the method cannot take is a result too
                rows.append(dict(study=study, value=v, nodes="", integration_points="", steps="", mean_mm="failed", max_mm=str(exc),
                                 ventricle_area_change_vs_fe=""))
                log(f"  study {study} = {v}: {exc}")
                continue
            record(study, v, run)
    # fuzzy against hard materials: the same discretisation with one-hot memberships from the true labels, and
    # from the FCM itself (each voxel its class of largest membership: separates where the classification puts
    # the tissues from eq. 12's blending of partial memberships)
    onehot = np.stack([res.truth.labels == k for k in (vc.VENTRICLES, vc.PARENCHYMA, vc.TUMOUR)]).astype(np.float64)
    u = res.run.model.classification.memberships
    argmax = (np.stack([np.argmax(u, axis=0) == k for k in range(len(u))]) & res.truth.mask[None]).astype(np.float64)
    for label, mem in (("true labels", onehot), ("FCM argmax", argmax)):
        for where, overrides in (("", []), (", node spacing 3 mm", coarse)):
            record("materials", f"hard ({label}){where}", run_with(overrides, mem))
    # the image's blur (partial volumes at the narrow ventricles' walls) against the classification
    _, sharp = prepare_case(res.spec, os.path.join(out, f"{res.spec.name}-psf{SHARP_PSF_MM:g}"), psf_sigma_mm=SHARP_PSF_MM)
    record("image blur", f"PSF sigma {SHARP_PSF_MM:g} mm", run_meshfree(sharp, "", [], write=False))
    # nodes at half the spacing near the ventricles only (their memberships): 3 mm nodes, 1.5 mm near them, the
    # cells there split to 1 mm (against the resolution study's 3 mm row)
    record("refinement", "nodes 3 mm, 1.5 mm within 6 mm of the ventricles", run_with(coarse + ['discretisation.refine_classes=["ventricles"]']))
    # the soft inclusions: ventricles given parenchyma properties in *both* models (coarsest FE mesh)
    E, nu = E_LABEL.copy(), NU_LABEL.copy()
    E[vc.VENTRICLES], nu[vc.VENTRICLES] = E[vc.PARENCHYMA], nu[vc.PARENCHYMA]
    stiff = run_with(["materials.ventricles.E=3000.0", "materials.ventricles.nu=0.49"])
    h, hc = res.fe_levels[0][:2]
    fem = true_fe_model(curve_mesh(res.truth.anatomy, h, hc), res.truth, stiff, res.spec, E=E, nu=nu)
    record("ventricles", "parenchyma properties in both models", stiff, fe=(fem, fem.solve()))
    return rows
