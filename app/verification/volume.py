"""`mtled verify --3d`: the fuzzy mesh-free model of a rendered 3D phantom against quadratic tetrahedra meshed on
its true surfaces.

The phantom (``PHANTOM``) is an ellipsoidal brain with two lateral ventricles and a spherical tumour under a
craniotomy, all smooth closed surfaces (``Ellipsoid``). The "MRI" is rendered from it as in 2D (cases.py: the
voxels' partial volumes, a Gaussian point-spread function inside the brain, Rician noise); the mesh-free model
sees that image and the mask at the 3D defaults. The FE model is TetGen's constrained Delaunay mesh (meshpy) of
the true surfaces, one tissue per tetrahedron, the same neo-Hookean law and loading, and the true ellipsoid as the
rigid skull. Reported: Table II in 3D (the difference at every FE node), the mean displacement of both models
(ventricles excluded), the sliding along the skull, and the same numbers for the mesh-free model given the true
labels and finer nodes: what the classification and the discretisation each cost.

Units: mm, Pa; energies Pa mm^3 (x 1e-9 gives J).
"""
from __future__ import annotations

import os
import time
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from . import cases as vc
from .fe import FEModel

J_PER_PA_MM3 = 1e-9
VOXEL_MM = 2.0  # mm, the rendered image's voxels (a clinical 3D T1 resampled for planning)
MARGIN_MM = 6.0  # mm of background around the brain in the image
PSF_SIGMA_MM = 1.0  # mm, as in 2D
SURFACE_EDGE_MM = {"brain": 7.0, "ventricles": 3.0, "tumour": 3.0}  # mm, the FE surface triangles' edges (about)
MAX_TET_VOLUME_MM3 = 200.0  # mm^3, TetGen's volume bound inside (edges about 5 mm)
FINER_NODE_SPACING_MM = 2.0  # mm, the breakdown's finer mesh-free nodes (3D default: 3 mm)


@dataclass(frozen=True)
class Ellipsoid:
    centre: tuple  # (3,) mm
    axes: tuple  # (3,) mm, semi-axes along x, y, z

    def radius_ratio(self, x: np.ndarray) -> np.ndarray:
        """(n,) 1: |D^-1 (x - c)|, < 1 inside, 1 on the surface."""
        return np.linalg.norm((np.asarray(x, float) - self.centre) / self.axes, axis=1)

    def inside(self, x: np.ndarray) -> np.ndarray:
        return self.radius_ratio(x) <= 1.0

    @property
    def volume(self) -> float:
        return 4.0 / 3.0 * np.pi * float(np.prod(self.axes))

    def surface(self, edge_mm: float) -> tuple[np.ndarray, np.ndarray]:
        """(points (n, 3) mm, triangles (m, 3) int, outward): an icosahedron subdivided until its longest edge on the
        ellipsoid is about ``edge_mm``, mapped radially onto it (every vertex on the true surface)."""
        p, t = icosphere(int(np.ceil(np.log2(max(1.1 * max(self.axes) / edge_mm, 1.0)))))
        return np.asarray(self.centre) + p * np.asarray(self.axes), t

    def evaluate(self, x: np.ndarray):
        """The rigid skull of this surface as a smooth level set (fe.SplineField's interface): (phi (n,) mm, grad (n, 3), Hessian (n, 3, 3))
        with phi = rbar (rho - 1), rho = |D^-1 (x - c)| and rbar the harmonic-mean semi-axis: zero exactly on the
        ellipsoid, negative inside, its gradient the outward normal direction (|grad phi| = 1 on a sphere)."""
        a = np.asarray(self.axes, float)
        rbar = 3.0 / np.sum(1.0 / a)
        y = (np.atleast_2d(x) - self.centre) / a  # (n, 3)
        rho = np.maximum(np.linalg.norm(y, axis=1), 1e-12)
        w = y / a  # D^-1 y = D^-2 (x - c)
        grad = rbar * w / rho[:, None]
        eye = np.diag(1.0 / a**2)
        hess = rbar * (eye[None] / rho[:, None, None] - np.einsum("ni,nj->nij", w, w) / rho[:, None, None] ** 3)
        return rbar * (rho - 1.0), grad, hess

    def __call__(self, x):
        return self.evaluate(x)[0]


