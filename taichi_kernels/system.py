"""The arrays one relaxation step needs, derived once from a preprocessing Model (NumPy only).

* **Fictitious mass** (adaptive DR, Joldes et al. 2011): in dynamic relaxation the mass only shapes the
  path to the static solution, so each integration point's density is scaled so that its critical time
  step equals ``dt * safety``. Every point then runs at its own stability limit; very soft regions
  (ventricles, E = 10 Pa) do not hold back convergence.
* **Gather lists** (node -> its pairs, ``nptr``/``npair``): the GPU's force pass writes w_q P_q per point and
  node j sums its own pairs in a fixed order, so forces are bitwise reproducible (no atomics); the CPU's
  scatters per chunk of points instead (taichi_kernels/forces.py).
* **Contact schedule**: the contact patches are stored in nested-dissection order (``contact_schedule``), so
  the Gauss-Seidel sweep runs two parameter-disjoint blocks at a time.
* **Exact essential BCs**: MLS does not interpolate, so the constraint is on the *approximated*
  displacement at each loaded node b, sum_j Phi_bj u_j = ubar_b. After each explicit update the
  nodal parameters are projected onto that constraint in the metric of M,
  u <- u + M^-1 Phi_B^T (Phi_B M^-1 Phi_B^T)^-1 (ubar - Phi_B u). At a fixed point M^-1 f lies in the
  range of M^-1 Phi_B^T, i.e. the constrained equilibrium (Lagrange multipliers = reactions).
* **Contact** on approximated positions, one constraint per contact node (``contact_groups``): the contact
  points (the smooth surface's element midpoints or centroids next to contact nodes) nearest a contact node form
  its patch, and the skull holds the patch's mean signed distance, sum_b w_b d(x_b) <= 0, x_b = X_b + sum_k
  Phi_bk u_k. A penetrating patch is moved back by the mass-metric projection onto its constraint, one patch
  after the other (Gauss-Seidel, so a patch sees its neighbours' corrections); CONTACT_PASSES passes in each of
  the PROJECTION_SWEEPS alternations with the essential BCs. Each patch keeps the step's accumulated correction
  lam >= 0 and moves by its change, lam <- max(lam + gap, 0) (projected Gauss-Seidel on the multipliers,
  Hildreth's method): a patch that a neighbour's correction pulled off the skull is moved back toward it. Every
  correction runs along the skull normals at the points' positions at the end of a recent step, so at a fixed
  point the reactions are exactly along the constraints' gradients: the fixed point is a constrained
  equilibrium whatever the predictor's push (docs/solver.md, Contact).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import sparse

# alternations of the essential-BC and contact projections per step (kernel and reference): the essential-BC
# projection moves contact nodes in the loaded nodes' supports, and the second alternation lets the contact
# answer it within the step (one alone leaves a slowly decaying fight between them: the curved-wall test)
PROJECTION_SWEEPS = 2
# passes over the contact patches per alternation (projected Gauss-Seidel on the step's corrections). The passes
# set how far a held patch's mean gap stays off zero at the fixed point (what the projection leaves): measured
# 0.002-0.008 mm with two
CONTACT_PASSES = 2
# mm: a step sweeps only the contact patches whose mean gap lies within this of the skull after its first
# essential-BC projection, or that it held at the end of the last step (a patch it misses is caught by the next step's scan)
CONTACT_MARGIN = 0.05
# steps between two updates of the contact points' correction directions (the skull normals at the end of a step,
# solver._contact_normals): at a fixed point every update gives the same normals, so the fixed point stays exact;
# updating every step cost 18 ms of the 3D MNI step's ~50 (its 62 k contact points' positions and lookups)
NORMALS_EVERY = 10
# levels of nested dissection of the contact patches (contact_schedule): pairs of blocks the kernel sweeps two at a time
CONTACT_LEVELS = 2


@dataclass(frozen=True)
class System:
    """Everything one relaxation step reads, as flat NumPy arrays (build_system), in five groups: the nodes and
    integration points with their supports, the essential BCs (the loaded nodes' projection), the contact
    points, the skull's distance grid, and the time step with the nodal shape functions for the termination."""

    # nodes and integration points, their supports (CSR, point-major and node-major) and materials
    dim: int
    n_nodes: int
    X: np.ndarray  # (N, d) mm, reference node positions
    mass: np.ndarray  # (N,) fictitious lumped mass, consistent unit Pa s^2 mm^(d-2)
    ptr: np.ndarray  # (Q+1,) int32, CSR of point supports
    idx: np.ndarray  # (nnz,) int32, node of each pair
    grad: np.ndarray  # (nnz, d) 1/mm, grad phi_j(x_q) (the trial functions: F)
    tgrad: np.ndarray  # (nnz, d) 1/mm, the test functions' gradients (the forces; consistent integration)
    w: np.ndarray  # (Q,) mm^d, quadrature weights
    mu: np.ndarray  # (Q,) Pa
    kappa: np.ndarray  # (Q,) Pa
    nptr: np.ndarray  # (N+1,) int32, CSR node -> its pairs
    npair: np.ndarray  # (nnz,) int32, pair ids grouped by node, ascending
    free: np.ndarray  # (N,) int32, 1 where the node is not loaded (Rayleigh quotient)
    body: np.ndarray  # (N, d) Pa mm^(d-1), nodal body force (a gravity stage's dead load; zero without one)
    # essential BCs
    bnode: np.ndarray  # (B,) int32, loaded nodes
    bptr: np.ndarray  # (B+1,) int32, CSR of Phi_B rows
    bidx: np.ndarray  # (nnzB,) int32
    bphi: np.ndarray  # (nnzB,) shape function values
    ubar: np.ndarray  # (B, d) mm, final enforced displacement
    ubar0: np.ndarray  # (B, d) mm, enforced displacement at the ramp's start (0 from rest; a stage's: the last one's)
    ainv: np.ndarray  # (d, B, B), per component: (Phi_B M^-1 Phi_B^T)^-1 on the rows that prescribe it, 0 elsewhere
    cnode: np.ndarray  # (K,) int32, nodes touched by the EBC correction
    cptr: np.ndarray  # (K+1,) int32
    cb: np.ndarray  # (nnzC,) int32, row b of Phi_B
    cphi: np.ndarray  # (nnzC,) Phi_bj
    # contact: patches (one per contact node, see contact_groups) of contact points, stored patch by patch
    knode: np.ndarray  # (G,) int32, the contact node of each patch, in Gauss-Seidel order
    gptr: np.ndarray  # (G+1,) int32, patch g holds contact points gptr[g]:gptr[g+1]
    kx: np.ndarray  # (Kc, d) mm, reference positions of the contact points
    kw: np.ndarray  # (Kc,) share of each point in its patch's mean gap (length / area fractions, sum 1 per patch)
    kn0: np.ndarray  # (Kc, d) the contact points' reference outward normals (the correction's first direction)
    koff: np.ndarray  # (Kc,) mm, allowed signed distance of each contact point (initial value, >= 0)
    kptr: np.ndarray  # (Kc+1,) int32, CSR of the contact points' rows of Phi (approximated positions)
    kidx: np.ndarray  # (nnzK,) int32
    kphi: np.ndarray  # (nnzK,) Phi_pk
    # (nnzK,) mm/mm: w_p Phi_pk / (m_k D_g), parameter k's move per unit correction of point p's patch g, along p's
    # normal (the mass-metric projection onto the patch's constraint, contact_groups)
    kcoef: np.ndarray
    # (2 CONTACT_LEVELS,) int32: the ends of the patch blocks of contact_schedule, swept pair by pair, the two
    # blocks of a pair in parallel (they share no parameter), then the rest; index order is Gauss-Seidel order
    ksplit: np.ndarray
    # (n_colours + 1,) int32: where the patches are in colour order (build_system's colour_contact, for a GPU), the
    # start of each colour (contact_colours); (0,) in nested-dissection order
    kcolour: np.ndarray
    # the skull: its signed distance on a grid
    sdf: np.ndarray  # (n_sdf,) mm, flattened (C order) signed distance grid
    sdf_shape: np.ndarray  # (d,) int32
    sdf_origin: np.ndarray  # (d,) mm
    sdf_spacing: np.ndarray  # (d,) mm
    # a retraction's rigid blade (preprocessing/blade.py: Blade), held off every contact point like the skull; None
    blade: object | None
    # (Kc,) float64: the side of the blade's cut each contact point lies on (+1, -1), whose face of the blade it meets
    # (preprocessing/blade.py: Blade.distance's side); 0: the blade as it is (no cut)
    kside: np.ndarray
    kD: np.ndarray  # (G,) each patch's D_g (contact_groups): its correction of dl [mm] is a force dl / (beta D_g)
    # the time step, and the nodal shape functions
    dt: float  # s
    lam_max: float  # 1/s^2, bound on the largest eigenvalue of M^-1 K
    # the shape functions at the nodes, CSR (N rows): approximated nodal displacement = Phi u (the termination's
    # windowed check looks at it, not at the MLS parameters u)
    aptr: np.ndarray  # (N+1,) int32
    aidx: np.ndarray  # (nnzA,) int32
    aphi: np.ndarray  # (nnzA,) Phi_ij

    @property
    def n_points(self) -> int:
        return len(self.w)

    @property
    def sdf_grid(self) -> np.ndarray:
        """(sdf_shape) mm: the signed distance grid as an array (a view of ``sdf``)."""
        return self.sdf.reshape(tuple(self.sdf_shape))

    def approximate(self, u: np.ndarray) -> np.ndarray:
        """(N, d) mm: the approximated displacement at the nodes, sum_j Phi_ij u_j, of nodal parameters u (N, d) mm."""
        rows = np.repeat(np.arange(self.n_nodes), np.diff(self.aptr))
        return np.stack([np.bincount(rows, weights=self.aphi * u[self.aidx, a], minlength=self.n_nodes)
                         for a in range(u.shape[1])], axis=1)


def fictitious_density_scale(dt_points: np.ndarray, dt: float, safety: float) -> np.ndarray:
    """(Q,) factor s_q on rho so that point q's critical step becomes dt * safety: (dt safety / dt_q)^2
    (the critical step scales with sqrt(rho))."""
    return (dt * safety / dt_points) ** 2


def ebc_inverse(A: np.ndarray) -> np.ndarray:
    """A^-1 of the essential-BC matrix A = Phi M^-1 Phi^T (n_loaded, n_loaded), on one BLAS thread: LAPACK's
    blocked inversion splits its products by the BLAS thread count, and the 3D demo's inverse then differed in the
    last bits between a Dask worker (one BLAS thread) and a serial sweep (all cores)."""
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1, user_api="blas"):
        return np.linalg.inv(A)


