"""From an image to a mesh-free model: the preprocessing stage's one entry point, :func:`build_model`."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from . import boundary, fcm, integration, mass, materials, mls, nodes
from .domain import Domain, boundary_faces, make_domain
from .errors import InputError
from .image import Image

# Fewer integration points per node than this (by dimension) leaves the quadrature rank-poor: nodal patterns
# that strain no integration point cost almost no energy, so dynamic relaxation barely damps them. Measured in
# 2D on the demo: 11 370 steps to 1e-5 mm at 1.0 points per node, 1 533 at 2.2. In 3D (MNI case) a nodal
# checkerboard costs half as much relative to dt as in 2D: at 1.45 the nodal parameters drift for 20 000
# steps, at 2.2 the default tolerance takes 2585 steps, at 3.8 775 (README, Known limitations). The paper's
# (2D) models have 1.2-1.4 (Table II).
MIN_POINTS_PER_NODE = {2: 1.5, 3: 3.0}


@dataclass(frozen=True)
class Classification:
    names: tuple  # (C,) str, class names in the case file's order
    memberships: np.ndarray  # (C, *image shape) float64, u in [0, 1], 0 outside the mask
    centroids: np.ndarray  # (C, channels) float64, normalised intensity
    iterations: int  # FCM iterations


@dataclass(frozen=True)
class Model:
    """Everything the solver needs, plus what the outputs need. Units: mm, s, Pa, kg/m^3."""

    dim: int  # 2 (plane strain) or 3
    nodes: np.ndarray  # (N, d) float64 mm, reference node positions
    surface: np.ndarray  # (N,) bool, node on the domain boundary
    normals: np.ndarray  # (N, d) float64, outward unit normal (surface nodes)
    radii: np.ndarray  # (N,) float64 mm, MLS influence radius
    points: np.ndarray  # (Q, d) float64 mm, integration points
    weights: np.ndarray  # (Q,) float64 mm^d, quadrature weights
    E: np.ndarray  # (Q,) float64 Pa, Young's modulus (eq. 12)
    nu: np.ndarray  # (Q,) float64, Poisson's ratio (eq. 12)
    mu: np.ndarray  # (Q,) float64 Pa, initial shear modulus
    kappa: np.ndarray  # (Q,) float64 Pa, initial bulk modulus
    density: float  # kg/m^3
    sf: mls.ShapeFunctions  # at the integration points, with gradients [1/mm]
    node_sf: mls.ShapeFunctions  # at the nodes, values only (approximated nodal displacements, EBCs)
    mass: np.ndarray  # (N,) float64 kg (d=3) or kg/mm (d=2), lumped mass
    dt_points: np.ndarray  # (Q,) float64 s, critical time step per integration point
    dt: float  # s, stable global time step
    loading: boundary.Loading
    domain: Domain  # the voxel-union domain and its signed distance field (the rigid skull)
    classification: Classification | None = field(default=None)
    contact_points: np.ndarray | None = field(default=None)  # (K, d) float64 mm, boundary-face centres held by the skull
    contact_sf: mls.ShapeFunctions | None = field(default=None)  # at contact_points, values only

    @property
    def n_nodes(self) -> int:
        return len(self.nodes)

    @property
    def n_points(self) -> int:
        return len(self.points)

    def quadrature_warning(self) -> str | None:
        """A one-line warning when the model has fewer than MIN_POINTS_PER_NODE[dim] integration points per node."""
        ratio = self.n_points / max(self.n_nodes, 1)
        least = MIN_POINTS_PER_NODE[self.dim]
        if ratio >= least:
            return None
        return (f"{self.n_points} integration points for {self.n_nodes} nodes ({ratio:.2f} per node, fewer than "
                f"{least} in {self.dim}D): spurious low-energy modes slow the relaxation; use a smaller cell_size")

    def summary(self) -> dict:
        return {
            "dim": self.dim,
            "nodes": self.n_nodes,
            "surface_nodes": int(self.surface.sum()),
            "loaded_nodes": int(self.loading.loaded.sum()),
            "contact_nodes": int(self.loading.contact.sum()),
            "integration_points": self.n_points,
            "support_pairs": int(len(self.sf.indices)),
            "mean_supports": float(np.mean(self.sf.counts())),
            "volume_mm^d": float(self.weights.sum()),
            "dt_s": self.dt,
            "peak_loading_mm": float(np.linalg.norm(self.loading.prescribed, axis=1).max()),
        }


# a voxel belongs to the classes to refine around where their memberships sum to at least this
REFINE_MEMBERSHIP = 0.5


def refinement_region(classification: Classification, classes, band: float, mask: np.ndarray, spacing) -> np.ndarray:
    """(*mask shape,) bool: the voxels within ``band`` [mm] of a voxel whose memberships of ``classes``
    (indices) sum to >= REFINE_MEMBERSHIP. Only the node density follows it; materials stay fuzzy (eq. 12)."""
    from scipy import ndimage

    core = (classification.memberships[list(classes)].sum(axis=0) >= REFINE_MEMBERSHIP) & mask
    if not core.any():
        return np.zeros_like(mask)
    return (ndimage.distance_transform_edt(~core, sampling=spacing) <= band) & mask


def classify(image: Image, channels: list, mask: np.ndarray, names, init, m: float = 2.0, tol: float = 1e-6) -> Classification:
    """Fuzzy c-means on the voxels inside ``mask`` (one or several channels, normalised to [0, 1])."""
    stack = np.stack([image.data] + list(channels))
    x = fcm.normalise_intensities(stack, mask)
    C = len(names)
    if init is None or len(init) == 0:
        v0 = fcm.default_init(x, C)
    else:
        v0 = np.asarray(init, dtype=np.float64).reshape(C, -1) if np.ndim(init) == 2 else np.asarray(init, float)[:, None]
        if v0.shape != (C, x.shape[1]):
            raise InputError(f"[classes] init: expected {C} centroids of {x.shape[1]} channel value(s), got {np.shape(init)}")
    res = fcm.fuzzy_c_means(x, v0, m=m, tol=tol)
    full = np.zeros((C,) + mask.shape)
    full[:, mask] = res.memberships.T
    return Classification(names=tuple(names), memberships=full, centroids=res.centroids, iterations=res.iterations)


def build_model(
    image: Image,
    mask: np.ndarray,
    classification: Classification,
    class_E,
    class_nu,
    density: float,
    node_spacing: float,
    cell_size: float,
    gauss_per_cell: int = 1,
    dilatation: float = 2.0,
    visibility: bool = True,
    material_sampling: str = "nearest",
    refine=(),
    refine_band: float = 6.0,
    loading: dict | None = None,
    contact: bool = True,
    time_step_safety: float = 1.1,
) -> Model:
    """Node cloud, integration grid, materials, MLS shape functions, mass, time step and loading.

    ``loading`` is ``{"type": "craniotomy", "centre", "radius", "depth"}`` or
    ``{"type": "surface-displacements", "points", "vectors", "match_distance", "path"}``. ``refine``: indices
    of classes near which the nodes are at half the spacing (:func:`refinement_region`).
    """
    d = image.dim
    for key, val in (("node_spacing", node_spacing), ("cell_size", cell_size), ("dilatation", dilatation)):
        if not val > 0:
            raise InputError(f"[discretisation] {key} = {val}: must be > 0")
    if not (isinstance(gauss_per_cell, int) and gauss_per_cell >= 1):
        raise InputError(f"[discretisation] gauss_per_cell = {gauss_per_cell}: must be an integer >= 1")
    domain = make_domain(mask, image.spacing, image.origin)
    extent = np.ptp(domain.inside_voxels(), axis=0).min() + float(np.min(image.spacing))
    if node_spacing > extent / 2:
        raise InputError(f"[discretisation] node_spacing = {node_spacing} mm is too coarse for a domain {extent:.1f} mm across")
    if len(refine):
        cloud = nodes.refine_node_cloud(domain, node_spacing, refinement_region(classification, refine, refine_band, mask, image.spacing))
    else:
        cloud = nodes.build_node_cloud(domain, node_spacing)
    if len(cloud.positions) < 2 * (d + 1):
        raise InputError(f"[discretisation] node_spacing = {node_spacing} mm leaves only {len(cloud.positions)} nodes")
    ip = integration.build_integration(domain, cell_size, gauss_per_cell)
    radii = mls.support_radii(cloud.positions, dilatation)
    vis = domain if visibility else None
    sf = mls.shape_functions(ip.positions, cloud.positions, radii, domain=vis, gradients=True)
    node_sf = mls.shape_functions(cloud.positions, cloud.positions, radii, domain=vis, gradients=False)
    # materials (eq. 12)
    u_inside = classification.memberships[:, mask].T
    if material_sampling == "nearest":
        u_q = materials.memberships_at_points(domain, u_inside, ip.positions)
    elif material_sampling == "cell-average":
        u_q = materials.memberships_at_points(domain, u_inside, ip.positions, cells=ip.cell, cell_of_voxel=ip.cell_of_voxel)
    else:
        raise InputError(f"[discretisation] material_sampling = {material_sampling!r}: use 'nearest' or 'cell-average'")
    E = materials.blend(u_q, class_E)
    nu = materials.blend(u_q, class_nu)
    dt_q = mass.point_time_steps(sf, E, nu, density)
    lm = mass.lumped_mass(sf, ip.weights, density, len(cloud.positions))
    if np.any(lm <= 0):
        j = int(np.flatnonzero(lm <= 0)[0])
        raise InputError(
            f"node at {np.round(cloud.positions[j], 3).tolist()} mm supports no integration point: "
            "decrease cell_size or increase dilatation"
        )
    loading = loading or {"type": "none"}
    kind = loading.get("type")
    if kind == "craniotomy":
        ld = boundary.craniotomy(cloud.positions, cloud.surface, boundary.loading_normals(domain, cloud.positions),
                                 loading["centre"], loading["radius"], loading["depth"], anchors=boundary_faces(domain)[0])
    elif kind == "surface-displacements":
        ld = boundary.surface_displacements(
            cloud.positions, cloud.surface, loading["points"], loading["vectors"], loading["match_distance"], loading.get("path", "surface displacements")
        )
    elif kind == "none":
        ld = boundary.Loading(np.zeros(len(cloud.positions), bool), np.zeros_like(cloud.positions), cloud.surface.copy())
    else:
        raise InputError(f"[loading] type = {kind!r}: use 'craniotomy' or 'surface-displacements'")
    if not contact:
        ld = boundary.Loading(ld.loaded, ld.prescribed, np.zeros_like(ld.contact), ld.centre)
    kx = boundary.contact_points(domain, cloud.positions, cloud.surface, ld.contact)
    csf = None
    if len(kx):  # at a convex staircase corner too few nodes are visible: that face is left to its neighbours
        csf, kept = mls.shape_functions(kx, cloud.positions, radii, domain=vis, gradients=False, drop_singular=True)
        kx = kx[kept]
    return Model(
        dim=d,
        nodes=cloud.positions,
        surface=cloud.surface,
        normals=cloud.normals,
        radii=radii,
        points=ip.positions,
        weights=ip.weights,
        E=E,
        nu=nu,
        mu=materials.shear_modulus(E, nu),
        kappa=materials.bulk_modulus(E, nu),
        density=float(density),
        sf=sf,
        node_sf=node_sf,
        mass=lm,
        dt_points=dt_q,
        dt=mass.stable_time_step(dt_q, time_step_safety),
        loading=ld,
        domain=domain,
        classification=classification,
        contact_points=kx,
        contact_sf=csf,
    )
