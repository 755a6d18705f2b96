"""Taichi kernels for one dynamic-relaxation step, in a small ``@ti.data_oriented`` class that holds the
model in Taichi fields (nodes, integration points, CSR supports and the precomputed MLS gradients).

Fields rather than ndarray arguments: a kernel launch with ~30 ndarray arguments costs ~0.6 ms of Python
overhead in Taichi 1.7 (measured here), more than the whole 2D step; field kernels launch in ~30 us. The
price is one compilation per model (kernels are instantiated per instance); Taichi's offline cache makes
that cheap for a model seen before.

Precision: the model, strains, stresses and forces follow ``ti.init(default_fp=...)``; the displacement
state (three N x d slots), the essential-BC residuals and the contact positions are always float64. Near
convergence one step changes u by ~1e-6 of its size, which a float32 state would round away: the increments
would stall and the termination test (eq. 9) fire early (docs/performance.md, Why the code is as it is).

Step = two launches:
  1. ``_forces_update``: per integration point, F = I + sum_j u_j (x) grad phi_j, S (ABAQUS
     neo-Hookean), P = F S, and its contributions w_q P_q grad phi_j scattered into the force buffer of
     its chunk of points (CPU; a GPU stores w_q P_q and gathers per node); then per node the sum of the
     chunks (fixed order: bitwise reproducible, no atomics) and the damped update of eq. 5.
  2. ``_constraints``: exact essential BCs (projection, see system.py), frictionless rigid-skull contact
     (projected Gauss-Seidel on approximated positions, see system.py; two parameter-disjoint blocks at a
     time, system.contact_schedule), and the step's max |u^{n+1} - u^n| and divergence flags.
A coloured model on a GPU runs the constraints as several launches instead, colour after colour
(``_constraints_coloured``). A fully serial model (small, on the CPU) runs both passes of up to STEP_BLOCK
steps in one launch (``_steps``, :meth:`TLEDSolver.advance`). ``forces_at`` runs the force pass alone on any state (the
Lanczos estimate of lambda_max in app/solve.py).
The displacement lives in three slots u[0..2] (u^{n-1}, u^n, u^{n+1}) that rotate by index, not by copy.
"""

from dataclasses import dataclass

import numpy as np
import taichi as ti

from .physics import neo_hookean_pk2, sdf_sample
from .system import CONTACT_LEVELS, CONTACT_MARGIN, CONTACT_PASSES, NORMALS_EVERY, PROJECTION_SWEEPS, System

SERIAL_PAIRS = 200_000  # CPU: below this many support pairs a serial loop beats a parallel one (measured, 2 cores: the
# 2D demo at 61 k pairs 0.59 ms serial against 1.14 ms parallel, 107 k 1.40 against 1.81, 236 k 2.23 against 2.25)
STEP_BLOCK = 25  # steps per launch at most, for a fully serial model (TLEDSolver.advance)
NODE_BLOCK = 1024  # nodes per task of the constraints' closing loop
PREFETCH_BLOCK = 256  # contact points per task of _prefetch_cells
COLOURS_PER_LAUNCH = 8  # colour sweep (GPU): colours per launch of _contact_colours, each its own parallel loop
FORCE_CHUNKS = 4  # CPU: contiguous blocks of integration points, each scattering into its own force buffer (see
# _forces_update); a constant, not the thread count, so that the summation order, and so the result to the last
# bit, is the same on every machine


# mm: what rounding may add to a contact patch's gap bound (see _contact_patch), generously: only patches within it
# of a pass's threshold look their distances up for nothing
LOOKUP_SLACK = {"f64": 1e-9, "f32": 1e-3}


@dataclass(frozen=True)
class Layout:
    """How a TLEDSolver lays a System out (:func:`_layout`): which loops run serially, how the force pass
    assembles, and ``key``, everything that sizes a field or enters the compiled kernels as a constant."""

    serial_surface: bool  # the surface-sized loops (essential BCs) run on one thread
    serial_volume: bool  # the loops over integration points and nodes run on one thread
    serial_contact: bool  # the contact sweep runs on one thread (else two nested-dissection blocks at once)
    chunks: int  # force assembly: chunks of integration points scattering into their own buffers; 0: gather
    fused: bool  # whole blocks of steps in one launch (every loop serial)
    colours: bool  # the contact sweeps colour by colour (a GPU)
    n_colours: int  # contact colours in the System
    cut: np.ndarray  # (chunks + 1,) int64, the integration points where the force chunks start
    nlo: np.ndarray  # (chunks,) int64, each chunk's lowest node
    nhi: np.ndarray  # (chunks,) int64, each chunk's highest node
    noff: np.ndarray  # (chunks + 1,) int64, each chunk's first row in the force buffer
    key: tuple  # equal keys: the same fields and kernels (TLEDSolver.load)