def contact_groups(model, mass, node_phi, contact):
    """The contact points grouped into patches, one per contact node, and the patches' constraint rows.

    Returns (kx (K, d) mm, Phi (CSR (K, N)), w (K,), group (K,) int, D (G,) 1/mass, gnode (G,) int, n (K, d)): the
    points (the model's contact points, the surface elements' midpoints / centroids nearest a contact node; the
    contact nodes themselves for a model that has none), their rows of Phi (approximated positions), each point's
    share of its patch's length / area (w, summing to 1 over a patch), its patch, and per patch
    D_g = sum_k |sum_(b in g) w_b n_b Phi_bk|^2 / m_k (reference normals n_b): the change of the patch's mean
    gap per unit of its correction along the mass metric; n the points' reference outward normals.

    Why patches (a mortar-type constraint, one multiplier per contact node): the skull holds each patch's
    *mean* signed distance, g_j = sum_(b in j) w_b d(x_b) <= 0, so the contact pressure is one value per contact
    node spread over its patch. One constraint per surface element (every voxel, against one node per node
    spacing) would over-determine the surface: the Gauss-Seidel projection would have no exact fixed point, and
    its few passes would leave the walls of a confined block off the skull and chattering. A linear field
    on a flat wall satisfies every patch exactly, and a uniform pressure is one multiplier per patch."""
    csf = getattr(model, "contact_sf", None)
    if csf is not None:
        Phi, kx = csf.matrix(model.n_nodes).tocsr(), model.contact_points
        w, nrm, owner = model.contact_weights, model.contact_normals, model.contact_node
    else:
        Phi, kx = node_phi[contact], model.nodes[contact]
        w, nrm, owner = np.ones(len(contact)), model.normals[contact], contact.astype(np.int64)
    Phi.sort_indices()
    gnode, group = np.unique(np.asarray(owner, np.int64), return_inverse=True)
    group = group.astype(np.int64)
    area = np.bincount(group, weights=w, minlength=len(gnode))
    w = np.asarray(w, np.float64) / area[group]
    rows = np.repeat(np.arange(Phi.shape[0]), np.diff(Phi.indptr))
    G = len(gnode)
    D = np.zeros(G)
    for a in range(model.dim):  # sum_k (sum_b w_b n_ba Phi_bk)^2 / m_k, component by component
        Ga = sparse.csr_matrix((w[rows] * nrm[rows, a] * Phi.data, (group[rows], Phi.indices)), shape=(G, Phi.shape[1]))
        D += np.asarray(Ga.multiply(Ga) @ (1.0 / mass)).ravel()
    return kx, Phi, w, group, D, gnode, np.asarray(nrm, np.float64)


