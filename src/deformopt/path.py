"""Minimum time along a fixed path, on a grid of the path coordinate (method.md §9).

A geometric path ``p(s)``, ``s in [0, S]``, is data: the natural C2 cubic spline through the
user's waypoints (task or joint space), in chord-length parametrisation.  Its geometry is only
needed at the points ``s_0 < ... < s_N`` of a uniform grid, so the cost of the problem depends
on ``N`` and not on the number of waypoints.

The problem (Verscheure et al. 2009; the path-velocity form of Bobrow, Pfeiffer and Johanni):
the squared path speed ``b = sd^2`` at the grid points is the unknown; on each interval the
path acceleration ``a_k = (b_{k+1} - b_k) / (2 ds)`` is constant, so ``b`` is linear in ``s``
and the interval lasts ``2 ds / (sqrt(b_k) + sqrt(b_{k+1}))`` (exact for that motion).  Along
the path ``qd = q'(s) sd`` and ``qdd = q'(s) a + q''(s) b``, so the joint torque is

    tau = m(s) a + c(s) b + d(s) sqrt(b) + g(s)

with ``m``, ``c``, ``g`` from the rigid body and ``d`` from friction linear in speed
(viscous; Coulomb friction is constant for ``sd > 0`` and goes into ``g``).  Every limit is a
row ``lo <= A a + C b + D sqrt(b) + G <= hi`` at the grid points:

* box torque limits: ``A = m``, ``C = c``, ``D = d``;
* the SCARA's speed-dependent limit ``max(-peak, -stall - slope qd) <= tau <= min(peak,
  stall - slope qd)`` is the box ``|tau| <= peak`` and the row ``|tau + slope q' sqrt(b)| <=
  stall``: the joint speed enters through ``sqrt(b)``, exactly, without approximation;
* joint acceleration limits: ``A = q'``, ``C = q''``;
* joint speed limits are bounds ``b_k <= min_i (qd_max_i / |q'_i(s_k)|)^2``.

Each row is imposed at **both ends** of every interval, with that interval's acceleration
(TOPP-RA's "interpolation" discretisation): at every grid point the limits hold with the
acceleration before and the one after it.  That is the proof at the grid points, and it is
checked again after the solve with the robot's own inverse dynamics and torque limits.  Between
grid points the torque is not linear in ``s``: the motion is evaluated at every controller
sample and at three points inside every grid interval, each checked against the limits, and
where a point exceeds a limit the exceeded side of its interval's rows is tightened by twice
the excess and the problem solved again (warm), until every point holds.

Without friction linear in speed and with box limits, ``D = 0``: the rows are linear in ``b``
and the objective ``sum 2 ds / (sqrt(b_k) + sqrt(b_{k+1}))`` is convex, so IPOPT's local
minimum is the global one.  With ``D != 0`` (viscous friction, speed-dependent limits) one side
of each such row is concave in ``b``; IPOPT still solves it (the answers match the collocation
route and the published SCARA time), but only a local optimum is claimed.

The NLP depends only on the grid size and the number of row kinds: the path enters as
parameters and bounds, so it is built once per process and reused for every path.
"""

from __future__ import annotations

import dataclasses
import enum
import logging
import time
from dataclasses import dataclass, field

import casadi as ca
import numpy as np
from scipy.interpolate import CubicSpline

from ._validate import finite_array
from .collocation import Constraints, Status, TrajectoryResult, TrajectorySample, hermite_interval_bounds, joint_map
from .errors import InputError, SingularityError

__all__ = [
    "PathSpace",
    "GeometricPath",
    "PathSettings",
    "LimitCheck",
    "PathResult",
    "time_optimal",
]

log = logging.getLogger(__name__)


class PathSpace(enum.Enum):
    """Where the waypoints live."""

    TASK = "task"  # task poses x (m[, rad]); the joints follow through the IK
    JOINT = "joint"  # joint angles q (rad)


