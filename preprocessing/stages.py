"""Surgery in stages: the tissue a resection removes, and the state a stage starts from.

A resection takes voxels out of the brain. The next stage's model is built on the remaining voxels
(:func:`preprocessing.model.build_model` with ``removed``): its integration points and nodes lie in them only, the
cavity wall is part of its surface, traction free, and the visibility criterion keeps supports from reaching across
the cavity. The skull stays the intact brain's. The stage starts from the last one's equilibrium, carried over by
:func:`transfer_state`. Units: mm.
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np
from scipy import sparse
from scipy.sparse.linalg import splu

from . import mls
from .errors import InputError


def voxel_centres(shape, spacing, origin) -> np.ndarray:
    """(prod(shape), d) float64 mm: the voxel centres of a grid, C order."""
    return np.asarray(origin, np.float64) + np.indices(shape).reshape(len(shape), -1).T * np.asarray(spacing, np.float64)


def region_in_ellipsoid(shape, spacing, origin, centre, radii) -> np.ndarray:
    """(*shape,) bool: the voxels whose centres lie in the ellipsoid (a sphere: equal ``radii``) of ``centre`` (d,) mm and
    semi-axes ``radii`` (d,) mm along the world axes."""
    x = voxel_centres(shape, spacing, origin)
    q = (x - np.asarray(centre, np.float64)) / np.asarray(radii, np.float64)
    return (np.sum(q * q, axis=1) <= 1.0).reshape(shape)


def region_of_class(memberships: np.ndarray, names, name: str, above: float) -> np.ndarray:
    """(*shape,) bool: the voxels where class ``name``'s membership (``memberships`` (C, *shape)) exceeds ``above``."""
    return np.asarray(memberships[list(names).index(name)]) > float(above)


def check_removal(removed: np.ndarray, mask: np.ndarray, where: str, min_left: float = 0.05) -> np.ndarray:
    """``removed & mask``, refused (InputError naming ``where``) if it holds no voxel of the brain ``mask`` or leaves
    less than ``min_left`` of it."""
    cut = np.asarray(removed, bool) & np.asarray(mask, bool)
    n, total = int(cut.sum()), int(np.asarray(mask, bool).sum())
    if n == 0:
        raise InputError(f"{where}: the region holds no voxel of the brain (outside it, or already removed)")
    if total - n < min_left * total:
        raise InputError(f"{where}: the region takes {n} of the brain's {total} voxels, leaving less than "
                         f"{100 * min_left:g} % of it")
    return cut


def transfer_state(old, old_nodal: np.ndarray, new) -> np.ndarray:
    """(N_new, d) mm: nodal parameters of model ``new`` whose approximated displacement at its nodes equals the
    displacement of model ``old`` (nodal parameters ``old_nodal`` (N_old, d)) there: ``old``'s MLS approximation,
    evaluated at ``new``'s nodes (with ``new``'s visibility, so nothing is read across a cavity), then the new nodal
    shape functions solved for the parameters (MLS does not interpolate)."""
    # the old displacement is read with the new visibility (nothing across a cavity), but across a cut the new model
    # makes (the old field is continuous there)
    vis = replace(new.domain, cuts=old.domain.cuts)
    sf, kept = mls.shape_functions(new.nodes, old.nodes, old.radii, domain=vis, gradients=False, drop_singular=True)
    u = np.zeros((new.n_nodes, new.dim))
    u[kept] = sf.interpolate(old_nodal)
    if len(kept) < new.n_nodes:  # a node that sees too few old nodes (a new corner): its nearest kept neighbour's value
        from scipy.spatial import cKDTree

        lost = np.setdiff1d(np.arange(new.n_nodes), kept)
        _, j = cKDTree(new.nodes[kept]).query(new.nodes[lost])
        u[lost] = u[kept][j]
    Phi = new.node_sf.matrix(new.n_nodes).tocsc()
    lu = splu(sparse.csc_matrix(Phi))
    return np.stack([lu.solve(np.ascontiguousarray(u[:, a])) for a in range(new.dim)], axis=1)