def _bisect(kx: np.ndarray, inc) -> tuple[np.ndarray, np.ndarray]:
    """Two disjoint masks over the points ``kx`` (K, d) whose rows of the incidence ``inc`` (CSR (K, N), ones)
    touch disjoint sets of parameters: the two sides of a plane across the longest extent, less the points whose
    supports reach the other side; the plane is moved until the two hold equal numbers of points."""
    K = len(kx)
    order = np.argsort(kx[:, int(np.argmax(np.ptp(kx, axis=0)))], kind="stable")

    def blocks(m):
        a = np.zeros(K, bool)
        a[order[:m]] = True
        touched_b = (inc.T @ (~a).astype(float)) > 0  # parameters the far side's points touch
        first = a & ((inc @ touched_b.astype(float)) == 0)
        touched_first = (inc.T @ first.astype(float)) > 0
        second = ~a & ((inc @ touched_first.astype(float)) == 0)
        return first, second

    lo, hi = 1, K - 1
    while lo < hi:  # the smallest split whose first block is at least as large as its second
        m = (lo + hi) // 2
        first, second = blocks(m)
        if first.sum() >= second.sum():
            hi = m
        else:
            lo = m + 1
    return blocks(lo)


def contact_schedule(kx: np.ndarray, Phi, levels: int = CONTACT_LEVELS) -> tuple[np.ndarray, np.ndarray]:
    """(perm (K,) int, ends (2 levels,) int): an order of the contact points ``kx`` (K, d) mm in ``levels`` pairs of
    blocks and a rest; the two blocks of a pair touch disjoint sets of parameters (the column sets of their rows
    of ``Phi``, CSR (K, N)). Pair l is perm[ends[2l-1]:ends[2l]] and perm[ends[2l]:ends[2l+1]] (ends[-1] = 0);
    the rest, perm[ends[-1]:], is swept alone.

    Why: the contact projection is Gauss-Seidel, each point seeing the corrections before it, which in point order
    is one thread's work (docs/performance.md). Two blocks that share no parameter commute: sweeping them at once on
    two threads, then what is left, is exactly Gauss-Seidel in that order. The first pair splits the points by
    a plane (:func:`_bisect`); the band along it that touches both sides (3D MNI: 2262 of 32 205 points) is
    split again, by a plane across it (nested dissection), leaving 120 (0.4 %) to the serial rest."""
    K = len(kx)
    perm, ends = np.zeros(0, np.int64), []
    rest = np.arange(K)
    inc = Phi.copy().tocsr()
    inc.data = np.ones_like(inc.data)
    for _ in range(levels):
        if len(rest) < 2:
            ends += [len(perm)] * 2
            continue
        first, second = _bisect(kx[rest], inc[rest])
        perm = np.concatenate([perm, rest[first], rest[second]])
        ends += [len(perm) - int(second.sum()), len(perm)]
        rest = rest[~first & ~second]
    return np.concatenate([perm, rest]), np.array(ends, np.int32)


