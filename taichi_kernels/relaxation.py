"""Dynamic relaxation parameters (paper eqs. 5-9; Joldes, Wittek & Miller 2011, adaptive DR).

The explicit update u^{n+1} = u^n + alpha (u^n - u^{n-1}) + beta M^-1 f^n with mass-proportional
damping c has, for an eigenmode of M^-1 K with eigenvalue lambda, the error recurrence
z^2 - (1 + alpha - beta lambda) z + alpha = 0. The lowest mode governs convergence; damping it
critically (c = 2 sqrt(lambda_min)) is optimal. lambda_min is estimated during the run by the Rayleigh
quotient of the last displacement increment (the paper's adaptive DR), and, once the load ramp is over, by
the Rayleigh-Ritz values on the states of the last half of the run (:func:`ritz_lowest`); the damping
follows the lower of the two. Near equilibrium with contact the last increment is dominated by fast modes,
so its quotient alone would over-damp the slowest mode (the brain sliding along the skull), about 20-fold.
"""
from __future__ import annotations

import math

import numpy as np


def damping_coefficients(c: float, dt: float) -> tuple[float, float]:
    """alpha = (2 - c dt)/(2 + c dt) (eq. 6) and beta = 2 dt^2/(2 + c dt) (eq. 7); c [1/s], dt [s]."""
    return (2.0 - c * dt) / (2.0 + c * dt), 2.0 * dt * dt / (2.0 + c * dt)


def fixed_beta_coefficients(lambda_min: float, dt: float, max_c_dt: float = 0.4) -> tuple[float, float]:
    """(alpha, beta) of eqs. 5-7 with beta held at dt^2 and the damping carried by alpha alone.

    Eqs. 6-7 tie beta to the damping c; there the time step is itself fictitious, and for any c there is a
    step dt' with beta = 2 dt'^2 / (2 + c dt') = dt^2. Critical damping of the lowest mode then gives
    alpha = (1 - dt sqrt(lambda_min))^2, the same rate rho = sqrt(alpha) as eqs. 6-7. Holding beta fixed
    keeps the predictor's force term beta M^-1 f constant when the damping is adapted, so a constrained
    equilibrium (reactions at loaded and contact nodes, f != 0 there) stays a fixed point of predictor plus
    projection; with beta changing, every adaptation kicked it. c dt' is capped at ``max_c_dt``: the scheme
    is stable for lambda dt^2 < 8 / (2 + c dt'), and lambda_max dt^2 = (2 / 1.1)^2 = 3.3."""
    s = min(dt * math.sqrt(max(lambda_min, 0.0)), 1.0)
    smax = 1.0 - math.sqrt(damping_coefficients(max_c_dt, 1.0)[0])  # sqrt(alpha) >= eq. 6's at c dt' = max_c_dt
    s = min(s, smax)
    return (1.0 - s) ** 2, dt * dt


def convergence_rate(alpha: float, beta: float, lam: float) -> float:
    """rho = largest |z| solving z^2 - (1 + alpha - beta lam) z + alpha = 0: the factor by which the
    error of the mode with eigenvalue ``lam`` shrinks per step (eq. 8)."""
    b = 1.0 + alpha - beta * lam
    disc = b * b - 4.0 * alpha
    if disc < 0.0:
        return math.sqrt(max(alpha, 0.0))
    r = math.sqrt(disc)
    return max(abs(0.5 * (b + r)), abs(0.5 * (b - r)))


def increment_rate(alpha: float, beta: float, lam: float) -> float:
    """rho such that (1 - rho) = |1 - z|, z the dominant root of the recurrence for eigenvalue ``lam``: the
    factor by which eq. 9 must divide a step's change of that mode to get its error, e = |du| / |1 - z|.

    For a critically or over-damped mode z is real and this is :func:`convergence_rate` (eq. 9 as the paper
    states it). An under-damped mode (lam above the one the damping is set for) oscillates: z = |z| e^(i theta)
    and a step changes it by |1 - z| ~ sqrt((1 - |z|)^2 + theta^2) of its error, much more than 1 - |z|. With
    rho = |z| eq. 9 would overestimate that mode's error by 2 / (1 - |z|) at worst (330x at 1 - |z| = 0.006)."""
    b = 1.0 + alpha - beta * lam
    disc = b * b - 4.0 * alpha
    if disc >= 0.0:
        return convergence_rate(alpha, beta, lam)
    re, im = 0.5 * b, 0.5 * math.sqrt(-disc)
    return max(1.0 - math.hypot(1.0 - re, im), 0.0)


