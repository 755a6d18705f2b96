"""From an image to a mesh-free model: the preprocessing stage's entry point, :func:`build_model`, in two parts: the
loading-independent :class:`Discretisation`, and :func:`with_loading`, which puts a loading on it."""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from . import boundary, consistency, fcm, integration, mass, materials, mls, nodes
from .domain import Domain, boundary_points, make_domain, resected_domain
from .errors import InputError
from .image import Image
from .surface import MAX_SIGMA, SURFACE_SIGMA

# Fewer integration points per node than this (by dimension) leaves the quadrature rank-poor: nodal patterns
# that strain no integration point cost almost no energy, so dynamic relaxation barely damps them. Measured in
# 2D on the demo: 11 370 steps to 1e-5 mm at 1.0 points per node, 1 533 at 2.2. In 3D (MNI case) a nodal
# checkerboard costs half as much relative to dt as in 2D: at 1.45 the nodal parameters drift for 20 000
# steps, at 2.2 the default tolerance takes 2585 steps, at 3.8 775 (docs/solver.md, Quadrature). The paper's
# (2D) models have 1.2-1.4 (Table II).
MIN_POINTS_PER_NODE = {2: 1.5, 3: 3.0}
# The default cell size as a fraction of the node spacing: about 2.25 integration points per interior node in 2D and
# 4.1 in 3D, above MIN_POINTS_PER_NODE with margin.
CELL_FRACTION = {2: 2.0 / 3.0, 3: 5.0 / 8.0}
# Surface nodes of a resected brain within this many voxels of the intact brain's skull lie on it (contact nodes);
# the fairing moves the surface by under half a voxel, and a cavity's wall lies voxels away.
SKULL_TOLERANCE = 0.25
# The default node spacing [mm] by dimension. 2D: the coarsest at which every `mtled verify` case meets the paper's
# bar (average <= 0.05 mm, maximum <= 0.6 mm against FE of the true anatomy) with the default cells; at 2 and 1.75 mm
# the 6-7 mm supports span the lateral ventricles and cases 1, 2 and 4 miss the average (docs/verification.md, At the
# default discretisation). 3D: `mtled verify --3d` at 3 mm meets the maximum and the brain's mean motion.
NODE_SPACING = {2: 1.5, 3: 3.0}
MATERIAL_SAMPLING = ("nearest", "cell-average")


def _positive(section: str, key: str, value, unit: str = "") -> None:
    if value is not None and not (np.isfinite(value) and value > 0):
        raise InputError(f"[{section}] {key} = {value}: must be > 0{unit}")


@dataclass(frozen=True)
class Materials:
    """The classes' materials, mixed at the integration points by ``mixing`` (paper eq. 12: "linear"). The one place
    their ranges are checked: construction raises InputError naming the key (``names``: the classes' names for it)."""

    E: tuple  # (C,) float Pa, each class's Young's modulus
    nu: tuple  # (C,) float, each class's Poisson's ratio, in (-1, 0.5)
    density: float = 1000.0  # kg/m^3
    mixing: str = "linear"  # materials.MIXING_RULES
    names: tuple = ()  # (C,) str, the classes' names (messages); empty: class 0, 1, ...

    def __post_init__(self):
        object.__setattr__(self, "E", tuple(float(e) for e in self.E))
        object.__setattr__(self, "nu", tuple(float(v) for v in self.nu))
        names = self.names or tuple(f"class {k}" for k in range(len(self.E)))
        if len(self.nu) != len(self.E) or len(names) != len(self.E):
            raise InputError(f"[materials] {len(self.E)} moduli, {len(self.nu)} Poisson's ratios and {len(names)} names: one of each per class")
        for n, E, nu in zip(names, self.E, self.nu):
            if not (np.isfinite(E) and E > 0):
                raise InputError(f"[materials] {n}.E = {E}: must be > 0 Pa")
            if not -1.0 < nu < 0.5:
                raise InputError(f"[materials] {n}.nu = {nu}: must lie in (-1, 0.5)")
        if self.mixing not in materials.MIXING_RULES:
            raise InputError(f"[materials] mixing = {self.mixing!r}: use one of {', '.join(materials.MIXING_RULES)}")
        _positive("materials", "density", self.density)


@dataclass(frozen=True)
class DiscretisationSettings:
    """How :func:`build_model` discretises a brain: the case file's ``[discretisation]`` values (docs/case-file.md).
    The one place their ranges are checked: construction raises InputError naming the key."""

    node_spacing: float | None = None  # mm; None: default_node_spacing (by dimension)
    cell_size: float | None = None  # mm, the background cells; None: default_cell_size (follows the node spacing)
    gauss_per_cell: int = 1  # Gauss points per cell and axis, 1..5
    dilatation: float = 2.0  # MLS support radius over the node spacing, >= 1
    visibility: bool = True  # supports do not reach across the surface (the visibility criterion)
    material_sampling: str = "nearest"  # memberships at a point: its voxel's ("nearest") or its cell's mean ("cell-average")
    refine: tuple = ()  # (k,) int, classes near which the nodes are at half the spacing (refinement_region)
    refine_band: float | None = None  # mm, how near; None: default_refine_band
    surface_smoothing: float = SURFACE_SIGMA  # voxels, the mask's Gaussian before its surface is taken, 0..MAX_SIGMA
    surface_fairing: bool = True  # the surface faired to the smoothest one that keeps every voxel on its side
    time_step_safety: float = 1.1  # the stable time step divided by this (mass.stable_time_step)
    check_quadrature: bool = True  # refuse a quadrature too poor for the nodes (quadrature_problem)

    def __post_init__(self):
        object.__setattr__(self, "refine", tuple(int(k) for k in self.refine))
        for key, unit in (("node_spacing", ""), ("cell_size", ""), ("dilatation", ""), ("refine_band", " mm"),
                          ("time_step_safety", "")):
            _positive("discretisation", key, getattr(self, key), unit)
        if self.dilatation < 1.0:
            raise InputError(f"[discretisation] dilatation = {self.dilatation}: must be >= 1 (supports would be empty)")
        g = self.gauss_per_cell
        if isinstance(g, bool) or not isinstance(g, (int, np.integer)) or not 1 <= g <= 5:
            raise InputError(f"[discretisation] gauss_per_cell = {g}: must be 1..5")
        if self.material_sampling not in MATERIAL_SAMPLING:
            raise InputError(f"[discretisation] material_sampling = {self.material_sampling!r}: use 'nearest' or 'cell-average'")
        s = self.surface_smoothing
        if not (np.isfinite(s) and 0.0 <= s <= MAX_SIGMA):
            raise InputError(f"[discretisation] surface_smoothing = {s}: must be between 0 and {MAX_SIGMA:g} voxels")
        for key in ("node_spacing", "cell_size", "dilatation", "refine_band", "surface_smoothing", "time_step_safety"):
            if getattr(self, key) is not None:  # the messages above show the values as given
                object.__setattr__(self, key, float(getattr(self, key)))


