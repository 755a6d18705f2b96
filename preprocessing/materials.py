"""Material properties per integration point from fuzzy memberships (paper eq. 12) and elastic moduli."""
from __future__ import annotations

import numpy as np


def blend(memberships: np.ndarray, class_values: np.ndarray) -> np.ndarray:
    """MP = sum_k u_k MP_k (paper eq. 12): (Q, C) memberships x (C,) class values -> (Q,)."""
    return np.asarray(memberships) @ np.asarray(class_values, dtype=np.float64)


MIXING_RULES = ("linear", "harmonic", "compliance")


def mix(memberships: np.ndarray, class_E, class_nu, rule: str = "linear") -> tuple[np.ndarray, np.ndarray]:
    """(E (Q,) Pa, nu (Q,)) at points with ``memberships`` (Q, C) of classes with ``class_E`` (C,) Pa and
    ``class_nu`` (C,):

    * ``linear``: E = sum_k u_k E_k and nu = sum_k u_k nu_k (paper eq. 12), the Voigt-like mean;
    * ``harmonic``: 1 / E = sum_k u_k / E_k, nu = sum_k u_k nu_k;
    * ``compliance``: the shear and bulk compliances mixed, 1 / mu = sum_k u_k / mu_k and 1 / kappa = sum_k u_k /
      kappa_k (the Reuss mean of a mixture under uniform stress), E and nu from them.

    The linear rule lets a stiff class dominate a partial-volume point; the other two let the soft one."""
    u = np.asarray(memberships, np.float64)
    E_k, nu_k = np.asarray(class_E, np.float64), np.asarray(class_nu, np.float64)
    if rule == "linear":
        return blend(u, E_k), blend(u, nu_k)
    if rule == "harmonic":
        return 1.0 / blend(u, 1.0 / E_k), blend(u, nu_k)
    if rule == "compliance":
        mu = 1.0 / blend(u, 1.0 / shear_modulus(E_k, nu_k))
        kappa = 1.0 / blend(u, 1.0 / bulk_modulus(E_k, nu_k))
        return 9.0 * kappa * mu / (3.0 * kappa + mu), (3.0 * kappa - 2.0 * mu) / (2.0 * (3.0 * kappa + mu))
    raise ValueError(f"mixing rule {rule!r}: use one of {MIXING_RULES}")


def shear_modulus(E, nu):
    """Initial shear modulus mu = E / (2 (1 + nu)) [Pa] from Young's modulus E [Pa] and Poisson's ratio nu [1]."""
    return np.asarray(E) / (2.0 * (1.0 + np.asarray(nu)))


def bulk_modulus(E, nu):
    """Initial bulk modulus kappa = E / (3 (1 - 2 nu)) [Pa]."""
    return np.asarray(E) / (3.0 * (1.0 - 2.0 * np.asarray(nu)))


def p_wave_modulus(E, nu):
    """Dilatational (P-wave) modulus lambda + 2 mu = kappa + 4 mu / 3 [Pa]; c = sqrt(M / rho)."""
    return bulk_modulus(E, nu) + 4.0 / 3.0 * shear_modulus(E, nu)


def memberships_at_points(domain, memberships_inside: np.ndarray, points, cells=None, cell_of_voxel=None) -> np.ndarray:
    """Memberships at integration points, (Q, C).

    Nearest voxel (the voxel that contains the point: the paper's choice) by default; with ``cells`` and
    ``cell_of_voxel`` given, the average over the inside voxels of each point's background cell.
    ``memberships_inside`` is (n_inside_voxels, C) in the C order of ``domain.mask``.
    """
    if cells is not None:
        C = memberships_inside.shape[1]
        n = int(max(cell_of_voxel.max(), cells.max())) + 1
        sums = np.zeros((n, C))
        np.add.at(sums, cell_of_voxel, memberships_inside)
        cnt = np.bincount(cell_of_voxel, minlength=n)
        out = sums[cells] / np.maximum(cnt[cells], 1)[:, None]
        empty = cnt[cells] == 0  # a cut cell whose inside holds no voxel centre: its point's nearest voxel
        if empty.any():
            out[empty] = memberships_at_points(domain, memberships_inside, points[empty])
        return out
    lookup = -np.ones(domain.mask.shape, np.int64)
    lookup[domain.mask] = np.arange(int(domain.mask.sum()))
    k = lookup[tuple(domain.voxel_index(points).T)]
    if np.any(k < 0):  # a point on a face shared with an outside voxel: use the nearest inside voxel
        from scipy.spatial import cKDTree

        bad = k < 0
        _, k[bad] = cKDTree(domain.inside_voxels()).query(points[bad])
    return memberships_inside[k]
