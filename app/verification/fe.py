"""The finite-element reference of `mtled verify` (paper §5): a hard segmentation, a conforming mesh of
quadratic triangles, the same ABAQUS neo-Hookean law, enforced craniotomy displacements and frictionless
rigid-skull contact, solved by Newton's method with load stepping (scikit-fem assembles).

Independent of the mesh-free solver on purpose: it shares only the inputs (labels, the skull's distance
field, the loading profile), never the discretisation or the solution method.

Units: mm, Pa; forces per mm of thickness [Pa mm]; energies [Pa mm^2] (x 1e-6 gives J per metre of
thickness, the unit of the paper's Table I).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage, sparse
from scipy.sparse.linalg import spsolve
from scipy.spatial import Delaunay

PROBE_CHUNK = 1024  # points per call of scikit-fem's probes in FEModel.interpolate (memory, see there)

# ---------------------------------------------------------------------------------------------------
# mesh


class FEFailed(RuntimeError):
    """The FE reference did not converge (a verification failure, exit status 1)."""


@dataclass(frozen=True)
class TriMesh:
    points: np.ndarray  # (n, 2) float64 mm, vertices
    triangles: np.ndarray  # (m, 3) int64, counter-clockwise vertex indices
    label: np.ndarray  # (m,) int64, tissue label of each triangle (1, 2, ...; never 0)


def conforming_mesh(labels: np.ndarray, spacing, origin, h_max: float) -> TriMesh:
    """A triangle mesh of the voxel union of ``labels > 0`` whose edges follow every voxel face between
    different labels (the outer boundary and the tissue interfaces), so each triangle holds one tissue.

    Vertices: every voxel corner on a boundary or interface, the corners within two voxels of one, then
    coarser lattices (every 2nd, 4th, ... corner) further in, up to spacing ``h_max`` [mm]. Each voxel face
    on a boundary is then an edge whose diametral circle holds no other vertex, so it is an edge of the
    Delaunay triangulation (Gabriel property): the mesh conforms without a constrained mesher.
    ``labels`` (nx, ny) int, 0 outside; ``spacing``, ``origin`` (2,) mm (origin = centre of voxel 0).
    """
    labels = np.asarray(labels)
    spacing = np.asarray(spacing, float)
    L = np.pad(labels, 1)
    w = [L[:-1, :-1], L[1:, :-1], L[:-1, 1:], L[1:, 1:]]  # the 4 voxels around each corner (nx+1, ny+1)
    same = (w[0] == w[1]) & (w[0] == w[2]) & (w[0] == w[3])
    touches = (w[0] > 0) | (w[1] > 0) | (w[2] > 0) | (w[3] > 0)
    iface = ~same & touches
    interior = same & (w[0] > 0)
    dist = ndimage.distance_transform_edt(~iface, sampling=spacing)  # mm to the nearest interface corner
    h0 = float(spacing.min())
    a, b = np.indices(iface.shape)
    keep = iface | (interior & (dist < 2 * h0))
    k = 1
    while 2**k * h0 <= h_max + 1e-9:
        s = 2**k
        lattice = interior & (a % s == 0) & (b % s == 0) & (dist >= s * h0)
        last = 2 ** (k + 1) * h0 > h_max + 1e-9
        keep |= lattice & ((dist < 2 * s * h0) | last)
        k += 1
    idx = np.argwhere(keep)
    tri = Delaunay(idx.astype(np.float64)).simplices
    pc = idx[tri].astype(np.float64)  # (m, 3, 2) corner coordinates
    area2 = (pc[:, 1, 0] - pc[:, 0, 0]) * (pc[:, 2, 1] - pc[:, 0, 1]) - (pc[:, 2, 0] - pc[:, 0, 0]) * (pc[:, 1, 1] - pc[:, 0, 1])
    cen = pc.mean(axis=1)  # corner (a, b) sits at voxel index (a - 1/2, b - 1/2): voxel = floor(centre)
    vox = np.floor(cen).astype(np.int64)
    lab = L[vox[:, 0] + 1, vox[:, 1] + 1]
    ok = (lab > 0) & (np.abs(area2) > 1e-9)
    tri, area2, lab = tri[ok], area2[ok], lab[ok]
    tri = np.where((area2 < 0)[:, None], tri[:, [0, 2, 1]], tri)
    # conformity: the triangles of each label cover exactly that label's voxels
    areas = np.bincount(lab, weights=np.abs(area2) / 2, minlength=labels.max() + 1)
    counts = np.bincount(labels.ravel(), minlength=labels.max() + 1)
    if not np.allclose(areas[1:], counts[1:], rtol=0, atol=1e-6):
        raise RuntimeError("conforming_mesh: triangulation does not follow the label interfaces")
    used, inv = np.unique(tri, return_inverse=True)
    pts = np.asarray(origin, float) + (idx[used] - 0.5) * spacing
    return TriMesh(points=pts, triangles=inv.reshape(-1, 3).astype(np.int64), label=lab.astype(np.int64))


# ---------------------------------------------------------------------------------------------------
# the rigid skull as a smooth function


class SplineField:
    """A 2D grid function (the skull's smoothed signed distance) as a cubic B-spline interpolant, with its
    exact gradient and Hessian, so the contact term of Newton's method has a consistent tangent.
    ``values`` (nx, ny) at ``origin + index * spacing`` [mm]."""

    def __init__(self, values: np.ndarray, origin, spacing):
        self.c = ndimage.spline_filter(np.asarray(values, float), order=3, mode="mirror")
        self.origin = np.asarray(origin, float)
        self.spacing = np.asarray(spacing, float)

    @staticmethod
    def _basis(u):
        """Cubic B-spline weights for the 4 grid values around each point, with 1st and 2nd derivatives."""
        b = np.stack([(1 - u) ** 3, 3 * u**3 - 6 * u**2 + 4, -3 * u**3 + 3 * u**2 + 3 * u + 1, u**3]) / 6
        db = np.stack([-0.5 * (1 - u) ** 2, 1.5 * u**2 - 2 * u, -1.5 * u**2 + u + 0.5, 0.5 * u**2])
        d2b = np.stack([1 - u, 3 * u - 2, 1 - 3 * u, u])
        return b, db, d2b

    def evaluate(self, x: np.ndarray):
        """Value (n,) [mm], gradient (n, 2) and Hessian (n, 2, 2) [1/mm] at points x (n, 2) [mm]."""
        t = (np.atleast_2d(x) - self.origin) / self.spacing
        i0 = np.floor(t).astype(np.int64) - 1
        bx, dbx, d2bx = self._basis(t[:, 0] - np.floor(t[:, 0]))
        by, dby, d2by = self._basis(t[:, 1] - np.floor(t[:, 1]))
        ii = np.clip(i0[:, 0, None] + np.arange(4), 0, self.c.shape[0] - 1)  # (n, 4)
        jj = np.clip(i0[:, 1, None] + np.arange(4), 0, self.c.shape[1] - 1)
        C = self.c[ii[:, :, None], jj[:, None, :]]  # (n, 4, 4)

        def q(wx, wy):
            return np.einsum("in,nij,jn->n", wx, C, wy)

        hx, hy = self.spacing
        val = q(bx, by)
        grad = np.stack([q(dbx, by) / hx, q(bx, dby) / hy], axis=1)
        hxy = q(dbx, dby) / (hx * hy)
        hess = np.stack([np.stack([q(d2bx, by) / hx**2, hxy], 1), np.stack([hxy, q(bx, d2by) / hy**2], 1)], 1)
        return val, grad, hess

    def __call__(self, x):
        return self.evaluate(x)[0]


# ---------------------------------------------------------------------------------------------------
# material: the ABAQUS neo-Hookean law in plane strain, with its consistent tangent


def neo_hookean_energy(F, mu, kappa):
    """W [Pa] = mu/2 (J^-2/3 I1 - 3) + kappa/2 (J - 1)^2 (paper eq. 13), plane strain (F33 = 1).
    ``F`` (2, 2, ...) in skfem's layout; ``mu``, ``kappa`` [Pa] broadcast over the trailing axes."""
    J = F[0, 0] * F[1, 1] - F[0, 1] * F[1, 0]
    I1 = np.einsum("ij...,ij...->...", F, F) + 1.0
    return 0.5 * mu * (J ** (-2.0 / 3.0) * I1 - 3.0) + 0.5 * kappa * (J - 1.0) ** 2


def neo_hookean_stress_tangent(F, mu, kappa):
    """First Piola-Kirchhoff stress P = dW/dF [Pa] (2, 2, ...) and tangent A = dP/dF [Pa] (2, 2, 2, 2, ...).

    With G = F^-T, a = mu J^-2/3, b = kappa J (J - 1):
    P = a F - a I1/3 G + b G;
    dP_iJ/dF_kL = a d_ik d_JL - 2a/3 (F_iJ G_kL + G_iJ F_kL) + 2a I1/9 G_iJ G_kL
                  + (a I1/3 - b) G_iL G_kJ + kappa J (2J - 1) G_iJ G_kL.
    """
    J = F[0, 0] * F[1, 1] - F[0, 1] * F[1, 0]
    G = np.stack([np.stack([F[1, 1], -F[1, 0]]), np.stack([-F[0, 1], F[0, 0]])]) / J  # F^-T
    return stress_tangent_from(F, G, J, np.einsum("ij...,ij...->...", F, F) + 1.0, mu, kappa)


def stress_tangent_from(F, G, J, I1, mu, kappa):
    """(P, A) of neo_hookean_stress_tangent from F (d, d, ...), G = F^-T, J = det F and I1 = tr C (plane strain:
    + 1 for the out-of-plane stretch), in any dimension d."""
    a = mu * J ** (-2.0 / 3.0)
    b = kappa * J * (J - 1.0)
    P = a * F - (a * I1 / 3.0) * G + b * G
    eye = np.eye(F.shape[0])
    GG = np.einsum("ij...,kl...->ijkl...", G, G)
    A = (
        a * np.einsum("ik,jl->ijkl", eye, eye)[(...,) + (None,) * (F.ndim - 2)]
        - (2.0 * a / 3.0) * (np.einsum("ij...,kl...->ijkl...", F, G) + np.einsum("ij...,kl...->ijkl...", G, F))
        + (2.0 * a * I1 / 9.0 + kappa * J * (2.0 * J - 1.0)) * GG
        + (a * I1 / 3.0 - b) * np.einsum("il...,kj...->ijkl...", G, G)
    )
    return P, A


# ---------------------------------------------------------------------------------------------------
# the FE problem


@dataclass
class FESolution:
    displacement: np.ndarray  # (n_dofnodes, 2) mm at every P2 node (vertices, then edge midpoints)
    nodes: np.ndarray  # (n_dofnodes, 2) mm, the P2 node positions
    strain_energy: float  # Pa mm^2 (per mm of thickness)
    load_steps: int
    newton_iterations: int
    max_penetration: float  # mm, largest skull distance above the allowed offset at a contact node
    residual: float  # final relative residual of the free degrees of freedom
    basis: object  # the skfem Basis, for interpolation at other points


class FEModel:
    """Quadratic triangles on ``mesh``; E, nu per triangle [Pa, 1] by its label (``E``/``nu`` indexed by
    label); ``skull`` the rigid skull's smoothed signed distance (a :class:`SplineField`, < 0 inside);
    ``prescribe(x)`` the enforced displacement (n, 2) mm at boundary points, with ``loaded(x)`` (n,) bool
    saying where it applies. Every other boundary node is a contact node: g(x + u) <= g0 with
    g0 = max(g(x), 0), the node's initial distance (zero on the skull), enforced by a smooth penalty."""

    def __init__(self, mesh: TriMesh, E, nu, skull: SplineField, loaded, prescribe, order: int = 2, penalty_factor: float = 1e3,
                 eps: float = 1e-3, blade=None):
        from skfem import Basis, ElementTriP1, ElementTriP2, ElementVector, MeshTri

        self.mesh = MeshTri(mesh.points.T.copy(), mesh.triangles.T.copy())
        elem = ElementTriP2() if order == 2 else ElementTriP1()
        self.basis = Basis(self.mesh, ElementVector(elem), intorder=4)
        self.scalar_basis = Basis(self.mesh, elem, intorder=4)
        self._dphi = np.stack([phi[0].grad for phi in self.scalar_basis.basis])  # (n_local, 2, elements, points)
        self.label = mesh.label  # (elements,) int, the true label of each triangle
        Eq = np.asarray(E, float)[mesh.label]
        nuq = np.asarray(nu, float)[mesh.label]
        nq = self.basis.X.shape[1]
        self.mu = np.repeat((Eq / (2 * (1 + nuq)))[:, None], nq, axis=1)
        self.kappa = np.repeat((Eq / (3 * (1 - 2 * nuq)))[:, None], nq, axis=1)
        nd = self.basis.nodal_dofs
        fd = self.basis.facet_dofs if order == 2 else np.zeros((2, 0), np.int64)
        self.node_dofs = np.concatenate([nd, fd], axis=1).T  # (n_dofnodes, 2): vertices, then edge midpoints
        self.ndof = self.basis.doflocs.shape[1]
        self.X = self.basis.doflocs[:, self.node_dofs[:, 0]].T  # (n_dofnodes, 2) mm
        # node k of the vector basis is scalar dof k (vertices, then edges): interpolation relies on it
        assert np.array_equal(self.node_dofs, np.arange(2 * len(self.X)).reshape(-1, 2))
        bfac = self.mesh.boundary_facets()
        bnodes = np.unique(self.mesh.facets[:, bfac])
        if order == 2:
            bnodes = np.concatenate([bnodes, nd.shape[1] + bfac])
        self.boundary = np.sort(bnodes).astype(np.int64)
        self._boundary_conditions(E, skull, loaded, prescribe, penalty_factor, eps)
        self.trace = None  # a callable(str) to follow the Newton iterations
        # a rigid indenter (preprocessing.blade.Blade) moved with the load: every contact node is held off it by the
        # same penalty as off the skull
        self.blade = blade
        self.fraction = 1.0  # the load fraction the blade is at
        # a blade in a cut (a slit in the mesh, geometry.slit_mesh): each contact node meets the blade's face on its
        # side (Blade.distance), a node on the plane the side of its elements
        self.blade_side = self.sides(blade)[self.contact] if blade is not None and blade.cut else None

    def sides(self, blade) -> np.ndarray:
        """(n_dofnodes,) float64: the side of ``blade``'s cut (Blade.side, +1 or -1) each node lies on; a node on the
        plane (a slit's, geometry.slit_mesh) the side of its elements."""
        cen = self.mesh.p[:, self.mesh.t].mean(axis=1).T  # (elements, d)
        dofs = self.scalar_basis.element_dofs  # (local, elements): node k is scalar dof k
        of_elements = np.zeros(len(self.X))
        of_elements[dofs.ravel()] = np.repeat(blade.side(cen)[None, :], dofs.shape[0], axis=0).ravel()
        on_plane = np.abs((self.X - blade.centre) @ blade.frame[0]) <= 1e-9 * float(np.ptp(self.X))
        return np.where(on_plane, of_elements, blade.side(self.X))

    def _boundary_conditions(self, E, skull, loaded, prescribe, penalty_factor, eps):
        """Split self.boundary into loaded and contact nodes; the contact's penalty parameters."""
        lo = loaded(self.X[self.boundary])
        self.loaded = self.boundary[lo]
        self.u_bar = prescribe(self.X[self.loaded])
        self.contact = self.boundary[~lo]
        self.skull = skull
        self.g0 = np.maximum(skull(self.X[self.contact]), 0.0) if len(self.contact) else np.zeros(0)
        self.penalty_factor = penalty_factor
        self.k_pen = penalty_factor * float(np.max(E))  # Pa: a contact force p [Pa mm] penetrates ~p/k_pen mm
        self.eps = eps  # mm, width of the penalty's smoothing band

    dim = 2
    blade = None  # a rigid indenter (preprocessing.blade.Blade), as __init__ sets it; the 3D model has none
    blade_side = None  # (contact,) each contact node's side of the blade's cut (None: no cut)
    fraction = 1.0  # the load fraction the blade is at

    def _F(self, u):
        from skfem.helpers import grad

        return grad(self.basis.interpolate(u)) + np.eye(2)[:, :, None, None]

    def stress_tangent(self, F):
        """(P, A) at the quadrature points (neo_hookean_stress_tangent, plane strain)."""
        return neo_hookean_stress_tangent(F, self.mu, self.kappa)

    def linear_solve(self, K, rhs, free):
        """K^-1 rhs for the tangent K restricted to the ``free`` dofs (a sparse direct solve)."""
        return spsolve(K, rhs)

    def min_jacobian(self, u) -> float:
        F = self._F(u)
        return float(np.min(F[0, 0] * F[1, 1] - F[0, 1] * F[1, 0]))

    def strain_energy(self, u) -> float:
        """Integral of W [Pa mm^2] (inf when some J <= 0)."""
        F = self._F(u)
        J = F[0, 0] * F[1, 1] - F[0, 1] * F[1, 0]
        if np.any(J <= 0):
            return np.inf
        return float(np.sum(neo_hookean_energy(F, self.mu, self.kappa) * self.basis.dx))

    def area_change(self, sol: FESolution, n_labels: int) -> np.ndarray:
        """(n_labels,) mm^2 (per mm of thickness): the integral of J - 1 over each label's triangles, the area
        each tissue gains (negative: loses) in the deformed state."""
        u = np.zeros(self.ndof)
        u[self.node_dofs] = sol.displacement
        F = self._F(u)
        dA = ((F[0, 0] * F[1, 1] - F[0, 1] * F[1, 0] - 1.0) * self.basis.dx).sum(axis=1)
        return np.bincount(self.label, weights=dA, minlength=n_labels)

    def gap(self, u):
        """(g, grad g, Hess g) of every contact node at displacement u; g > 0 penetrates the skull."""
        x = self.X[self.contact] + u[self.node_dofs[self.contact]]
        g, n, H = self.skull.evaluate(x)
        return g - self.g0, n, H

    def blade_gap(self, u):
        """(g, grad g, Hess g) of every contact node against the blade at the current load fraction; g > 0
        penetrates it (None without a blade)."""
        if self.blade is None or not len(self.contact):
            return None
        x = self.X[self.contact] + u[self.node_dofs[self.contact]]
        s, n, H = self.blade.distance(x, self.fraction, self.blade_side)
        return -s, -n, -H

    def blade_force(self, sol: FESolution) -> np.ndarray:
        """(2,) Pa mm (per mm of thickness): the force the brain exerts on the blade at ``sol``, the penalty's
        reaction, sum k h'(g) grad g over the contact nodes."""
        u = np.zeros(self.ndof)
        u[self.node_dofs] = sol.displacement
        g, n, _ = self.blade_gap(u)
        return (self.penalty(g)[1][:, None] * n).sum(axis=0)

    def penalty(self, g):
        """The contact penalty k h(g) [Pa mm^2] and its first two derivatives, per contact node.

        h is C2-smooth: h' = 0 for g <= -eps, (g + eps)^2 / (4 eps) for |g| < eps, g for g >= eps, so the
        contact stiffness rises continuously from 0 to k across a 2 eps band and Newton does not chatter
        between active sets. A node at rest carries force k (g + eps)^2 / (4 eps): penetration < eps + p/k."""
        e, k = self.eps, self.k_pen
        mid = (g > -e) & (g < e)
        hi = g >= e
        h = np.where(hi, 0.5 * g**2 + e**2 / 6, np.where(mid, (g + e) ** 3 / (12 * e), 0.0))
        h1 = np.where(hi, g, np.where(mid, (g + e) ** 2 / (4 * e), 0.0))
        h2 = np.where(hi, 1.0, np.where(mid, (g + e) / (2 * e), 0.0))
        return k * h, k * h1, k * h2

    def energy(self, u) -> float:
        """Total potential [Pa mm^2]: strain energy plus contact penalty (inf when some J <= 0)."""
        e = self.strain_energy(u) + float(np.sum(self.penalty(self.gap(u)[0])[0]))
        b = self.blade_gap(u)
        return e if b is None else e + float(np.sum(self.penalty(b[0])[0]))

    def assemble(self, u, stick_all: bool = False):
        """Gradient r [Pa mm] (ndof,) and Hessian K (sparse) of the total potential at displacement u.

        ``stick_all`` adds the full contact stiffness at every contact node: the predictor of a load step
        then keeps the boundary on the skull instead of pushing it through."""
        d = self.dim
        P, A = self.stress_tangent(self._F(u))
        # element vectors and matrices from the scalar shape-function gradients dphi (a, J, e, q):
        # r_e[a, i] = sum_q P_iJ dphi_aJ dx,  K_e[a, i, b, k] = sum_q dphi_aJ A_iJkL dphi_bL dx
        dphi, dx = self._dphi, self.basis.dx
        re = np.einsum("ijeq,ajeq,eq->eai", P, dphi, dx)
        ke = np.einsum("ajeq,ijkleq,bleq,eq->eaibk", dphi, A, dphi, dx, optimize=True)
        dofs = d * self.scalar_basis.element_dofs.T[:, :, None] + np.arange(d)  # (e, a, i) vector dof
        r = np.bincount(dofs.ravel(), weights=re.ravel(), minlength=self.ndof)
        nl = dofs.shape[1] * d
        flat = dofs.reshape(len(dofs), nl)
        rows = np.repeat(flat, nl, axis=1).ravel()
        cols = np.tile(flat, (1, nl)).ravel()
        K = sparse.coo_matrix((ke.reshape(len(dofs), nl, nl).ravel(), (rows, cols)), shape=(self.ndof, self.ndof))
        if len(self.contact):
            g, n, H = self.gap(u)
            _, f, kk = self.penalty(g)
            if stick_all:
                kk = np.full_like(kk, self.k_pen)
            dofs = self.node_dofs[self.contact]
            np.add.at(r, dofs, f[:, None] * n)
            # d2/du2 of k h(g(u)) = k h'' grad g grad g^T + k h' Hess g
            vals = kk[:, None, None] * np.einsum("ni,nj->nij", n, n) + f[:, None, None] * H
            rows = np.repeat(dofs, d, axis=1).ravel()
            cols = np.tile(dofs, (1, d)).ravel()
            K = K + sparse.coo_matrix((vals.ravel(), (rows, cols)), shape=K.shape)
            b = self.blade_gap(u)
            if b is not None:  # the blade's penalty, the same form (its actual stiffness also in a predictor)
                g, n, H = b
                _, f, kk = self.penalty(g)
                np.add.at(r, dofs, f[:, None] * n)
                vals = kk[:, None, None] * np.einsum("ni,nj->nij", n, n) + f[:, None, None] * H
                K = K + sparse.coo_matrix((vals.ravel(), (rows, cols)), shape=K.shape)
        return r, K.tocsr()

    # penalty continuation: (k / E_max, eps [mm]) from soft to the final stiffness; Newton converges
    # quickly at each stage from the previous stage's solution, where a stiff penalty from the start
    # needs many damped steps while the contact band settles
    CONTINUATION = ((10.0, 3e-2), (30.0, 1.5e-2), (100.0, 7e-3), (300.0, 3e-3), (1000.0, 1.5e-3))

    def solve(self, load_steps: int = 4, tol: float = 1e-9, max_iter: int = 30, min_fraction: float = 1.0 / 64) -> FESolution:
        """Newton's method (consistent tangent, backtracking line search on the total potential) over load
        fractions 1/load_steps, ..., 1 with a soft penalty, then penalty continuation up to ``k_pen`` and
        ``eps`` at full load; a load step that fails (J <= 0, no convergence) is retried at half the
        increment. Converged when the free residual is below ``tol`` x the reaction norm."""
        u = np.zeros(self.ndof)
        D = self.node_dofs[self.loaded].ravel()
        free = np.setdiff1d(np.arange(self.ndof), D)
        target = self.u_bar.ravel()
        final = (self.k_pen, self.eps)
        E_max = self.k_pen / self.penalty_factor
        stages = [(f * E_max, e) for f, e in self.CONTINUATION if f * E_max < final[0] or e > final[1]] + [final]
        self.k_pen, self.eps = stages[0]
        done, inc = 0.0, 1.0 / load_steps
        steps = iters = 0
        res = np.nan
        try:
            while done < 1.0 - 1e-12:
                s = min(1.0, done + inc)
                self.fraction = s  # the blade moves with the load
                ok, v, it, res = self._newton(u, D, free, s * target, max(tol, 1e-4), max_iter)
                iters += it
                if ok:
                    u, done, steps = v, s, steps + 1
                    inc = min(inc * 1.5, 1.0 / load_steps)
                else:
                    inc /= 2
                    if inc < min_fraction / load_steps:
                        raise FEFailed(f"FE Newton failed at load fraction {s:.3f} (relative residual {res:.2e})")
            todo, prev, halvings = list(stages[1:]), stages[0], 0
            while todo:  # intermediate states need not be converged tightly
                k, e = todo[0]
                self.k_pen, self.eps = k, e
                ok, v, it, res = self._newton(u, D, free, target, tol if len(todo) == 1 else max(tol, 1e-4), max_iter,
                                              predictor=False)
                iters += it
                if not ok:  # a stage too far from the last: one half-way (geometrically) first
                    halvings += 1
                    if halvings > 4:
                        raise FEFailed(f"FE Newton failed in penalty continuation at k = {k:.3g} Pa (relative residual {res:.2e})")
                    todo.insert(0, (float(np.sqrt(prev[0] * k)), float(np.sqrt(prev[1] * e))))
                    continue
                u, prev = v, todo.pop(0)
        finally:
            self.k_pen, self.eps = final
            self.fraction = 1.0
        g = self.gap(u)[0]
        if self.blade is not None:
            g = np.maximum(g, self.blade_gap(u)[0])
        return FESolution(
            displacement=u[self.node_dofs], nodes=self.X, strain_energy=self.strain_energy(u), load_steps=steps,
            newton_iterations=iters, max_penetration=float(np.max(g, initial=0.0)), residual=float(res), basis=self.basis,
        )

    def _newton(self, u0, D, free, uD, tol, max_iter, predictor: bool = True):
        u = u0.copy()
        if predictor:  # move the loaded dofs, solve for the free ones with the tangent at u0
            du = np.zeros_like(u)
            du[D] = uD - u[D]
            r, K = self.assemble(u, stick_all=True)
            du[free] = self.linear_solve(K[free][:, free], -(r[free] + K[free][:, D] @ du[D]), free)
            u = u + du
            if not np.isfinite(self.energy(u)):
                return False, u0, 1, np.inf
        rel = np.inf
        for it in range(2, max_iter + 1):
            r, K = self.assemble(u)
            rel = np.linalg.norm(r[free]) / max(np.linalg.norm(r[D]), 1e-30)
            if rel < tol:
                return True, u, it, rel
            d = np.zeros_like(u)
            d[free] = self.linear_solve(K[free][:, free], -r[free], free)
            if np.max(np.abs(d)) < 1e-12:
                return True, u, it, rel
            e0 = self.energy(u)
            slope = float(r[free] @ d[free])
            t = 1.0
            while t > 1e-6:  # Armijo backtracking on the total potential
                e1 = self.energy(u + t * d)
                if np.isfinite(e1) and e1 <= e0 + 1e-4 * t * slope + 1e-13 * abs(e0):
                    break
                t /= 2
            if t <= 1e-6:
                # near the solution, and near collapsing elements (the 10 Pa ventricles reach J ~ 0.03), the
                # energy decrease falls below its rounding error: the residual norm is the merit function then
                t, r0 = 1.0, np.linalg.norm(r[free])
                while t > 1e-3:
                    if np.isfinite(self.strain_energy(u + t * d)) and np.linalg.norm(self.assemble(u + t * d)[0][free]) < (1 - 1e-4 * t) * r0:
                        break
                    t /= 2
                if t <= 1e-3:
                    return False, u0, it, rel
            u = u + t * d
            if self.trace is not None:
                self.trace(f"    Newton {it}: residual {rel:.2e}, step {t:.3g}, min J {self.min_jacobian(u):.3f}")
        return False, u0, max_iter, rel

    def inside(self, x: np.ndarray, tol: float = 1e-9) -> tuple[np.ndarray, np.ndarray]:
        """(points (n, 2) mm, moved (n,) bool): x with every point outside the mesh, or within ``tol`` mm of its
        boundary, moved onto the nearest boundary edge and ``tol`` inside it. A mesh of chords lies inside a convex
        stretch of the curve it follows (by the chords' sagitta, h^2 / (8 R)): points on the curve are outside it."""
        if not hasattr(self, "_edges"):
            f = self.mesh.boundary_facets()
            a, b = self.mesh.p[:, self.mesh.facets[0, f]].T, self.mesh.p[:, self.mesh.facets[1, f]].T
            t = self.mesh.f2t[0, f]
            third = self.mesh.p[:, self.mesh.t[:, t]].T.reshape(len(f), 3, 2).mean(axis=1)  # the owning triangle's centroid
            n = np.stack([b[:, 1] - a[:, 1], a[:, 0] - b[:, 0]], axis=1)
            n /= np.linalg.norm(n, axis=1, keepdims=True)
            n *= np.where(np.sum((third - a) * n, axis=1) > 0, -1.0, 1.0)[:, None]  # outward
            from scipy.spatial import cKDTree

            self._edges = (a, b, n, cKDTree(0.5 * (a + b)))
        a, b, n, tree = self._edges
        x = np.asarray(x, float).copy()
        _, idx = tree.query(x, k=min(8, len(a)))
        idx = idx.reshape(len(x), -1)
        ab = b[idx] - a[idx]
        t = np.clip(np.einsum("nkd,nkd->nk", x[:, None] - a[idx], ab) / np.einsum("nkd,nkd->nk", ab, ab), 0.0, 1.0)
        proj = a[idx] + t[..., None] * ab
        # the nearest edge; of two at the same place (a slit's faces, geometry.slit_mesh), the one x is inside of
        beyond = np.einsum("nkd,nkd->nk", x[:, None] - proj, n[idx]) > 0.0
        k = np.argmin(np.linalg.norm(x[:, None] - proj, axis=2) + 1e-9 * beyond, axis=1)
        rows = np.arange(len(x))
        p, nn = proj[rows, k], n[idx[rows, k]]
        moved = np.sum((x - p) * nn, axis=1) > -tol
        x[moved] = p[moved] - tol * nn[moved]
        return x, moved

    def interpolate(self, sol: FESolution, x: np.ndarray, chunk: int = PROBE_CHUNK) -> np.ndarray:
        """(n, 2) mm: the FE displacement at points x (n, 2) mm in the mesh; a point outside it (within a chord's
        sagitta of a curved boundary) takes the value at the nearest boundary point (``inside``).

        In chunks of ``chunk`` points: scikit-fem's probes (its element finder) take ~3 GB for the 15.7 k FE
        nodes of verify case 1 at once and ~5 GB for its voxel centres; each point's value is its own, so the
        chunks change nothing."""
        x = self.inside(x)[0]
        out = np.zeros((len(x), 2))
        for s in range(0, len(x), chunk):
            M = self.scalar_basis.probes(x[s:s + chunk].T)  # (n, n_dofnodes), same node order
            out[s:s + chunk] = np.stack([M @ sol.displacement[:, 0], M @ sol.displacement[:, 1]], axis=1)
        return out
