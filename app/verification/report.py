"""Outputs of `mtled verify`: Markdown and CSV tables, PNG figures (matplotlib) and a rerun recording."""
from __future__ import annotations

import os

import numpy as np

from ..results import write_csv, write_text

TABLE2_COLUMNS = ["case", "fe_nodes", "fe_elements", "meshfree_nodes", "integration_points", "max_loading_mm", "steps",
                  "converged", "mean_difference_mm", "max_difference_mm", "area_mean_difference_mm", "fe_sliding_mm",
                  "meshfree_sliding_mm", "sliding_ratio"]
VOXEL_COLUMNS = ["case", "fe_voxel_elements", "fe_voxel_vs_true_mean_mm", "fe_voxel_vs_true_max_mm", "fe_voxel_sliding_mm",
                 "fe_sliding_mm"]


def table2_rows(results) -> list:
    rows = []
    for r in results:
        n_el = r.fe_levels[-1][2]
        sl = r.sliding
        rows.append(dict(
            case=r.spec.name, fe_nodes=len(r.fe_solution.nodes), fe_elements=n_el, meshfree_nodes=r.run.nodes,
            integration_points=r.run.integration_points, max_loading_mm=r.spec.depth, steps=r.run.steps, converged=r.run.converged,
            mean_difference_mm=round(float(r.diff.mean()), 4), max_difference_mm=round(float(r.diff.max()), 4),
            area_mean_difference_mm=round(r.area_mean, 4), fe_sliding_mm=round(sl["fe"], 4),
            meshfree_sliding_mm=round(sl["meshfree"], 4), sliding_ratio=round(sl["meshfree"] / sl["fe"], 3),
        ))
    return rows


def voxel_rows(results) -> list:
    """The FE model on the voxel union of the mask against the FE model of the true geometry."""
    rows = []
    for r in results:
        if r.fe_voxel is None:
            continue
        rows.append(dict(case=r.spec.name, fe_voxel_elements=len(r.fe_voxel[0].label), fe_voxel_vs_true_mean_mm=round(r.fe_voxel_difference[0], 4),
                         fe_voxel_vs_true_max_mm=round(r.fe_voxel_difference[1], 4), fe_voxel_sliding_mm=round(r.sliding["fe_voxel"], 4),
                         fe_sliding_mm=round(r.sliding["fe"], 4)))
    return rows


def budget_rows(results) -> list:
    """The area budget (``area_budget``): integral of J - 1 [mm^2] per tissue in each model."""
    from .cases import PARENCHYMA, TUMOUR, VENTRICLES

    rows = []
    for r in results:
        row = dict(case=r.spec.name)
        for model in ("fe", "meshfree"):
            dA = r.area_change[model]
            row[f"{model}_total_mm2"] = round(float(dA.sum()), 1)
            for k, name in ((VENTRICLES, "ventricles"), (PARENCHYMA, "parenchyma"), (TUMOUR, "tumour")):
                row[f"{model}_{name}_mm2"] = round(float(dA[k]), 1)
        rows.append(row)
    return rows


def table1_rows(results) -> list:
    rows = []
    for r in results:
        for h, hc, n_el, n_nodes, W, secs, its, pen in r.fe_levels:
            rows.append(dict(case=r.spec.name, h_max_mm=h, chord_mm=hc, elements=n_el, nodes=n_nodes, strain_energy_J_per_m=round(W, 6),
                             newton_iterations=its, max_penetration_mm=float(f"{pen:.2g}"), seconds=round(secs, 1)))
    return rows


def markdown(rows, columns=None) -> str:
    if not rows:
        return ""
    cols = columns or list(rows[0])
    out = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    out += ["| " + " | ".join(str(r[c]) for c in cols) + " |" for r in rows]
    return "\n".join(out) + "\n"


