"""How a :class:`~.solver.TLEDSolver` lays a System out in Taichi fields, and the copy in.

Owns the :class:`Layout` (which loops run serially, how the force pass assembles, the key that decides whether two
systems share fields and kernels), the allocation of every field (:meth:`Storage._allocate`) and the upload of a
System's arrays into them (:meth:`Storage._upload`). Fields rather than ndarray arguments: a kernel launch with ~30
ndarray arguments costs ~0.6 ms of Python overhead in Taichi 1.7 (measured here), more than the whole 2D step; field
kernels launch in ~30 us. The price is one compilation per model (kernels are instantiated per instance); Taichi's
offline cache makes that cheap for a model seen before.

Precision: the model, strains, stresses and forces follow ``ti.init(default_fp=...)``; the displacement state (three
N x d slots), the essential-BC residuals and the contact positions are always float64. Near convergence one step
changes u by ~1e-6 of its size, which a float32 state would round away: the increments would stall and the
termination test (eq. 9) fire early (docs/performance.md, Why the code is as it is).
"""

from dataclasses import dataclass

import numpy as np
import taichi as ti

from .system import CONTACT_LEVELS, System

SERIAL_PAIRS = 200_000  # CPU: below this many support pairs a serial loop beats a parallel one (measured, 2 cores: the
# 2D demo at 61 k pairs 0.59 ms serial against 1.14 ms parallel, 107 k 1.40 against 1.81, 236 k 2.23 against 2.25)
STEP_BLOCK = 25  # steps per launch at most, for a fully serial model (TLEDSolver.advance)
PREFETCH_BLOCK = 256  # contact points per task of Constraints._prefetch_cells
COLOURS_PER_LAUNCH = 8  # colour sweep (GPU): colours per launch of Constraints._contact_colours, each its own parallel loop
FORCE_CHUNKS = 4  # CPU: contiguous blocks of integration points, each scattering into its own force buffer (see
# forces.ForcePass); a constant, not the thread count, so that the summation order, and so the result to the last
# bit, is the same on every machine


@dataclass(frozen=True)
class Layout:
    """How a TLEDSolver lays a System out (:func:`plan_layout`): which loops run serially, how the force pass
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


def plan_layout(s: System, max_steps: int, precision: str, on_cpu: bool, serial_pairs: int, force_chunks, fuse_steps,
            colour_sweep) -> Layout:
    """How a TLEDSolver for ``s`` is laid out: the loop flags, the force chunks (the cut of the integration points
    and each chunk's node range, see forces.ForcePass) and ``key``, everything that sizes a field or enters the
    compiled kernels as a constant. Two systems with the same key run on the same fields and kernels
    (:meth:`TLEDSolver.load`)."""
    N, Q, nnz = s.n_nodes, s.n_points, len(s.idx)
    # On the CPU a parallel loop costs ~60 us of thread-pool dispatch on this class of machine (more than
    # a surface-sized loop's work): the surface loops always run serially there, the volume loops when the
    # model has fewer than ``serial_pairs`` support pairs. GPUs keep every loop parallel.
    serial_volume = bool(on_cpu and nnz < serial_pairs)
    serial_contact = bool(on_cpu and len(s.kidx) < serial_pairs)
    # force assembly (see forces.ForcePass). CPU: T contiguous chunks of integration points (equal pair counts;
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

class Storage:
    """The fields of a TLEDSolver (mixed into it): their allocation for a :class:`Layout`, the upload of a System's
    arrays, and :meth:`load`, another System of the same layout on the same fields and kernels."""

    def _allocate(self, s: System, plan: Layout):
        """Every field, sized for ``s`` laid out by ``plan`` (one FieldsBuilder tree: :meth:`close` frees it)."""
        precision = self.precision
        self.key = plan.key
        self.serial_surface, self.serial_volume, self.serial_contact = plan.serial_surface, plan.serial_volume, plan.serial_contact
        self.chunks, self.fused = plan.chunks, plan.fused
        self.colours, self.n_colours = plan.colours, plan.n_colours
        r = ti.f64 if precision == "f64" else ti.f32
        self.np_real = np.float64 if precision == "f64" else np.float32
        self.d = d = s.dim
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
        # the force chunks' layout: see plan_layout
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
        # position at the end of a recent step (the direction of its corrections, constraints.Constraints._contact_patch)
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
        self.kside = field(ti.f64, self.n_k)  # each contact point's side of the blade's cut (System.kside)
        # the distance grid cell each contact point was in at the last scan, and a sink for the loads that bring
        # those cells back into the cache before the scan (_prefetch_cells)
        self.kcell = field(i32, self.n_k)
        self.kpf = field(r, (self.n_k + PREFETCH_BLOCK - 1) // PREFETCH_BLOCK)
        # each contact patch's accumulated correction within the step [mm] (>= 0, along the skull normals): the
        # multiplier of the projected Gauss-Seidel contact (constraints.py)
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
        self.u = vfield(ti.f64, (3, N))  # u^{n-1}, u^n, u^{n+1} rotating by index: solver.slots
        self.f = field(r, (2, N, d))  # f(u^n) in slot step % 2
        self.hist, self.jmin = field(ti.f64, self.max_steps), field(r, self.max_steps)
        self.bad = field(i32, 2)
        self.ramps = field(r, STEP_BLOCK)  # load factors of the steps of one _steps launch
        self._ramps_loaded = None
        self.ray = field(r, 2)
        self._tree = fb.finalize()

    def fits(self, system: System, max_steps: int, precision: str = "f64") -> bool:
        """Whether a solver for ``system`` (same options) would have this one's layout (field sizes, loop flags,
        compiled constants), so that :meth:`load` can put it on these fields and kernels."""
        options = (str(precision), *self._options[1:])
        try:
            return self._tree is not None and plan_layout(system, max_steps, *options).key == self.key
        except ValueError:  # the options do not apply to it (a colour sweep, and no colours)
            return False

    def load(self, system: System):
        """Put ``system`` on this solver's fields (it must :meth:`fits`), and reset the state: the kernels,
        compiled for the first model, run the new one unchanged. A sweep over materials or loads changes the
        model's values, not its layout; a new TLEDSolver would compile its kernels again (Taichi's offline cache
        serves only the first instance of a process; docs/performance.md)."""
        plan = plan_layout(system, self.max_steps, *self._options)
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
            self._load(self.kside, s.kside)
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
