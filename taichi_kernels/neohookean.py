"""ABAQUS neo-Hookean law (paper eq. 13) in NumPy, batched over integration points: the reference
the Taichi kernels are tested against.

    U = mu/2 (I1bar - 3) + kappa/2 (J - 1)^2,   I1bar = J^(-2/3) I1,   I1 = tr C,  C = F^T F

Second Piola-Kirchhoff stress S = 2 dU/dC = mu J^(-2/3) (I - I1/3 C^-1) + kappa J (J - 1) C^-1.
Plane strain (d = 2): F33 = 1, so I1 = tr C_2x2 + 1 and J = det F_2x2; the in-plane S is the same
formula with the 2x2 identity.
"""
from __future__ import annotations

import numpy as np


def invariants(F: np.ndarray):
    """(I1, J, C^-1) of deformation gradients F (Q, d, d); I1 counts F33 = 1 in plane strain."""
    d = F.shape[-1]
    C = np.einsum("qki,qkj->qij", F, F)
    I1 = np.trace(C, axis1=1, axis2=2) + (1.0 if d == 2 else 0.0)
    return I1, np.linalg.det(F), np.linalg.inv(C)


def strain_energy_density(F: np.ndarray, mu, kappa) -> np.ndarray:
    """U [Pa = J/m^3] per point for F (Q, d, d), mu and kappa [Pa] (Q,)."""
    I1, J, _ = invariants(F)
    return 0.5 * mu * (J ** (-2.0 / 3.0) * I1 - 3.0) + 0.5 * kappa * (J - 1.0) ** 2


def second_piola_kirchhoff(F: np.ndarray, mu, kappa) -> np.ndarray:
    """S [Pa] (Q, d, d) for F (Q, d, d), mu and kappa [Pa] (Q,)."""
    d = F.shape[-1]
    I1, J, Cinv = invariants(F)
    eye = np.eye(d)[None]
    mu = np.asarray(mu, dtype=np.float64).reshape(-1, 1, 1)
    kappa = np.asarray(kappa, dtype=np.float64).reshape(-1, 1, 1)
    Jr = J.reshape(-1, 1, 1)
    return mu * Jr ** (-2.0 / 3.0) * (eye - I1.reshape(-1, 1, 1) / 3.0 * Cinv) + kappa * Jr * (Jr - 1.0) * Cinv


def first_piola_kirchhoff(F, mu, kappa) -> np.ndarray:
    """P = F S [Pa] (Q, d, d): the stress whose divergence balances nodal forces in the reference frame."""
    return np.einsum("qij,qjk->qik", F, second_piola_kirchhoff(F, mu, kappa))
