"""Taichi kernels for one dynamic-relaxation step, and a small driver that holds the device arrays.

All kernels take ``ti.types.ndarray`` arguments and the dimension as a template, so each compiles once
per (d, precision) and serves every model size (no per-model recompilation in sweeps). Floating-point
precision follows ``ti.init(default_fp=...)``, which the app sets (``precision = "f32" | "f64"``).

Step = two launches:
  1. ``_forces_update``: per integration point, F = I + sum_j u_j (x) grad phi_j, S (ABAQUS
     neo-Hookean), P = F S, pair contributions w_q P grad phi_j into a buffer; then per node a gather of
     its own pairs (fixed order: bitwise reproducible) and the damped update of eq. 5.
  2. ``_constraints``: exact essential BCs (projection, see system.py), frictionless rigid-skull contact,
     and the step's max |u^{n+1} - u^n| and divergence flags.
"""

import numpy as np
import taichi as ti

from .system import System

nd = ti.types.ndarray()


@ti.func
def _neo_hookean_pk2(F, mu, kappa, d: ti.template()):
    """S = mu J^-2/3 (I - I1/3 C^-1) + kappa J (J - 1) C^-1 (eq. 13); returns (S, J)."""
    C = F.transpose() @ F
    J = F.determinant()
    I1 = C.trace()
    if ti.static(d == 2):
        I1 += 1.0  # plane strain: F33 = 1
    Cinv = C.inverse()
    Jp = ti.max(J, 1e-12)
    Jm23 = ti.pow(Jp, -2.0 / 3.0)
    S = mu * Jm23 * (ti.Matrix.identity(float, d) - I1 / 3.0 * Cinv) + kappa * J * (J - 1.0) * Cinv
    return S, J


@ti.kernel
def _forces_update(
    d: ti.template(),
    step: ti.i32,
    alpha: float,
    beta: float,
    ptr: nd, idx: nd, grad: nd, w: nd, mu: nd, kappa: nd, pf: nd,
    nptr: nd, npair: nd, mass: nd,
    u_prev: nd, u: nd, u_new: nd, f: nd,
    jmin: nd, bad: nd,
):
    for q in range(w.shape[0]):
        F = ti.Matrix.identity(float, d)
        for k in range(ptr[q], ptr[q + 1]):
            j = idx[k]
            for a in ti.static(range(d)):
                for b in ti.static(range(d)):
                    F[a, b] += u[j, a] * grad[k, b]
        S, J = _neo_hookean_pk2(F, mu[q], kappa[q], d)
        P = F @ S
        ti.atomic_min(jmin[step], J)
        if J <= 0.0:
            ti.atomic_max(bad[0], q + 1)
        for k in range(ptr[q], ptr[q + 1]):
            for a in ti.static(range(d)):
                acc = 0.0
                for b in ti.static(range(d)):
                    acc += P[a, b] * grad[k, b]
                pf[k, a] = w[q] * acc
    for j in range(mass.shape[0]):
        for a in ti.static(range(d)):
            acc = 0.0
            for k in range(nptr[j], nptr[j + 1]):
                acc -= pf[npair[k], a]
            f[j, a] = acc
            u_new[j, a] = u[j, a] + alpha * (u[j, a] - u_prev[j, a]) + beta * acc / mass[j]


@ti.func
def _sdf_sample(d: ti.template(), x, sdf: ti.template(), shape: ti.template(), origin: ti.template(), spacing: ti.template()):
    """Multilinear interpolation of the flattened grid ``sdf`` at x [mm]: (value, gradient)."""
    i0 = ti.Vector([0] * d)
    t = ti.Vector([0.0] * d)
    for a in ti.static(range(d)):
        c = (x[a] - origin[a]) / spacing[a]
        i = ti.cast(ti.floor(c), ti.i32)
        i = ti.min(ti.max(i, 0), shape[a] - 2)
        i0[a] = i
        t[a] = ti.min(ti.max(c - i, 0.0), 1.0)
    val = 0.0
    g = ti.Vector([0.0] * d)
    for corner in ti.static(range(2**d)):
        flat = 0
        for a in ti.static(range(d)):
            flat = flat * shape[a] + i0[a] + ((corner >> a) & 1)
        s = sdf[flat]
        wv = 1.0
        for a in ti.static(range(d)):
            wv *= t[a] if (corner >> a) & 1 else 1.0 - t[a]
        val += wv * s
        for ax in ti.static(range(d)):
            wg = 1.0
            for a in ti.static(range(d)):
                if ti.static(a == ax):
                    wg *= (1.0 if (corner >> a) & 1 else -1.0) / spacing[a]
                else:
                    wg *= t[a] if (corner >> a) & 1 else 1.0 - t[a]
            g[ax] += wg * s
    return val, g