def default_node_spacing(dim: int) -> float:
    """mm: the node spacing of a ``dim``-dimensional model whose case file gives none (NODE_SPACING)."""
    return NODE_SPACING[dim]


def default_cell_size(dim: int, node_spacing: float) -> float:
    """mm: the background cell size that follows ``node_spacing`` [mm] (CELL_FRACTION)."""
    return CELL_FRACTION[dim] * float(node_spacing)


def default_refine_band(node_spacing: float, dilatation: float) -> float:
    """mm: the band around a refined class, the coarse nodes' support radius (dilatation x node_spacing [mm]), so
    no coarse node's support reaches the class."""
    return float(dilatation) * float(node_spacing)


@dataclass(frozen=True)
class Classification:
    names: tuple  # (C,) str, class names in the case file's order
    memberships: np.ndarray  # (C, *image shape) float64, u in [0, 1], 0 outside the mask
    centroids: np.ndarray  # (C, channels) float64, final centroids, image intensity units
    iterations: int  # FCM iterations
    init: np.ndarray | None = None  # (C, channels) float64, initial centroids, image intensity units
    fixed: np.ndarray | None = None  # (C,) bool, classes held at their initial centroid (semi-supervised)
    voxel_volume: float = 1.0  # mm^d

    def report(self) -> list[dict]:
        """Per class: ``name``, ``init`` and ``centroid`` (image units), ``fixed``, ``volume`` (mm^d, the sum of its
        memberships times the voxel volume), ``fraction`` (of the brain), ``core_voxels`` (voxels where it has the
        largest membership) and ``core_membership`` (its mean membership there: 1 for a crisp class)."""
        C = len(self.names)
        inside = self.memberships.sum(axis=0) > 0
        u = self.memberships[:, inside].T  # (n, C)
        core = fcm.core(u) if len(u) else np.zeros(0, np.int64)
        total = float(u.sum()) * self.voxel_volume
        rows = []
        for k, name in enumerate(self.names):
            mine = core == k
            vol = float(u[:, k].sum()) * self.voxel_volume
            rows.append({
                "name": name,
                "init": None if self.init is None else self.init[k].tolist(),
                "centroid": self.centroids[k].tolist(),
                "fixed": bool(self.fixed[k]) if self.fixed is not None else False,
                "volume": vol,
                "fraction": vol / total if total > 0 else 0.0,
                "core_voxels": int(mine.sum()),
                "core_membership": float(u[mine, k].mean()) if mine.any() else 0.0,
            })
        return rows

    def report_text(self, unit: str) -> str:
        """The report as lines for a log; ``unit`` the volume's (mm^2 or mm^3)."""
        def vals(v):
            return "-" if v is None else ", ".join(f"{x:.4g}" for x in v)
        lines = []
        for r in self.report():
            lines.append(f"  {r['name']}: centroid {vals(r['centroid'])} (init {vals(r['init'])}{', fixed' if r['fixed'] else ''}), "
                         f"volume {r['volume']:.4g} {unit} ({100 * r['fraction']:.2f} %), core {r['core_voxels']} voxels "
                         f"of mean membership {r['core_membership']:.2f}")
        return "\n".join(lines)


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
    node_sf: mls.ShapeFunctions  # at the nodes, with gradients [1/mm] (approximated nodal displacements, EBCs, the strain check)
    mass: np.ndarray  # (N,) float64 kg (d=3) or kg/mm (d=2), lumped mass
    dt_points: np.ndarray  # (Q,) float64 s, critical time step per integration point
    dt: float  # s, stable global time step
    loading: boundary.Loading
    domain: Domain  # the voxel-union domain and its signed distance field (the rigid skull)
    classification: Classification | None = field(default=None)
    contact_points: np.ndarray | None = field(default=None)  # (K, d) float64 mm, surface quadrature points held by the skull
    contact_sf: mls.ShapeFunctions | None = field(default=None)  # at contact_points, values only
    contact_weights: np.ndarray | None = field(default=None)  # (K,) float64 mm^(d-1), length / area of each contact point's element
    contact_normals: np.ndarray | None = field(default=None)  # (K,) float64, outward unit normal of each contact point's element
    # (K,) int64, each contact point's patch: the contact node nearest it (a model with a blade: the point itself)
    contact_node: np.ndarray | None = field(default=None)
    # (K,) float64: for a blade in a cut, the side of the cut each contact point lies on (+1, -1: Blade.side), whose
    # face of the blade it meets (Blade.distance); None: the blade as it is, or no blade
    contact_side: np.ndarray | None = field(default=None)
    point_memberships: np.ndarray | None = field(default=None)  # (Q, C) float64, memberships at the integration points (eq. 12)
    # the loading-independent part it was built from (with_loading puts a new loading on it); None: built by hand
    discretisation: "Discretisation | None" = field(default=None, repr=False)

    @property
    def n_nodes(self) -> int:
        return len(self.nodes)

    @property
    def n_points(self) -> int:
        return len(self.points)

    def quadrature_warning(self) -> str | None:
        """A one-line warning when the model has fewer than MIN_POINTS_PER_NODE[dim] integration points per node
        (:func:`build_model` refuses such a model unless asked not to)."""
        return quadrature_problem(self.n_points, self.n_nodes, self.dim, None)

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