@dataclass(frozen=True, eq=False)
class GeometricPath:
    """The natural C2 cubic spline through waypoints, in chord-length parametrisation.

    Attributes
    ----------
    space : PathSpace
    waypoints : (K, dim) array
        Task poses (m[, rad]) or joint angles (rad).
    knots : (K,) array
        The path coordinate of each waypoint: cumulative chord length (task units or rad).
    spline : scipy.interpolate.CubicSpline
        ``p(s)``; ``spline(s, 1)`` and ``spline(s, 2)`` are ``p'`` and ``p''``.
    """

    space: PathSpace
    waypoints: np.ndarray
    knots: np.ndarray
    spline: CubicSpline = field(repr=False)

    @classmethod
    def through(cls, waypoints, space="task") -> "GeometricPath":
        """The path through ``waypoints`` ((K, dim), K >= 2, consecutive ones distinct)."""
        sp = PathSpace(space) if not isinstance(space, PathSpace) else space
        wp = finite_array("waypoints", waypoints)
        if wp.ndim != 2 or wp.shape[0] < 2:
            raise InputError(f"waypoints must have shape (K, dim) with K >= 2, got {wp.shape}")
        seg = np.linalg.norm(np.diff(wp, axis=0), axis=1)
        if np.any(seg <= 1e-9):
            i = int(np.argmax(seg <= 1e-9))
            raise InputError(f"waypoints {i} and {i + 1} coincide; remove repeated waypoints")
        knots = np.concatenate([[0.0], np.cumsum(seg)])
        return cls(sp, wp.copy(), knots, CubicSpline(knots, wp, axis=0, bc_type="natural"))

    @property
    def length(self) -> float:
        """``S``, the end of the path coordinate."""
        return float(self.knots[-1])

    def evaluate(self, s) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``p, p', p''`` at path coordinates ``s`` (M,): each (M, dim)."""
        s = np.asarray(s, float)
        return self.spline(s), self.spline(s, 1), self.spline(s, 2)

    def joint(self, robot, s) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Joint geometry ``q(s), q'(s), q''(s)`` (M, dof) of the path for ``robot``.

        Raises
        ------
        UnreachableError
            A point of a task path outside the workspace or the joint limits (a joint path
            outside the joint limits).
        SingularityError
            A point within ``Constraints().singularity_margin`` of an elbow singularity.
        """
        p, dp, ddp = self.evaluate(s)
        if p.shape[1] != robot.dof:
            raise InputError(f"{self.space.value}-space waypoints of robot {robot.name!r} need {robot.dof} columns, got {p.shape[1]}")
        if self.space is PathSpace.JOINT:
            q, dq, ddq = p, dp, ddp
            lo, hi = robot.limits.q_min, robot.limits.q_max
            bad = (q < lo) | (q > hi)
            if bad.any():
                i, j = np.argwhere(bad)[0]
                raise InputError(f"the joint path leaves joint {j + 1}'s range [{lo[j]}, {hi[j]}] rad at s = {np.ravel(s)[i]:.4g} "
                                 f"(q = {q[i, j]:.4f} rad); move the waypoints inside")
        else:
            q = robot.inverse_kinematics(p)
        margin = Constraints().singularity_margin
        el = robot.kinematics.elbow * q[:, 1]
        if np.any(el < margin) or np.any(el > np.pi - margin):
            i = int(np.argmax((el < margin) | (el > np.pi - margin)))
            raise SingularityError(f"the path passes within {margin} rad of an elbow singularity at s = {np.ravel(s)[i]:.4g} "
                                   f"(q2 = {q[i, 1]:.4f} rad); move the waypoints away from the stretched or folded arm")
        if self.space is PathSpace.TASK:
            dq = robot.inverse_velocity(q, dp)
            ddq = robot.inverse_acceleration(q, dq, ddp)
        return q, dq, ddq

    def task(self, robot, s) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Task geometry ``x(s), x'(s), x''(s)`` (M, dim)."""
        if self.space is PathSpace.TASK:
            return self.evaluate(s)
        q, dq, ddq = self.evaluate(s)
        return robot.joint_to_task(q, dq, ddq)


@dataclass(frozen=True)
class PathSettings:
    """Numerics of :func:`time_optimal`.

    Attributes
    ----------
    grid : int
        Intervals ``N`` of the uniform grid of the path coordinate (``N + 1`` points).  The
        duration converges as ``N`` grows (first order in the grid step near switches); it does
        not depend on the number of waypoints.
    rate_hz : float
        Controller rate: the returned trajectory is sampled at ``1 / rate_hz`` (and at its end).
    limit_tol : float
        Relative tolerance of the limit checks at the grid points and the samples (of each
        limit's magnitude: peak torque, speed limit, acceleration limit).
    refine_rounds : int
        At most this many re-solves with tightened rows when samples exceed a limit.
    tol : float
        IPOPT's tolerance.
    max_iter : int
    max_wall_time : float, s
    print_level : int
        IPOPT's print level (0 silent).
    """

    grid: int = 1000
    rate_hz: float = 1000.0
    limit_tol: float = 1e-6
    refine_rounds: int = 8
    tol: float = 1e-9
    max_iter: int = 500
    max_wall_time: float = 60.0
    print_level: int = 0

    def __post_init__(self):
        if int(self.grid) != self.grid or self.grid < 2:
            raise InputError(f"PathSettings.grid (intervals of the path grid) must be an integer >= 2, got {self.grid!r}")
        if not (np.isfinite(self.rate_hz) and self.rate_hz > 0):
            raise InputError(f"PathSettings.rate_hz must be a positive number of Hz, got {self.rate_hz!r}")
        if not (0 < self.limit_tol < 0.01):
            raise InputError(f"PathSettings.limit_tol must be in (0, 0.01), got {self.limit_tol!r}")
        if int(self.refine_rounds) != self.refine_rounds or self.refine_rounds < 0:
            raise InputError(f"PathSettings.refine_rounds must be a non-negative integer, got {self.refine_rounds!r}")

    def ipopt_options(self, warm: bool) -> dict:
        """casadi ``nlpsol`` options of the first solve, or of a re-solve after tightening (``warm``)."""
        opts = {
            "ipopt.tol": self.tol,
            "ipopt.max_iter": int(self.max_iter),
            "ipopt.max_wall_time": float(self.max_wall_time),
            "ipopt.print_level": int(self.print_level),
            "ipopt.sb": "yes",
            "ipopt.mu_strategy": "adaptive",
            "print_time": False,
            "error_on_fail": False,
            "calc_lam_p": False,
            # No relaxation of the bounds: b >= 0 holds strictly at every iterate (sqrt(b) is evaluated).
            "ipopt.bound_relax_factor": 0.0,
        }
        if warm:
            # A re-solve after tightening a few rows: the previous primal-dual point is near optimal.
            # Measured (grid 1000): mu_init 1e-9 needs 5-6 iterations per re-solve on the thesis
            # circle and the planar arm's path, 1e-7 needs 8-12 and 1e-6 up to 18.
            opts.update({"ipopt.warm_start_init_point": "yes", "ipopt.mu_init": 1e-9, "ipopt.mu_strategy": "monotone",
                         "ipopt.warm_start_bound_push": 1e-9, "ipopt.warm_start_mult_bound_push": 1e-9,
                         "ipopt.warm_start_slack_bound_push": 1e-9})
        return opts