@ti.kernel
def _constraints(
    d: ti.template(),
    step: ti.i32,
    ramp: float,
    n_b: ti.i32,
    n_c: ti.i32,
    n_k: ti.i32,
    mass: nd, u: nd, u_new: nd,
    bptr: nd, bidx: nd, bphi: nd, ubar: nd, ainv: nd, res: nd, lam: nd,
    cnode: nd, cptr: nd, cb: nd, cphi: nd,
    X: nd, knode: nd, koff: nd, sdf: nd, sdf_shape: nd, sdf_origin: nd, sdf_spacing: nd,
    hist: nd, bad: nd,
):
    # essential BCs: residual of the approximated displacement at loaded nodes
    for b in range(n_b):
        for a in ti.static(range(d)):
            acc = ramp * ubar[b, a]
            for k in range(bptr[b], bptr[b + 1]):
                acc -= bphi[k] * u_new[bidx[k], a]
            res[b, a] = acc
    for b in range(n_b):
        for a in ti.static(range(d)):
            acc = 0.0
            for c in range(n_b):
                acc += ainv[b, c] * res[c, a]
            lam[b, a] = acc
    for i in range(n_c):
        j = cnode[i]
        for a in ti.static(range(d)):
            acc = 0.0
            for k in range(cptr[i], cptr[i + 1]):
                acc += cphi[k] * lam[cb[k], a]
            u_new[j, a] += acc / mass[j]
    # frictionless rigid skull: project penetrating contact nodes along the distance gradient
    for i in range(n_k):
        j = knode[i]
        x = ti.Vector([0.0] * d)
        for a in ti.static(range(d)):
            x[a] = X[j, a] + u_new[j, a]
        for _ in range(2):
            val, g = _sdf_sample(d, x, sdf, sdf_shape, sdf_origin, sdf_spacing)
            gap = val - koff[i]
            if gap > 0.0:
                x -= gap * g / ti.max(g.norm(), 1e-30)
        for a in ti.static(range(d)):
            u_new[j, a] = x[a] - X[j, a]
    for j in range(mass.shape[0]):
        m = 0.0
        for a in ti.static(range(d)):
            v = u_new[j, a]
            if not (v == v) or ti.abs(v) > 1e30:
                ti.atomic_max(bad[1], j + 1)
            m = ti.max(m, ti.abs(v - u[j, a]))
        ti.atomic_max(hist[step], m)


@ti.kernel
def _rayleigh(d: ti.template(), u_prev: nd, u: nd, f_prev: nd, f: nd, mass: nd, free: nd, out: nd):
    """Serial (reproducible) sums du.df and du.M du over free nodes."""
    num = 0.0
    den = 0.0
    ti.loop_config(serialize=True)
    for j in range(mass.shape[0]):
        if free[j] != 0:
            for a in ti.static(range(d)):
                du = u[j, a] - u_prev[j, a]
                num += du * (f[j, a] - f_prev[j, a])
                den += mass[j] * du * du
    out[0] = num
    out[1] = den


def _nd(arr: np.ndarray, dtype):
    a = np.ascontiguousarray(arr)
    if a.size == 0:  # Taichi rejects empty ndarrays: keep one dummy element, never read
        a = np.zeros((1,) + a.shape[1:], dtype=a.dtype)
    t = ti.ndarray(dtype, a.shape)
    t.from_numpy(a.astype(np.float64 if dtype == ti.f64 else np.float32 if dtype == ti.f32 else np.int32))
    return t