def estimated_error(max_change: np.ndarray, rho: np.ndarray) -> np.ndarray:
    """Estimated max absolute error rho/(1 - rho) ||u^{n+1} - u^n||_inf [mm] (eq. 9)."""
    rho = np.minimum(np.asarray(rho, dtype=np.float64), 1.0 - 1e-12)
    return rho / (1.0 - rho) * np.asarray(max_change)


def window_error(u_now: np.ndarray, u_mid: np.ndarray, u_old: np.ndarray, rho_cap: float = 0.999) -> float:
    """Estimated max absolute error [mm] of ``u_now`` from three states W steps apart (u_old, u_mid, u_now):
    r = |u_now - u_mid|_2 / |u_mid - u_old|_2 is the observed contraction over W steps, and the error is
    r/(1 - r) max|u_now - u_mid| (eq. 9 applied to the W-step map, Aitken's estimate for a linearly
    converging iteration). r is capped at ``rho_cap`` (no decay seen: the estimate is 999 window changes).

    Why next to eq. 9: eq. 9 takes rho from the Rayleigh quotient of the last increment, which the fastest
    moving modes dominate. A slow global mode (the brain sliding along the frictionless skull) that the
    damping over-damps then creeps on at a rate eq. 9 does not see: at 1 mm nodes eq. 9 alone stops a run
    0.37 mm from equilibrium at tolerance 0.01 mm (docs/solver.md). Over a window of a quarter of the run the creep dominates the
    change, so its rate is observed directly."""
    a = np.asarray(u_now) - np.asarray(u_mid)
    b = np.asarray(u_mid) - np.asarray(u_old)
    den = float(np.sum(b * b))
    r = rho_cap if den <= 0.0 else min(math.sqrt(float(np.sum(a * a)) / den), rho_cap)
    return r / (1.0 - r) * float(np.abs(a).max(initial=0.0))


def ritz_lowest(us, fs, mass, free, lam_max: float, rcond: float = 1e-6) -> float | None:
    """lambda_min estimate [1/s^2] from states kept over a window of the run: the smallest Rayleigh-Ritz value of
    M^-1 K on the span of the differences of consecutive states ``us`` (list of (N, d) mm), over the free nodes,
    with K du ~ -df from their internal forces ``fs`` (list of (N, d)); None when not meaningful.

    Why next to the increment's quotient (:func:`rayleigh_lowest`): the last increment is dominated by the fast
    modes, so its quotient overestimates lambda_min (about 20x at 1 mm nodes) and the damping
    c = 2 sqrt(lambda) over-damps the slowest mode (the brain sliding along the skull), which then creeps. Over
    a window of the run the fast modes have decayed and the differences span the slow ones. By Courant-Fischer
    the estimate is never below the lowest eigenvalue (so it cannot ratchet down past it, a linearised K
    assumed) and never above the quotient of any one difference. Directions whose mass-metric Gram eigenvalue
    is below ``rcond`` of the largest are dropped (nearly parallel differences)."""
    m = np.asarray(free, bool)
    D = np.stack([(us[i + 1] - us[i])[m].ravel() for i in range(len(us) - 1)], axis=1)
    G = -np.stack([(fs[i + 1] - fs[i])[m].ravel() for i in range(len(fs) - 1)], axis=1)
    w = np.repeat(np.asarray(mass)[m], us[0].shape[1])
    B = _gram(D, w[:, None] * D)
    A = _gram(D, G)
    A = 0.5 * (A + A.T)
    ev, V = np.linalg.eigh(B)
    keep = ev > rcond * ev.max()
    if not keep.any():
        return None
    T = V[:, keep] / np.sqrt(ev[keep])
    lam = np.linalg.eigvalsh(T.T @ A @ T)
    lam = lam[lam > 0.0]
    if lam.size == 0:
        return None
    return float(min(lam.min(), lam_max))


