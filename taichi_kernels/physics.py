"""The physics the step kernels share, as Taichi functions: the neo-Hookean stress (paper eq. 13) and the skull's
distance sample. The scheduling (fields, loops, launches) is taichi_kernels/solver.py and its rooms (layout.py, forces.py, constraints.py); the NumPy twins the tests
compare with are taichi_kernels/neohookean.py and taichi_kernels/reference.py."""
import taichi as ti

JM23_NEWTON = 0.05  # |J - 1| below which j_minus_two_thirds iterates instead of calling pow


@ti.func
def j_minus_two_thirds(J, Jm1):
    """J^(-2/3) (eq. 13's deviatoric factor) from J and Jm1 = J - 1, to rounding.

    Near J = 1 (nearly incompressible tissue: almost every point) by two Newton steps for y = J^(-1/3),
    y <- y (4 - J y^3) / 3, from the cubic Taylor polynomial of (1 + x)^(-1/3): that start is within
    35/243 x^4 < 1e-6 of y for |x| <= JM23_NEWTON, and each step squares the relative error (e <- -2 e^2,
    so < 1e-23 after two), leaving a few ulps of rounding. Elsewhere pow. Why: pow costs about half of the
    neo-Hookean stress per point (docs/performance.md)."""
    r = ti.cast(0.0, float)
    if ti.abs(Jm1) <= JM23_NEWTON:
        y = 1.0 + Jm1 * (-1.0 / 3.0 + Jm1 * (2.0 / 9.0 - 14.0 / 81.0 * Jm1))
        for _ in ti.static(range(2)):
            y = y * (4.0 - J * (y * y * y)) * (1.0 / 3.0)
        r = y * y
    else:
        r = ti.pow(ti.max(J, 1e-12), -2.0 / 3.0)
    return r


@ti.func
def neo_hookean_pk2(H, mu, kappa, d: ti.template()):
    """S = mu J^-2/3 (I - I1/3 C^-1) + kappa J (J - 1) C^-1 (eq. 13) from the displacement gradient H = F - I;
    returns (S, J).

    Written in terms of H so that nothing of order one cancels: C - I = H + H^T + H^T H, J - 1 from the
    minors of H, and I - I1/3 C^-1 = C^-1 dev(C - I). The textbook form loses the strain's digits against
    the identity, which in float32 (~1e-7) is most of the force resolution near equilibrium."""
    E2 = H + H.transpose() + H.transpose() @ H  # C - I = 2 E (Green-Lagrange)
    Jm1 = H.trace()
    if ti.static(d == 2):
        Jm1 += H[0, 0] * H[1, 1] - H[0, 1] * H[1, 0]
    else:
        Jm1 += (H[0, 0] * H[1, 1] - H[0, 1] * H[1, 0] + H[0, 0] * H[2, 2] - H[0, 2] * H[2, 0]
                + H[1, 1] * H[2, 2] - H[1, 2] * H[2, 1] + H.determinant())
    J = 1.0 + Jm1
    Id = ti.Matrix.identity(float, d)
    Cinv = (Id + E2).inverse()
    # plane strain: I1 = tr C + 1 (F33 = 1), so C - I1/3 I = E2 - tr(E2)/3 I in 2D as in 3D
    dev = E2 - E2.trace() / 3.0 * Id
    Jm23 = j_minus_two_thirds(J, Jm1)
    S = mu * Jm23 * (Cinv @ dev) + kappa * J * Jm1 * Cinv
    return S, J


@ti.func
def sdf_sample(d: ti.template(), x, sdfg: ti.template(), shape: ti.template(), origin: ti.template(), spacing: ti.template()):
    """Multilinear interpolation at x [mm] of the skull's distance and of its (central-difference) gradient,
    stored per grid point in ``sdfg`` (n_sdf, 1 + d): (value, gradient). Interpolating the gradient grid,
    rather than differentiating the interpolant, gives a normal field that is continuous across cells, so a
    node sliding along the wall is not projected back and forth between two cells' normals."""
    i0 = ti.Vector([0] * d)
    t = ti.Vector([0.0] * d)
    for a in ti.static(range(d)):
        c = (x[a] - origin[a]) / spacing[a]
        i = ti.cast(ti.floor(c), ti.i32)
        i = ti.min(ti.max(i, 0), shape[a] - 2)
        i0[a] = i
        t[a] = ti.min(ti.max(c - i, 0.0), 1.0)
    r = ti.Vector([0.0] * (d + 1))
    for corner in ti.static(range(2**d)):
        flat = 0
        for a in ti.static(range(d)):
            flat = flat * shape[a] + i0[a] + ((corner >> a) & 1)
        wv = 1.0
        for a in ti.static(range(d)):
            wv *= t[a] if (corner >> a) & 1 else 1.0 - t[a]
        r += wv * sdfg[flat]
    g = ti.Vector([0.0] * d)
    for a in ti.static(range(d)):
        g[a] = r[a + 1]
    return r[0], g
