"""Dynamic relaxation parameters (paper eqs. 5-9; Joldes, Wittek & Miller 2011, adaptive DR).

The explicit update u^{n+1} = u^n + alpha (u^n - u^{n-1}) + beta M^-1 f^n with mass-proportional
damping c has, for an eigenmode of M^-1 K with eigenvalue lambda, the error recurrence
z^2 - (1 + alpha - beta lambda) z + alpha = 0. The lowest mode governs convergence; damping it
critically (c = 2 sqrt(lambda_min)) is optimal. lambda_min is estimated during the run by the Rayleigh
quotient of the last displacement increment, which DR aligns with the lowest mode.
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
    damping over-damps then creeps on at a rate eq. 9 does not see: at 1 mm nodes eq. 9 stopped a run
    with 0.37 mm error at tolerance 0.01 mm. Over a window of a quarter of the run the creep dominates the
    change, so its rate is observed directly."""
    a = np.asarray(u_now) - np.asarray(u_mid)
    b = np.asarray(u_mid) - np.asarray(u_old)
    den = float(np.sum(b * b))
    r = rho_cap if den <= 0.0 else min(math.sqrt(float(np.sum(a * a)) / den), rho_cap)
    return r / (1.0 - r) * float(np.abs(a).max(initial=0.0))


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