def quadrature_problem(n_points: int, n_nodes: int, dim: int, cell_size: float | None) -> str | None:
    """What is wrong with a quadrature of ``n_points`` integration points for ``n_nodes`` nodes in ``dim`` D, and
    what to change (a smaller ``cell_size`` [mm] or more Gauss points), or None when it has at least
    MIN_POINTS_PER_NODE[dim] per node."""
    ratio = n_points / max(n_nodes, 1)
    least = MIN_POINTS_PER_NODE[dim]
    if ratio >= least:
        return None
    fix = "a smaller cell_size"
    if cell_size is not None:  # the point count scales with cell_size^-d
        fix = f"cell_size <= {cell_size * (ratio / least) ** (1.0 / dim):.3g} mm, or a larger gauss_per_cell"
    return (f"{n_points} integration points for {n_nodes} nodes ({ratio:.2f} per node, fewer than {least} in {dim}D) "
            f"leave near-zero-energy nodal modes that relaxation does not damp: use {fix}")


def _drop_points(ip: integration.IntegrationPoints, kept: np.ndarray) -> integration.IntegrationPoints:
    """The integration points ``kept`` (indices) of ``ip``, each dropped point's weight added to its nearest kept
    point, so the weights still sum to the enclosed volume (a point of a cut cell at a convex corner can see too
    few nodes for an MLS fit)."""
    from dataclasses import replace

    from scipy.spatial import cKDTree

    if len(kept) == 0:
        raise InputError("no integration point has enough visible supporting nodes: decrease node_spacing or increase dilatation")
    drop = np.setdiff1d(np.arange(len(ip.weights)), kept)
    w = ip.weights[kept].copy()
    _, near = cKDTree(ip.positions[kept]).query(ip.positions[drop])
    np.add.at(w, near, ip.weights[drop])
    return replace(ip, positions=ip.positions[kept], weights=w, cell=ip.cell[kept])


def _rows(sf: mls.ShapeFunctions, keep: np.ndarray) -> mls.ShapeFunctions:
    """The shape functions at the points where ``keep`` (P,) bool is set."""
    counts = sf.counts()[keep]
    pairs = np.repeat(keep, sf.counts())
    return mls.ShapeFunctions(indptr=np.concatenate([[0], np.cumsum(counts)]).astype(np.int64), indices=sf.indices[pairs],
                              phi=sf.phi[pairs], grad=None if sf.grad is None else sf.grad[pairs],
                              test_grad=None if sf.test_grad is None else sf.test_grad[pairs])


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


def classify(image: Image, channels: list, mask: np.ndarray, names, init, m: float = 2.0, tol: float = 1e-6,
             fixed=(), seeds: dict | None = None, check: bool = True) -> Classification:
    """Fuzzy c-means on the voxels inside ``mask``, one or several channels.

    ``init`` (C,) or (C, channels): the initial centroids in the image's own intensities (None: spread over the
    quantiles, in the order of ``names``). ``fixed``: names of classes held at their init; ``seeds``: name -> (*image
    shape) bool region whose median intensity is that class's centroid, held fixed (semi-supervised FCM). With
    ``check``, a class that lost its identity (:func:`fcm.identity_problem`) is an InputError naming it."""
    stack = np.stack([image.data] + list(channels))
    C = len(names)
    if C > 1 and all(np.ptp(ch[mask]) <= 1e-12 * max(float(np.abs(ch[mask]).max()), 1e-300) for ch in stack):
        raise InputError(f"{image.path}: no contrast inside the mask (every voxel is {float(stack[0][mask][0]):.6g}): "
                         f"{C} tissue classes cannot be told apart")
    scale = fcm.intensity_scale(stack, mask)
    x = fcm.normalise_intensities(stack, mask, scale)
    held = np.zeros(C, bool)
    if init is None or len(init) == 0:
        v0 = fcm.default_init(x, C)
        if fixed:
            raise InputError(f"[classes] fixed = {list(fixed)}: a fixed class needs its init (give [classes] init)")
    else:
        v = np.asarray(init, dtype=np.float64)
        v = v.reshape(C, -1) if v.ndim == 2 else v[:, None]
        if v.shape != (C, x.shape[1]):
            raise InputError(f"[classes] init: expected {C} centroids of {x.shape[1]} channel value(s), got {np.shape(init)}")
        v0 = scale.forward(v)
    for name in fixed:
        if name not in names:
            raise InputError(f"[classes] fixed: {name!r} is not a class in {list(names)}")
        held[list(names).index(name)] = True
    for name, region in (seeds or {}).items():
        if name not in names:
            raise InputError(f"[classes] seeds: {name!r} is not a class in {list(names)}")
        sel = np.asarray(region, bool) & mask
        if not sel.any():
            raise InputError(f"[classes] seeds {name}: the seed region holds no voxel of the brain mask")
        k = list(names).index(name)
        v0[k] = scale.forward(np.median(stack[:, sel], axis=1))
        held[k] = True
    res = fcm.fuzzy_c_means(x, v0, m=m, tol=tol, fixed=held)
    if check and (problem := fcm.identity_problem(names, v0, res.centroids, res.memberships, held,
                                                  scale.inverse(v0), scale.inverse(res.centroids))):
        raise InputError(f"[classes] {problem}")
    full = np.zeros((C,) + mask.shape)
    full[:, mask] = res.memberships.T
    return Classification(names=tuple(names), memberships=full, centroids=scale.inverse(res.centroids),
                          iterations=res.iterations, init=scale.inverse(v0), fixed=held,
                          voxel_volume=float(np.prod(image.spacing)))