@dataclass(frozen=True)
class LimitCheck:
    """The largest excess over each limit, relative to its magnitude (negative: inside).

    Attributes
    ----------
    torque, speed, acceleration : float
        ``max (tau - hi, lo - tau) / magnitude`` over joints and points (the torque limits with
        the reserve), ``max (|qd| - qd_max) / qd_max`` (when speed limits apply, else ``-inf``),
        ``max (|qdd| - qdd_max) / qdd_max`` (when acceleration limits apply, else ``-inf``).
    points : int
        How many points were checked.
    """

    torque: float
    speed: float
    acceleration: float
    points: int

    def ok(self, tol: float) -> bool:
        """Every excess at most ``tol``."""
        return max(self.torque, self.speed, self.acceleration) <= tol


@dataclass(frozen=True, eq=False)
class PathResult:
    """A minimum-time motion along a path.

    Attributes
    ----------
    status : Status
        ``CONVERGED`` only when IPOPT converged **and** every limit holds at every checked
        point (within ``PathSettings.limit_tol``); else the IPOPT status, or ``SOLVER_ERROR``
        when points still exceed a limit after the refinement rounds.
    trajectory : TrajectoryResult or None
        Sampled at the controller rate (``None`` when no speed profile exists, e.g. an
        infeasible start speed).  Its ``tau`` is the robot's inverse dynamics at the samples.
    duration : float, s
    s, sd : (N+1,) arrays
        Grid of the path coordinate and the path speed there (units/s).
    sdd : (N,) array
        Path acceleration on each interval (units/s^2).
    t : (N+1,) array, s
        Time at each grid point.
    grid_check, sample_check, inner_check : LimitCheck
        The limits at the grid points (with the acceleration before and after each), at the
        controller samples, and at three interior points of every grid interval.
    iterations : int
        IPOPT iterations over all solves.
    rounds : int
        Re-solves with tightened rows.
    solve_time, wall_time : float, s
        IPOPT's wall time; the whole call's.
    message : str
    robot, path
        What was planned (for :meth:`evaluate`).
    torque_reserve : float
    """

    status: Status
    trajectory: TrajectoryResult | None
    duration: float
    s: np.ndarray
    sd: np.ndarray
    sdd: np.ndarray
    t: np.ndarray
    grid_check: LimitCheck
    sample_check: LimitCheck
    inner_check: LimitCheck
    iterations: int
    rounds: int
    solve_time: float
    wall_time: float
    message: str = ""
    robot: object = field(default=None, repr=False)
    path: GeometricPath | None = field(default=None, repr=False)
    torque_reserve: float = 0.0

    @property
    def ok(self) -> bool:
        return self.status.ok

    def evaluate(self, t) -> TrajectorySample:
        """The planned motion itself (not an interpolant of samples) at times ``t`` (s, within
        ``[0, duration]``): constant path acceleration on each grid interval, the path's exact
        geometry, ``tau`` the robot's inverse dynamics."""
        if not np.isfinite(self.duration):
            raise InputError(f"this plan has no motion ({self.message})")
        ts = np.atleast_1d(finite_array("t", t)).ravel()
        if ts.size and (ts.min() < 0 or ts.max() > self.duration * (1 + 1e-12)):
            raise InputError(f"times must lie in [0, {self.duration}] s, got [{ts.min()}, {ts.max()}]")
        state = _Profile(self.s, self.sd, self.sdd, self.t).at_times(ts)
        q, qd, qdd, tau = _joint_state(self.robot, self.path, state)
        x, xd, xdd = _task_state(self.robot, self.path, state)
        return TrajectorySample(t=ts, x=x, xd=xd, xdd=xdd, q=q, qd=qd, qdd=qdd, tau=tau)

    def _trajectory(self, ts) -> TrajectoryResult:
        """The :class:`TrajectoryResult` of the samples ``ts``."""
        m = self.evaluate(ts)
        bounds = hermite_interval_bounds(ts, m.x, m.xd)
        q_range = np.stack([np.minimum(m.q[:-1], m.q[1:]), np.maximum(m.q[:-1], m.q[1:])], axis=-1)
        return TrajectoryResult(
            status=self.status, duration=self.duration, cost=self.duration, cost_name="time_along_path", t=ts, x=m.x, xd=m.xd,
            xdd=m.xdd, q=m.q, qd=m.qd, qdd=m.qdd, tau=m.tau, iterations=self.iterations, solve_time=self.solve_time,
            start=m.x[0].copy(), goal=m.x[-1].copy(), start_vel=m.xd[0].copy(), goal_vel=m.xd[-1].copy(),
            xd_bound=bounds.xd_norm, xdd_bound=bounds.xdd_norm, xd_bound_axis=bounds.xd_axis, xdd_bound_axis=bounds.xdd_axis,
            q_range=q_range, robot_name=self.robot.name, message=self.message, torque_reserve=self.torque_reserve,
            joint_map=joint_map(self.robot),
        )


