"""Lumped mass (paper §2.4) and the meshless stable time step (Joldes, Wittek & Miller 2012)."""
from __future__ import annotations

import numpy as np

from .materials import p_wave_modulus
from .mls import ShapeFunctions


def lumped_mass(sf: ShapeFunctions, weights: np.ndarray, density, n_nodes: int) -> np.ndarray:
    """(N,) nodal mass: each integration point's rho w_q shared equally by its n_q support nodes.

    ``density`` [kg/m^3] (scalar or (Q,)), ``weights`` [mm^d]. The result is in kg x 1e-9 per mm^(3-d),
    i.e. kg for d = 3 and kg per mm of thickness for d = 2 (plane strain).
    """
    share = np.asarray(density, dtype=np.float64) * weights * 1e-9 / sf.counts()
    return np.bincount(sf.indices, weights=np.repeat(share, sf.counts()), minlength=n_nodes)


def wave_speed(E, nu, density):
    """Dilatational wave speed c = sqrt((lambda + 2 mu) / rho) [mm/s] from E [Pa], nu [1], rho [kg/m^3]."""
    return np.sqrt(p_wave_modulus(E, nu) / np.asarray(density)) * 1e3


def point_time_steps(sf: ShapeFunctions, E, nu, density) -> np.ndarray:
    """(Q,) s: critical time step of each integration point with equal mass lumping,

        dt_q = 2 / (c_q sqrt(n_q sum_j |grad phi_j(x_q)|^2))

    (Joldes, Wittek & Miller 2012, "Stable time step estimates for mesh-free particle methods"). The global
    maximum eigenvalue of M^-1 K is bounded by the largest point value, so min dt_q is stable.
    """
    g2 = np.add.reduceat((sf.grad**2).sum(axis=1), sf.indptr[:-1])
    return 2.0 / (wave_speed(E, nu, density) * np.sqrt(sf.counts() * g2))


def stable_time_step(dt_points: np.ndarray, safety: float = 1.1) -> float:
    """Global explicit time step [s]: min_q dt_q / safety."""
    return float(dt_points.min() / safety)
