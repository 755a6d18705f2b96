"""The solver for one dynamic-relaxation model: a small ``@ti.data_oriented`` class that holds the model in Taichi
fields and takes steps. It is built from three rooms, each a mixin with its own module:

* :mod:`.layout` (``Storage``): the Layout, the fields' allocation and the upload of a System;
* :mod:`.forces` (``ForcePass``): stress, force assembly and the damped update;
* :mod:`.constraints` (``Constraints``): the essential BCs, the contact with the skull and a blade;

and this module: the kernels that launch them, the step loop's interface (:meth:`TLEDSolver.advance`) and what it
reports (the step's max change, the Rayleigh sums, the state, forces and failures). The relaxation loop that drives
it is :mod:`.relax`; the NumPy twin of every pass is :mod:`.reference`.

Step = two launches:
  1. ``_forces_update``: the force pass (forces.py) and the damped update of eq. 5.
  2. ``_constraints``: the constraints (constraints.py), then the step's max |u^{n+1} - u^n| and divergence flags.
A coloured model on a GPU runs the constraints as several launches instead, colour after colour
(``Constraints._constraints_coloured``). A fully serial model (small, on the CPU) runs both passes of up to
STEP_BLOCK steps in one launch (``_steps``, :meth:`TLEDSolver.advance`). ``forces_at`` runs the force pass alone on
any state (the Lanczos estimate of lambda_max in relax.py).
The displacement lives in three slots u[0..2] (u^{n-1}, u^n, u^{n+1}) that rotate by index, not by copy (:func:`slots`).
"""

import numpy as np
import taichi as ti

from .constraints import Constraints
from .forces import ForcePass
from .layout import SERIAL_PAIRS, STEP_BLOCK, Storage, plan_layout
from .system import System

NODE_BLOCK = 1024  # nodes per task of the step's closing loop (_change_body)


@ti.pyfunc
def slots(n):
    """(u^{n-1}, u^n, u^{n+1}) slots of the state for step n, in Python and in kernels alike."""
    return (n + 2) % 3, n % 3, (n + 1) % 3


@ti.data_oriented
class TLEDSolver(Storage, ForcePass, Constraints):
    """Taichi fields for one model and the per-step launches. The app drives the loop.

    ``precision`` must match ``ti.init(default_fp=...)``. ``force_chunks``: how the force pass assembles (see
    forces.ForcePass): that many chunks scattering into their own buffers, or 0 for the gather pass; by
    default 1 (serial) for a small model on the CPU, FORCE_CHUNKS for a large one, 0 on a GPU. ``fuse_steps``:
    run blocks of steps in one launch (:meth:`advance`); by default where every loop is serial. ``colour_sweep``:
    sweep the contact points colour by colour, each colour's points in parallel (a model built with
    ``colour_contact=True``); by default on a GPU when the model has colours. Call
    :meth:`close` to free the fields. :meth:`load` puts another model of the same layout (a sweep over
    materials or loads) on the same fields and kernels, with no compilation.
    """

    def __init__(self, system: System, max_steps: int, precision: str = "f64", serial_pairs: int = SERIAL_PAIRS,
                 force_chunks: int | None = None, fuse_steps: bool | None = None, colour_sweep: bool | None = None):
        self.sys = system
        self.on_cpu = on_cpu = ti.lang.impl.current_cfg().arch in (ti.x64, ti.arm64)
        self._options = (str(precision), on_cpu, serial_pairs, force_chunks, fuse_steps, colour_sweep)
        self.precision = str(precision)
        self.max_steps = int(max_steps)
        plan = plan_layout(system, max_steps, *self._options)
        self._allocate(system, plan)
        self._upload(system, plan)

    def warm_up(self):
        """Run each kernel and copy out that the relaxation loop calls once (compiling it, or loading it from Taichi's
        offline cache), then :meth:`reset`: a solve that follows compiles nothing."""
        self.step(0.99, 0.5 * self.sys.dt**2, 0.0)
        self.rayleigh_sums()
        self.history(0, 1)
        self.failure()
        self.displacement()
        self.forces_at(np.zeros((self.sys.n_nodes, self.sys.dim)))  # the Lanczos estimate's force pass
        self.reset()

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
        p, c, _ = slots(self.step_index)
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
            for i, ramp in enumerate(ramps):
                p, c, w = slots(n + i)
                self._forces_update(n + i, p, c, w, (n + i) % 2, alpha, beta)
                if self.colours:
                    self._constraints_coloured(n + i, w, ramp)
                    self._change(n + i, c, w)
                else:
                    self._constraints(n + i, c, w, ramp)
        self.step_index = n + len(ramps)

    @ti.kernel
    def _forces_update(self, step: ti.i32, p: ti.i32, c: ti.i32, o: ti.i32, fs: ti.i32, alpha: float, beta: float):
        self._forces_body(step, p, c, o, fs, alpha, beta)

    @ti.kernel
    def _constraints(self, step: ti.i32, c: ti.i32, o: ti.i32, ramp: float):
        self._constraints_body(step, o, ramp)
        self._change_body(step, c, o)

    @ti.kernel
    def _steps(self, n0: ti.i32, k: ti.i32, alpha: float, beta: float, forces_only: ti.i32):
        """Steps n0 .. n0 + k - 1 of a fully serial model in one launch (see :meth:`advance`), the load factors
        in ``ramps``; ``forces_only``: the force pass alone (:meth:`forces_at`)."""
        ti.loop_config(serialize=True)
        for i in range(k):
            n = n0 + i
            p, c, o = slots(n)
            self._forces_body(n, p, c, o, n % 2, alpha, beta)
            if forces_only == 0:
                self._constraints_body(n, o, self.ramps[i])
                self._change_body(n, c, o)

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
    def _change(self, step: ti.i32, c: ti.i32, o: ti.i32):
        self._change_body(step, c, o)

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
        _, c, _ = slots(n)
        p = slots(n - 1)[1]
        self._rayleigh(p, c, (n - 1) % 2, n % 2)
        out = self.ray.to_numpy()
        return float(out[0]), float(out[1])

    def displacement(self) -> np.ndarray:
        """(N, d) mm: the newest nodal parameters u^{n+1}."""
        return self.u.to_numpy()[self.step_index % 3][: self.sys.n_nodes].astype(np.float64)

    def state_and_forces(self) -> tuple[np.ndarray, np.ndarray]:
        """((N, d) mm, (N, d)): the state u^n the last step evaluated and its internal forces f(u^n)."""
        n = self.step_index - 1
        u = self.u.to_numpy()[slots(n)[1]][: self.sys.n_nodes].astype(np.float64)
        return u, self.forces()

    def forces_at(self, u: np.ndarray) -> np.ndarray:
        """(N, d): the nodal forces f(u) (internal plus body) of an arbitrary state u (N, d) mm, by the step's own force pass.
        Overwrites the state and the step's diagnostics: call :meth:`reset` before stepping again."""
        self.set_state(u, u)
        p, c, o = slots(self.step_index)
        fs = self.step_index % 2
        if self.fused and self.step_index < self.max_steps:  # the kernel the steps use: one fewer to compile
            self._steps(self.step_index, 1, 0.0, 0.0, 1)
        else:
            self._forces_update(min(self.step_index, self.max_steps - 1), p, c, o, fs, 0.0, 0.0)
        return self.f.to_numpy()[fs][: self.sys.n_nodes].astype(np.float64)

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