# --------------------------------------------------------------------------------------------
# the NLP (built once per grid size and row count)
# --------------------------------------------------------------------------------------------
class _GridNLP:
    """``min sum 2 ds / (sqrt(b_k) + sqrt(b_{k+1}))`` s.t. ``lbg <= A a + C b + D sqrt(b) <= ubg``
    at both ends of each interval.  Variables: the interior ``b_1 .. b_{N-1}``; parameters: the
    end values ``b_0``, ``b_N``, the step and the row coefficients (N+1, R) each."""

    def __init__(self, N: int, R: int, settings: PathSettings):
        n = N + 1
        b = ca.MX.sym("b", N - 1)
        P = ca.MX.sym("p", 3 + 3 * n * R)
        b0, bN, ds = P[0], P[1], P[2]
        A, C, D = (ca.reshape(P[3 + i * n * R:3 + (i + 1) * n * R], n, R) for i in range(3))
        bf = ca.vertcat(b0, b, bN)
        sb = ca.sqrt(bf)
        a = ca.repmat((bf[1:] - bf[:-1]) / (2 * ds), 1, R)
        rows = []
        for j in (slice(0, N), slice(1, n)):  # the left and the right end of every interval
            rows.append(ca.vec(A[j, :] * a + C[j, :] * ca.repmat(bf[j], 1, R) + D[j, :] * ca.repmat(sb[j], 1, R)))
        nlp = {"x": b, "p": P, "f": ca.sum1(2 * ds / (sb[:-1] + sb[1:])), "g": ca.vertcat(*rows)}
        self.N, self.R = N, R
        self.cold = ca.nlpsol(f"path_time_{N}_{R}", "ipopt", nlp, settings.ipopt_options(False))
        fns = {k: self.cold.get_function(f) for k, f in (("hess_lag", "nlp_hess_l"), ("jac_g", "nlp_jac_g"), ("grad_f", "nlp_grad_f"))}
        self.warm = ca.nlpsol(f"path_time_{N}_{R}_warm", "ipopt", nlp, {**settings.ipopt_options(True), **fns})


_NLPS: dict = {}


def _nlp(N: int, R: int, settings: PathSettings) -> _GridNLP:
    key = (N, R, settings.tol, settings.max_iter, settings.max_wall_time, settings.print_level)  # what the solvers depend on
    if key not in _NLPS:
        t0 = time.perf_counter()
        _NLPS[key] = _GridNLP(N, R, settings)
        log.debug("built the path NLP (N = %d, %d rows per point) in %.2f s", N, R, time.perf_counter() - t0)
    return _NLPS[key]


# --------------------------------------------------------------------------------------------
# the rows of the limits along the path
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class _Rows:
    """Row coefficients at points (M, R) and their bounds; ``joint[r]`` the joint of row kind r."""

    A: np.ndarray
    C: np.ndarray
    D: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    bmax: np.ndarray  # (M,) squared path speed allowed by the joint speed limits
    joint: np.ndarray  # (R,)
    torque: np.ndarray  # (R,) bool: a torque row (else an acceleration row)
    mag: np.ndarray  # (R,) the magnitude of the row's limit (peak torque or qdd_max)


