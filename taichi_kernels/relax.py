"""The relaxation loop and its one entry point, :func:`solve` (model, settings) -> :class:`Solution`.

:func:`relax` is adaptive dynamic relaxation driven from the host on a :class:`~.solver.TLEDSolver`, with the
termination of eq. 9 and a windowed check of the same estimate over the last half of the run (``Snapshots``,
``dr.window_error``). The damping follows the lower of two lowest-eigenvalue estimates: the last increment's Rayleigh
quotient and the Rayleigh-Ritz values on the kept states (``dr.ritz_lowest``). After termination, the checks a
converged state must pass: the strain sampled at the nodes against the integration points' (:func:`check_strain_sampling`).
:func:`solve` chains them: the System of a model, a solver for it, the relaxation, the checks, and a retraction's
force on its blade. Pure computation: the caller owns Taichi's start, progress reports and files."""
from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from . import relaxation as dr


RAYLEIGH_WINDOW = 4  # lowest-eigenvalue estimates averaged (geometric mean) for the damping
# The windowed check (dr.window_error): windows of this fraction of the steps so far, at least
# MIN_WINDOW steps, on states kept at most MAX_SNAPSHOTS per half run (their spacing doubles as the run grows).
WINDOW_FRACTION = 0.25
MIN_WINDOW = 100
MAX_SNAPSHOTS = 32
RITZ_STATES = 12  # at most this many of them, evenly spaced and ending at the newest, span the Rayleigh-Ritz space
# The window damping (dr.ritz_lowest) is abandoned for the run if, after the load ramp, a check's largest step
# change exceeds the smallest one seen by this factor: light damping lets a constrained model chatter (measured:
# a block between frictionless walls, 1 mm nodes, 2 Gauss points, grew 1e-4 -> 0.05 mm per step), which the
# increment's estimate damps away (tests/test_physics.py's confined compression fails without this guard)
GROWTH_LIMIT = 10.0
# The time step from the largest eigenvalue of M^-1 K (dr.lanczos_largest at the undeformed state) times this
# margin, capped by the point-wise bound of build_system. The margin covers Lanczos' approach from below and the
# stiffening under deformation (measured: the tangent's lambda_max at the converged verify case 1 is 1.0005 x
# the undeformed one); the scheme is stable for lambda_max dt^2 < 2 (1 + alpha) >= 3.33 (fixed_beta_coefficients).
# Measured: the Lanczos value is 0.31-0.33 of the bound (verify case 1 at 3 and 1.2 mm nodes) and 0.27 (3D MNI),
# so the step is ~1.65-1.75x longer. The contact's projected Gauss-Seidel (taichi_kernels/system.py) keeps the contact
# nodes from rattling at this step.
LAMBDA_MARGIN = 1.2
PROBE_MM = 1e-3  # mm, largest nodal displacement of a Lanczos probe: K v by a difference of internal forces
# A converged state whose strain sampled at the nodes exceeds the strain at the integration points by this factor
# (strain_sampling_ratio) is a failure, not a result. Measured at the defaults: 0.99-1.00 (verify cases), 1.07
# (2D demo), 1.10 (3D MNI), 1.01-1.04 (confined blocks); 3.7 for a 3D block at one integration point per node
# (check off) that relaxation stopped on with a 7.5 mm nodal pattern (docs/solver.md)
STRAIN_RATIO_LIMIT = 1.5