def _layout(s: System, max_steps: int, precision: str, on_cpu: bool, serial_pairs: int, force_chunks, fuse_steps,
            colour_sweep) -> Layout:
    """How a TLEDSolver for ``s`` is laid out: the loop flags, the force chunks (the cut of the integration points
    and each chunk's node range, see _forces_update) and ``key``, everything that sizes a field or enters the
    compiled kernels as a constant. Two systems with the same key run on the same fields and kernels
    (:meth:`TLEDSolver.load`)."""
    N, Q, nnz = s.n_nodes, s.n_points, len(s.idx)
    # On the CPU a parallel loop costs ~60 us of thread-pool dispatch on this class of machine (more than
    # a surface-sized loop's work): the surface loops always run serially there, the volume loops when the
    # model has fewer than ``serial_pairs`` support pairs. GPUs keep every loop parallel.
    serial_volume = bool(on_cpu and nnz < serial_pairs)
    serial_contact = bool(on_cpu and len(s.kidx) < serial_pairs)
    # force assembly (see _forces_update). CPU: T contiguous chunks of integration points (equal pair counts;
    # one, serial, for a small model), chunk t scattering into its own buffer over the node range
    # [nlo_t, nhi_t] it touches, at rows noff_t..; GPU: the per-point w_q P_q and node-major copies of the
    # pairs, so the gather pass reads them contiguously
    chunks = (1 if serial_volume else FORCE_CHUNKS) if on_cpu else 0
    if force_chunks is not None:
        chunks = int(force_chunks)
    # a coloured model (system.contact_colours) on a GPU sweeps its contact points colour by colour
    n_colours = max(len(s.kcolour) - 1, 0)
    colours = bool(not on_cpu and n_colours > 0) if colour_sweep is None else bool(colour_sweep)
    if colours and n_colours == 0:
        raise ValueError("colour_sweep needs a model built with colour_contact=True")
    # every loop serial: whole blocks of steps run in one launch (advance)
    fused = bool(on_cpu and serial_volume and serial_contact and chunks == 1 and not colours)
    if fuse_steps is not None:
        fused = bool(fuse_steps)
    if fused and colours:
        raise ValueError("the colour sweep runs from the host: it cannot fuse steps")
    T = max(chunks, 1)
    cut = np.searchsorted(s.ptr, np.linspace(0, nnz, T + 1), side="left").clip(0, Q)
    cut[0], cut[-1] = 0, Q
    nlo = np.array([s.idx[s.ptr[cut[t]]:s.ptr[cut[t + 1]]].min(initial=N) for t in range(T)], np.int64)
    nhi = np.array([s.idx[s.ptr[cut[t]]:s.ptr[cut[t + 1]]].max(initial=-1) for t in range(T)], np.int64)
    nlo = np.minimum(nlo, nhi + 1)  # an empty chunk: an empty range
    noff = np.concatenate([[0], np.cumsum(nhi - nlo + 1)])
    sizes = (s.dim, N, Q, nnz, len(s.bnode), len(s.bidx), len(s.cnode), len(s.cb), len(s.knode), len(s.kx), len(s.kidx),
             len(s.sdf))
    key = (precision, on_cpu, int(max_steps), sizes, s.blade is not None, chunks, fused, serial_volume, serial_contact, int(noff[-1]),
           colours, n_colours if colours else 0)
    return Layout(serial_surface=bool(on_cpu), serial_volume=serial_volume, serial_contact=serial_contact, chunks=chunks,
                  fused=fused, colours=colours, n_colours=n_colours, cut=cut, nlo=nlo, nhi=nhi, noff=noff, key=key)


def sdf_slopes(grid: np.ndarray, spacing) -> np.ndarray:
    """(d,) mm/mm: L_a = max |v_(i + e_a) - v_i| / h_a over the edges of the distance grid ``grid`` along axis a
    (spacing h_a [mm]). Its multilinear interpolant f, clamped at the grid's border as physics.sdf_sample clamps, then
    satisfies |f(x) - f(y)| <= sum_a L_a |x_a - y_a|: along axis a, f is piecewise linear, each piece's slope a
    convex combination of edge slopes. For a distance field L_a ~ 1."""
    g = np.asarray(grid, np.float64)
    return np.array([np.abs(np.diff(g, axis=a)).max(initial=0.0) / float(h) for a, h in enumerate(spacing)])