def build_model(
    image: Image,
    mask: np.ndarray,
    classification: Classification,
    mats: Materials,
    settings: DiscretisationSettings = DiscretisationSettings(),
    loading: dict | None = None,
    contact: bool = True,
    removed: np.ndarray | None = None,
    intact: Discretisation | None = None,
) -> Model:
    """Node cloud, integration grid, materials, MLS shape functions, mass, time step and loading, of the brain
    ``mask`` (*image shape,) bool with the memberships ``classification``, its classes' materials ``mats``, discretised
    as ``settings`` says.

    The cell size defaults to :func:`default_cell_size`, smaller where that leaves fewer than MIN_POINTS_PER_NODE
    integration points per node (a small domain at a coarse spacing). A given cell size that leaves fewer is an
    InputError saying what to change (``settings.check_quadrature=False``: built anyway, for studies of that defect).
    ``loading`` is ``{"type": "craniotomy", "centre", "radius", "depth"}``,
    ``{"type": "surface-displacements", "points", "vectors", "match_distance", "path"}`` or a
    :class:`boundary.Loading` of the cloud's nodes (the cloud does not depend on the loading); ``contact``: the skull
    holds the rest of the outer surface. ``removed`` (*mask shape,) bool: voxels a resection took out
    (:mod:`preprocessing.stages`); the model fills the rest, the cavity wall a traction-free part of its surface.
    ``intact``: the discretisation of the brain before the resection, whose skull holds the model (only the surface
    nodes on it are contact nodes) and whose parts the resection leaves as they were are taken from it: the surface
    and the signed distance away from a cavity deep inside the brain (:func:`domain.resected_domain`), and the
    shape functions of the points that no changed node or removed voxel can reach
    (:func:`mls.update_shape_functions`).
    """
    st = settings
    node_spacing = st.node_spacing or default_node_spacing(image.dim)
    cell_size, gauss_per_cell, dilatation, refine = st.cell_size, st.gauss_per_cell, st.dilatation, st.refine
    d = image.dim
    follow = cell_size is None  # the default cell size follows the node spacing, and the cloud (below)
    if follow:
        cell_size = default_cell_size(d, node_spacing)
    if len(mats.E) != classification.memberships.shape[0]:
        raise InputError(f"[materials] {len(mats.E)} materials for {classification.memberships.shape[0]} classes")
    if removed is not None:
        mask = np.asarray(mask, bool) & ~np.asarray(removed, bool)
    domain = None
    if intact is not None and removed is not None:
        domain = resected_domain(intact.domain, removed, st.surface_smoothing, st.surface_fairing)
    # the intact brain's shape functions hold where the domain is the intact one's: not after a whole rebuild, whose
    # surface (faired again) may move anywhere within its voxels
    earlier = intact if domain is not None else None
    if domain is None:
        domain = make_domain(mask, image.spacing, image.origin, smoothing=st.surface_smoothing, fairing=st.surface_fairing)
    if intact is not None:  # the same grid (the mask's shape and PAD)
        domain = replace(domain, skull=intact.domain.skull)
    extent = np.ptp(domain.inside_voxels(), axis=0).min() + float(np.min(image.spacing))
    if node_spacing > extent / 2:
        raise InputError(f"[discretisation] node_spacing = {node_spacing} mm is too coarse for a domain {extent:.1f} mm across")
    band = default_refine_band(node_spacing, dilatation) if st.refine_band is None else st.refine_band
    region = refinement_region(classification, refine, band, mask, image.spacing) if len(refine) else None
    if region is not None and not region.any():
        region = None
    cloud = nodes.build_node_cloud(domain, node_spacing) if region is None else nodes.refine_node_cloud(domain, node_spacing, region)
    if len(cloud.positions) < 2 * (d + 1):
        raise InputError(f"[discretisation] node_spacing = {node_spacing} mm leaves only {len(cloud.positions)} nodes")
    ip = integration.build_integration(domain, cell_size, gauss_per_cell, refine=region)
    ratio = len(ip.weights) / len(cloud.positions)
    if follow and ratio < MIN_POINTS_PER_NODE[d]:
        # a small domain at a coarse spacing has many surface nodes for its volume: the default cells shrink until the
        # quadrature is well-posed (the points scale with cell_size^-d)
        cell_size *= 0.95 * (ratio / MIN_POINTS_PER_NODE[d]) ** (1.0 / d)
        ip = integration.build_integration(domain, cell_size, gauss_per_cell, refine=region)
    if st.check_quadrature and (problem := quadrature_problem(len(ip.weights), len(cloud.positions), d, None if follow else cell_size)):
        raise InputError(f"[discretisation] {problem}")
    radii = mls.support_radii(cloud.positions, dilatation)
    vis = domain if st.visibility else None
    surf = domain.surface
    shape_functions = _shape_functions(cloud.positions, radii, vis, earlier, removed)
    sf, kept = shape_functions(ip.positions, "sf", gradients=True)
    if len(kept) < len(ip.weights):
        ip = _drop_points(ip, kept)
    node_sf = shape_functions(cloud.positions, "node_sf", gradients=True, strict=True)[0]
    # the surface's quadrature points: the boundary integrals of the consistent integration, and the contact
    # points. At a convex corner too few nodes may be visible: such a point is left to its neighbours
    bsf, bkept = shape_functions(surf.points, "boundary_sf", gradients=False)
    # the surface the loading and the skull act on: a cavity's wall (a resected brain) is traction free
    outer = cloud.surface
    if intact is not None:
        outer = cloud.surface & (domain.skull_distance(cloud.positions) >= -SKULL_TOLERANCE * float(np.min(image.spacing)))
    # materials (eq. 12)
    u_inside = classification.memberships[:, mask].T
    if st.material_sampling == "nearest":
        u_q = materials.memberships_at_points(domain, u_inside, ip.positions)
    else:  # "cell-average"
        u_q = materials.memberships_at_points(domain, u_inside, ip.positions, cells=ip.cell, cell_of_voxel=ip.cell_of_voxel)
    E, nu = materials.mix(u_q, mats.E, mats.nu, mats.mixing)
    density = mats.density
    dt_q = mass.point_time_steps(sf, E, nu, density)
    lm = mass.lumped_mass(sf, ip.weights, density, len(cloud.positions))
    if np.any(lm <= 0):
        j = int(np.flatnonzero(lm <= 0)[0])
        raise InputError(
            f"node at {np.round(cloud.positions[j], 3).tolist()} mm supports no integration point: "
            "decrease cell_size or increase dilatation"
        )
    disc = Discretisation(
        dim=d, nodes=cloud.positions, surface=cloud.surface, normals=cloud.normals, outer=outer, radii=radii,
        points=ip.positions, weights=ip.weights, sf=sf, node_sf=node_sf, boundary_points=surf.points[bkept],
        boundary_sf=bsf, boundary_weights=surf.weights[bkept], boundary_normals=surf.normals[bkept], E=E, nu=nu,
        density=float(density), mass=lm, dt_points=dt_q, dt=mass.stable_time_step(dt_q, st.time_step_safety),
        domain=domain, classification=classification, point_memberships=u_q)
    return with_loading(disc, loading, contact)