def lanczos_largest(stiffness_action, mass: np.ndarray, iterations: int = 40, rtol: float = 1e-3, seed: int = 0) -> tuple[float, float]:
    """(lambda_max, residual) [1/s^2]: the largest eigenvalue of M^-1 K by Lanczos in the mass inner product
    (M^-1 K is symmetric there), with full reorthogonalisation; ``stiffness_action(v)`` returns K v for a
    flat vector v (n,), ``mass`` (n,) is diag M. Stops when the Ritz residual |beta_k s_k| is below ``rtol`` of
    the Ritz value: some eigenvalue then lies within the residual of it (Kahan-Parlett).

    Why: the time step bound (preprocessing.mass.point_time_steps) bounds lambda_max point by point and is ~3x
    above the true value (verify case 1: 0.31 x the bound at 3 mm nodes, 0.33 x at 1.2 mm; 3D MNI: 0.27 x), and
    the relaxation's steps scale with dt sqrt(lambda_min)^-1. Lanczos converges from below, so the caller adds
    a margin (and keeps the bound as a cap)."""
    m = np.asarray(mass, dtype=np.float64)
    rng = np.random.default_rng(seed)
    q = rng.standard_normal(m.size)
    Q = [q / math.sqrt(_dot(q, m * q))]
    a, b = [], []
    theta, res = 0.0, math.inf
    for _ in range(min(iterations, m.size)):
        w = np.asarray(stiffness_action(Q[-1]), dtype=np.float64) / m
        a.append(_dot(w, m * Q[-1]))
        for _ in range(2):  # twice is enough (Kahan's "twice is enough" for Gram-Schmidt)
            for v in Q:
                w = w - _dot(w, m * v) * v
        bk = math.sqrt(max(_dot(w, m * w), 0.0))
        T = np.diag(a) + np.diag(b, 1) + np.diag(b, -1)
        ev, V = np.linalg.eigh(T)
        theta, res = float(ev[-1]), abs(bk * V[-1, -1])
        if res <= rtol * abs(theta) or bk == 0.0:
            break
        b.append(bk)
        Q.append(w / bk)
    return theta, res


# The long sums below (over every free degree of freedom) go through NumPy's own loops, not BLAS: a BLAS dot or
# matrix product splits a long sum by its thread count, so a run would differ in the last bits between processes
# with different BLAS threads (a Dask worker has one; a sweep's runs must be bitwise those of a serial sweep).
def _dot(a: np.ndarray, b: np.ndarray) -> float:
    """sum(a * b) by pairwise summation."""
    return float(np.sum(a * b))


def _gram(X: np.ndarray, Y: np.ndarray) -> np.ndarray:
    """X^T Y (k, k) for tall (n, k) X and Y, by einsum's loop (no BLAS)."""
    return np.einsum("ni,nj->ij", X, Y)


def rayleigh_lowest(du_dot_df: float, du_m_du: float, lam_max: float) -> float | None:
    """Estimate of lambda_min = -du.df / du.M du [1/s^2] (K du ~ -df); None when not meaningful."""
    if not (du_m_du > 0.0) or not math.isfinite(du_dot_df):
        return None
    lam = -du_dot_df / du_m_du
    if not (lam > 0.0):
        return None
    return min(lam, lam_max)


def load_ramp(step: int, ramp_steps: int) -> float:
    """Smooth load factor in [0, 1]: (1 - cos(pi s))/2 with s = step / ramp_steps, then 1."""
    if ramp_steps <= 0 or step >= ramp_steps:
        return 1.0
    return 0.5 * (1.0 - math.cos(math.pi * step / ramp_steps))