@ti.data_oriented
class TLEDSolver:
    """Taichi fields for one model and the per-step launches. The app drives the loop.

    ``precision`` must match ``ti.init(default_fp=...)``. ``force_chunks``: how the force pass assembles (see
    ``_forces_update``): that many chunks scattering into their own buffers, or 0 for the gather pass; by
    default 1 (serial) for a small model on the CPU, FORCE_CHUNKS for a large one, 0 on a GPU. ``fuse_steps``:
    run blocks of steps in one launch (:meth:`advance`); by default where every loop is serial. ``colour_sweep``:
    sweep the contact points colour by colour, each colour's points in parallel (a model built with
    ``colour_contact=True``); by default on a GPU when the model has colours. Call
    :meth:`close` to free the fields. :meth:`load` puts another model of the same layout (a sweep over
    materials or loads) on the same fields and kernels, with no compilation.
    """

    def __init__(self, system: System, max_steps: int, precision: str = "f64", serial_pairs: int = SERIAL_PAIRS,
                 force_chunks: int | None = None, fuse_steps: bool | None = None, colour_sweep: bool | None = None):
        self.sys = s = system
        self.on_cpu = on_cpu = ti.lang.impl.current_cfg().arch in (ti.x64, ti.arm64)
        self._options = (str(precision), on_cpu, serial_pairs, force_chunks, fuse_steps, colour_sweep)
        self.precision = str(precision)
        plan = _layout(s, max_steps, *self._options)
        self.key = plan.key
        self.serial_surface, self.serial_volume, self.serial_contact = plan.serial_surface, plan.serial_volume, plan.serial_contact
        self.chunks, self.fused = plan.chunks, plan.fused
        self.colours, self.n_colours = plan.colours, plan.n_colours
        r = ti.f64 if precision == "f64" else ti.f32
        self.np_real = np.float64 if precision == "f64" else np.float32
        self.d = d = s.dim
        self.max_steps = int(max_steps)
        self.n_b, self.n_c, self.n_k, self.n_g = len(s.bnode), len(s.cnode), len(s.kx), len(s.knode)
        N, Q, nnz = s.n_nodes, s.n_points, len(s.idx)
        fb = ti.FieldsBuilder()
        i32 = ti.i32

        def field(dtype, shape, n=0):
            """A dense scalar field, or (n > 0) a field of n-vectors: the hot loops load a node's or a pair's
            d components as one vector (13 % faster than d scalar loads in the force pass, measured here)."""
            shape = tuple(max(int(m), 1) for m in np.atleast_1d(shape))  # Taichi has no empty fields
            f = ti.Vector.field(n, dtype) if n else ti.field(dtype)
            fb.dense((ti.i, ti.ij, ti.ijk)[len(shape) - 1], shape).place(f)
            return f

        def vfield(dtype, shape):
            return field(dtype, shape, d)

        # model (static)
        self.ptr, self.idx, self.grad = field(i32, Q + 1), field(i32, nnz), vfield(r, nnz)
        self.tgrad = vfield(r, nnz)  # the test functions' gradients (consistent integration): the forces
        # w_q mu_q and w_q kappa_q: the stress comes out already weighted, so no multiply by w_q sits in the per-pair
        # scatter loop, where fast-math LLVM would move it (docs/performance.md)
        self.wmu, self.wkappa = field(r, Q), field(r, Q)
        # the force chunks' layout: see _layout
        T = max(self.chunks, 1)
        noff = plan.noff
        self.qcut, self.nlo, self.nhi, self.noff = field(i32, T + 1), field(i32, T), field(i32, T), field(i32, T + 1)
        self.fbuf = vfield(r, int(noff[-1]) if self.chunks else 1)
        gather = self.chunks == 0
        self.wP = field(r, (Q if gather else 1, d, d))  # w_q P_q, the only per-point output of the first pass
        self.nptr, self.gradT, self.qT = field(i32, N + 1), vfield(r, nnz if gather else 1), field(i32, nnz if gather else 1)
        self.mass, self.free = field(r, N), field(i32, N)
        self.body = vfield(r, N)
        self.bptr, self.bidx, self.bphi = field(i32, self.n_b + 1), field(i32, len(s.bidx)), field(r, len(s.bphi))
        self.ubar, self.ainv = field(r, (self.n_b, d)), field(r, (d, self.n_b, self.n_b))
        self.ubar0 = field(r, (self.n_b, d))
        self.res, self.lam = field(ti.f64, (self.n_b, d)), field(ti.f64, (self.n_b, d))
        self.cnode, self.cptr, self.cb, self.cphi = field(i32, self.n_c), field(i32, self.n_c + 1), field(i32, len(s.cb)), field(r, len(s.cphi))
        self.koff, self.kw, self.gptr = field(r, self.n_k), field(r, self.n_k), field(i32, self.n_g + 1)
        self.kptr, self.kidx, self.kphi = field(i32, self.n_k + 1), field(i32, len(s.kidx)), field(r, len(s.kphi))
        self.kx, self.kcoef = field(ti.f64, (self.n_k, d)), field(r, len(s.kcoef))
        self.ksplit = field(i32, 2 * CONTACT_LEVELS + 1)  # 0, then the patch block ends of contact_schedule
        # each contact point's approximated position at the current pass [mm], and the unit skull normal at its
        # position at the end of a recent step (the direction of its corrections, _contact_patch)
        self.kxc, self.kn = field(ti.f64, self.n_k, d), field(ti.f64, self.n_k, d)
        # the colour sweep: the colours' starts, padded with n_g to whole launches of COLOURS_PER_LAUNCH
        self.kcol = field(i32, -(-self.n_colours // COLOURS_PER_LAUNCH) * COLOURS_PER_LAUNCH + 1)
        self.knear = field(i32, self.n_g)  # contact patch within CONTACT_MARGIN of the skull this step
        # a retraction's blade (System.blade): its centre at the start, its motion over the ramp, its frame (rows:
        # normal, height, width), the core's half-extents (0 along the normal) and its radius
        self.has_blade = s.blade is not None
        self.beta = np.nan  # the last step's beta (advance): no step, no reaction
        self.bl_c0, self.bl_mv, self.bl_half = field(ti.f64, d), field(ti.f64, d), field(ti.f64, d)
        self.bl_R, self.bl_r = field(ti.f64, (d, d)), field(ti.f64, 1)
        # the distance grid cell each contact point was in at the last scan, and a sink for the loads that bring
        # those cells back into the cache before the scan (_prefetch_cells)
        self.kcell = field(i32, self.n_k)
        self.kpf = field(r, (self.n_k + PREFETCH_BLOCK - 1) // PREFETCH_BLOCK)
        # each contact patch's accumulated correction within the step [mm] (>= 0, along the skull normals): the
        # multiplier of the projected Gauss-Seidel contact (see _constraints)
        self.klam = field(ti.f64, self.n_g)
        # each contact point's position at its last distance lookup [mm] and its gap there [mm], and the distance
        # grid's slope bound along each axis [mm/mm]: a point that cannot have reached the pass's threshold since
        # then needs no lookup (_contact_patch)
        self.kxlook, self.kglook = field(ti.f64, self.n_k, d), field(ti.f64, self.n_k)
        self.sdf_slope = field(ti.f64, d)
        self.sdfg, self.sdf_shape = field(r, len(s.sdf), d + 1), field(i32, d)
        self.sdf_origin, self.sdf_spacing = field(r, d), field(r, d)
        # state
        # the state is float64 in both precisions (mixed precision, see the module docstring)
        self.u = vfield(ti.f64, (3, N))  # slots: see _slots
        self.f = field(r, (2, N, d))  # f(u^n) in slot step % 2
        self.hist, self.jmin = field(ti.f64, self.max_steps), field(r, self.max_steps)
        self.bad = field(i32, 2)
        self.ramps = field(r, STEP_BLOCK)  # load factors of the steps of one _steps launch
        self._ramps_loaded = None
        self.ray = field(r, 2)
        self._tree = fb.finalize()
        self._upload(s, plan)

    def fits(self, system: System, max_steps: int, precision: str = "f64") -> bool:
        """Whether a solver for ``system`` (same options) would have this one's layout (field sizes, loop flags,
        compiled constants), so that :meth:`load` can put it on these fields and kernels."""
        options = (str(precision), *self._options[1:])
        try:
            return self._tree is not None and _layout(system, max_steps, *options).key == self.key
        except ValueError:  # the options do not apply to it (a colour sweep, and no colours)
            return False

    def load(self, system: System):
        """Put ``system`` on this solver's fields (it must :meth:`fits`), and reset the state: the kernels,
        compiled for the first model, run the new one unchanged. A sweep over materials or loads changes the
        model's values, not its layout; a new TLEDSolver would compile its kernels again (Taichi's offline cache
        serves only the first instance of a process; docs/performance.md)."""
        plan = _layout(system, self.max_steps, *self._options)
        if self._tree is None or plan.key != self.key:
            raise ValueError("the system's layout differs from the solver's: build a new TLEDSolver")
        self.sys = system
        self._upload(system, plan)

    def _upload(self, s: System, plan: Layout):
        """Copy the model's arrays into the fields, then reset the state."""
        d, Q = self.d, s.n_points
        if self.chunks == 0:
            rows = np.repeat(np.arange(Q, dtype=np.int32), np.diff(s.ptr))
            self._load(self.gradT, s.tgrad[s.npair])
            self._load(self.qT, rows[s.npair])
        self._load(self.ksplit, np.array([0, *s.ksplit], np.int32))
        if self.colours:
            self._load(self.kcol, np.concatenate([s.kcolour, np.full(self.kcol.shape[0] - len(s.kcolour), self.n_g)]))
        for name, a in zip(("qcut", "nlo", "nhi", "noff"), (plan.cut, plan.nlo, plan.nhi, plan.noff)):
            self._load(getattr(self, name), a)
        grid = s.sdf_grid
        grads = np.gradient(grid, *s.sdf_spacing)
        self._load(self.sdfg, np.stack([grid.ravel()] + [g.ravel() for g in grads], axis=1))
        self._load(self.sdf_slope, sdf_slopes(grid.astype(self.np_real), s.sdf_spacing))  # of the values as stored
        self._load(self.wmu, s.w * s.mu)
        self._load(self.wkappa, s.w * s.kappa)
        for name in ("ptr", "idx", "grad", "tgrad", "nptr", "mass", "free", "body", "bptr", "bidx", "bphi", "ubar", "ubar0",
                     "cnode", "cptr", "cb", "cphi", "kx", "koff", "kw", "gptr", "kptr", "kidx", "kphi", "kcoef",
                     "sdf_shape", "sdf_origin", "sdf_spacing"):
            self._load(getattr(self, name), getattr(s, name))
        self._load(self.ainv, s.ainv if self.n_b else np.zeros((d, 1, 1)))
        if s.blade is not None:
            b = s.blade
            for f, a in ((self.bl_c0, b.centre), (self.bl_mv, b.motion), (self.bl_half, np.concatenate([[0.0], b.half])),
                         (self.bl_R, b.frame), (self.bl_r, [b.radius])):
                f.from_numpy(np.asarray(a, np.float64))
        self._ramps_loaded = None
        self.reset()

    def _load(self, f, a):
        a = np.asarray(a)
        if a.size == 0:
            return
        shape = tuple(f.shape) + ((f.n,) if isinstance(f, ti.MatrixField) else ())
        full = np.zeros(shape, dtype=np.int32 if f.dtype == ti.i32 else self.np_real)
        full[tuple(slice(0, n) for n in a.shape)] = a
        f.from_numpy(full)

    def close(self):
        """Free the fields (the solver is unusable afterwards)."""
        if self._tree is not None:
            self._tree.destroy()
            self._tree = None

    def _slots(self, n):
        """(u^{n-1}, u^n, u^{n+1}) slots for step n."""
        return (n + 2) % 3, n % 3, (n + 1) % 3

    def reset(self, u0: np.ndarray | None = None):
        """Zero state (or start from u0 (N, d) mm), zero history."""
        self.u.fill(0)
        self.f.fill(0)
        self.klam.fill(0)
        self._load(self.kn, self.sys.kn0)
        self.kcell.fill(0)
        self.kxlook.fill(0)
        self.kglook.fill(np.inf)  # no lookup yet: no bound
        self.hist.fill(0)
        self.jmin.fill(1e30)
        self.bad.fill(0)
        self.step_index = 0
        if u0 is not None:
            self.set_state(u0, u0)

    def set_state(self, u_prev: np.ndarray, u: np.ndarray):
        """Set u^{n-1} and u^n (N, d) mm for the next step (kernel tests)."""
        a = self.u.to_numpy()
        p, c, _ = self._slots(self.step_index)
        a[p], a[c] = u_prev, u
        self.u.from_numpy(a.astype(np.float64))

    def step(self, alpha: float, beta: float, ramp: float):
        """One relaxation step: u^{n+1} from u^n and u^{n-1}."""
        self.advance(alpha, beta, (ramp,))

    def advance(self, alpha: float, beta: float, ramps):
        """len(ramps) relaxation steps with the same alpha and beta, step i at load factor ramps[i].

        A fully serial model (``fused``) runs up to STEP_BLOCK of them per launch: there the ~45 us of each
        launch's Python and dispatch was a fifth of the 2D demo's step (measured here). Otherwise two
        launches per step."""
        ramps = [float(r) for r in ramps]
        self.beta = float(beta)  # the last step's: contact_reactions
        n = self.step_index
        if n + len(ramps) > self.max_steps:
            raise RuntimeError("step limit of the history buffer reached")
        if self.fused:
            for i in range(0, len(ramps), STEP_BLOCK):
                part = ramps[i:i + STEP_BLOCK]
                part = tuple(part + [0.0] * (STEP_BLOCK - len(part)))
                if part != self._ramps_loaded:  # a copy in is a launch too: after the load ramp, none
                    self.ramps.from_numpy(np.array(part, self.np_real))
                    self._ramps_loaded = part
                self._steps(n + i, min(len(ramps) - i, STEP_BLOCK), alpha, beta, 0)
        else:
            constraints = self._constraints_coloured if self.colours else self._constraints
            for i, ramp in enumerate(ramps):
                p, c, w = self._slots(n + i)
                self._forces_update(n + i, p, c, w, (n + i) % 2, alpha, beta)
                constraints(n + i, c, w, ramp)
        self.step_index = n + len(ramps)

    @ti.func
    def _point_stress(self, q, c):
        """(w_q P_q, J_q) at integration point q for the state in slot c: H = grad u = sum_j u_j (x) grad phi_j,
        S from eq. 13, P = F S."""
        d = ti.static(self.d)
        H = ti.Matrix.zero(float, d, d)  # grad u, kept apart from I (see physics.neo_hookean_pk2)
        # A while loop with an exit that is never taken (node indices are >= 0): without it LLVM's loop vectoriser
        # makes this reduction 4 pairs at a time with AVX2 gathers, which ran the 3D force pass 1.2 ms (9 %) and
        # the 2D step 8 % slower than the scalar loop (same process; Taichi has no pragma to turn it off)
        k, ke = self.ptr[q], self.ptr[q + 1]
        while k < ke:
            j = self.idx[k]
            uj, gk = self.u[c, j], self.grad[k]
            for a in ti.static(range(d)):
                for b in ti.static(range(d)):
                    H[a, b] += ti.cast(uj[a], float) * gk[b]
            if j < 0:
                break
            k += 1
        S, J = neo_hookean_pk2(H, self.wmu[q], self.wkappa[q], d)  # w_q S_q: eq. 13 is linear in (mu, kappa)
        return S + H @ S, J

    @ti.kernel
    def _forces_update(self, step: ti.i32, p: ti.i32, c: ti.i32, o: ti.i32, fs: ti.i32, alpha: float, beta: float):
        self._forces_body(step, p, c, o, fs, alpha, beta)

    @ti.kernel
    def _constraints(self, step: ti.i32, c: ti.i32, o: ti.i32, ramp: float):
        self._constraints_body(step, c, o, ramp)

    @ti.kernel
    def _steps(self, n0: ti.i32, k: ti.i32, alpha: float, beta: float, forces_only: ti.i32):
        """Steps n0 .. n0 + k - 1 of a fully serial model in one launch (see :meth:`advance`), the load factors
        in ``ramps``; ``forces_only``: the force pass alone (:meth:`forces_at`)."""
        ti.loop_config(serialize=True)
        for i in range(k):
            n = n0 + i
            p, c, o = (n + 2) % 3, n % 3, (n + 1) % 3  # _slots
            self._forces_body(n, p, c, o, n % 2, alpha, beta)
            if forces_only == 0:
                self._constraints_body(n, c, o, self.ramps[i])

    @ti.func
    def _forces_body(self, step, p, c, o, fs, alpha, beta):
        """f_j = b_j - sum_q w_q P_q grad phi_j(x_q) (eq. 3, with the nodal body force b_j), then the damped update (eq. 5).

        CPU: each chunk of integration points computes its stresses and scatters them at once into its own
        buffer (serially, so no atomics: on the CPU a float atomic add is a compare-and-swap loop, 4-5x slower),
        and each node sums the chunks that touch it. One pass over the pairs, read in storage order, where the
        two-pass gather below writes and re-reads Q d^2 stresses and a node-major copy of the pairs
        (docs/performance.md). GPU: that gather (massively parallel, no atomics).
        Both sum in a fixed order: bitwise reproducible."""
        d = ti.static(self.d)
        tgrad, wP = ti.static(self.tgrad, self.wP)
        nptr, gradT, qT, mass, u, f = ti.static(self.nptr, self.gradT, self.qT, self.mass, self.u, self.f)
        if ti.static(self.chunks > 0):
            qcut, nlo, nhi, noff, fbuf = ti.static(self.qcut, self.nlo, self.nhi, self.noff, self.fbuf)
            ti.loop_config(serialize=self.chunks == 1, block_dim=1)
            for t in range(ti.static(self.chunks)):
                lo, off = nlo[t], noff[t]
                for r in range(noff[t], noff[t + 1]):
                    fbuf[r] = ti.Vector([0.0] * d)
                jm = ti.cast(1e30, float)
                for q in range(qcut[t], qcut[t + 1]):
                    wPq, J = self._point_stress(q, c)
                    jm = ti.min(jm, J)
                    if J <= 0.0:
                        ti.atomic_max(self.bad[0], q + 1)
                    for k in range(self.ptr[q], self.ptr[q + 1]):
                        r = self.idx[k] - lo + off
                        fbuf[r] = fbuf[r] - wPq @ tgrad[k]  # not -=: Taichi makes that an atomic in a parallel loop
                ti.atomic_min(self.jmin[step], jm)
        else:
            for q in range(ti.static(self.sys.n_points)):
                wPq, J = self._point_stress(q, c)
                ti.atomic_min(self.jmin[step], J)
                if J <= 0.0:
                    ti.atomic_max(self.bad[0], q + 1)
                for a in ti.static(range(d)):
                    for b in ti.static(range(d)):
                        wP[q, a, b] = wPq[a, b]
        ti.loop_config(serialize=self.serial_volume)
        for j in range(ti.static(self.sys.n_nodes)):
            fj = self.body[j]  # the dead load, then the internal forces
            if ti.static(self.chunks > 0):
                for t in ti.static(range(self.chunks)):
                    if self.nlo[t] <= j and j <= self.nhi[t]:
                        for a in ti.static(range(d)):
                            fj[a] += self.fbuf[self.noff[t] + j - self.nlo[t]][a]
            else:
                for k in range(nptr[j], nptr[j + 1]):
                    q = qT[k]
                    for a in ti.static(range(d)):
                        for b in ti.static(range(d)):
                            fj[a] -= wP[q, a, b] * gradT[k][b]
            for a in ti.static(range(d)):
                f[fs, j, a] = fj[a]
                u[o, j][a] = u[c, j][a] + ti.cast(alpha, ti.f64) * (u[c, j][a] - u[p, j][a]) + ti.cast(beta * fj[a] / mass[j], ti.f64)

    @ti.func
    def _contact_position(self, i, o):
        """Approximated position X_p + sum_k Phi_pk u_k of contact point i in state slot o (float64)."""
        d = ti.static(self.d)
        x = ti.Vector([0.0] * d, dt=ti.f64)
        for a in ti.static(range(d)):
            x[a] = self.kx[i, a]
        for k in range(self.kptr[i], self.kptr[i + 1]):
            for a in ti.static(range(d)):
                x[a] += self.kphi[k] * self.u[o, self.kidx[k]][a]
        return x

    @ti.func
    def _contact_patch(self, g, o, scan: ti.template(), ramp):
        """Contact patch g's projection in state slot o (see _constraints): its mean gap sum_b w_b gap_b over its
        points' approximated positions, then one projected Gauss-Seidel update of its correction,
        lam <- max(lam + gap, 0), whose change moves each point's supporting parameters along the skull normal at
        the point's position at the end of a recent step (kcoef; _contact_normals). ``scan``: the step's first
        pass, which visits every patch, zeroes its correction and flags it near when its mean gap lies within CONTACT_MARGIN of the skull or the skull held it at the end of the
        last step (its correction was positive); later passes skip the others. (A patch left out does not move in
        that pass either: its correction starts at 0 and its gap is negative.) Why the held ones: the step's later
        passes and its second essential-BC projection can move a patch by more than the margin, and a held patch
        left out would meet the skull only every other step and chatter (0.1 mm a step on an oblique 3D block).

        With a blade, a patch's gap is the larger of its mean gap to the skull and its deepest point's gap to the
        blade: a blade's edge may fall inside a patch, whose mean would let the points under the edge into it.

        A patch whose correction is 0 and whose mean gap lies below the pass's threshold (0; -CONTACT_MARGIN in the
        scan) stays where it is, and is not near in the scan. Its points' gaps are bounded without a lookup from
        their last ones, kglook + sum_a L_a |x_a - kxlook_a| (sdf_slopes), and the patch looks its distances up
        only when the weighted bound reaches the threshold: the same patches move, by the same lookups, as with
        every lookup made (a skipped patch's normals are not needed: it does not move)."""
        d = ti.static(self.d)
        go = True
        if ti.static(not scan):
            go = self.knear[g] != 0
        if go:
            b0, b1 = self.gptr[g], self.gptr[g + 1]
            held = False  # the scan: the skull held the patch at the end of the last step
            if ti.static(scan):
                held = self.klam[g] > 0.0
                self.klam[g] = 0.0
            bound = ti.cast(0.0, ti.f64)
            deepest = ti.cast(-1e30, ti.f64)  # the blade: its patch's deepest point (exact, no bound needed)
            for b in range(b0, b1):
                x = self._contact_position(b, o)
                self.kxc[b] = x
                e = self.kglook[b]
                for a in ti.static(range(d)):
                    e += self.sdf_slope[a] * ti.abs(x[a] - self.kxlook[b][a])
                if ti.static(self.has_blade):
                    pen, _out = self._blade_gap(x, ramp)
                    deepest = ti.max(deepest, pen)
                bound += self.kw[b] * e
            if ti.static(self.has_blade):
                bound = ti.max(bound, deepest)
            threshold = -CONTACT_MARGIN if ti.static(scan) else 0.0
            look = True
            if not held and self.klam[g] == 0.0 and bound < threshold - ti.static(LOOKUP_SLACK[self.precision]):
                look = False
                if ti.static(scan):
                    self.knear[g] = 0
            if look:
                gap = ti.cast(0.0, ti.f64)
                for b in range(b0, b1):
                    x = self.kxc[b]
                    val, _n = sdf_sample(d, x, self.sdfg, self.sdf_shape, self.sdf_origin, self.sdf_spacing)
                    gb = ti.cast(val - self.koff[b], ti.f64)
                    self.kglook[b] = gb
                    self.kxlook[b] = x
                    if ti.static(scan):
                        self.kcell[b] = self._sdf_cell(x)
                    gap += self.kw[b] * gb
                if ti.static(self.has_blade):  # the skull's mean gap, or the blade's deepest point
                    gap = ti.max(gap, deepest)
                if ti.static(scan):
                    self.knear[g] = 1 if gap > -CONTACT_MARGIN or held else 0
                dl = ti.max(self.klam[g] + gap, 0.0) - self.klam[g]
                if dl != 0.0:
                    self.klam[g] += dl
                    for b in range(b0, b1):
                        dx = dl * self.kn[b]
                        for k in range(self.kptr[b], self.kptr[b + 1]):
                            j = self.kidx[k]
                            for a in ti.static(range(d)):
                                # not -=: in the parallel block loop Taichi would make that an atomic
                                self.u[o, j][a] = self.u[o, j][a] - dx[a] * self.kcoef[k]

    @ti.func
    def _constraints_body(self, step, c, o, ramp):
        """Essential BCs and contact on the predicted state in slot o, then the step's max |u^{n+1} - u^n| into
        hist[step]. The EBC projection moves contact nodes in the loaded nodes' supports and the contact
        projection moves them back; alternating the two projections twice per step lets a loaded block slide
        along the skull (a single pass leaves a slowly decaying fight between them: see the curved-wall test)."""
        if ti.static(self.on_cpu and not self.serial_contact):
            self._prefetch_cells()
        for _sweep in ti.static(range(PROJECTION_SWEEPS)):
            self._ebc_body(o, ramp)
            for _pass in ti.static(range(CONTACT_PASSES)):
                self._contact_pass(o, ti.static(_sweep == 0 and _pass == 0), ramp)
        if step % ti.static(NORMALS_EVERY) == 0:
            self._contact_normals(o, ramp)
        self._change_body(step, c, o)

    @ti.func
    def _contact_normals(self, o, ramp):
        """The skull normal at each point of the near patches at the end of the step (slot o), the direction of
        its corrections in the next NORMALS_EVERY steps (see _contact_patch); for a patch whose deepest point lies
        further into the blade than the patch into the skull, the blade's normal at that point, for all its points."""
        d = ti.static(self.d)
        ti.loop_config(serialize=self.serial_contact)  # each patch writes its own points' normals: any order
        for g in range(ti.static(self.n_g)):
            if self.knear[g] != 0:
                blade = False
                away = ti.Vector([0.0] * d, dt=ti.f64)
                if ti.static(self.has_blade):  # a patch the blade holds (see _contact_patch) moves out of it as one
                    deepest, mean = ti.cast(-1e30, ti.f64), ti.cast(0.0, ti.f64)
                    for b in range(self.gptr[g], self.gptr[g + 1]):
                        x = self._contact_position(b, o)
                        val, _n = sdf_sample(d, x, self.sdfg, self.sdf_shape, self.sdf_origin, self.sdf_spacing)
                        mean += self.kw[b] * ti.cast(val - self.koff[b], ti.f64)
                        pen, out = self._blade_gap(x, ramp)
                        if pen > deepest:
                            deepest, away = pen, out
                    blade = deepest > mean
                for b in range(self.gptr[g], self.gptr[g + 1]):
                    x = self._contact_position(b, o)
                    _val, n = sdf_sample(d, x, self.sdfg, self.sdf_shape, self.sdf_origin, self.sdf_spacing)
                    nb = ti.cast(n / ti.max(n.norm(), 1e-30), ti.f64)
                    if blade:
                        nb = -away
                    self.kn[b] = nb

    @ti.func
    def _ebc_body(self, o, ramp):
        """The exact essential BCs on the state in slot o: the residual of the approximated displacement at the
        loaded nodes, ubar(ramp) - Phi_B u with ubar(ramp) = ubar0 + ramp (ubar - ubar0) (the load ramp from the
        last stage's enforced displacement ubar0, zero from rest), and the mass-metric projection onto
        Phi_B u = ubar(ramp) (system.py)."""
        d = ti.static(self.d)
        u, mass = ti.static(self.u, self.mass)
        bptr, bidx, bphi, ubar, ubar0 = ti.static(self.bptr, self.bidx, self.bphi, self.ubar, self.ubar0)
        ainv, res, lam = ti.static(self.ainv, self.res, self.lam)
        cnode, cptr, cb, cphi = ti.static(self.cnode, self.cptr, self.cb, self.cphi)
        n_b, n_c = ti.static(self.n_b, self.n_c)
        ti.loop_config(serialize=self.serial_surface)
        for b in range(n_b):
            for a in ti.static(range(d)):
                acc = ti.cast(ubar0[b, a] + ramp * (ubar[b, a] - ubar0[b, a]), ti.f64)
                for k in range(bptr[b], bptr[b + 1]):
                    acc -= bphi[k] * u[o, bidx[k]][a]
                res[b, a] = acc
        ti.loop_config(serialize=self.serial_surface)
        for b in range(n_b):
            for a in ti.static(range(d)):
                acc = ti.cast(0.0, ti.f64)
                for e in range(n_b):
                    acc += ainv[a, b, e] * res[e, a]
                lam[b, a] = acc
        ti.loop_config(serialize=self.serial_surface)
        for i in range(n_c):
            j = cnode[i]
            for a in ti.static(range(d)):
                acc = ti.cast(0.0, ti.f64)
                for k in range(cptr[i], cptr[i + 1]):
                    acc += cphi[k] * lam[cb[k], a]
                u[o, j][a] += acc / mass[j]

    @ti.func
    def _contact_pass(self, o, scan: ti.template(), ramp):
        """One pass of the frictionless rigid-skull contact over the patches, in index order (Gauss-Seidel: each
        patch sees the corrections of the patches before it): serially, or the pairs of blocks of
        contact_schedule two at a time (they share no parameter, so this is still Gauss-Seidel in index order),
        then the rest. A coloured model on a GPU sweeps colour by colour instead (_contact_colours).

        The step's first pass (``scan``) visits every patch and flags those within CONTACT_MARGIN of the skull;
        the later passes sweep only those. Projected Gauss-Seidel on each patch's correction within the step,
        lam <- max(lam + gap, 0) (Hildreth's method): a patch that a neighbour's correction pulled off the skull
        is moved back toward it, so the step lands near the nearest feasible state (the mass-metric projection)."""
        n_g = ti.static(self.n_g)
        if ti.static(self.serial_contact):  # one thread: the same order in one loop (a third of the code
            ti.loop_config(serialize=True)  # to compile, or to load from the cache: 0.5 s of the demo)
            for g in range(n_g):
                self._contact_patch(g, o, scan, ramp)
        else:
            for level in ti.static(range(CONTACT_LEVELS)):
                ti.loop_config(block_dim=1)
                for h in range(2):
                    for g in range(self.ksplit[2 * level + h], self.ksplit[2 * level + h + 1]):
                        self._contact_patch(g, o, scan, ramp)
            ti.loop_config(serialize=True)
            for g in range(self.ksplit[2 * CONTACT_LEVELS], n_g):
                self._contact_patch(g, o, scan, ramp)

    @ti.func
    def _blade_gap(self, x, ramp):
        """(p, out): how far x [mm] lies inside the blade at load factor ``ramp``, p = r - |x - core(x)| (> 0
        inside; preprocessing/blade.py), and the unit direction out of it there (world axes)."""
        d = ti.static(self.d)
        q = ti.Vector([0.0] * d, dt=ti.f64)  # x's offset from its nearest core point, in the blade's frame
        for a in ti.static(range(d)):
            t = ti.cast(0.0, ti.f64)
            for c in ti.static(range(d)):
                t += self.bl_R[a, c] * (x[c] - self.bl_c0[c] - ti.cast(ramp, ti.f64) * self.bl_mv[c])
            q[a] = t - ti.min(ti.max(t, -self.bl_half[a]), self.bl_half[a])
        dist = q.norm()
        out = ti.Vector([0.0] * d, dt=ti.f64)
        for c in ti.static(range(d)):
            for a in ti.static(range(d)):
                out[c] += self.bl_R[a, c] * q[a]
        return self.bl_r[0] - dist, out / ti.max(dist, 1e-30)

    @ti.func
    def _sdf_cell(self, x):
        """The flat index of the distance grid's cell (its lowest corner) that holds x [mm], as physics.sdf_sample finds it."""
        d = ti.static(self.d)
        flat = 0
        for a in ti.static(range(d)):
            i = ti.cast(ti.floor((x[a] - self.sdf_origin[a]) / self.sdf_spacing[a]), ti.i32)
            flat = flat * self.sdf_shape[a] + ti.min(ti.max(i, 0), self.sdf_shape[a] - 2)
        return flat

    @ti.func
    def _prefetch_cells(self):
        """Load the distance grid's cells the contact points were in at the last scan (each corner's cache line)
        back into the cache, in a loop of independent loads, before the step's scan needs them. Why: the force
        pass streams ~115 MB through the caches (3D MNI) and evicts the grid, and in the scan each point's lookup
        would wait for its own misses, after its position (docs/performance.md). The values are unused (a sink per
        block of points keeps the loads); the result does not depend on them."""
        d = ti.static(self.d)
        sz = self.sdf_shape[d - 1]
        sy = self.sdf_shape[d - 2] * sz if ti.static(d == 3) else 0
        nb = ti.static((self.n_k + PREFETCH_BLOCK - 1) // PREFETCH_BLOCK)
        ti.loop_config(block_dim=1)
        for t in range(nb):
            acc = ti.cast(0.0, float)
            for i in range(t * PREFETCH_BLOCK, ti.min((t + 1) * PREFETCH_BLOCK, ti.static(self.n_k))):
                b = self.kcell[i]
                acc += self.sdfg[b][0] + self.sdfg[b + sz][0]
                if ti.static(d == 3):
                    acc += self.sdfg[b + sy][0] + self.sdfg[b + sy + sz][0]
            self.kpf[t] = acc

    @ti.func
    def _change_body(self, step, c, o):
        """The step's max |u^{n+1} - u^n| into hist[step]. CPU: over blocks of nodes, one atomic per block (one
        per node, a compare-and-swap loop there, cost 0.9 ms of the 3D step); GPU: one thread per node."""
        if ti.static(self.on_cpu):
            nb = ti.static((self.sys.n_nodes + NODE_BLOCK - 1) // NODE_BLOCK)
            ti.loop_config(serialize=self.serial_volume, block_dim=1)
            for t in range(nb):
                m = ti.cast(0.0, ti.f64)
                for j in range(t * NODE_BLOCK, ti.min((t + 1) * NODE_BLOCK, ti.static(self.sys.n_nodes))):
                    m = ti.max(m, self._node_change(j, c, o))
                ti.atomic_max(self.hist[step], m)
        else:
            for j in range(ti.static(self.sys.n_nodes)):
                ti.atomic_max(self.hist[step], self._node_change(j, c, o))

    @ti.kernel
    def _ebc(self, o: ti.i32, ramp: float):
        self._ebc_body(o, ramp)

    @ti.kernel
    def _contact_colours(self, o: ti.i32, first: ti.i32, scan: ti.template(), ramp: float):
        """Colours first .. first + COLOURS_PER_LAUNCH - 1 of a coloured model (system.contact_colours), one
        after the other, each colour's points at once (they share no parameter: the same result as sweeping
        them in index order). One launch holds several colours (each its own parallel loop) so that a pass
        costs ~n_colours / COLOURS_PER_LAUNCH launches, not n_colours."""
        for cc in ti.static(range(COLOURS_PER_LAUNCH)):
            for g in range(self.kcol[first + cc], self.kcol[first + cc + 1]):
                self._contact_patch(g, o, scan, ramp)

    @ti.kernel
    def _change(self, step: ti.i32, c: ti.i32, o: ti.i32):
        self._change_body(step, c, o)

    @ti.kernel
    def _normals(self, o: ti.i32, ramp: float):
        self._contact_normals(o, ramp)

    def _constraints_coloured(self, step: int, c: int, o: int, ramp: float):
        """_constraints for the colour sweep: the same projections in the same order, from the host."""
        for sweep in range(PROJECTION_SWEEPS):
            self._ebc(o, ramp)
            for p in range(CONTACT_PASSES):
                for first in range(0, self.n_colours, COLOURS_PER_LAUNCH):
                    self._contact_colours(o, first, sweep == 0 and p == 0, ramp)
        if step % NORMALS_EVERY == 0:
            self._normals(o, ramp)
        self._change(step, c, o)

    @ti.func
    def _node_change(self, j, c, o):
        """max_a |u^{n+1}_ja - u^n_ja| [mm] of node j (slots c, o), flagging a non-finite or runaway value."""
        m = ti.cast(0.0, ti.f64)
        for a in ti.static(range(self.d)):
            v = self.u[o, j][a]
            if not (v == v) or ti.abs(v) > 1e30:
                ti.atomic_max(self.bad[1], j + 1)
            m = ti.max(m, ti.abs(v - self.u[c, j][a]))
        return m

    @ti.kernel
    def _rayleigh(self, p: ti.i32, c: ti.i32, fp: ti.i32, fc: ti.i32):
        """Serial (reproducible) sums du.df and du.M du over free nodes."""
        d = ti.static(self.d)
        u, f, mass = ti.static(self.u, self.f, self.mass)
        num = ti.cast(0.0, ti.f64)
        den = ti.cast(0.0, ti.f64)
        ti.loop_config(serialize=True)
        for j in range(ti.static(self.sys.n_nodes)):
            if self.free[j] != 0:
                for a in ti.static(range(d)):
                    du = u[c, j][a] - u[p, j][a]
                    num += du * (f[fc, j, a] - f[fp, j, a])
                    den += mass[j] * du * du
        self.ray[0] = num
        self.ray[1] = den

    def rayleigh_sums(self) -> tuple[float, float]:
        """(du.df, du.M du) over free nodes for the last two states: the lowest-eigenvalue estimate's parts.

        Uses u^n - u^{n-1} with the forces f(u^n) - f(u^{n-1}) evaluated in the last two steps."""
        n = self.step_index - 1  # the step just taken computed f(u^n) with u^n in slot n % 3
        _, c, _ = self._slots(n)
        p = self._slots(n - 1)[1]
        self._rayleigh(p, c, (n - 1) % 2, n % 2)
        out = self.ray.to_numpy()
        return float(out[0]), float(out[1])

    def displacement(self) -> np.ndarray:
        """(N, d) mm: the newest nodal parameters u^{n+1}."""
        return self.u.to_numpy()[self.step_index % 3][: self.sys.n_nodes].astype(np.float64)

    def state_and_forces(self) -> tuple[np.ndarray, np.ndarray]:
        """((N, d) mm, (N, d)): the state u^n the last step evaluated and its internal forces f(u^n)."""
        n = self.step_index - 1
        u = self.u.to_numpy()[self._slots(n)[1]][: self.sys.n_nodes].astype(np.float64)
        return u, self.forces()

    def forces_at(self, u: np.ndarray) -> np.ndarray:
        """(N, d): the nodal forces f(u) (internal plus body) of an arbitrary state u (N, d) mm, by the step's own force pass.
        Overwrites the state and the step's diagnostics: call :meth:`reset` before stepping again."""
        self.set_state(u, u)
        p, c, o = self._slots(self.step_index)
        fs = self.step_index % 2
        if self.fused and self.step_index < self.max_steps:  # the kernel the steps use: one fewer to compile
            self._steps(self.step_index, 1, 0.0, 0.0, 1)
        else:
            self._forces_update(min(self.step_index, self.max_steps - 1), p, c, o, fs, 0.0, 0.0)
        return self.f.to_numpy()[fs][: self.sys.n_nodes].astype(np.float64)

    def contact_reactions(self) -> np.ndarray:
        """(Kc, d) Pa mm^(d-1): the force on the skull or blade at each contact point in the last step (in the
        System's patch order). A patch's correction dl [mm] of a step stands for the force dl / (beta D_g) (the
        step's update moves a parameter by beta f / m, and the mass-metric projection spreads dl over its
        parameters with weights summing to D_g), shared by its points by their weights along their normals; at
        equilibrium it balances the internal forces there."""
        s = self.sys
        G, K = len(s.knode), len(s.kx)
        if G == 0:
            return np.zeros((0, s.dim))
        lam = self.klam.to_numpy()[:G].astype(np.float64)
        patch = np.repeat(np.arange(G), np.diff(s.gptr))
        per = lam / (self.beta * np.maximum(s.kD, 1e-300))
        return per[patch][:, None] * s.kw[:, None] * self.kn.to_numpy()[:K].astype(np.float64)

    def forces(self) -> np.ndarray:
        """(N, d): the nodal forces f(u^n) (internal plus body) of the last step."""
        return self.f.to_numpy()[(self.step_index - 1) % 2][: self.sys.n_nodes].astype(np.float64)

    @ti.kernel
    def _history_slice(self, start: ti.i32, mc: ti.types.ndarray(), jm: ti.types.ndarray()):
        ti.loop_config(serialize=True)
        for i in range(mc.shape[0]):
            mc[i] = self.hist[start + i]
            jm[i] = self.jmin[start + i]

    def history(self, start: int, stop: int) -> tuple[np.ndarray, np.ndarray]:
        """max |du| per step [mm] and min J per step for steps start..stop-1 (copies only that slice: the
        loop asks every few steps, and the history field is max_steps long)."""
        n = max(int(stop) - int(start), 0)
        mc, jm = np.zeros(n, np.float64), np.zeros(n, self.np_real)
        if n:
            self._history_slice(int(start), mc, jm)
        return mc.astype(np.float64), jm.astype(np.float64)

    def failure(self) -> tuple[int, int]:
        """(integration point with J <= 0, node with a non-finite value), -1 where none."""
        b = self.bad.to_numpy()
        return int(b[0]) - 1, int(b[1]) - 1