def icosphere(levels: int) -> tuple[np.ndarray, np.ndarray]:
    """The unit sphere: an icosahedron with each triangle split in 4, ``levels`` times, vertices pushed onto the
    sphere. Returns (points (n, 3), triangles (m, 3) int, counter-clockwise seen from outside)."""
    g = (1.0 + 5**0.5) / 2
    p = np.array([[-1, g, 0], [1, g, 0], [-1, -g, 0], [1, -g, 0], [0, -1, g], [0, 1, g], [0, -1, -g], [0, 1, -g],
                  [g, 0, -1], [g, 0, 1], [-g, 0, -1], [-g, 0, 1]], float)
    t = np.array([[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4], [11, 10, 2], [10, 7, 6],
                  [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8], [3, 8, 9], [4, 9, 5], [2, 4, 11], [6, 2, 10], [8, 6, 7],
                  [9, 8, 1]])
    p /= np.linalg.norm(p, axis=1, keepdims=True)
    for _ in range(levels):
        edges = np.sort(np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]]), axis=1)
        uniq, inv = np.unique(edges, axis=0, return_inverse=True)
        mid = p[uniq].mean(axis=1)
        mid /= np.linalg.norm(mid, axis=1, keepdims=True)
        m = len(p) + inv.reshape(3, -1).T  # (triangles, 3): midpoints of edges 01, 12, 20
        p = np.concatenate([p, mid])
        a, b, c = t.T
        t = np.concatenate([np.stack([a, m[:, 0], m[:, 2]], 1), np.stack([m[:, 0], b, m[:, 1]], 1),
                            np.stack([m[:, 2], m[:, 1], c], 1), m])
    return p, t


@dataclass(frozen=True)
class Phantom:
    brain: Ellipsoid
    ventricles: tuple  # of Ellipsoid, disjoint, inside the brain
    tumour: Ellipsoid
    craniotomy_direction: tuple  # (3,) from the brain's centre: the craniotomy is where this ray leaves the brain
    radius: float  # mm, craniotomy radius
    depth: float  # mm, peak enforced displacement

    def labels_at(self, x: np.ndarray) -> np.ndarray:
        """(n,) int: 0 outside, vc.PARENCHYMA, vc.VENTRICLES, vc.TUMOUR."""
        lab = np.where(self.brain.inside(x), vc.PARENCHYMA, 0)
        for v in self.ventricles:
            lab = np.where(v.inside(x) & (lab > 0), vc.VENTRICLES, lab)
        return np.where(self.tumour.inside(x) & (lab > 0), vc.TUMOUR, lab)

    @property
    def craniotomy_centre(self) -> np.ndarray:
        d = np.asarray(self.craniotomy_direction, float)
        d = d / np.linalg.norm(d)
        return np.asarray(self.brain.centre) + d / np.linalg.norm(d / self.brain.axes)

    def volumes(self) -> dict:
        """mm^3 per label (the surfaces are disjoint and nested in the brain)."""
        v = sum(e.volume for e in self.ventricles)
        return {vc.PARENCHYMA: self.brain.volume - v - self.tumour.volume, vc.VENTRICLES: v, vc.TUMOUR: self.tumour.volume}


# An adult-sized ellipsoidal brain (96 x 80 x 72 mm: about 290 cm^3), two lateral ventricles 8 mm wide (4 mm apart),
# and a tumour of 7 mm radius (0.5 % of the brain) 8 mm below a 25 mm craniotomy pushed in 5 mm.
PHANTOM = Phantom(
    brain=Ellipsoid((0.0, 0.0, 0.0), (48.0, 40.0, 36.0)),
    ventricles=(Ellipsoid((-6.0, 2.0, 4.0), (4.0, 14.0, 8.0)), Ellipsoid((6.0, 2.0, 4.0), (4.0, 14.0, 8.0))),
    tumour=Ellipsoid((31.4, -6.0, 14.6), (7.0, 7.0, 7.0)),
    craniotomy_direction=(1.0, -0.2, 0.5),
    radius=25.0,
    depth=5.0,
)


@dataclass(frozen=True)
class Truth3D:
    labels: np.ndarray  # (nx, ny, nz) int64: 0 outside, 1 parenchyma, 2 ventricles, 3 tumour
    image: np.ndarray  # (nx, ny, nz) float32, rendered intensity
    affine: np.ndarray  # (4, 4) voxel -> world mm
    phantom: Phantom

    @property
    def mask(self) -> np.ndarray:
        return self.labels > 0


def label_samples(phantom: Phantom, X: np.ndarray) -> np.ndarray:
    """(4, n) float64: how many of the geometry.PARTIAL_VOLUME_SAMPLES^3 samples of the voxel (VOXEL_MM) centred at
    each of X (n, 3) mm carry each label (0 outside, vc.PARENCHYMA, vc.VENTRICLES, vc.TUMOUR)."""
    from .geometry import PARTIAL_VOLUME_SAMPLES as S

    offsets = ((np.arange(S) + 0.5) / S - 0.5) * VOXEL_MM
    count = np.zeros((4, len(X)))
    for dx in offsets:
        for dy in offsets:
            for dz in offsets:
                lab = phantom.labels_at(X + np.array([dx, dy, dz]))
                for k in range(4):
                    count[k] += lab == k
    return count