def _torque_coefficients(robot, q, dq, ddq):
    """``m, c, d, g`` (M, dof) of ``tau = m a + c v^2 + d v + g`` along the path (``v = sd > 0``).

    Computed from the robot's own inverse dynamics: ``tau`` is affine in ``qdd`` (gives ``m``)
    and, for friction at most linear in speed beside Coulomb's, a quadratic in ``v`` (three
    evaluations give it; a fourth checks it)."""
    Z = np.zeros_like(q)
    ID = robot.inverse_dynamics
    m = ID(q, Z, dq) - ID(q, Z, Z)
    H = [ID(q, v * dq, v * v * ddq) for v in (1.0, 2.0, 3.0)]
    c = (H[2] - 2 * H[1] + H[0]) / 2
    d = H[1] - H[0] - 3 * c
    g = H[0] - d - c
    v = 0.5
    probe = ID(q, v * dq, v * v * ddq)
    scale = np.abs(np.stack(H)).max() + 1.0
    if np.abs(probe - (c * v * v + d * v + g)).max() > 1e-9 * scale:
        raise InputError(
            f"robot {robot.name!r} has friction that is not viscous or Coulomb (effects {list(robot.effect_names)}); the path grid "
            "needs torque quadratic in the path speed: use min_time_along_path(..., method='collocation')"
        )
    return m, c, d, g


def _rows(robot, q, dq, ddq, lim: "_Limits") -> _Rows:
    """The limit rows at the points of ``q, dq, ddq`` (M, dof)."""
    m, c, d, g = _torque_coefficients(robot, q, dq, ddq)
    n = robot.dof
    tl = robot.limits.torque
    k = 1.0 - lim.reserve
    A, C, D, lo, hi, torque = [m], [c], [d], [-k * tl.magnitude - g], [k * tl.magnitude - g], [True]
    if tl.type == "speed_dependent":
        # |tau + k slope qd| <= k stall: the voltage side of the limit (collocation's torque limits).
        A.append(m)
        C.append(c)
        D.append(d + k * tl.slope * dq)
        lo.append(-k * tl.stall - g)
        hi.append(k * tl.stall - g)
        torque.append(True)
    elif tl.type != "box":
        raise InputError(f"torque limits of type {tl.type!r} are not supported along a path; use method='collocation'")
    if lim.qdd_max is not None:
        amax = np.broadcast_to(lim.qdd_max, (len(q), n))
        A.append(dq)
        C.append(ddq)
        D.append(np.zeros_like(dq))
        lo.append(-amax)
        hi.append(amax)
        torque.append(False)
    bmax = np.full(len(q), np.inf)
    if lim.velocity:
        with np.errstate(divide="ignore"):
            bmax = np.min((robot.limits.qd_max / np.abs(dq)) ** 2, axis=1)
    joint = np.tile(np.arange(n), len(torque))
    kind = np.repeat(torque, n)
    mag = np.where(kind, tl.magnitude[joint], 1.0 if lim.qdd_max is None else lim.qdd_max[joint])
    return _Rows(np.hstack(A), np.hstack(C), np.hstack(D), np.hstack(lo), np.hstack(hi), bmax, joint, kind, mag)


def _guess(rows: _Rows) -> np.ndarray:
    """A start for IPOPT: 0.7 of the zero-acceleration speed limit curve at each point."""
    v = np.geomspace(1e-3, 1e3, 61)
    val = rows.C[:, None, :] * (v * v)[None, :, None] + rows.D[:, None, :] * v[None, :, None]
    ok = ((val >= rows.lo[:, None, :]) & (val <= rows.hi[:, None, :])).all(axis=2) & ((v * v)[None, :] <= rows.bmax[:, None])
    first_bad = np.where(ok.all(axis=1), len(v), np.argmin(ok, axis=1))
    vmax = np.where(first_bad > 0, v[np.maximum(first_bad - 1, 0)], v[0])
    b = (0.7 * vmax) ** 2
    return b[1:-1]


# --------------------------------------------------------------------------------------------
# checks
# --------------------------------------------------------------------------------------------
def _excess(robot, q, qd, qdd, tau, lim):
    """Per point and joint, the excess over each side of each limit, relative to the limit's
    magnitude, from the robot's own torque limits: ``(tau over hi, tau under lo, |qd| over
    qd_max, qdd over qdd_max, qdd under -qdd_max)``, each (M, dof) (``-inf`` where a limit is off)."""
    lo, hi = robot.torque_limits(qd)
    k = 1.0 - lim.reserve
    mag = robot.limits.torque.magnitude
    off = np.full_like(qd, -np.inf)
    e_qd = (np.abs(qd) - robot.limits.qd_max) / robot.limits.qd_max if lim.velocity else off
    if lim.qdd_max is None:
        return (tau - k * hi) / mag, (k * lo - tau) / mag, e_qd, off, off
    return (tau - k * hi) / mag, (k * lo - tau) / mag, e_qd, (qdd - lim.qdd_max) / lim.qdd_max, (-lim.qdd_max - qdd) / lim.qdd_max