class Snapshots:
    """Nodal states and their internal forces kept every ``spacing`` steps over the last half of the run, for
    :func:`dr.window_error` (termination) and :func:`dr.ritz_lowest` (damping)."""

    def __init__(self, base: int, approximate=None):
        self.spacing = base
        self.states = {}
        self.approximate = approximate or (lambda u: u)  # nodal parameters -> what the window error looks at

    def add(self, n: int, u: np.ndarray, f: np.ndarray | None = None):
        while n / 2 / self.spacing > MAX_SNAPSHOTS:  # thin out: keep every other state
            self.spacing *= 2
            self.states = {k: v for k, v in self.states.items() if k % self.spacing == 0}
        if n % self.spacing == 0:
            self.states[n] = (u, f)
        keep = n // 2 - 3 * self.spacing  # the oldest state a window of ~n/4 (rounded up) reaches
        for k in [k for k in self.states if k < keep]:
            del self.states[k]

    def window(self, n: int) -> int:
        """The window [steps] used at step n: ~WINDOW_FRACTION n, at least MIN_WINDOW, a multiple of the spacing."""
        w = max(MIN_WINDOW, int(round(WINDOW_FRACTION * n / self.spacing)) * self.spacing)
        return -(-w // self.spacing) * self.spacing

    def window_error(self, n: int) -> float:
        """dr.window_error at step n over windows of ~WINDOW_FRACTION n steps; inf if the states are missing."""
        w = self.window(n)
        if any(k not in self.states for k in (n, n - w, n - 2 * w)):
            return math.inf
        return dr.window_error(*(self.approximate(self.states[k][0]) for k in (n, n - w, n - 2 * w)))

    def window_lambda(self, n: int, first: int, mass: np.ndarray, free: np.ndarray, lam_max: float) -> float | None:
        """dr.ritz_lowest on the states of the last two windows at step n (~the last half of the run) no older
        than step ``first`` (the end of the load ramp: before it the differences are driven by the load); None
        if fewer than three."""
        w = self.window(n)
        ks = sorted(k for k in self.states if k >= max(first, n - 2 * w) and self.states[k][1] is not None)
        if len(ks) < 3:
            return None
        ks = ks[::-1][:: -(-len(ks) // RITZ_STATES)][::-1]
        return dr.ritz_lowest([self.states[k][0] for k in ks], [self.states[k][1] for k in ks], mass, free, lam_max)


def largest_eigenvalue(solver) -> float:
    """lambda_max [1/s^2] of M^-1 K at the undeformed state, every node free (the essential-BC projection, and
    the contact's for a fixed active set, are mass-metric projections: they only remove directions, so by Cauchy
    interlacing they cannot raise it): dr.lanczos_largest with
    K v = -(f(h v) - f(0)) / h through the solver's own force pass, h scaling the probe to PROBE_MM. Leaves the
    solver reset."""
    sys = solver.sys
    shape = (sys.n_nodes, sys.dim)
    solver.reset()
    f0 = solver.forces_at(np.zeros(shape)).ravel()

    def stiffness_action(v):
        h = PROBE_MM / max(float(np.abs(v).max()), 1e-300)
        return -(solver.forces_at(h * v.reshape(shape)).ravel() - f0) / h

    lam, _ = dr.lanczos_largest(stiffness_action, np.repeat(sys.mass, sys.dim))
    solver.reset()
    return lam


def green_strain_norm(G: np.ndarray) -> np.ndarray:
    """|E|^2 (n,) [1] of the Green-Lagrange strain E = (F^T F - I) / 2, F = I + G, for displacement gradients
    G (n, d, d) [1]: zero for any rigid motion, however large."""
    F = np.eye(G.shape[-1])[None] + G
    E = 0.5 * (np.einsum("nki,nkj->nij", F, F) - np.eye(G.shape[-1])[None])
    return np.einsum("nij,nij->n", E, E)


def _strain_terms(sf, node_sf, weights: np.ndarray, n_nodes: int, nodal: np.ndarray):
    """The two rules' terms of the strain of nodal parameters ``nodal`` (N, d) mm: (V (N,) mm^d the node volumes
    sum_q w_q phi_j(x_q), |E|^2 at the nodes (N,), w_q |E(x_q)|^2 at the points (Q,), the points' row of each
    shape-function pair)."""
    rows = np.repeat(np.arange(sf.n_points), sf.counts())
    V = np.bincount(sf.indices, weights=sf.phi * weights[rows], minlength=n_nodes)
    return V, green_strain_norm(node_sf.gradient(nodal)), weights * green_strain_norm(sf.gradient(nodal)), rows


def strain_sampling_ratio(sf, node_sf, weights: np.ndarray, n_nodes: int, nodal: np.ndarray) -> float:
    """The strain of nodal parameters ``nodal`` (N, d) mm integrated with the nodes as quadrature points over the
    strain integrated with the integration points: sum_j V_j |E(x_j)|^2 / sum_q w_q |E(x_q)|^2, with the node
    volumes V_j = sum_q w_q phi_j(x_q) [mm^d] (they sum to the domain's volume: partition of unity). ``sf``,
    ``node_sf``: the shape functions at the points and at the nodes, with gradients; ``weights`` (Q,) mm^d.

    A displacement smooth on the scale of the node spacing gives about 1 (a linear one exactly 1, both rules
    being exact for it); a pattern of the nodes that the integration points do not strain (a near-zero-energy
    mode of the quadrature, which relaxation neither restores nor sees moving) strains the nodes and raises it.
    1 where the body is unstrained (rms strain under 1e-6)."""
    V, at_node, at_point, _ = _strain_terms(sf, node_sf, weights, n_nodes, nodal)
    at_points, at_nodes = float(np.sum(at_point)), float(np.sum(V * at_node))
    floor = 1e-12 * float(weights.sum())
    if at_points <= floor and at_nodes <= floor:
        return 1.0
    return at_nodes / max(at_points, floor)


def strain_excess_node(sf, node_sf, weights: np.ndarray, n_nodes: int, nodal: np.ndarray) -> int:
    """The node where the strain sampled at the nodes most exceeds the points' (the arguments of
    :func:`strain_sampling_ratio`): argmax_j V_j |E(x_j)|^2 - sum_q w_q phi_j(x_q) |E(x_q)|^2, each point's share
    of the integrated strain handed to its nodes by the shape functions (which sum to one). Why: where a failing
    ratio comes from tells its cause (a pattern spread over the cloud, or a kink at one place)."""
    V, at_node, at_point, rows = _strain_terms(sf, node_sf, weights, n_nodes, nodal)
    share = np.bincount(sf.indices, weights=sf.phi * at_point[rows], minlength=n_nodes)
    return int(np.argmax(V * at_node - share))


class SolveFailed(RuntimeError):
    """The solve diverged or did not converge; ``result`` keeps the diagnostics so far."""

    def __init__(self, message: str, result: "Solution"):
        super().__init__(message)
        self.result = result


@dataclass
class Solution:
    converged: bool
    steps: int
    nodal: np.ndarray  # (N, d) mm, MLS nodal parameters (not the approximated displacement)
    max_change: np.ndarray  # (steps,) mm, max |u^{n+1} - u^n| per step (paper Figure 10)
    estimated_error: np.ndarray  # (steps,) mm, eq. 9
    rho: np.ndarray  # (steps,), convergence-rate estimate used per step
    min_J: np.ndarray  # (steps,), smallest Jacobian over the integration points
    seconds: float  # wall time of the loop
    lambda_min: float  # final lowest-eigenvalue estimate [1/s^2]
    window_error: float = math.nan  # mm, the windowed estimate (dr.window_error) at the last check
    window_damping: bool = True  # False where the run fell back to the increment's estimate (GROWTH_LIMIT)
    dt: float = math.nan  # s, the (fictitious) time step the run used
    lambda_max: float = math.nan  # 1/s^2, the largest-eigenvalue bound the time step was set for
    strain_ratio: float = math.nan  # strain_sampling_ratio of the final state (set by check_strain_sampling)
    # (d,) Pa mm^(d-1): a retraction's force of the brain on its blade at equilibrium (blade_force); None: no blade
    blade_force: np.ndarray | None = None


class Damping:
    """The adaptive damping of the relaxation: lambda_min [1/s^2] from the increment's Rayleigh quotient (the
    paper's adaptive DR, :meth:`adapt`) and from the Ritz values of the states kept over a window of the run
    (:meth:`check`), the lower of the two setting (alpha, beta); ``rho`` is eq. 9's convergence rate."""

    def __init__(self, dt: float, lam_max: float):
        self.dt, self.lam_max = dt, lam_max  # s, 1/s^2
        self.lam_inc = self.lam_min = 1e-4 * lam_max
        self.lam_win = math.inf
        self.window = True  # damping from the window's estimate, until a chatter is seen (GROWTH_LIMIT)
        self.floor = math.inf  # the smallest check's largest step change after the ramp [mm]
        self.recent = []  # the last lowest-eigenvalue estimates
        self.alpha, self.beta = dr.fixed_beta_coefficients(self.lam_min, dt)
        self.rho = dr.convergence_rate(self.alpha, self.beta, self.lam_min)

    def adapt(self, rayleigh_sums) -> None:
        """After a step: the increment's estimate from ``rayleigh_sums`` (du.df, du.M du), then (alpha, beta)."""
        lam = dr.rayleigh_lowest(*rayleigh_sums, self.lam_max)
        if lam is None:
            return
        # the geometric mean of the last RAYLEIGH_WINDOW estimates: near equilibrium with contact, single
        # estimates cycle by ~2x (period 4 here), and each change of the damping kicks the solution
        self.recent = (self.recent + [lam])[-RAYLEIGH_WINDOW:]
        self.lam_inc = float(np.exp(np.mean(np.log(self.recent))))
        self.lam_min = min(self.lam_inc, self.lam_win)
        self.alpha, self.beta = dr.fixed_beta_coefficients(self.lam_min, self.dt)
        # eq. 9's rho for the mode that dominates the step's change (under-damped once the damping follows the
        # window estimate: dr.increment_rate)
        self.rho = dr.increment_rate(self.alpha, self.beta, self.lam_inc)

    def check(self, n: int, mc: np.ndarray, snaps: "Snapshots", ramp_steps: int, check_every: int, mass, free) -> None:
        """At a check (step ``n``, the steps' max changes ``mc`` [mm] since the last): the window's estimate from
        the kept states, unless the run chatters (a step change GROWTH_LIMIT over the smallest check's)."""
        if n - check_every >= ramp_steps and len(mc):
            self.floor = min(self.floor, float(mc.max()))
            if float(mc.max()) > GROWTH_LIMIT * self.floor:
                self.window, self.lam_win = False, math.inf
        lam = snaps.window_lambda(n, ramp_steps, mass, free, self.lam_max) if self.window else None
        if lam is not None:  # damp the slowest mode, not the fast ones the last increment sees (dr.ritz_lowest)
            self.lam_win = lam


class Termination:
    """The stop: eq. 9's estimate below ``tolerance`` [mm] for ``consecutive`` steps after the ramp, and then the
    windowed estimate over the last half of the run (``dr.window_error``) below it too."""

    def __init__(self, tolerance: float, consecutive: int, ramp_steps: int):
        self.tolerance, self.consecutive, self.ramp_steps = tolerance, consecutive, ramp_steps
        self.run = 0  # consecutive steps below tolerance
        self.werr = math.nan  # mm, the windowed estimate at the last check that needed it
        self.converged = False

    def count(self, first_step: int, est: np.ndarray) -> None:
        """The steps ``first_step``.. with eq. 9's estimates ``est`` [mm]."""
        for k in range(len(est)):
            self.run = self.run + 1 if (first_step + k >= self.ramp_steps and est[k] < self.tolerance) else 0

    def decide(self, n: int, snaps: "Snapshots") -> bool:
        """At a check (step ``n``): once eq. 9 holds, whether the state still creeps over the last half of the run."""
        if self.run >= self.consecutive:
            self.werr = snaps.window_error(n)
            self.converged = self.werr < self.tolerance
        return self.converged


def relax(
    solver,
    tolerance: float,
    consecutive: int,
    max_steps: int,
    ramp_steps: int = 200,
    adapt_every: int = 10,
    check_every: int = 25,
    progress=None,
    points=None,
    estimate_lambda_max: bool = True,
    u0: np.ndarray | None = None,
) -> Solution:
    """Run dynamic relaxation until the estimated error stays below ``tolerance`` [mm] for
    ``consecutive`` steps after the load ramp (eq. 9) and the windowed estimate over the last half of the
    run (``dr.window_error``, checked every ``check_every`` steps) is below it too, or fail.

    ``progress(step, max_change, estimated_error, window_error)`` is called every ``check_every`` steps with
    the new history slices and the last windowed estimate [mm] (NaN until eq. 9 first holds), for progress
    bars and live recordings. ``points`` (Q, d) mm, the integration points, lets a J <= 0 failure name its
    position. ``estimate_lambda_max``: the time step from the estimated largest eigenvalue
    (:func:`largest_eigenvalue` x LAMBDA_MARGIN, capped by the system's bound), else from the bound alone.
    ``u0`` (N, d) mm: the nodal parameters to start from (a stage: the last stage's equilibrium), else rest.
    Raises :class:`SolveFailed`.
    """
    sys = solver.sys
    t0 = time.perf_counter()  # the estimate counts as part of the solve
    dt, lam_max = sys.dt, sys.lam_max
    if estimate_lambda_max:
        # sys.dt = 2 / (safety sqrt(sys.lam_max)): the same safety on the smaller lambda_max
        lam_max = min(lam_max, LAMBDA_MARGIN * largest_eigenvalue(solver))
        dt = sys.dt * math.sqrt(sys.lam_max / lam_max)
    damping = Damping(dt, lam_max)
    stop = Termination(tolerance, consecutive, ramp_steps)
    rhos = np.zeros(max_steps)  # eq. 9's rho used per step
    done = 0  # steps already reported
    n = 0
    solver.reset(u0)
    # the windowed check on the approximated displacement at the nodes: with the light damping of the slowest
    # mode the MLS parameters can keep drifting along directions that hardly change it (3D MNI: a windowed
    # estimate of 0.14 mm on the parameters where the approximated displacement is 0.007 mm from converged)
    snaps = Snapshots(check_every, sys.approximate)

    def snapshot(steps):
        mc, jm = solver.history(0, steps)
        return Solution(
            stop.converged, steps, solver.displacement(), mc, dr.estimated_error(mc, rhos[:steps]), rhos[:steps].copy(),
            jm, time.perf_counter() - t0, damping.lam_min, stop.werr, damping.window, dt, lam_max,
        )

    while n < max_steps:
        # the steps up to the next adaptation or check, in one call (a fully serial model runs them in one launch)
        k = min(adapt_every - n % adapt_every, check_every - n % check_every, max_steps - n)
        solver.advance(damping.alpha, damping.beta, [dr.load_ramp(n + i, ramp_steps) for i in range(k)])
        rhos[n:n + k] = damping.rho
        n += k
        if n % adapt_every == 0 and n >= 2:
            damping.adapt(solver.rayleigh_sums())
        if n % check_every == 0 or n == max_steps:
            mc, jm = solver.history(done, n)
            est = dr.estimated_error(mc, rhos[done:n])
            _check_finite(solver, mc, est, done, n, points, progress, stop.werr, snapshot)
            stop.count(done, est)
            snaps.add(n, *solver.state_and_forces())
            damping.check(n, mc, snaps, ramp_steps, check_every, sys.mass, sys.free)
            stop.decide(n, snaps)
            if progress is not None:
                progress(done, mc, est, stop.werr)
            done = n
            if stop.converged:
                break
    res = snapshot(n)
    if not stop.converged:
        raise SolveFailed(f"did not converge within max_steps = {max_steps}: "
                          + _why_not(res.estimated_error[-1], stop.werr, stop.run, consecutive, tolerance), res)
    return res


def _check_finite(solver, mc, est, done, n, points, progress, werr, snapshot) -> None:
    """SolveFailed (diverged) if a step of ``done``..``n`` made J <= 0 at an integration point or a displacement
    non-finite, naming the first and where it is; the diagnostics so far reach ``progress`` first."""
    bad_q, bad_node = solver.failure()
    if bad_q < 0 and bad_node < 0 and np.all(np.isfinite(mc)):
        return
    if progress is not None:  # the diagnostics up to the failure reach the recording
        progress(done, mc, est, werr)
    res = snapshot(n)
    if bad_q >= 0:
        x = np.round(points[bad_q], 2).tolist() if points is not None else "unknown"
        raise SolveFailed(f"diverged: J <= 0 at integration point {bad_q} (x = {x} mm) by step {n}", res)
    x = np.round(solver.sys.X[max(bad_node, 0)], 2).tolist()
    raise SolveFailed(f"diverged: non-finite displacement at node {bad_node} (x = {x} mm) by step {n}", res)


def _why_not(est: float, werr: float, run: int, consecutive: int, tolerance: float) -> str:
    """Which of the two termination tests held the run back, with its number and the tolerance [mm]."""
    if run >= consecutive and math.isfinite(werr):
        return (f"the windowed estimate {werr:.3g} mm > tolerance {tolerance} mm (eq. 9's estimate {est:.3g} mm held "
                f"for the last {consecutive} steps, but the state still creeps over the last half of the run)")
    if run >= consecutive:
        return (f"eq. 9's estimate {est:.3g} mm held for the last {consecutive} steps, but the run is too short for the "
                f"windowed check (two windows of a quarter of the run, at least {MIN_WINDOW} steps each)")
    if est < tolerance:
        return (f"eq. 9's estimated error {est:.3g} mm was below the tolerance {tolerance} mm for only the last {run} "
                f"of the consecutive = {consecutive} steps it needs")
    return f"eq. 9's estimated error {est:.3g} mm > tolerance {tolerance} mm"


def check_strain_sampling(run: Solution, model) -> Solution:
    """Set ``run.strain_ratio`` (:func:`strain_sampling_ratio` of the final state of ``model``, a preprocessing
    Model) and raise :class:`SolveFailed` (not converged) if it exceeds STRAIN_RATIO_LIMIT: the termination
    tests watch the state change, and a mode that the quadrature does not strain neither changes nor resists."""
    run.strain_ratio = strain_sampling_ratio(model.sf, model.node_sf, model.weights, model.n_nodes, run.nodal)
    if run.strain_ratio > STRAIN_RATIO_LIMIT:
        run.converged = False
        j = strain_excess_node(model.sf, model.node_sf, model.weights, model.n_nodes, run.nodal)
        where = "a loaded" if model.loading.loaded[j] else "a contact" if model.loading.contact[j] else "a"
        raise SolveFailed(
            f"spurious mode: at step {run.steps} the strain sampled at the nodes is {run.strain_ratio:.2f} times the "
            f"strain at the integration points (a smooth displacement gives about 1, the limit is {STRAIN_RATIO_LIMIT}), "
            f"most at {where} node at x = {np.round(model.nodes[j], 2).tolist()} mm: the quadrature leaves a nodal "
            "pattern unstrained (use a smaller [discretisation] cell_size or a larger gauss_per_cell), or the state "
            "kinks there (where loaded and contact nodes meet: check the loading and its match_distance)", run)
    return run


@dataclass(frozen=True)
class SolveSettings:
    """How :func:`solve` runs a model: the case file's ``[solver]`` values (docs/case-file.md; app/case.py checks
    them) and where the run is."""

    tolerance: float = 0.01  # mm, eq. 9's estimated error at termination
    consecutive: int = 50  # steps the estimate must stay below the tolerance
    max_steps: int = 20000  # steps at most (the solver's history is this long)
    ramp_steps: int = 200  # steps of the load ramp (dr.load_ramp)
    precision: str = "f64"  # "f64" or "f32": as ti.init(default_fp=...)
    estimate_lambda_max: bool = True  # the time step from Lanczos' lambda_max (relax), else the System's bound alone
    colour_contact: bool = False  # build the contact colours (a GPU's colour sweep, system.contact_colours)


def new_solver(system, max_steps: int, precision: str):
    """A fresh TLEDSolver (:func:`solve`'s default): a caller that solves many models of one layout passes a pool
    that reuses one (app/run.py: solver_for)."""
    from .solver import TLEDSolver

    return TLEDSolver(system, max_steps, precision)


def solve(model, settings: SolveSettings, u0: np.ndarray | None = None, progress=None, solver_for=new_solver,
          system=None) -> Solution:
    """The equilibrium of ``model`` (a preprocessing Model) under its loading: its System (system.build_system, or
    ``system`` when the caller has built it), a solver (``solver_for(system, max_steps, precision)``), the relaxation
    from nodal parameters ``u0`` (N, d) mm or rest (:func:`relax`), the strain check, and with a blade its force
    (:func:`blade_force`). ``progress(solver, first_step, max_change, estimated_error, window_error)`` every check.
    Raises :class:`SolveFailed`."""
    from .system import build_system

    if system is None:
        system = build_system(model, colour_contact=settings.colour_contact)
    solver = solver_for(system, settings.max_steps, settings.precision)
    report = None if progress is None else (lambda *a: progress(solver, *a))
    run = relax(solver, settings.tolerance, settings.consecutive, settings.max_steps, ramp_length(system, settings.ramp_steps),
                progress=report, points=model.points, estimate_lambda_max=settings.estimate_lambda_max, u0=u0)
    check_strain_sampling(run, model)
    if system.blade is not None:
        run.blade_force = blade_force(solver, system)
    return run


def ramp_length(system, ramp_steps: int) -> int:
    """The steps of the load ramp (dr.load_ramp) for ``system``: ``ramp_steps`` for a load from rest; from a
    displacement in force (a later stage, a warm update: System.ubar0), ``ramp_steps`` times the largest change of
    the enforced displacement over the largest enforced displacement, so that the load moves at most as fast per step
    as a load from rest does (a craniotomy 10 % deeper ramps over a tenth of the steps; a stage that keeps its
    loading, none). A blade's path is ramped in full: it starts from rest."""
    ubar, ubar0 = np.asarray(system.ubar), np.asarray(system.ubar0)
    if system.blade is not None or not ubar0.any():
        return int(ramp_steps)
    peak = max(float(np.abs(ubar).max(initial=0.0)), float(np.abs(ubar0).max(initial=0.0)))
    change = float(np.abs(ubar - ubar0).max(initial=0.0))
    return int(math.ceil(ramp_steps * min(change / peak, 1.0))) if peak > 0 else 0


def blade_force(solver, system) -> np.ndarray:
    """(d,) Pa mm^(d-1): the force of the brain on the blade at the solver's last step, the contact reactions
    (Constraints.contact_reactions) of the patches the blade holds (reference.blade_patches)."""
    from . import reference

    held, _ = reference.blade_patches(system, solver.displacement(), 1.0)
    patch = np.repeat(np.arange(len(held)), np.diff(system.gptr))
    return solver.contact_reactions()[held[patch]].sum(axis=0)
