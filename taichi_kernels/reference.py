"""A plain NumPy implementation of one relaxation step: the reference for kernel tests and benchmarks.

Same mathematics as :mod:`taichi_kernels.solver`, written for clarity (vectorised, no Taichi).
"""
from __future__ import annotations

import numpy as np
from scipy import ndimage

from .neohookean import first_piola_kirchhoff
from .system import CONTACT_MARGIN, CONTACT_PASSES, NORMALS_EVERY, PROJECTION_SWEEPS, System


def deformation_gradients(sys: System, u: np.ndarray) -> np.ndarray:
    """F_q = I + sum_j u_j (x) grad phi_j(x_q), (Q, d, d)."""
    d = sys.dim
    outer = u[sys.idx][:, :, None] * sys.grad[:, None, :]
    return np.eye(d)[None] + np.add.reduceat(outer, sys.ptr[:-1], axis=0)


def internal_forces(sys: System, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Nodal forces f = b - sum_q w_q P_q grad~phi_j (paper eq. 3 with the consistent test gradients and the nodal
    body force b, sign: the force on the node) and J (Q,).

    Units: Pa mm^(d-1) (N in 3D, N/mm in plane strain scaled by 1e-6... consistent with the mass unit)."""
    F = deformation_gradients(sys, u)
    P = first_piola_kirchhoff(F, sys.mu, sys.kappa)
    rows = np.repeat(np.arange(sys.n_points), np.diff(sys.ptr))
    pair = sys.w[rows, None] * np.einsum("nab,nb->na", P[rows], sys.tgrad)
    f = sys.body.astype(np.float64).copy()  # the dead load (zero without gravity), as the kernel starts its sum
    np.add.at(f, sys.idx, -pair)
    return f, np.linalg.det(F)


def impose_essential(sys: System, u: np.ndarray, ramp: float) -> np.ndarray:
    """Project u onto sum_j Phi_bj u_j = ubar0_b + ramp (ubar_b - ubar0_b) in the mass metric (see system.py)."""
    if len(sys.bnode) == 0:
        return u
    B = len(sys.bnode)
    rows = np.repeat(np.arange(B), np.diff(sys.bptr))
    approx = np.zeros((B, sys.dim))
    np.add.at(approx, rows, sys.bphi[:, None] * u[sys.bidx])
    res = sys.ubar0 + ramp * (sys.ubar - sys.ubar0) - approx
    lam = np.stack([sys.ainv[a] @ res[:, a] for a in range(sys.dim)], axis=1)
    corr = np.zeros_like(u)
    np.add.at(corr, sys.bidx, sys.bphi[:, None] * lam[rows])
    return u + corr / sys.mass[:, None]


def blade_gaps(sys: System, x: np.ndarray, ramp: float, side=None) -> tuple[np.ndarray, np.ndarray]:
    """(p (K,) mm, out (K, d)): how far points x (K, d) lie inside the blade at load factor ``ramp`` (> 0 inside;
    -inf without a blade) and the unit direction out of it; ``side`` (K,): each point's side of the blade's cut
    (System.kside; default: all the contact points')."""
    if sys.blade is None:
        return np.full(len(x), -np.inf), np.zeros_like(x)
    s, n, _ = sys.blade.distance(x, ramp, sys.kside if side is None else side)
    return -s, n


def project_contact(sys: System, u: np.ndarray, near: np.ndarray | None = None, lam: np.ndarray | None = None,
                    flag: np.ndarray | None = None, normals: np.ndarray | None = None, ramp: float = 1.0) -> np.ndarray:
    """Frictionless rigid skull on approximated positions (see system.py): one projected Gauss-Seidel pass over the
    contact patches in order. Patch g's mean gap g_g = sum_b w_b (d(x_b) - off_b) (d: the multilinear distance)
    sets its accumulated correction lam_g = max(lam_g + g_g, 0) [mm], and its points' parameters move by the
    change along each point's ``normals`` (K, d) (the skull normals at the end of a recent step, contact_normals;
    default: the reference normals), through ``kcoef``. ``lam`` (G,) carries the corrections between the passes of one step (updated in
    place; default: zeros). Only the patches flagged in ``near`` (G,) bool are swept (default: all). ``flag`` (G,)
    bool, the step's first pass: every patch is visited, flag[g] set to whether its mean gap lies within
    CONTACT_MARGIN of the skull when its turn comes or its lam (the last step's) is positive, and lam zeroed. A
    blade (System.blade, at load factor ``ramp``) counts where a point lies further into it than into the skull."""
    G = len(sys.knode)
    if G == 0:
        return u
    grid = sys.sdf_grid
    lam = np.zeros(G) if lam is None else lam
    normals = sys.kn0 if normals is None else normals
    u = u.copy()
    for g in range(G):
        if near is not None and not near[g]:
            continue
        gap, deepest, moves = 0.0, -np.inf, []
        for b in range(sys.gptr[g], sys.gptr[g + 1]):
            sl = slice(sys.kptr[b], sys.kptr[b + 1])
            x = sys.kx[b] + sys.kphi[sl] @ u[sys.kidx[sl]]
            c = ((x - sys.sdf_origin) / sys.sdf_spacing)[:, None]
            gap += sys.kw[b] * (ndimage.map_coordinates(grid, c, order=1, mode="nearest")[0] - sys.koff[b])
            deepest = max(deepest, blade_gaps(sys, x[None], ramp, sys.kside[b:b + 1])[0][0])
            moves.append((sl, normals[b]))
        gap = max(gap, deepest)  # the skull's mean gap, or the blade's deepest point
        if flag is not None:
            flag[g] = gap > -CONTACT_MARGIN or lam[g] > 0.0
            lam[g] = 0.0
        dl = max(lam[g] + gap, 0.0) - lam[g]
        if dl == 0.0:
            continue
        lam[g] += dl
        for sl, n in moves:
            u[sys.kidx[sl]] -= dl * sys.kcoef[sl, None] * n[None, :]
    return u


def patch_gaps(sys: System, u: np.ndarray) -> np.ndarray:
    """(G,) mm: each contact patch's mean gap sum_b w_b gap_b (<= 0 where the skull holds it; see contact_gaps)."""
    gap, _ = contact_gaps(sys, u)
    patch = np.repeat(np.arange(len(sys.knode)), np.diff(sys.gptr))
    return np.bincount(patch, weights=sys.kw * gap, minlength=len(sys.knode))


def contact_positions(sys: System, u: np.ndarray) -> np.ndarray:
    """(K, d) mm: approximated deformed positions of the contact points, X_p + sum_k Phi_pk u_k."""
    rows = np.repeat(np.arange(len(sys.kx)), np.diff(sys.kptr))
    x = sys.kx.copy()
    np.add.at(x, rows, sys.kphi[:, None] * u[sys.kidx])
    return x


def contact_gaps(sys: System, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(gap (K,) mm, normal (K, d)) at the contact points' approximated positions: signed distance beyond
    the allowed level (<= 0 where the skull holds) and the unit skull normal, both as the kernel samples
    them (multilinear distance; multilinear interpolant of the central-difference gradient)."""
    d = sys.dim
    if len(sys.kx) == 0:
        return np.zeros(0), np.zeros((0, d))
    grid = sys.sdf_grid
    c = ((contact_positions(sys, u) - sys.sdf_origin) / sys.sdf_spacing).T
    gap = ndimage.map_coordinates(grid, c, order=1, mode="nearest") - sys.koff
    n = np.stack([ndimage.map_coordinates(g, c, order=1, mode="nearest") for g in np.gradient(grid, *sys.sdf_spacing)], 1)
    return gap, n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)


def blade_patches(sys: System, u: np.ndarray, ramp: float) -> tuple[np.ndarray, np.ndarray]:
    """(held (G,) bool, away (G, d)): the patches whose deepest point lies further into the blade than the patch
    (its mean) into the skull, and the unit direction out of the blade at that point."""
    G = len(sys.knode)
    if sys.blade is None or G == 0:
        return np.zeros(G, bool), np.zeros((G, sys.dim))
    skull, _ = contact_gaps(sys, u)
    pen, out = blade_gaps(sys, contact_positions(sys, u), ramp)
    patch = np.repeat(np.arange(G), np.diff(sys.gptr))
    mean = np.bincount(patch, weights=sys.kw * skull, minlength=G)
    held, away = np.zeros(G, bool), np.zeros((G, sys.dim))
    for g in range(G):
        b = sys.gptr[g] + int(np.argmax(pen[sys.gptr[g]:sys.gptr[g + 1]]))
        held[g], away[g] = pen[b] > mean[g], out[b]
    return held, away


def contact_normals(sys: System, u: np.ndarray, near: np.ndarray, normals: np.ndarray, ramp: float = 1.0) -> None:
    """Set ``normals`` (K, d) of the points of the patches flagged ``near`` (G,) to the unit skull normal at their
    approximated positions (the multilinear interpolant of the distance field's central-difference gradient)."""
    _, n = contact_gaps(sys, u)
    patch = np.repeat(np.arange(len(sys.knode)), np.diff(sys.gptr))
    held, away = blade_patches(sys, u, ramp)
    n = np.where(held[patch][:, None], -away[patch], n)  # a blade's patch moves out of it as one
    sel = near[patch]
    normals[sel] = n[sel]


def relaxation_step(sys: System, u_prev, u, alpha: float, beta: float, ramp: float, lam: np.ndarray | None = None,
                    normals: np.ndarray | None = None, step: int = 0):
    """One damped explicit step (eq. 5) with essential BCs and contact. Returns (u_new, f, J, max|du|). ``lam``
    (G,): the contact patches' corrections of the last step (which patches the skull held), ``normals`` (K, d):
    the contact points' skull normals at the end of the last update; both updated in place, the normals at the end
    of a step whose index ``step`` is a multiple of NORMALS_EVERY (default: zeros and the reference normals, a first
    step)."""
    f, J = internal_forces(sys, u)
    u_new = u + alpha * (u - u_prev) + beta * f / sys.mass[:, None]
    near = np.zeros(len(sys.knode), bool)  # flagged by the step's first pass
    lam = np.zeros(len(sys.knode)) if lam is None else lam  # the step's contact corrections, carried over the sweeps
    for sweep in range(PROJECTION_SWEEPS):  # alternating projections, as the kernel
        u_new = impose_essential(sys, u_new, ramp)
        for p in range(CONTACT_PASSES):
            first = sweep == 0 and p == 0
            u_new = project_contact(sys, u_new, None if first else near, lam=lam, flag=near if first else None,
                                    normals=normals, ramp=ramp)
    if normals is not None and step % NORMALS_EVERY == 0:
        contact_normals(sys, u_new, near, normals, ramp)
    return u_new, f, J, float(np.abs(u_new - u).max())