def _summary(e) -> LimitCheck:
    return LimitCheck(float(np.maximum(e[0], e[1]).max()), float(e[2].max()), float(np.maximum(e[3], e[4]).max()), int(e[0].shape[0]))


# --------------------------------------------------------------------------------------------
# the entry point
# --------------------------------------------------------------------------------------------
def time_optimal(robot, path, *, start_speed: float = 0.0, end_speed: float = 0.0, torque_reserve: float = 0.0,
                 velocity_limits: bool = True, qdd_max=None, settings: PathSettings | None = None) -> PathResult:
    """The minimum-time motion along ``path`` under the robot's limits.

    Parameters
    ----------
    robot : Robot or str
    path : GeometricPath or (K, dim) array
        A path, or task-space waypoints (see :meth:`GeometricPath.through` for joint space).
    start_speed, end_speed : float
        Path speed ``sd`` at the ends (path units per second: m/s along a task path by chord
        length, rad/s along a joint path); 0 starts or ends at rest.
    torque_reserve : float
        Fraction of every torque limit held back (``[0, 1)``), as in
        :class:`~deformopt.collocation.Constraints`.
    velocity_limits : bool
        Enforce the robot's joint speed limits ``|qd| <= qd_max``.
    qdd_max : (dof,) array, optional
        Joint acceleration limits (rad/s^2).
    settings : PathSettings, optional

    Returns
    -------
    PathResult

    Raises
    ------
    InputError
        Bad arguments, a path outside the workspace (:class:`UnreachableError`) or near a
        singularity (:class:`SingularityError`), end speeds beyond the speed limits.

    Notes
    -----
    The limits are checked with the robot's own inverse dynamics and torque limits at every
    grid point (with the acceleration before and after it), at every controller sample, and at
    ``s_k + (1/4, 1/2, 3/4) ds`` inside every grid interval (where the torque between grid
    points bulges most).  Rows of intervals with a point over a limit are tightened by twice the
    excess (cumulatively) and the problem is re-solved from its solution, at most
    ``settings.refine_rounds`` times.
    """
    t_start = time.perf_counter()
    if isinstance(robot, str):
        from .models import load_robot

        robot = load_robot(robot)
    settings = settings or PathSettings()
    path = path if isinstance(path, GeometricPath) else GeometricPath.through(path, "task")
    if not 0 <= torque_reserve < 1:
        raise InputError(f"torque_reserve must be in [0, 1), got {torque_reserve}")
    for nm, v in (("start_speed", start_speed), ("end_speed", end_speed)):
        if not (np.isfinite(v) and v >= 0):
            raise InputError(f"{nm} must be a finite path speed >= 0, got {v!r}")
    if qdd_max is not None:
        qdd_max = finite_array("qdd_max", qdd_max, shape=(robot.dof,))
        if np.any(qdd_max <= 0):
            raise InputError(f"qdd_max must be positive, got {qdd_max}")
    lim = _Limits(float(torque_reserve), bool(velocity_limits), qdd_max)
    N = int(settings.grid)
    s_grid = np.linspace(0.0, path.length, N + 1)
    ds = path.length / N
    q, dq, ddq = path.joint(robot, s_grid)
    rows = _rows(robot, q, dq, ddq, lim)
    b0, bN = float(start_speed) ** 2, float(end_speed) ** 2
    for nm, b_end, i in (("start_speed", b0, 0), ("end_speed", bN, N)):
        if b_end > rows.bmax[i] * (1 + 1e-12):
            raise InputError(f"{nm} {np.sqrt(b_end):.4g} needs joint speeds {np.array2string(dq[i] * np.sqrt(b_end), precision=4)} rad/s, "
                             f"beyond the speed limits {robot.limits.qd_max}; ask for at most {np.sqrt(rows.bmax[i]):.4g}")
    R = rows.A.shape[1]
    nlp = _nlp(N, R, settings)
    p = np.concatenate([[b0, bN, ds], rows.A.ravel(order="F"), rows.C.ravel(order="F"), rows.D.ravel(order="F")])
    ubx = rows.bmax[1:-1].copy()
    # Tightening of the upper and the lower bound of the rows of each interval (both ends), row units.
    shrink = np.zeros((2, N, R))
    tol = settings.limit_tol
    # The rows hold half the tolerance back, so that the exact check after the solve passes
    # with IPOPT's own constraint tolerance.
    margin = 0.5 * tol * rows.mag
    args = {"x0": np.minimum(_guess(rows), 0.9 * ubx), "p": p, "lbx": 0.0, "ubx": ubx}
    solver = nlp.cold
    iterations, solve_time, rounds = 0, 0.0, 0
    inner = np.array([0.25, 0.5, 0.75])
    while True:
        lbg = np.concatenate([(rows.lo[j] + margin + shrink[1]).ravel(order="F") for j in (slice(0, N), slice(1, N + 1))])
        ubg = np.concatenate([(rows.hi[j] - margin - shrink[0]).ravel(order="F") for j in (slice(0, N), slice(1, N + 1))])
        if np.any(lbg > ubg):
            status, stats = Status.SOLVER_ERROR, {"return_status": "tightened rows left no room: the grid is too coarse"}
            break
        t1 = time.perf_counter()
        sol = solver(**args, lbg=lbg, ubg=ubg)
        solve_time += time.perf_counter() - t1
        stats = solver.stats()
        iterations += int(stats.get("iter_count", 0))
        status = Status.from_ipopt(stats)
        if not status.ok and solver is nlp.warm:  # the tightened problem from scratch
            log.debug("warm re-solve failed (%s); solving cold", stats.get("return_status"))
            t1 = time.perf_counter()
            sol = nlp.cold(x0=np.minimum(_guess(rows), 0.9 * ubx), p=p, lbx=0.0, ubx=ubx, lbg=lbg, ubg=ubg)
            solve_time += time.perf_counter() - t1
            stats = nlp.cold.stats()
            iterations += int(stats.get("iter_count", 0))
            status = Status.from_ipopt(stats)
        b = np.concatenate([[b0], np.asarray(sol["x"], float).ravel(), [bN]])
        if not status.ok or not np.all(np.isfinite(b)) or b.min() < -1e-12 * max(1.0, b.max()):
            return _failed(robot, path, status, stats, s_grid, iterations, rounds, solve_time, t_start)
        b = np.maximum(b, 0.0)  # IPOPT's bound relaxation: at most 1e-12 relative below zero (tested above)
        prof = _Profile.of(s_grid, b)
        grid_check = _grid_check(robot, q, dq, ddq, prof, lim)
        ts = _sample_times(prof.duration, settings.rate_hz)
        samples = prof.at_times(ts)
        s_in = (s_grid[:-1, None] + ds * inner[None, :]).ravel()
        probes = [samples, prof.at_s(s_in, np.repeat(np.arange(N), inner.size))]
        e = [_excess(robot, *_joint_state(robot, path, st)[:4], lim) for st in probes]
        sample_check = _summary(e[0])
        inner_check = _summary(e[1])
        done = sample_check.ok(tol) and grid_check.ok(tol) and inner_check.ok(tol)
        if done or rounds >= settings.refine_rounds:
            break
        rounds += 1
        over, ubx = _tighten(shrink, ubx, rows, probes, e, b, tol, N)
        log.debug("path round %d: %d points over a limit; re-solving", rounds, over)
        args = {"x0": np.minimum(b[1:-1], ubx), "lam_x0": sol["lam_x"], "lam_g0": sol["lam_g"], "p": p, "lbx": 0.0, "ubx": ubx}
        solver = nlp.warm
    msg = stats.get("return_status", "")
    if not done:
        status = Status.SOLVER_ERROR
        worst = max(sample_check.torque, inner_check.torque), max(sample_check.speed, inner_check.speed)
        msg = (f"limits exceeded after {rounds} refinement rounds (relative excess: torque {worst[0]:.2e}, speed {worst[1]:.2e}, "
               f"acceleration {max(sample_check.acceleration, inner_check.acceleration):.2e}); use a finer PathSettings.grid")
    res = PathResult(status=status, trajectory=None, duration=prof.duration, s=s_grid, sd=prof.v, sdd=prof.a, t=prof.t,
                     grid_check=grid_check, sample_check=sample_check, inner_check=inner_check, iterations=iterations, rounds=rounds,
                     solve_time=solve_time, wall_time=0.0, message=msg, robot=robot, path=path, torque_reserve=lim.reserve)
    traj = res._trajectory(ts)
    return dataclasses.replace(res, trajectory=traj, wall_time=time.perf_counter() - t_start)


