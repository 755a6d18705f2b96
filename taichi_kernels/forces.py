"""The force pass of a relaxation step (mixed into :class:`~.solver.TLEDSolver`): per integration point the deformation
gradient F = I + sum_j u_j (x) grad phi_j, the neo-Hookean stress (eq. 13, physics.neo_hookean_pk2) and P = F S; their
contributions w_q P_q grad phi_j assembled into the nodal forces (eq. 3, plus the nodal body force), then the damped
explicit update of eq. 5. Reads the model's fields and the state; writes the forces f, the next state's prediction
and the per-step minimum Jacobian (and a J <= 0 flag)."""

import taichi as ti

from .physics import neo_hookean_pk2


class ForcePass:
    """The force pass's Taichi functions; the kernels that launch them are the solver's."""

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