def write_reports(out: str, results, study_rows) -> str:
    t1, t2, budget = table1_rows(results), table2_rows(results), budget_rows(results)
    write_csv(os.path.join(out, "table1.csv"), t1)
    write_csv(os.path.join(out, "table2.csv"), t2)
    write_csv(os.path.join(out, "budget.csv"), budget)
    write_csv(os.path.join(out, "studies.csv"), study_rows)
    fe_err = [f"- {r.spec.name}: coarsest FE level against the finest, at its nodes: average {r.fe_coarse_error[0]:.4f} mm, "
              f"maximum {r.fe_coarse_error[1]:.4f} mm" for r in results if r.fe_coarse_error]
    text = (
        "# mtled verify: fuzzy mesh-free model against a finite-element model of the true geometry and labels\n\n"
        "## Table I analogue: FE h-refinement (quadratic triangles on the true curves)\n\n" + markdown(t1)
        + ("\n" + "\n".join(fe_err) + "\n" if fe_err else "")
        + "\n## Table II analogue: differences at every FE node\n\n" + markdown(t2, TABLE2_COLUMNS)
        + "\nSliding: mean |u . t| along the skull (the boundary outside the craniotomy, t the true outline's tangent).\n"
        + ("\n## FE on the voxel union of the mask against FE on the true geometry (at the voxel centres)\n\n"
           + markdown(voxel_rows(results), VOXEL_COLUMNS) if voxel_rows(results) else "")
        + "\n## Area budget: integral of J - 1 per tissue [mm^2 per mm of thickness]\n\n"
        "The area the craniotomy pushes in must be taken by the soft ventricles (parenchyma and tumour have nu = 0.49); "
        "where the mesh-free ventricles take less, the parenchyma around them is compressed instead.\n\n" + markdown(budget)
        + ("\n## Studies (first case, against its finest FE solution)\n\n" + markdown(study_rows) if study_rows else "")
    )
    write_text(os.path.join(out, "verify.md"), text)
    figures(out, results)
    recording(out, results)
    print(text)
    return text


def figures(out: str, results):
    """figure9.png (labels, memberships, difference map per case) and figure10.png (max change per step)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..recording import display_slice

    n = len(results)
    fig, ax = plt.subplots(n, 3, figsize=(11, 3.6 * n), squeeze=False)
    for i, r in enumerate(results):
        lab = display_slice(r.truth.labels.astype(float), 2)
        ax[i, 0].imshow(lab, cmap="gray", interpolation="nearest")
        ax[i, 0].set_title(f"{r.spec.name}: true labels (FE, {r.fe_levels[-1][2]} P2 triangles)", fontsize=9)
        mem = r.run.model.classification.memberships
        rgb = np.stack([display_slice(mem[2], 2), display_slice(0.6 * mem[1], 2), display_slice(mem[0], 2)], -1)
        ax[i, 1].imshow(np.clip(rgb, 0, 1), interpolation="nearest")
        ax[i, 1].set_title("FCM memberships: tumour red, ventricles blue", fontsize=9)
        im = ax[i, 2].imshow(display_slice(r.diff_map, 2), cmap="magma", interpolation="nearest")
        ax[i, 2].set_title(f"|u_meshfree - u_FE| [mm] (max {np.nanmax(r.diff_map):.2f}, {r.spec.depth} mm load)", fontsize=9)
        fig.colorbar(im, ax=ax[i, 2], fraction=0.046)
        for a in ax[i]:
            a.set_axis_off()
    fig.tight_layout()
    fig.savefig(os.path.join(out, "figure9.png"), dpi=90)
    plt.close(fig)
    fig, a = plt.subplots(figsize=(6, 4))
    for r in results:
        a.semilogy(np.arange(1, len(r.run.max_change) + 1), r.run.max_change, label=f"{r.spec.name} ({r.spec.depth} mm)")
    a.set_xlabel("dynamic-relaxation step")
    a.set_ylabel("max displacement change per step [mm]")
    a.set_title("Figure 10 analogue")
    a.legend()
    a.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(os.path.join(out, "figure10.png"), dpi=90)
    plt.close(fig)


def recording(out: str, results):
    """recording.rrd: per case under ``verify/<case>/``, the convergence curve, the FE mesh, the FE and
    mesh-free displacement magnitudes and their difference."""
    import rerun as rr

    from ..recording import display_slice

    rec = rr.RecordingStream("fuzzy-mtled-verify", recording_id="fuzzy-mtled-verify")
    rec.save(os.path.join(out, "recording.rrd"))
    try:
        for r in results:
            p = f"verify/{r.spec.name}"
            mc = r.run.max_change
            rec.send_columns(f"{p}/convergence/max_displacement_change", indexes=[rr.TimeColumn("step", sequence=np.arange(1, len(mc) + 1))],
                             columns=rr.Scalars.columns(scalars=mc))
            rec.set_time("step", sequence=len(mc))
            edges = r.fe.mesh.p.T[r.fe.mesh.facets.T]
            rec.log(f"{p}/fe/mesh", rr.LineStrips2D(edges, radii=0.05))
            for name, img in (("fe/displacement_magnitude", np.linalg.norm(r.fe_field, axis=-1)), ("meshfree/displacement_magnitude",
                              np.linalg.norm(r.run.field, axis=-1)), ("difference", r.diff_map)):
                rec.log(f"{p}/{name}", rr.DepthImage(np.nan_to_num(display_slice(img, 2)).astype(np.float32), meter=1.0, colormap="turbo"))
    finally:
        rec.flush(timeout_sec=10.0)
        rec.disconnect()