# where a Discretisation's shape functions were taken: the points of each
_EVALUATED_AT = {"sf": "points", "node_sf": "nodes", "boundary_sf": "boundary_points"}


def _shape_functions(X: np.ndarray, radii: np.ndarray, vis: Domain | None, intact: Discretisation | None, removed):
    """The MLS shape functions of the nodes X (N, d) mm with ``radii`` (N,) mm (visibility in ``vis``) as a function
    ``(points (P, d) mm, rows, gradients, strict=False) -> (ShapeFunctions, kept)``: computed afresh, or for a
    resected brain on the intact brain's domain with a cavity (``intact`` and ``removed``) taken from the intact
    brain's shape functions ``rows`` (a Discretisation field: "sf", "node_sf" or "boundary_sf") where no node changed
    and no removed voxel lies within reach (:func:`mls.update_shape_functions`). Outside the cavity the domain is the
    intact one, so a segment's visibility changes only where it passes through the cavity. ``strict``: a point that
    cannot be supported is an InputError instead of being left out."""
    if intact is None or removed is None:
        def fresh(points, rows, gradients, strict=False):
            if strict:
                return mls.shape_functions(points, X, radii, domain=vis, gradients=gradients), np.arange(len(points))
            return mls.shape_functions(points, X, radii, domain=vis, gradients=gradients, drop_singular=True)
        return fresh
    from scipy.spatial import cKDTree

    X0, r0, dom = intact.nodes, intact.radii, intact.domain
    dist, j = cKDTree(X).query(X0)
    renumber = np.where(dist <= 1e-9 * float(r0.max()), j, -1)
    found = np.zeros(len(X), bool)
    found[renumber[renumber >= 0]] = True
    moved = np.zeros(len(X), bool)  # kept nodes whose radius changed (their neighbours did)
    moved[renumber[renumber >= 0]] = np.abs(radii[renumber[renumber >= 0]] - r0[renumber >= 0]) > 1e-12 * float(r0.max())
    cavity = dom.origin + np.argwhere(np.asarray(removed, bool) & dom.mask) * dom.spacing
    changed = np.concatenate([X0[renumber < 0], X[~found | moved], cavity])
    # a segment to a node passes through the cavity only within a voxel's diagonal of a removed voxel's centre
    reach = max(float(r0.max()), float(radii.max())) + float(np.linalg.norm(dom.spacing))

    def reuse(points, rows, gradients, strict=False):
        return mls.update_shape_functions(getattr(intact, rows), getattr(intact, _EVALUATED_AT[rows]), renumber, changed,
                                          points, X, radii, domain=vis, gradients=gradients, reach=reach,
                                          drop_singular=not strict)
    return reuse