class TLEDSolver:
    """Device arrays for one model and the per-step launches. The app drives the loop.

    ``precision`` must match ``ti.init(default_fp=...)``.
    """

    def __init__(self, system: System, max_steps: int, precision: str = "f64"):
        self.sys = system
        self.real = ti.f64 if precision == "f64" else ti.f32
        r, i = self.real, ti.i32
        s = system
        d = s.dim
        self.d = d
        self.max_steps = int(max_steps)
        self.ptr, self.idx, self.grad = _nd(s.ptr, i), _nd(s.idx, i), _nd(s.grad, r)
        self.w, self.mu, self.kappa = _nd(s.w, r), _nd(s.mu, r), _nd(s.kappa, r)
        self.pf = ti.ndarray(r, (len(s.idx), d))
        self.nptr, self.npair, self.mass = _nd(s.nptr, i), _nd(s.npair, i), _nd(s.mass, r)
        self.free = _nd(s.free, i)
        N = s.n_nodes
        self.u = [ti.ndarray(r, (N, d)) for _ in range(3)]  # rotating u^{n-1}, u^n, u^{n+1}
        self.f = [ti.ndarray(r, (N, d)) for _ in range(2)]
        self.nb = len(s.bnode)
        self.bptr = _nd(s.bptr, i)
        self.bidx, self.bphi = _nd(s.bidx, i), _nd(s.bphi, r)
        self.ubar = _nd(s.ubar, r)
        self.ainv = _nd(s.ainv if self.nb else np.zeros((1, 1)), r)
        self.res, self.lam = ti.ndarray(r, (max(self.nb, 1), d)), ti.ndarray(r, (max(self.nb, 1), d))
        self.cnode = _nd(s.cnode, i)
        self.cptr, self.cb, self.cphi = _nd(s.cptr, i), _nd(s.cb, i), _nd(s.cphi, r)
        self.X = _nd(s.X, r)
        self.knode = _nd(s.knode, i)
        self.koff = _nd(s.koff, r)
        self.sdf, self.sdf_shape = _nd(s.sdf, r), _nd(s.sdf_shape, i)
        self.sdf_origin, self.sdf_spacing = _nd(s.sdf_origin, r), _nd(s.sdf_spacing, r)
        self.hist = ti.ndarray(r, (self.max_steps,))
        self.jmin = ti.ndarray(r, (self.max_steps,))
        self.bad = ti.ndarray(i, (2,))
        self.ray = ti.ndarray(r, (2,))
        self.reset()

    def reset(self, u0: np.ndarray | None = None):
        """Zero state (or start from u0 (N, d) mm), zero history."""
        for a in self.u:
            a.fill(0)
        for a in self.f:
            a.fill(0)
        if u0 is not None:
            self.u[0].from_numpy(u0.astype(self.u[0].to_numpy().dtype))
            self.u[1].from_numpy(u0.astype(self.u[0].to_numpy().dtype))
        self.hist.fill(0)
        self.jmin.fill(1e30)
        self.bad.fill(0)
        self.step_index = 0

    def step(self, alpha: float, beta: float, ramp: float):
        """One relaxation step: u^{n+1} from u^n, u^{n-1}; then rotates the buffers."""
        n = self.step_index
        if n >= self.max_steps:
            raise RuntimeError("step limit of the history buffer reached")
        u_prev, u, u_new = self.u
        f = self.f[1]
        _forces_update(
            self.d, n, alpha, beta, self.ptr, self.idx, self.grad, self.w, self.mu, self.kappa, self.pf,
            self.nptr, self.npair, self.mass, u_prev, u, u_new, f, self.jmin, self.bad,
        )
        _constraints(
            self.d, n, ramp, self.nb, len(self.sys.cnode), len(self.sys.knode), self.mass, u, u_new,
            self.bptr, self.bidx, self.bphi, self.ubar, self.ainv, self.res, self.lam,
            self.cnode, self.cptr, self.cb, self.cphi,
            self.X, self.knode, self.koff, self.sdf, self.sdf_shape, self.sdf_origin, self.sdf_spacing,
            self.hist, self.bad,
        )
        self.u = [u, u_new, u_prev]
        self.f = [f, self.f[0]]
        self.step_index = n + 1

    def rayleigh_sums(self) -> tuple[float, float]:
        """(du.df, du.M du) over free nodes for the last two states: the lowest-eigenvalue estimate's parts.

        Uses u^n - u^{n-1} with the forces f(u^n) - f(u^{n-1}) evaluated in the last two steps."""
        # after step(): self.u = [u^n, u^{n+1}, u^{n-1}] and self.f = [f(u^n), f(u^{n-1})]
        _rayleigh(self.d, self.u[2], self.u[0], self.f[1], self.f[0], self.mass, self.free, self.ray)
        out = self.ray.to_numpy()
        return float(out[0]), float(out[1])

    def displacement(self) -> np.ndarray:
        """(N, d) mm: the newest nodal parameters u^{n+1}."""
        return self.u[1].to_numpy().astype(np.float64)

    def history(self, start: int, stop: int) -> tuple[np.ndarray, np.ndarray]:
        """max |du| per step [mm] and min J per step for steps start..stop-1."""
        return self.hist.to_numpy()[start:stop].astype(np.float64), self.jmin.to_numpy()[start:stop].astype(np.float64)

    def failure(self) -> tuple[int, int]:
        """(integration point with J <= 0, node with a non-finite value), -1 where none."""
        b = self.bad.to_numpy()
        return int(b[0]) - 1, int(b[1]) - 1