def render(phantom: Phantom, noise: float = 0.03, seed: int = 0) -> Truth3D:
    """The phantom's labels at the voxel centres and its image: partial volumes (:func:`label_samples`), blurred
    inside the brain by a Gaussian PSF of PSF_SIGMA_MM, Rician noise of ``noise`` x the parenchyma intensity
    (cases.make_truth in 3D)."""
    lo = np.asarray(phantom.brain.centre) - np.asarray(phantom.brain.axes) - MARGIN_MM
    shape = tuple(int(k) for k in np.ceil(2 * (np.asarray(phantom.brain.axes) + MARGIN_MM) / VOXEL_MM) + 1)
    affine = np.diag([VOXEL_MM] * 3 + [1.0])
    affine[:3, 3] = lo
    X = lo + np.indices(shape).reshape(3, -1).T * VOXEL_MM
    labels = phantom.labels_at(X).reshape(shape)
    mask = labels > 0
    n = label_samples(phantom, X)
    total = sum(n[k] * v for k, v in vc.INTENSITY.items())
    count = n[1:].sum(axis=0)
    clean = np.where(count > 0, total / np.maximum(count, 1), vc.INTENSITY[vc.PARENCHYMA]).reshape(shape)
    clean[~mask] = 0.0
    s = PSF_SIGMA_MM / VOXEL_MM
    inside = mask.astype(np.float64)
    blurred = np.where(mask, ndimage.gaussian_filter(clean * inside, s) / np.maximum(ndimage.gaussian_filter(inside, s), 1e-12), 0.0)
    rng = np.random.default_rng(seed)
    sd = noise * vc.INTENSITY[vc.PARENCHYMA]
    image = np.hypot(blurred + sd * rng.standard_normal(shape), sd * rng.standard_normal(shape))
    return Truth3D(labels=labels.astype(np.int64), image=image.astype(np.float32), affine=affine, phantom=phantom)


def case_toml(truth: Truth3D) -> str:
    """The mesh-free case file: the image and mask beside it, the paper's materials, everything else the defaults.
    ``init`` is each class's median intensity over its true voxels, what a user reads off the image."""
    x, lab = truth.image[truth.mask], truth.labels[truth.mask]
    init = [float(np.median(x[lab == k])) for k in (vc.VENTRICLES, vc.PARENCHYMA, vc.TUMOUR)]
    c = truth.phantom.craniotomy_centre
    return f"""# mtled verify --3d: rendered from known surfaces (see app/verification/volume.py).
{vc.inputs_toml(init)}

{vc.MATERIALS_TOML}

[loading]
type = "craniotomy"
centre = [{c[0]:.3f}, {c[1]:.3f}, {c[2]:.3f}]
radius = {truth.phantom.radius}
depth = {truth.phantom.depth}
"""


def resection_case_toml(truth: Truth3D) -> str:
    """:func:`case_toml` in two stages: the craniotomy, then the tumour's true sphere resected (its voxels leave the
    brain, from the craniotomy's equilibrium)."""
    text = case_toml(truth)
    ph = truth.phantom
    c, t = ph.craniotomy_centre, ph.tumour
    if len(set(t.axes)) != 1:
        raise ValueError("the resection stage removes a sphere: the phantom's tumour must be one")
    return text[:text.index("[loading]")] + f"""[[stage]]
name = "craniotomy"
loading = {{ type = "craniotomy", centre = [{c[0]:.3f}, {c[1]:.3f}, {c[2]:.3f}], radius = {ph.radius}, depth = {ph.depth} }}

[[stage]]
name = "resection"
resection = {{ sphere = {{ centre = [{t.centre[0]}, {t.centre[1]}, {t.centre[2]}], radius = {t.axes[0]} }} }}
"""


@dataclass(frozen=True)
class TetMesh:
    points: np.ndarray  # (n, 3) float64 mm, vertices
    tets: np.ndarray  # (m, 4) int64, positively oriented
    label: np.ndarray  # (m,) int64, tissue label of each tetrahedron (1, 2, 3)