@dataclass(frozen=True)
class Discretisation:
    """The part of a model that does not depend on its loading (:func:`with_loading` adds that): the node cloud, the
    integration points and their materials, the MLS shape functions, the mass and the time step. Units: mm, Pa,
    kg/m^3, s."""

    dim: int
    nodes: np.ndarray  # (N, d) float64 mm
    surface: np.ndarray  # (N,) bool, node on the domain boundary
    normals: np.ndarray  # (N, d) float64, outward unit normal (surface nodes)
    outer: np.ndarray  # (N,) bool, surface nodes the loading and the skull act on (a resected brain: not the cavity's)
    radii: np.ndarray  # (N,) float64 mm, MLS influence radius
    points: np.ndarray  # (Q, d) float64 mm, integration points
    weights: np.ndarray  # (Q,) float64 mm^d
    sf: mls.ShapeFunctions  # at the integration points, with gradients [1/mm] (no consistent test gradients yet)
    node_sf: mls.ShapeFunctions  # at the nodes, with gradients [1/mm]
    boundary_points: np.ndarray  # (K, d) float64 mm, the smooth surface's quadrature points that see enough nodes
    boundary_sf: mls.ShapeFunctions  # at boundary_points, values only
    boundary_weights: np.ndarray  # (K,) float64 mm^(d-1), each point's element length / area
    boundary_normals: np.ndarray  # (K, d) float64, outward unit normal of each point's element
    E: np.ndarray  # (Q,) float64 Pa (eq. 12)
    nu: np.ndarray  # (Q,) float64
    density: float  # kg/m^3
    mass: np.ndarray  # (N,) float64 kg (d=3) or kg/mm (d=2), lumped
    dt_points: np.ndarray  # (Q,) float64 s
    dt: float  # s
    domain: Domain
    classification: Classification | None
    point_memberships: np.ndarray  # (Q, C) float64
    # (K,) float64: 0 for the points of the smooth surface, +1 / -1 for those on the front / back face of a cut
    # (cut_discretisation; the front faces the cut's normal); None: no cut
    boundary_side: np.ndarray | None = None


# the face points and face nodes of a cut lie this far [mm, times the smallest voxel spacing] off its plane, on their
# own side, so each sees the nodes on its side only (Cut.side puts a point on the plane behind it)
CUT_FACE_OFFSET = 1e-6
# the cut's faces are integrated on cells of this size [times the smallest voxel spacing]: contact points as dense as
# the outer surface's (a voxel apart, the blade's edge pushes the face through between them)
CUT_FACE_CELL = 0.5
# the faces' nodes lie this far apart [times the local node spacing], as the outer surface's (nodes.build_node_cloud)
CUT_NODE_SPACING = 0.75


def cut_discretisation(disc: Discretisation, cut, dilatation: float, time_step_safety: float) -> tuple:
    """``disc`` with the brain divided along ``cut`` (preprocessing.blade.Cut), and (N',) int64: each node's index
    in ``disc`` (-1: a new node).

    No support reaches through the cut: a node's weight sees around its edge (the diffraction criterion,
    mls.diffracted). Each face gets a row (a lattice in 3D) of nodes CUT_NODE_SPACING x the local node spacing h
    apart, just off the plane on its side, with radius ``dilatation`` x h, in place of the interior nodes within h / 2
    of the plane and of its edge (the outer surface's rule, nodes.build_node_cloud): the MLS of a point beside the
    cut has nodes on the cut's face, as a point beside the outer surface has the surface nodes (with one-sided
    supports of the interior nodes alone, a point beside a node on the plane has a singular moment matrix). The faces
    are traction-free parts of the surface (surface nodes, not outer ones), integrated on points just off the plane
    (CUT_FACE_CELL voxels apart, an area weight each, the outward normal -normal on the front face, +normal on the
    back), so the consistent integration sees the new boundary. An integration point whose share of the volume the
    cut divides is split in two (split_points); the others stay. The shape functions are recomputed only within
    reach of the changes (mls.update_shape_functions), and the mass and time step follow them. A point the cut leaves
    with too few visible nodes is dropped (its weight with it); a node left so is an InputError."""
    from scipy.spatial import cKDTree

    dom = replace(disc.domain, cuts=disc.domain.cuts + (cut,))
    h = float(np.min(dom.spacing))
    fx, fa = cut.faces(CUT_FACE_CELL * h)
    sd = dom.signed_distance(fx)
    if not (sd < 0.0).any():
        raise InputError("retraction: cut: the cut does not pass through the brain")
    X0, r0, n = disc.nodes, disc.radii, cut.frame[0]
    # the node spacing where the cut is: the nodes within a support radius of it
    near = np.unique(np.concatenate(cKDTree(X0).query_ball_point(fx[sd < 0.0], float(r0.max())))).astype(np.int64)
    hn = float(np.median(r0[near])) / dilatation
    # the faces' nodes, CUT_NODE_SPACING x h apart along the cut, half a spacing inside the brain or more (the outer
    # surface's nodes are there beyond), as build_node_cloud puts the outer surface's
    fn, _ = cut.faces(CUT_NODE_SPACING * hn)
    fn = fn[dom.signed_distance(fn) < -0.5 * hn]
    t = (X0 - cut.centre) @ n
    inplane = np.all(np.abs((X0 - cut.centre) @ cut.frame[1:].T) <= cut.half + 0.5 * hn, axis=1)
    drop = (np.abs(t) < 0.5 * hn) & inplane & ~disc.surface
    off = CUT_FACE_OFFSET * h * n
    m = len(fn)
    X = np.concatenate([X0[~drop], fn + off, fn - off])
    radii = np.concatenate([r0[~drop], np.full(2 * m, dilatation * hn)])
    old = np.concatenate([np.flatnonzero(~drop), np.full(2 * m, -1)]).astype(np.int64)
    renumber = np.full(len(X0), -1, np.int64)
    renumber[old[old >= 0]] = np.flatnonzero(old >= 0)
    # every place whose segments may now be blocked (the cut inside the brain, and a sampling tolerance beyond) and
    # every node gone or added
    changed = np.concatenate([fx[sd < h], X0[drop], X[old < 0]])
    reach = max(float(r0.max()), float(radii.max())) + CUT_FACE_CELL * h * np.sqrt(dom.dim)

    def update(rows, points, gradients, strict=False):
        return mls.update_shape_functions(getattr(disc, rows), getattr(disc, _EVALUATED_AT[rows]), renumber, changed,
                                          points, X, radii, domain=dom, gradients=gradients, reach=reach,
                                          drop_singular=not strict)

    # the integration points whose share of the volume the cut divides: each replaced by its parts on either side
    qx, qw, parent = split_points(disc.points, disc.weights, cut)
    sf, kept = update("sf", qx, True)
    kept_parent = parent[kept]
    node_sf = update("node_sf", X, True, strict=True)[0]
    bsf_old, bkept = update("boundary_sf", disc.boundary_points, False)
    # the faces: the cells' midpoints within half a cell of the brain, weighted by the part of the cell inside (the
    # signed distance across the cell, linear), each twice, a hair off the plane on either side
    part = sd < 0.5 * CUT_FACE_CELL * h
    fx, fa = fx[part], fa[part] * np.clip(0.5 - sd[part] / (CUT_FACE_CELL * h), 0.0, 1.0)
    face_x = np.concatenate([fx + off, fx - off])
    face_n = np.concatenate([np.tile(-n, (len(fx), 1)), np.tile(n, (len(fx), 1))])
    face_side = np.repeat([1.0, -1.0], len(fx))
    fsf, fkept = mls.shape_functions(face_x, X, radii, domain=dom, gradients=False, drop_singular=True)
    side0 = np.zeros(len(disc.boundary_points)) if disc.boundary_side is None else disc.boundary_side
    bsf = mls.ShapeFunctions(indptr=np.concatenate([bsf_old.indptr, bsf_old.indptr[-1] + fsf.indptr[1:]]),
                             indices=np.concatenate([bsf_old.indices, fsf.indices]), phi=np.concatenate([bsf_old.phi, fsf.phi]),
                             grad=None)
    w, E, nu, u_q = qw[kept], disc.E[kept_parent], disc.nu[kept_parent], disc.point_memberships[kept_parent]
    dt_q = mass.point_time_steps(sf, E, nu, disc.density)
    lm = mass.lumped_mass(sf, w, disc.density, len(X))
    if np.any(lm <= 0):
        j = int(np.flatnonzero(lm <= 0)[0])
        raise InputError(f"retraction: cut: the node at {np.round(X[j], 3).tolist()} mm supports no integration point "
                         "beside the cut: decrease cell_size")
    keep = old[old >= 0]
    cut_disc = replace(
        disc, nodes=X, radii=radii, surface=np.concatenate([disc.surface[keep], np.ones(2 * m, bool)]),
        normals=np.concatenate([disc.normals[keep], np.tile(-n, (m, 1)), np.tile(n, (m, 1))]),
        outer=np.concatenate([disc.outer[keep], np.zeros(2 * m, bool)]),
        points=qx[kept], weights=w, sf=sf, node_sf=node_sf, E=E, nu=nu, point_memberships=u_q,
        boundary_points=np.concatenate([disc.boundary_points[bkept], face_x[fkept]]), boundary_sf=bsf,
        boundary_weights=np.concatenate([disc.boundary_weights[bkept], np.concatenate([fa, fa])[fkept]]),
        boundary_normals=np.concatenate([disc.boundary_normals[bkept], face_n[fkept]]),
        boundary_side=np.concatenate([side0[bkept], face_side[fkept]]), mass=lm, dt_points=dt_q,
        dt=mass.stable_time_step(dt_q, time_step_safety), domain=dom)
    return cut_disc, old