@dataclass(frozen=True)
class _Limits:
    reserve: float
    velocity: bool
    qdd_max: np.ndarray | None


@dataclass(frozen=True, eq=False)
class _Profile:
    """A speed profile on the grid: ``b`` linear in ``s`` on each interval (constant ``a``)."""

    s: np.ndarray  # (n,)
    v: np.ndarray  # (n,) path speed
    a: np.ndarray  # (N,) path acceleration
    t: np.ndarray  # (n,) time at the grid points

    @classmethod
    def of(cls, s, b) -> "_Profile":
        v = np.sqrt(b)
        ds = np.diff(s)
        return cls(s, v, np.diff(b) / (2 * ds), np.concatenate([[0.0], np.cumsum(2 * ds / (v[:-1] + v[1:]))]))

    @property
    def duration(self) -> float:
        return float(self.t[-1])

    def at_times(self, ts):
        """``(s, sd, sdd, k)`` at times ``ts``: ``s = s_k + v_k tau + a_k tau^2 / 2`` in interval ``k``."""
        k = np.clip(np.searchsorted(self.t, ts, side="right") - 1, 0, len(self.t) - 2)
        tau = ts - self.t[k]
        s = np.minimum(self.s[k] + self.v[k] * tau + 0.5 * self.a[k] * tau * tau, self.s[-1])
        return s, self.v[k] + self.a[k] * tau, self.a[k], k

    def at_s(self, s, k):
        """``(s, sd, sdd, k)`` at path coordinates ``s`` inside intervals ``k``."""
        b = np.maximum(self.v[k] ** 2 + 2 * self.a[k] * (s - self.s[k]), 0.0)
        return s, np.sqrt(b), self.a[k], k