def tet_mesh(phantom: Phantom, scale: float = 1.0) -> TetMesh:
    """TetGen's quality constrained Delaunay tetrahedralisation (meshpy) of the phantom's surfaces: every surface
    triangle is a face of the mesh, so each tetrahedron lies in one tissue (its region's attribute). ``scale``
    multiplies the surface edges and the cube root of the volume bound (0.5: a mesh refined twice over)."""
    from meshpy.tet import MeshInfo, Options, build

    parts = [("brain", phantom.brain)] + [("ventricles", v) for v in phantom.ventricles] + [("tumour", phantom.tumour)]
    pts, facets, offset = [], [], 0
    for name, e in parts:
        p, t = e.surface(SURFACE_EDGE_MM[name] * scale)
        pts.append(p)
        facets.extend((t + offset).tolist())
        offset += len(p)
    info = MeshInfo()
    info.set_points(np.concatenate(pts).tolist())
    info.set_facets(facets)
    # a point in each region and its label; the parenchyma's lies between the brain surface and the rest
    seeds = [(np.asarray(v.centre), vc.VENTRICLES) for v in phantom.ventricles] + [(np.asarray(phantom.tumour.centre), vc.TUMOUR)]
    b = phantom.brain
    probe = np.asarray(b.centre) + np.array([0.0, 0.0, -0.9 * b.axes[2]])
    assert phantom.labels_at(probe[None])[0] == vc.PARENCHYMA
    seeds.append((probe, vc.PARENCHYMA))
    info.regions.resize(len(seeds))
    for i, (x, lab) in enumerate(seeds):
        info.regions[i] = list(map(float, x)) + [float(lab), MAX_TET_VOLUME_MM3 * scale**3]
    mesh = build(info, options=Options("pq2.0AaY"), attributes=True, volume_constraints=True)
    P = np.asarray(mesh.points, float)
    T = np.asarray(mesh.elements, np.int64)
    lab = np.rint(np.asarray(mesh.element_attributes, float)).astype(np.int64)
    v = np.einsum("ni,ni->n", np.cross(P[T[:, 1]] - P[T[:, 0]], P[T[:, 2]] - P[T[:, 0]]), P[T[:, 3]] - P[T[:, 0]])
    T = np.where((v < 0)[:, None], T[:, [0, 2, 1, 3]], T)
    return TetMesh(points=P, tets=T, label=lab)


def curved_mesh(mesh: TetMesh, surfaces=()):
    """The mesh as skfem's quadratic-geometry MeshTet2: the midpoint of every edge of a boundary or interface facet
    moved radially onto the nearest of ``surfaces`` (Ellipsoids), so the P2 elements follow the true curved
    surfaces: at the default mesh the brain's FE volume is the ellipsoid's to 1e-5 (straight chords: 0.8 % less,
    tests/test_verify3d.py). ``surfaces`` must hold every surface the mesh has: an edge moves to the nearest one."""
    from skfem import MeshTet, MeshTet2

    m2 = MeshTet2.from_mesh(MeshTet(mesh.points.T.copy(), mesh.tets.T.copy()))
    if not surfaces:
        return m2
    f2t = m2.f2t
    inner = f2t[1] >= 0
    lab = mesh.label
    on_surface = ~inner | (lab[f2t[0]] != lab[np.where(inner, f2t[1], 0)])
    facets = np.nonzero(on_surface)[0]
    edges = np.unique(m2.t2e[:, np.unique(f2t[0, facets])].ravel())
    # of those tetrahedra's edges, the ones that are an edge of a surface facet
    fe = np.sort(np.concatenate([m2.facets[[0, 1]][:, facets], m2.facets[[1, 2]][:, facets], m2.facets[[0, 2]][:, facets]], axis=1), axis=0)
    ev = np.sort(m2.edges[:, edges], axis=0)
    key = lambda a: a[0].astype(np.int64) * (m2.nvertices + 1) + a[1]
    edges = edges[np.isin(key(ev), key(fe))]
    doflocs = m2.doflocs.copy()
    x = doflocs[:, m2.nvertices + edges].T
    rho = np.stack([s.radius_ratio(x) for s in surfaces])
    k = np.argmin(np.abs(rho - 1.0), axis=0)
    rk = rho[k, np.arange(len(x))]
    c = np.asarray([s.centre for s in surfaces], float)[k]
    doflocs[:, m2.nvertices + edges] = (c + (x - c) / rk[:, None]).T
    return MeshTet2(doflocs, m2.t)