# an integration point's share of the volume, a box of its weight's size about it, is divided by a cut on this many
# samples per axis
CUT_SPLIT_SAMPLES = 4


def split_points(x: np.ndarray, w: np.ndarray, cut) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(x' (Q', d) mm, w' (Q',) mm^d, parent (Q',) int64): the integration points x (Q, d) with weights w (Q,),
    each whose share of the volume (the cube of volume w about it) the cut divides replaced by one point on each side,
    at the centroid of that side's part, weighted by its volume (CUT_SPLIT_SAMPLES^d samples of the cube); the
    others as they are. ``parent``: each point's index in x (its materials)."""
    d = x.shape[1]
    a = w ** (1.0 / d)  # mm, the side of each point's cube
    t = (x - cut.centre) @ cut.frame[0]
    inplane = np.all(np.abs((x - cut.centre) @ cut.frame[1:].T) <= cut.half + np.sqrt(d) * a[:, None], axis=1)
    hit = np.flatnonzero((np.abs(t) < 0.5 * np.sqrt(d) * a) & inplane)
    k = CUT_SPLIT_SAMPLES
    u = (np.arange(k) + 0.5) / k - 0.5
    offs = np.stack(np.meshgrid(*[u] * d, indexing="ij"), -1).reshape(-1, d)  # (k^d, d) in cube sides
    xs = x[hit][:, None, :] + a[hit][:, None, None] * offs[None]  # (H, k^d, d)
    ts = (xs - cut.centre) @ cut.frame[0]
    ins = np.all(np.abs((xs - cut.centre) @ cut.frame[1:].T) <= cut.half, axis=2)
    front = (ts > 0.0) | ~ins  # beyond the cut's edge the cube is not divided: its samples all go with the point
    front = np.where(ins.any(axis=1, keepdims=True) & ~ins, (t[hit] > 0.0)[:, None], front)
    parts_x, parts_w, parts_p = [], [], []
    for side in (True, False):
        sel = front == side
        n = sel.sum(axis=1)
        ok = n > 0
        cen = np.einsum("hs,hsd->hd", sel, xs) / np.maximum(n, 1)[:, None]
        parts_x.append(cen[ok])
        parts_w.append((w[hit] * n / k**d)[ok])
        parts_p.append(hit[ok])
    keep = np.ones(len(x), bool)
    keep[hit] = False
    xs_all = np.concatenate([x[keep]] + parts_x)
    return (xs_all, np.concatenate([w[keep]] + parts_w),
            np.concatenate([np.flatnonzero(keep)] + parts_p).astype(np.int64))


def loading_on(ld: boundary.Loading, old: np.ndarray, disc: Discretisation, before: Discretisation) -> boundary.Loading:
    """``ld`` (a loading of ``before``'s nodes) on ``disc``'s nodes, ``old`` (N',) their indices in ``before`` (-1:
    a new node, neither loaded nor in contact): a cut's (cut_discretisation). A body force is that of the same
    acceleration on the new quadrature."""
    def take(a, fill=0):
        if a is None:
            return None
        out = np.full((len(old),) + a.shape[1:], fill, dtype=a.dtype)
        out[old >= 0] = a[old[old >= 0]]
        return out

    body = ld.body
    if body is not None:  # b_j = int phi_j rho a dV: the acceleration back from the total, then the new nodes' shares
        acc = body.sum(axis=0) / (before.density * 1e-3 * before.weights.sum())
        body = boundary.body_force(disc.sf, disc.weights, disc.density, acc, len(old))
    return replace(ld, loaded=take(ld.loaded, False), prescribed=take(ld.prescribed), contact=take(ld.contact, False),
                   initial=take(ld.initial), body=body)


def with_loading(disc: Discretisation, loading=None, contact: bool = True) -> Model:
    """The model of ``disc`` under ``loading`` (build_model's forms; None: none, the whole outer surface on the
    skull), the skull's contact on the rest of the outer surface (``contact``). The loaded nodes decide the consistent
    test gradients (their boundary integral sits on them) and the contact points, so those are computed here: a new
    loading on the same brain (a later stage, a new intraoperative measurement) rebuilds this part only."""
    X, outer = disc.nodes, disc.outer
    loading = loading or {"type": "none"}
    kind = "given" if isinstance(loading, boundary.Loading) else loading.get("type")
    if kind == "given":  # node sets built by the caller (tests: rollers, symmetry planes)
        ld = loading
    elif kind == "craniotomy":
        ld = boundary.craniotomy(X, outer, boundary.loading_normals(disc.domain, X), loading["centre"], loading["radius"],
                                 loading["depth"], anchors=boundary_points(disc.domain)[0])
    elif kind == "surface-displacements":
        ld = boundary.surface_displacements(
            X, outer, loading["points"], loading["vectors"], loading["match_distance"], loading.get("path", "surface displacements"),
            hold=bool(loading.get("hold", False)),
        )
    elif kind == "none":
        ld = boundary.Loading(np.zeros(len(X), bool), np.zeros_like(X), outer.copy())
    else:  # the case file's loading is checked where it is read (app/case.py)
        raise ValueError(f"loading type {kind!r}: use 'craniotomy', 'surface-displacements' or a boundary.Loading")
    if not contact:
        ld = replace(ld, contact=np.zeros_like(ld.contact))
    bx, bsf, ba, bn = disc.boundary_points, disc.boundary_sf, disc.boundary_weights, disc.boundary_normals
    bva = ba[:, None] * bn
    # the loaded part of the surface is integrated on the loaded nodes, where its reactions act (lumped_boundary);
    # the rest on the surface's own points (the contact points among them)
    on_loaded = boundary.nearest_in(bx, X, disc.surface, ld.loaded)
    held = boundary.nearest_in(bx, X, disc.surface, ld.contact)
    if disc.boundary_side is not None:  # a cut's faces: never loaded; a blade holds them, the skull never reaches them
        faces = disc.boundary_side != 0
        on_loaded &= ~faces
        held = np.where(faces, ld.blade is not None, held)
    parts = [(_rows(bsf, ~on_loaded), bva[~on_loaded])]
    if on_loaded.any():
        lnodes = np.flatnonzero(ld.loaded)
        parts.append((_rows(disc.node_sf, ld.loaded), consistency.lumped_boundary(bx[on_loaded], bva[on_loaded], X[lnodes])))
    sf = consistency.consistent_test_gradients(disc.sf, disc.weights, len(X), parts)
    kx = bx[held]
    return Model(
        dim=disc.dim,
        nodes=X,
        surface=disc.surface,
        normals=disc.normals,
        radii=disc.radii,
        points=disc.points,
        weights=disc.weights,
        E=disc.E,
        nu=disc.nu,
        mu=materials.shear_modulus(disc.E, disc.nu),
        kappa=materials.bulk_modulus(disc.E, disc.nu),
        density=disc.density,
        sf=sf,
        node_sf=disc.node_sf,
        mass=disc.mass,
        dt_points=disc.dt_points,
        dt=disc.dt,
        loading=ld,
        domain=disc.domain,
        classification=disc.classification,
        contact_points=kx,
        contact_sf=_rows(bsf, held) if held.any() else None,
        contact_weights=ba[held] if held.any() else None,
        contact_normals=bn[held] if held.any() else None,
        # one patch per contact node; with a blade, whose edge may fall anywhere, one per contact point
        contact_node=(np.arange(len(kx)) if ld.blade is not None else boundary.nearest_surface_node(kx, X, disc.surface))
        if held.any() else None,
        # a blade in a cut: each contact point meets the blade's face on its own side of the cut
        contact_side=ld.blade.side(kx) if held.any() and ld.blade is not None and ld.blade.cut else None,
        point_memberships=disc.point_memberships,
        discretisation=disc,
    )
