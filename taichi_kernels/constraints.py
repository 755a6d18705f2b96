"""The constraints of a relaxation step (mixed into :class:`~.solver.TLEDSolver`), on the state the force pass predicted:
the exact essential boundary conditions (the mass-metric projection onto Phi_B u = ubar, system.py) and the
frictionless rigid-skull contact (projected Gauss-Seidel on the approximated positions of the contact points, in
patches; system.contact_schedule), with a retraction's blade as a second rigid body. The order of the passes within a
step is :data:`SCHEDULE`, the same for the one-launch path (:meth:`Constraints._constraints_body`) and the colour
sweep a GPU runs from the host (:meth:`Constraints._constraints_coloured`). Also the force each contact point puts
on the skull or blade (:meth:`Constraints.contact_reactions`)."""

import numpy as np
import taichi as ti

from .layout import COLOURS_PER_LAUNCH, PREFETCH_BLOCK
from .physics import sdf_sample
from .system import CONTACT_LEVELS, CONTACT_MARGIN, CONTACT_PASSES, NORMALS_EVERY, PROJECTION_SWEEPS

# mm: what rounding may add to a contact patch's gap bound (see _contact_patch), generously: only patches within it
# of a pass's threshold look their distances up for nothing
LOOKUP_SLACK = {"f64": 1e-9, "f32": 1e-3}


def constraint_schedule(sweeps: int = PROJECTION_SWEEPS, passes: int = CONTACT_PASSES) -> tuple:
    """The constraint passes of one step, in order: ``("ebc", False)`` (the essential BCs' projection) and
    ``("contact", scan)`` (a contact pass; ``scan``: the step's first, which visits every patch). The EBC
    projection moves contact nodes in the loaded nodes' supports and the contact projection moves them back;
    alternating the two ``sweeps`` times per step lets a loaded block slide along the skull (a single pass leaves
    a slowly decaying fight between them: see the curved-wall test)."""
    return tuple(op for sweep in range(sweeps)
                 for op in (("ebc", False), *(("contact", sweep == 0 and p == 0) for p in range(passes))))


SCHEDULE = constraint_schedule()


class Constraints:
    """The constraints' Taichi functions and the host loop of the colour sweep."""

    @ti.func
    def _constraints_body(self, step, o, ramp):
        """Essential BCs and contact on the predicted state in slot o, in the order of SCHEDULE, and every
        NORMALS_EVERY steps the contact normals at the result."""
        if ti.static(self.on_cpu and not self.serial_contact):
            self._prefetch_cells()
        for op in ti.static(SCHEDULE):
            if ti.static(op[0] == "ebc"):
                self._ebc_body(o, ramp)
            else:
                self._contact_pass(o, ti.static(op[1]), ramp)
        if step % ti.static(NORMALS_EVERY) == 0:
            self._contact_normals(o, ramp)

    def _constraints_coloured(self, step: int, o: int, ramp: float):
        """:meth:`_constraints_body` for the colour sweep: the same passes in the same order, from the host."""
        for kind, scan in SCHEDULE:
            if kind == "ebc":
                self._ebc(o, ramp)
            else:
                for first in range(0, self.n_colours, COLOURS_PER_LAUNCH):
                    self._contact_colours(o, first, scan, ramp)
        if step % NORMALS_EVERY == 0:
            self._normals(o, ramp)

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
        """Contact patch g's projection in state slot o (see the module docstring): its mean gap sum_b w_b gap_b over its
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
                    pen, _out = self._blade_gap(x, ramp, self.kside[b])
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
                        pen, out = self._blade_gap(x, ramp, self.kside[b])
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
    def _blade_gap(self, x, ramp, side):
        """(p, out): how far x [mm] lies inside the blade at load factor ``ramp``, p = r - |x - core(x)| (> 0
        inside; preprocessing/blade.py), and the unit direction out of it there (world axes). ``side`` (+1, -1; 0:
        none): the side of the blade's cut x is on, whose face it meets: the blade moved back by r along side x
        normal (Blade.distance)."""
        d = ti.static(self.d)
        q = ti.Vector([0.0] * d, dt=ti.f64)  # x's offset from its nearest core point, in the blade's frame
        for a in ti.static(range(d)):
            t = ti.cast(0.0, ti.f64)
            if ti.static(a == 0):
                t = side * self.bl_r[0]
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
    def _normals(self, o: ti.i32, ramp: float):
        self._contact_normals(o, ramp)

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