class TetModel(FEModel):
    """Quadratic tetrahedra (ElementTetP2) on a :class:`TetMesh`: FEModel's potential, contact penalty and Newton
    solver in 3D. ``skull`` evaluates (phi, grad, Hessian) of the rigid skull (an :class:`Ellipsoid`)."""

    dim = 3

    def __init__(self, mesh: TetMesh, E, nu, skull, loaded, prescribe, surfaces=(), penalty_factor: float = 1e3, eps: float = 1e-3):
        from skfem import Basis, ElementTetP2, ElementVector

        self.mesh = curved_mesh(mesh, surfaces)
        elem = ElementTetP2()
        self.basis = Basis(self.mesh, ElementVector(elem), intorder=4)
        self.scalar_basis = Basis(self.mesh, elem, intorder=4)
        self._dphi = np.stack([phi[0].grad for phi in self.scalar_basis.basis])
        self.label = mesh.label
        Eq, nuq = np.asarray(E, float)[mesh.label], np.asarray(nu, float)[mesh.label]
        nq = self.basis.X.shape[1]
        self.mu = np.repeat((Eq / (2 * (1 + nuq)))[:, None], nq, axis=1)
        self.kappa = np.repeat((Eq / (3 * (1 - 2 * nuq)))[:, None], nq, axis=1)
        nd, ed = self.basis.nodal_dofs, self.basis.edge_dofs
        self.node_dofs = np.concatenate([nd, ed], axis=1).T  # (n_dofnodes, 3): vertices, then edge midpoints
        self.ndof = self.basis.doflocs.shape[1]
        self.X = self.basis.doflocs[:, self.node_dofs[:, 0]].T
        assert np.array_equal(self.node_dofs, np.arange(3 * len(self.X)).reshape(-1, 3))
        bfac = self.mesh.boundary_facets()
        self.boundary = np.sort(np.concatenate([np.unique(self.mesh.facets[:, bfac]), nd.shape[1] + self.mesh.boundary_edges()])).astype(np.int64)
        self._boundary_conditions(E, skull, loaded, prescribe, penalty_factor, eps)
        self.trace = None

    def _F(self, u):
        from skfem.helpers import grad

        return grad(self.basis.interpolate(u)) + np.eye(3)[:, :, None, None]

    def strain_energy(self, u) -> float:
        """Integral of W [Pa mm^3] (inf when some J <= 0)."""
        F = self._F(u)
        if np.any(det3(F) <= 0):
            return np.inf
        return float(np.sum(neo_hookean_energy_3d(F, self.mu, self.kappa) * self.basis.dx))

    def stress_tangent(self, F):
        return neo_hookean_stress_tangent_3d(F, self.mu, self.kappa)

    def volume_change(self, sol, n_labels: int = 4) -> np.ndarray:
        """(n_labels,) mm^3: the integral of J - 1 over each label's tetrahedra."""
        u = np.zeros(self.ndof)
        u[self.node_dofs] = sol.displacement
        dV = ((det3(self._F(u)) - 1.0) * self.basis.dx).sum(axis=1)
        return np.bincount(self.label, weights=dV, minlength=n_labels)

    def min_jacobian(self, u) -> float:
        return float(np.min(det3(self._F(u))))

    LINEAR_TOL = 1e-8  # relative residual of each Newton direction (the final Newton tolerance is 1e-9 of the reactions)

    def linear_solve(self, K, rhs, free):
        """K^-1 rhs by conjugate gradients preconditioned with smoothed-aggregation AMG (pyamg) whose near-null
        space is the six rigid-body modes of the free nodes. A direct factor of the 75 k unknowns of the default
        mesh fills to 2.6e8 entries in nested-dissection order (94 s, measured here); CG takes 150-250 iterations
        (10-20 s) at the tolerance of LINEAR_TOL."""
        import pyamg

        x = self.X[free // 3]
        comp = free % 3
        B = np.zeros((len(free), 6))
        for i in range(3):
            B[comp == i, i] = 1.0
        for j, (a, b) in enumerate(((0, 1), (1, 2), (0, 2))):
            B[comp == a, 3 + j] = -x[comp == a, b]
            B[comp == b, 3 + j] = x[comp == b, a]
        K = K.tocsr()
        ml = pyamg.smoothed_aggregation_solver(K, B=B, symmetry="symmetric", strength=("symmetric", {"theta": 0.0}), max_coarse=300)
        return ml.solve(rhs, tol=self.LINEAR_TOL, accel="cg", maxiter=2000)


def det3(F):
    """det F for F (3, 3, ...)."""
    return (F[0, 0] * (F[1, 1] * F[2, 2] - F[1, 2] * F[2, 1]) - F[0, 1] * (F[1, 0] * F[2, 2] - F[1, 2] * F[2, 0])
            + F[0, 2] * (F[1, 0] * F[2, 1] - F[1, 1] * F[2, 0]))


def cofactor3(F):
    """cof F = det(F) F^-T for F (3, 3, ...)."""
    c = np.empty_like(F)
    for i in range(3):
        for j in range(3):
            i1, i2, j1, j2 = (i + 1) % 3, (i + 2) % 3, (j + 1) % 3, (j + 2) % 3
            c[i, j] = F[i1, j1] * F[i2, j2] - F[i1, j2] * F[i2, j1]
    return c


def neo_hookean_energy_3d(F, mu, kappa):
    """W [Pa] = mu/2 (J^-2/3 I1 - 3) + kappa/2 (J - 1)^2 (paper eq. 13). ``F`` (3, 3, ...)."""
    J = det3(F)
    I1 = np.einsum("ij...,ij...->...", F, F)
    return 0.5 * mu * (J ** (-2.0 / 3.0) * I1 - 3.0) + 0.5 * kappa * (J - 1.0) ** 2


def neo_hookean_stress_tangent_3d(F, mu, kappa):
    """P = dW/dF [Pa] (3, 3, ...) and A = dP/dF (3, 3, 3, 3, ...): fe.neo_hookean_stress_tangent's formulas with
    G = F^-T and I1 = tr C in 3D."""
    from .fe import stress_tangent_from

    J = det3(F)
    return stress_tangent_from(F, cofactor3(F) / J, J, np.einsum("ij...,ij...->...", F, F), mu, kappa)


# ---------------------------------------------------------------------------------------------------
# the comparison


E_LABEL = np.array([0.0, 3000.0, 10.0, 6000.0])  # Pa, by label (outside, parenchyma, ventricles, tumour): the case's
NU_LABEL = np.array([0.3, 0.49, 0.1, 0.49])


def prepare(case_dir: str, phantom: Phantom = PHANTOM) -> tuple[Truth3D, str]:
    """Write DIR/{image,mask,labels}.nii.gz and case.toml; return (truth, case path)."""
    from ..results import write_nifti

    truth = render(phantom)
    os.makedirs(case_dir, exist_ok=True)
    write_nifti(os.path.join(case_dir, "image.nii.gz"), truth.image, truth.affine)
    write_nifti(os.path.join(case_dir, "mask.nii.gz"), truth.mask.astype(np.float32), truth.affine)
    write_nifti(os.path.join(case_dir, "labels.nii.gz"), truth.labels.astype(np.float32), truth.affine)
    path = os.path.join(case_dir, "case.toml")
    with open(path, "w") as f:
        f.write(case_toml(truth))
    return truth, path


def without_label(mesh: TetMesh, label: int) -> TetMesh:
    """``mesh`` without its tetrahedra of ``label`` (verification.drop_label)."""
    from . import drop_label

    points, tets, labels = drop_label(mesh.points, mesh.tets, mesh.label, label)
    return TetMesh(points=points, tets=tets, label=labels)


def fe_model(mesh: TetMesh, run, phantom: Phantom, outer_only: bool = False) -> TetModel:
    """The FE model on ``mesh`` with the true ellipsoid as the skull, loaded as in 2D (verification.fe_model): the
    mesh-free model's craniotomy field (its centre, profile and normal directions) at the FE boundary nodes within
    the radius (``outer_only``: only those on the brain's ellipsoid, not a cavity's wall)."""
    from fuzzy_mtled.preprocessing.boundary import craniotomy_profile, loading_normals

    dom, c0 = run.model.domain, run.model.loading.centre

    def loaded(x):
        near = np.linalg.norm(x - c0, axis=1) < phantom.radius
        return near & (np.abs(phantom.brain.radius_ratio(x) - 1.0) < 1e-3) if outer_only else near

    def prescribe(x):
        return -loading_normals(dom, x) * craniotomy_profile(np.linalg.norm(x - c0, axis=1), phantom.radius, phantom.depth)[:, None]

    surfaces = (phantom.brain, *phantom.ventricles, phantom.tumour)
    return TetModel(mesh, E_LABEL, NU_LABEL, phantom.brain, loaded, prescribe, surfaces=surfaces)


@dataclass(frozen=True)
class Row:
    """One mesh-free model against the FE model (mm unless named)."""
    model: str
    nodes: int
    steps: int
    converged: bool
    mean: float  # mean |u_meshfree - u_fe| over the FE nodes
    max: float
    mean_u_meshfree: float  # mean |u| over the FE nodes outside the ventricles
    mean_u_fe: float
    sliding_meshfree: float  # mean tangential |u| at the FE contact nodes (the skull outside the craniotomy)
    sliding_fe: float
    ventricles_dv_meshfree: float  # mm^3, the ventricles' volume change
    ventricles_dv_fe: float


def compare(name: str, run, fem: TetModel, sol, phantom: Phantom) -> Row:
    from . import meshfree_at

    x = sol.nodes
    u_fe = sol.displacement
    u_mf = meshfree_at(run, x)
    d = np.linalg.norm(u_mf - u_fe, axis=1)
    solid = phantom.labels_at(x) != vc.VENTRICLES
    xc = fem.X[fem.contact]
    n = phantom.brain.evaluate(xc)[1]
    n /= np.linalg.norm(n, axis=1, keepdims=True)

    def tangential(u):
        return float(np.mean(np.linalg.norm(u - np.sum(u * n, axis=1, keepdims=True) * n, axis=1)))

    m = run.model
    J = np.linalg.det(np.eye(3) + m.sf.gradient(run.nodal))
    vent = phantom.labels_at(m.points) == vc.VENTRICLES
    return Row(model=name, nodes=run.nodes, steps=run.steps, converged=bool(run.converged), mean=float(d.mean()), max=float(d.max()),
               mean_u_meshfree=float(np.linalg.norm(u_mf[solid], axis=1).mean()), mean_u_fe=float(np.linalg.norm(u_fe[solid], axis=1).mean()),
               sliding_meshfree=tangential(u_mf[fem.contact]), sliding_fe=tangential(u_fe[fem.contact]),
               ventricles_dv_meshfree=float(np.sum(m.weights[vent] * (J[vent] - 1.0))),
               ventricles_dv_fe=float(fem.volume_change(sol)[vc.VENTRICLES]))


def partial_volume_memberships(truth: Truth3D) -> np.ndarray:
    """(3, *shape) the share of each tissue in each voxel's samples inside the brain (:func:`label_samples`), in the
    case's class order (ventricles, parenchyma, tumour): the memberships a perfect fuzzy classification of the
    rendered image would give (no PSF, no noise); 0 / 1 / 0 where no sample is inside."""
    shape = truth.labels.shape
    n = label_samples(truth.phantom, truth.affine[:3, 3] + np.indices(shape).reshape(3, -1).T * VOXEL_MM)
    count = n[[vc.VENTRICLES, vc.PARENCHYMA, vc.TUMOUR]]
    total = count.sum(axis=0)
    frac = np.where(total > 0, count / np.maximum(total, 1.0), np.array([0.0, 1.0, 0.0])[:, None])
    return frac.reshape((3,) + shape)


def true_memberships(truth: Truth3D) -> np.ndarray:
    """(3, *shape) one-hot memberships of the true labels in the case's class order (ventricles, parenchyma,
    tumour): the mesh-free model with a perfect classification."""
    return np.stack([(truth.labels == k).astype(np.float64) for k in (vc.VENTRICLES, vc.PARENCHYMA, vc.TUMOUR)])


def verify_resection_3d(out: str, truth: Truth3D, case_dir: str, log=print, overrides=()) -> Row:
    """The phantom in two stages (:func:`resection_case_toml`) against the FE model of its true surfaces without the
    tumour's tetrahedra, its cavity's wall free and only the ellipsoid's nodes loaded: an elastic body with
    frictionless contact ends where the resected geometry under the same loading does. The mesh-free run's outputs
    in DIR/resection/."""
    from . import run_meshfree

    path = os.path.join(case_dir, "resection.toml")
    with open(path, "w") as f:
        f.write(resection_case_toml(truth))
    t0 = time.perf_counter()
    run = run_meshfree(path, os.path.join(out, "resection"), overrides)
    log(f"resection: mesh-free {run.nodes} nodes, {run.steps} steps over both stages, converged {run.converged}, "
        f"{time.perf_counter() - t0:.1f} s")
    t0 = time.perf_counter()
    mesh = without_label(tet_mesh(truth.phantom), vc.TUMOUR)
    fem = fe_model(mesh, run, truth.phantom, outer_only=True)
    sol = fem.solve()
    log(f"  FE: {len(mesh.tets)} quadratic tetrahedra without the tumour, {sol.newton_iterations} Newton iterations, "
        f"largest penetration {sol.max_penetration:.4f} mm, {time.perf_counter() - t0:.0f} s")
    return compare("resection (the tumour removed)", run, fem, sol, truth.phantom)


def run_verify_3d(out: str, log=print, overrides=(), breakdown: bool = True, resection: bool = False) -> tuple[list, dict]:
    """Table II in 3D: the mesh-free model at the defaults (and, with ``breakdown``, given the true labels, at
    FINER_NODE_SPACING_MM, given the true partial volumes as memberships, with the nodes refined near the ventricles,
    and both of these at FINER_NODE_SPACING_MM) against the FE model of the true surfaces. Writes DIR/verify3d.md and
    DIR/table2_3d.csv; each mesh-free run's result.h5 and recording.rrd in its folder of DIR (phantom3d/,
    true-labels/, finer-nodes/, partial-volumes/, refined/, partial-volumes-refined-finer/). With ``resection``,
    also the phantom with its tumour resected (:func:`verify_resection_3d`), in DIR/resection/."""
    from . import run_meshfree

    cdir = os.path.join(out, "phantom3d")
    truth, path = prepare(cdir)
    t0 = time.perf_counter()
    run = run_meshfree(path, cdir, overrides)
    log(f"phantom3d: mesh-free {run.nodes} nodes, {run.integration_points} integration points, {run.steps} steps, "
        f"converged {run.converged}, {time.perf_counter() - t0:.1f} s")
    t0 = time.perf_counter()
    mesh = tet_mesh(truth.phantom)
    fem = fe_model(mesh, run, truth.phantom)
    sol = fem.solve()
    fe = {"tetrahedra": len(mesh.tets), "nodes": len(sol.nodes), "load_steps": sol.load_steps, "newton_iterations": sol.newton_iterations,
          "max_penetration_mm": sol.max_penetration, "strain_energy_J": sol.strain_energy * J_PER_PA_MM3, "seconds": time.perf_counter() - t0}
    log(f"  FE: {fe['tetrahedra']} quadratic tetrahedra, {fe['nodes']} nodes, {sol.newton_iterations} Newton iterations, "
        f"strain energy {fe['strain_energy_J']:.6f} J, {fe['seconds']:.0f} s")
    rows = [compare("defaults", run, fem, sol, truth.phantom)]
    if breakdown:
        finer = f"discretisation.node_spacing={FINER_NODE_SPACING_MM}"
        refined = 'discretisation.refine_classes=["ventricles"]'
        pv = partial_volume_memberships(truth)
        variants = (("true labels", "true-labels", (), true_memberships(truth)),
                    (f"{FINER_NODE_SPACING_MM:g} mm nodes", "finer-nodes", (finer,), None),
                    ("true partial volumes", "partial-volumes", (), pv),
                    ("refined near the ventricles", "refined", (refined,), None),
                    (f"true partial volumes, refined, {FINER_NODE_SPACING_MM:g} mm nodes", "partial-volumes-refined-finer",
                     (refined, finer), pv))
        for name, sub, extra, memb in variants:
            r = run_meshfree(path, os.path.join(out, sub), list(overrides) + list(extra), memberships=memb)
            rows.append(compare(name, r, fem, sol, truth.phantom))
    if resection:
        rows.append(verify_resection_3d(out, truth, cdir, log, overrides))
    for r in rows:
        log(f"  {r.model}: {r.nodes} nodes, {r.steps} steps; difference average {r.mean:.4f} mm, maximum {r.max:.4f} mm; "
            f"mean |u| {r.mean_u_meshfree:.3f} / {r.mean_u_fe:.3f} mm ({r.mean_u_meshfree / r.mean_u_fe:.2f} x); "
            f"sliding {r.sliding_meshfree:.3f} / {r.sliding_fe:.3f} mm ({r.sliding_meshfree / r.sliding_fe:.2f} x)")
    write_report(out, rows, fe)
    return rows, fe


COLUMNS = ("model", "nodes", "steps", "mean", "max", "mean_u_meshfree", "mean_u_fe", "sliding_meshfree", "sliding_fe",
           "ventricles_dv_meshfree", "ventricles_dv_fe")


def write_report(out: str, rows: list, fe: dict) -> str:
    from ..results import write_csv, write_text

    write_csv(os.path.join(out, "table2_3d.csv"), [{c: getattr(r, c) for c in COLUMNS} for r in rows])
    lines = ["# mtled verify --3d", "",
             "The mesh-free model of a rendered 3D phantom (2 mm voxels; ellipsoidal brain, two ventricles, a tumour of 0.5 % "
             "of the brain under a 5 mm craniotomy) against quadratic tetrahedra meshed on its true surfaces, with the true "
             "ellipsoid as the rigid skull. Differences at every FE node; mean |u| outside the ventricles; sliding: the "
             "mean tangential displacement at the FE contact nodes.", "",
             f"FE: {fe['tetrahedra']} tetrahedra, {fe['nodes']} nodes, {fe['newton_iterations']} Newton iterations, largest "
             f"penetration {fe['max_penetration_mm']:.4f} mm, {fe['seconds']:.0f} s.", "",
             "| model | nodes | steps | average mm | maximum mm | mean u, mesh-free / FE | sliding, mesh-free / FE | ventricles dV mm^3, mesh-free / FE |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r.model} | {r.nodes} | {r.steps} | {r.mean:.4f} | {r.max:.3f} | {r.mean_u_meshfree:.3f} / {r.mean_u_fe:.3f} "
                     f"({r.mean_u_meshfree / r.mean_u_fe:.2f}) | {r.sliding_meshfree:.3f} / {r.sliding_fe:.3f} "
                     f"({r.sliding_meshfree / r.sliding_fe:.2f}) | {r.ventricles_dv_meshfree:.1f} / {r.ventricles_dv_fe:.1f} |")
    path = os.path.join(out, "verify3d.md")
    write_text(path, "\n".join(lines) + "\n")
    return path