def contact_colours(Phi) -> tuple[np.ndarray, np.ndarray]:
    """(perm (K,) int, starts (n_colours + 1,) int32): the contact points (rows of ``Phi``, CSR (K, N)) grouped
    into colours whose points pairwise share no parameter, colour c being perm[starts[c]:starts[c + 1]]
    (greedy colouring in index order: each point takes the lowest colour none of the points it shares a
    parameter with has taken).

    Why: within a colour the projections commute, so a GPU sweeps each colour's points at once, one thread each,
    and the result is Gauss-Seidel in the order perm (the nested dissection of contact_schedule leaves a GPU
    two threads, each sweeping ~15 k points of the 3D case in turn). 3D MNI: 132 colours of 32 205 points."""
    K = Phi.shape[0]
    if K == 0:
        return np.zeros(0, np.int64), np.zeros(1, np.int32)
    inc = Phi.copy().tocsr()
    inc.data = np.ones_like(inc.data)
    conflict = (inc @ inc.T).tocsr()
    colour = np.full(K, -1, np.int64)
    for i in range(K):
        nb = colour[conflict.indices[conflict.indptr[i]:conflict.indptr[i + 1]]]
        taken = np.zeros(len(nb) + 1, bool)
        taken[nb[(nb >= 0) & (nb <= len(nb))]] = True
        colour[i] = int(np.argmin(taken))  # the lowest colour not taken (at most len(nb))
    perm = np.argsort(colour, kind="stable")
    starts = np.concatenate([[0], np.cumsum(np.bincount(colour))]).astype(np.int32)
    return perm, starts