def _joint_state(robot, path, state):
    """``(q, qd, qdd, tau)`` (M, dof) at ``state = (s, sd, sdd, k)``: the robot's inverse dynamics."""
    s, sd, sdd, _ = state
    q, dq, ddq = path.joint(robot, s)
    qd = dq * sd[:, None]
    qdd = dq * sdd[:, None] + ddq * (sd * sd)[:, None]
    return q, qd, qdd, robot.inverse_dynamics(q, qd, qdd)


def _task_state(robot, path, state):
    """``(x, xd, xdd)`` (M, dim) at ``state = (s, sd, sdd, k)``."""
    s, sd, sdd, _ = state
    x, dx, ddx = path.task(robot, s)
    return x, dx * sd[:, None], dx * sdd[:, None] + ddx * (sd * sd)[:, None]


def _tighten(shrink, ubx, rows: _Rows, probes, excesses, b, tol, N):
    """Tighten (in place) the bound on the exceeded side of the rows of every interval with a
    point over a torque or acceleration limit, by twice the excess plus the tolerance (tightening
    by the excess alone left a quarter of it after each round on coarse grids; twice removes it
    in one or two), and the speed bounds at the ends of intervals with a point over a speed limit
    by the relative excess; return the count of such points and ``ubx``."""
    over = 0
    full = np.concatenate([[np.inf], ubx, [np.inf]])
    n_joint = int(rows.joint.max()) + 1
    for (_, _, _, k), e in zip(probes, excesses):
        for side in (0, 1):  # the upper bound, the lower bound
            for kind, ex in ((rows.torque, e[side]), (~rows.torque, e[3 + side])):
                i, j = np.nonzero(ex > -0.5 * tol)  # (point, joint) pairs over the limit
                if kind.any() and i.size:
                    over += i.size
                    worst = np.zeros((N, n_joint))
                    np.maximum.at(worst, (k[i], j), 2.0 * ex[i, j] + tol)
                    shrink[side] += np.where(kind[None, :], worst[:, rows.joint], 0.0) * rows.mag[None, :]
        bad = np.flatnonzero((e[2] > -0.5 * tol).any(axis=1))
        over += bad.size
        for i in bad:
            f = (1.0 - 2.0 * tol) / (1.0 + max(float(e[2][i].max()), 0.0))
            for j in (k[i], k[i] + 1):
                full[j] = min(full[j], b[j] * f * f)
    return over, full[1:-1]


def _sample_times(duration: float, rate_hz: float) -> np.ndarray:
    """Controller samples ``0, 1/rate, ...`` and the end."""
    n = int(np.floor(duration * rate_hz + 1e-9)) + 1
    ts = np.arange(n) / rate_hz
    return np.append(ts, duration) if ts[-1] < duration - 1e-12 * max(1.0, duration) else ts


def _grid_check(robot, q, dq, ddq, prof: _Profile, lim: _Limits) -> LimitCheck:
    """The limits at every grid point with the acceleration before and after it (robot's own functions)."""
    parts = []
    for j in (slice(0, -1), slice(1, None)):
        qd = dq[j] * prof.v[j, None]
        qdd = dq[j] * prof.a[:, None] + ddq[j] * (prof.v[j] ** 2)[:, None]
        parts.append(_excess(robot, q[j], qd, qdd, robot.inverse_dynamics(q[j], qd, qdd), lim))
    return _summary([np.concatenate([p[i] for p in parts]) for i in range(5)])


def _failed(robot, path, status, stats, s_grid, iterations, rounds, solve_time, t_start) -> PathResult:
    nan = LimitCheck(float("nan"), float("nan"), float("nan"), 0)
    msg = (f"no speed profile: IPOPT {stats.get('return_status', 'failed')} (the end speeds may be too high to start or stop "
           "within the path, or the limits cannot hold the path at any speed)")
    status = status if not status.ok else Status.SOLVER_ERROR
    n = len(s_grid)
    return PathResult(status=status, trajectory=None, duration=float("nan"), s=s_grid, sd=np.full(n, np.nan), sdd=np.full(n - 1, np.nan),
                      t=np.full(n, np.nan), grid_check=nan, sample_check=nan, inner_check=nan, iterations=iterations, rounds=rounds,
                      solve_time=solve_time, wall_time=time.perf_counter() - t_start, message=msg, robot=robot, path=path)