SKULL_OFF = 1e20  # mm: the allowed skull distance of a contact point that only a blade holds (finite in f32)


def build_system(model, mass_scaling: bool = True, safety: float = 1.1, components: np.ndarray | None = None,
                 colour_contact: bool = False) -> System:
    """The solver's arrays for ``model``. ``components`` (N, d) bool, optional: which displacement components
    of each loaded node are prescribed (default: all); the others stay free (rollers, symmetry planes).
    ``colour_contact``: the contact points in colour order (contact_colours; for a GPU), else in the nested
    dissection order of contact_schedule."""
    d = model.dim
    sf = model.sf
    N = model.n_nodes
    counts = sf.counts()
    dt = model.dt
    scale = fictitious_density_scale(model.dt_points, dt, safety) if mass_scaling else np.ones(model.n_points)
    # consistent units: rho [kg/m^3] * 1e-6 = Pa s^2 / mm^2; times w [mm^d] -> Pa s^2 mm^(d-2)
    share = model.density * 1e-6 * scale * model.weights / counts
    mass = np.bincount(sf.indices, weights=np.repeat(share, counts), minlength=N)
    npair = np.argsort(sf.indices, kind="stable").astype(np.int32)
    nptr = np.concatenate([[0], np.cumsum(np.bincount(sf.indices, minlength=N))]).astype(np.int32)
    loaded = model.loading.loaded
    bnode = np.flatnonzero(loaded).astype(np.int32)
    node_phi = model.node_sf.matrix(N).tocsr()  # shape functions at the nodes: EBC rows and contact rows
    Phi = node_phi[bnode]
    Phi.sort_indices()
    comp = np.ones((len(bnode), d), bool) if components is None else np.asarray(components, bool)[bnode]
    ainv = np.zeros((d, len(bnode), len(bnode)))
    if len(bnode):
        Minv = 1.0 / mass
        A = (Phi.multiply(Minv[None, :]) @ Phi.T).toarray()
        inverses = {}  # components prescribed on the same rows (all of them, by default) share one inverse
        for a in range(d):  # the projection of component a acts only through the rows that prescribe it
            r = np.flatnonzero(comp[:, a])
            if len(r):
                key = r.tobytes()
                if key not in inverses:
                    inverses[key] = ebc_inverse(A[np.ix_(r, r)])
                ainv[a][np.ix_(r, r)] = inverses[key]
    PhiT = Phi.T.tocsr()
    PhiT.sort_indices()
    touched = np.flatnonzero(np.diff(PhiT.indptr) > 0).astype(np.int32)
    sub = PhiT[touched]
    contact = np.flatnonzero(model.loading.contact).astype(np.int32)
    kx, PhiK, kw, group, D, gnode, knormal = contact_groups(model, mass, node_phi, contact)
    G, K = len(gnode), len(kx)
    # the patches' parameter incidence and centres: the Gauss-Seidel schedule orders patches, not points
    member = sparse.csr_matrix((np.ones(K), (group, np.arange(K))), shape=(G, K))
    inc = (member @ PhiK).tocsr()
    inc.sort_indices()
    centre = (member @ kx) / np.maximum(np.bincount(group, minlength=G), 1)[:, None] if G else np.zeros((0, d))
    if colour_contact:
        perm, kcolour = contact_colours(inc)
        ksplit = np.full(2 * CONTACT_LEVELS, G, np.int32)  # no blocks: a CPU sweeps them serially, in colour order
    else:
        perm, ksplit = contact_schedule(centre, inc)
        kcolour = np.zeros(0, np.int32)
    rank = np.empty(G, np.int64)
    rank[perm] = np.arange(G)
    order = np.argsort(rank[group], kind="stable")  # the points patch by patch, in the schedule's order
    side = np.zeros(K) if getattr(model, "contact_side", None) is None else np.asarray(model.contact_side, np.float64)
    kx, PhiK, kw, gsorted, side = kx[order], PhiK[order], kw[order], rank[group[order]], side[order]
    kn0 = knormal[order]
    gptr = np.concatenate([[0], np.cumsum(np.bincount(gsorted, minlength=G))]).astype(np.int32)
    rows = np.repeat(np.arange(K), np.diff(PhiK.indptr))
    kcoef = kw[rows] * PhiK.data / (mass[PhiK.indices] * np.maximum(D[perm], 1e-300)[gsorted[rows]])
    contact = gnode[perm].astype(np.int32)
    koff = np.maximum(model.domain.skull_distance(kx), 0.0) if len(kx) else np.zeros(0)
    if not model.loading.skull:  # held by a blade only: the skull never reaches them
        koff = koff + SKULL_OFF
    return System(
        dim=d,
        n_nodes=N,
        X=model.nodes,
        mass=mass,
        ptr=sf.indptr.astype(np.int32),
        idx=sf.indices.astype(np.int32),
        grad=sf.grad,
        tgrad=sf.grad if sf.test_grad is None else sf.test_grad,
        w=model.weights,
        mu=model.mu,
        kappa=model.kappa,
        nptr=nptr,
        npair=npair,
        free=(~loaded).astype(np.int32),
        body=np.zeros((N, d)) if model.loading.body is None else model.loading.body,
        bnode=bnode,
        bptr=Phi.indptr.astype(np.int32),
        bidx=Phi.indices.astype(np.int32),
        bphi=Phi.data.astype(np.float64),
        ubar=model.loading.prescribed[bnode],
        ubar0=np.zeros((len(bnode), d)) if model.loading.initial is None else model.loading.initial[bnode],
        ainv=ainv,
        cnode=touched,
        cptr=sub.indptr.astype(np.int32),
        cb=sub.indices.astype(np.int32),
        cphi=sub.data.astype(np.float64),
        knode=contact,
        gptr=gptr,
        kn0=kn0,
        kw=kw,
        koff=koff,
        kptr=PhiK.indptr.astype(np.int32),
        kidx=PhiK.indices.astype(np.int32),
        kx=kx,
        kphi=PhiK.data.astype(np.float64),
        kcoef=kcoef,
        ksplit=ksplit,
        kcolour=kcolour,
        sdf=model.domain.skull.ravel().astype(np.float64),
        sdf_shape=np.array(model.domain.skull.shape, np.int32),
        sdf_origin=model.domain.sdf_origin,
        sdf_spacing=model.domain.spacing,
        blade=model.loading.blade,
        kside=side,
        kD=np.asarray(D, np.float64)[perm] if G else np.zeros(0),
        dt=dt,
        lam_max=(2.0 / (dt * safety)) ** 2,
        aptr=node_phi.indptr.astype(np.int32),
        aidx=node_phi.indices.astype(np.int32),
        aphi=node_phi.data.astype(np.float64),
    )
