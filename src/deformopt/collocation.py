"""Offline optimal trajectories: Hermite–Simpson direct collocation solved by IPOPT (method.md §3).

The decision variables on a uniform grid ``t_0 < ... < t_N`` (``N`` intervals, ``n = N + 1``
points) are the configuration ``y_j``, its velocity ``yd_j`` and acceleration ``ydd_j`` at the
grid points, the accelerations ``ydd_c`` at the interval centres, the controls ``u_j`` at the
grid points and, for free-time costs, the duration ``T``.  Per interval of length ``h``:

* the position is the cubic Hermite through ``(y_j, yd_j)`` and ``(y_{j+1}, yd_{j+1})``
  (P6)–(P7); its centre value is ``y_c = (y_j + y_{j+1}) / 2 + h (yd_j - yd_{j+1}) / 8``;
* the velocity centre value is ``yd_c = (yd_j + yd_{j+1}) / 2 + h (ydd_j - ydd_{j+1}) / 8``;
* Simpson's rule links both: ``y_{j+1} - y_j = h (yd_j + 4 yd_c + yd_{j+1}) / 6`` and
  ``yd_{j+1} - yd_j = h (ydd_j + 4 ydd_c + ydd_{j+1}) / 6``;
* the controls are piecewise linear (P5), so the centre control is ``(u_j + u_{j+1}) / 2``;
* the dynamics hold at the grid points and the centres, written **implicitly** as inverse
  dynamics: ``u_j = ID(y_j, yd_j, ydd_j)`` and ``(u_j + u_{j+1}) / 2 = ID(y_c, yd_c, ydd_c)``.

The implicit form (accelerations as variables, inverse dynamics as equalities) avoids the mass
matrix inverse of the explicit form and is what makes the solve fast (several times faster
than the explicit form; the README's benchmark table has the figures).  The Simpson condition on the
position makes the Hermite cubic's derivative at the centre equal ``yd_c``, so the cubic in
``y`` *is* the collocation interpolant: :meth:`TrajectoryResult.sample` evaluates it (position
cubic, velocity quadratic, acceleration linear per interval) and the stored per-interval bounds
of method.md §4 are exact sups of that interpolant.

For a robot the configuration is the task-space pose ``x`` (method.md §3) and ``ID`` is
``robot.smooth_functions.tau_task`` (tanh-smoothed Coulomb friction, so IPOPT sees smooth
functions).  The lower-level core :class:`SecondOrderSystem` takes any casadi inverse-dynamics
function, e.g. a double integrator (tests) or the path-coordinate dynamics of
:func:`min_time_along_path` (TOPP-style: ``y = s`` the arc length along a fixed path).

The NLP of a :class:`CollocationProblem` is built once (boundary states, duration, cost weights
and torque reserve are NLP parameters, box torque limits are variable bounds) and solved many
times; :meth:`CollocationProblem.solve` warm-starts IPOPT from a neighbouring result's primal
*and* dual solution (a primal-only warm start was measured to be worse than a cold start for
minimum time, so a result without matching duals is ignored and the solve starts cold).
"""

from __future__ import annotations

import dataclasses
import enum
import hashlib
import logging
import signal
import threading
import time
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from ._validate import finite_array
from .bernstein import hermite_to_bezier, quadratic_abs_max
from .errors import InfeasibleGoal, InputError, SingularityError, UnreachableError

__all__ = [
    "Status",
    "Cost",
    "Disc",
    "Constraints",
    "SolverSettings",
    "SecondOrderSystem",
    "robot_system",
    "CollocationProblem",
    "TrajectoryResult",
    "TrajectorySample",
    "SolverState",
    "IntervalBounds",
    "hermite_interval_bounds",
    "check_boundary_state",
    "joint_map",
    "solve",
    "min_time_along_path",
    "get_problem",
]

log = logging.getLogger(__name__)


class Status(enum.Enum):
    """Outcome of one optimisation."""

    CONVERGED = "converged"
    ACCEPTABLE = "acceptable"  # IPOPT's "solved to acceptable level"
    INFEASIBLE = "infeasible"
    ITERATION_LIMIT = "iteration_limit"
    TIME_LIMIT = "time_limit"
    SOLVER_ERROR = "solver_error"

    @property
    def ok(self) -> bool:
        """Whether the solution can be used (converged or acceptable)."""
        return self in (Status.CONVERGED, Status.ACCEPTABLE)

    @classmethod
    def from_ipopt(cls, stats: dict) -> "Status":
        """The status of an IPOPT run from casadi's ``solver.stats()`` (a usable status only
        when IPOPT also reports success)."""
        status = _IPOPT_STATUS.get(stats.get("return_status", "unknown"), cls.SOLVER_ERROR)
        return status if stats.get("success", False) or not status.ok else cls.SOLVER_ERROR


_IPOPT_STATUS = {
    "Solve_Succeeded": Status.CONVERGED,
    "Solved_To_Acceptable_Level": Status.ACCEPTABLE,
    "Infeasible_Problem_Detected": Status.INFEASIBLE,
    "Maximum_Iterations_Exceeded": Status.ITERATION_LIMIT,
    "Maximum_CpuTime_Exceeded": Status.TIME_LIMIT,
    "Maximum_WallTime_Exceeded": Status.TIME_LIMIT,
}


def _call_ipopt(solver, args: dict) -> dict:
    """``solver(**args)``, but a Ctrl-C during the solve raises :class:`KeyboardInterrupt`.

    casadi checks for Ctrl-C in IPOPT's iteration callback: Python's default handler raises
    there, IPOPT catches it and returns ``NonIpopt_Exception_Thrown`` as if the solve had failed,
    and the interrupt is lost.  Under the default handler (main thread only) this records the
    signal and raises afterwards, so an interrupted solve never becomes a result.  Any other
    handler (e.g. a library build's, which lets the solve finish) is left alone.
    """
    if threading.current_thread() is not threading.main_thread() or signal.getsignal(signal.SIGINT) is not signal.default_int_handler:
        return solver(**args)
    hit = []

    def handler(signum, frame):
        hit.append(signum)
        signal.default_int_handler(signum, frame)

    signal.signal(signal.SIGINT, handler)
    try:
        sol = solver(**args)
    finally:
        signal.signal(signal.SIGINT, signal.default_int_handler)
    if hit:
        raise KeyboardInterrupt("IPOPT solve interrupted")
    return sol


# --------------------------------------------------------------------------------------------
# settings
# --------------------------------------------------------------------------------------------
_COST_TERMS = ("time", "energy", "torque_rate", "jerk", "custom")


@dataclass(frozen=True)
class Cost:
    """A weighted sum of cost terms.

    ``J = time * T + energy * int ||u||^2 dt + torque_rate * int ||du/dt||^2 dt
    + jerk * int ||dddy/dt^3||^2 dt + custom * int L(y, yd, ydd, u) dt``.

    The integrals are exact for the collocation interpolant (``u`` piecewise linear, ``y``
    piecewise cubic); the custom running cost ``L`` is integrated with Simpson's rule over grid
    points and centres.  A positive ``time`` weight frees the duration.  Which terms are present
    fixes the NLP's structure; the weights themselves are NLP parameters, so costs with the same
    terms but different weights share one built problem.

    Attributes
    ----------
    time, energy, torque_rate, jerk, custom : float
        Non-negative weights (units: 1/s, 1/(N^2 m^2 s), ... so that ``J`` is dimensionless in
        the user's chosen sense; the shipped costs use one term at a time).
    custom_fn : casadi.Function, optional
        ``L(y, yd, ydd, u) -> scalar`` (inputs ``(dim,)``, ``(dim,)``, ``(dim,)``, ``(n_u,)``).
    name : str
        Label stored with results (defaults to the term names and weights).
    """

    time: float = 0.0
    energy: float = 0.0
    torque_rate: float = 0.0
    jerk: float = 0.0
    custom: float = 0.0
    custom_fn: ca.Function | None = field(default=None, compare=False)
    name: str = ""

    def __post_init__(self):
        for k in _COST_TERMS:
            v = getattr(self, k)
            if not (np.isfinite(v) and v >= 0):
                raise InputError(f"cost weight {k} must be finite and >= 0, got {v!r}")
        if all(getattr(self, k) == 0 for k in _COST_TERMS):
            raise InputError("a cost needs at least one positive weight (time, energy, torque_rate, jerk, custom)")
        if self.custom > 0 and self.custom_fn is None:
            raise InputError("cost weight custom > 0 needs custom_fn, a casadi.Function L(y, yd, ydd, u) -> scalar")
        if not self.name:
            terms = [k for k in _COST_TERMS if getattr(self, k) > 0]
            label = terms[0] if len(terms) == 1 and getattr(self, terms[0]) == 1 else "+".join(f"{getattr(self, k):g}*{k}" for k in terms)
            if self.custom > 0:
                label = label.replace("custom", f"custom:{self.custom_fn.name()}")
            object.__setattr__(self, "name", label)

    @classmethod
    def parse(cls, spec) -> "Cost":
        """A :class:`Cost` from a name (``"time"``, ``"energy"``, ``"torque_rate"``, ``"jerk"``),
        a dict of weights (``{"energy": 1.0, "time": 0.5}``) or a :class:`Cost`."""
        if isinstance(spec, Cost):
            return spec
        if isinstance(spec, str):
            if spec not in _COST_TERMS or spec == "custom":
                raise InputError(f"unknown cost {spec!r}; use one of time, energy, torque_rate, jerk, a dict of weights or a Cost")
            return cls(**{spec: 1.0})
        if isinstance(spec, dict):
            unknown = set(spec) - set(_COST_TERMS) - {"name"}
            if unknown:
                raise InputError(f"unknown cost terms {sorted(unknown)}; known: {list(_COST_TERMS)}")
            return cls(**{k: float(v) if k != "name" else v for k, v in spec.items()})
        raise InputError(f"cost must be a name, a dict of weights or a Cost, got {spec!r}")

    @property
    def free_time(self) -> bool:
        return self.time > 0

    @property
    def structure(self) -> tuple:
        """The terms present (what the NLP graph depends on)."""
        fn = self.custom_fn.name() + str(id(self.custom_fn)) if self.custom_fn is not None else None
        return tuple(getattr(self, k) > 0 for k in _COST_TERMS) + (fn,)

    def weights(self) -> np.ndarray:
        return np.array([getattr(self, k) for k in _COST_TERMS], dtype=float)


@dataclass(frozen=True)
class Disc:
    """A disc obstacle in the task plane: the tool point ``(x, y)`` must stay outside.

    Attributes
    ----------
    center : (2,) tuple, m
    radius : float, m
    """

    center: tuple
    radius: float

    def __post_init__(self):
        c = finite_array("Disc.center", self.center, shape=(2,))
        if not self.radius > 0:
            raise InputError(f"Disc.radius must be positive, got {self.radius}")
        object.__setattr__(self, "center", tuple(float(v) for v in c))
        object.__setattr__(self, "radius", float(self.radius))


@dataclass(frozen=True)
class Constraints:
    """The constraint set of a robot collocation problem (besides the boundary states).

    Attributes
    ----------
    torque_reserve : float
        Fraction of the torque limit held back for feedback and later deformation (the thesis
        plans with a reserve): the plan uses ``(1 - torque_reserve)`` times the limits.  In
        ``[0, 1)``; an NLP parameter, so it may be changed per solve.
    joint_limits : bool
        Enforce ``q_min <= q <= q_max`` at grid points and centres.
    joint_margin : float, rad
        Plan that far inside the joint limits, at every point including the boundary states
        (a boundary state inside the margin makes the problem infeasible): a trajectory that
        rides a limit between its collocation points crosses it slightly, and a sound range
        bound of it crosses it more.
    velocity_limits : bool
        Enforce ``|qd| <= qd_max``.
    singularity_margin : float, rad
        Keep the elbow angle at least this far from 0 and pi (the closed-form IK and the
        Jacobian inverse used in the task-space dynamics are singular there).
    obstacles : tuple of Disc
        The tool point stays outside every disc (checked at grid points and centres).
    workspace_lower, workspace_upper : tuple of float, optional
        A box on the task pose ``x`` (``(dim,)`` each; ``-inf``/``inf`` for free coordinates).
    min_duration, max_duration : float, s
        Bounds of the duration when it is free (minimum-time costs).
    """

    torque_reserve: float = 0.0
    joint_limits: bool = True
    joint_margin: float = 0.0
    velocity_limits: bool = True
    singularity_margin: float = 0.05
    obstacles: tuple = ()
    workspace_lower: tuple | None = None
    workspace_upper: tuple | None = None
    min_duration: float = 0.05
    max_duration: float = 30.0

    def __post_init__(self):
        if not 0 <= self.torque_reserve < 1:
            raise InputError(f"torque_reserve must be in [0, 1), got {self.torque_reserve}")
        if not 0 < self.min_duration < self.max_duration:
            raise InputError(f"need 0 < min_duration < max_duration, got {self.min_duration}, {self.max_duration}")
        if not (np.isfinite(self.joint_margin) and 0 <= self.joint_margin < 0.5):
            raise InputError(f"joint_margin must be in [0, 0.5) rad, got {self.joint_margin}")
        if not 0 <= self.singularity_margin < 1.5:
            raise InputError(f"singularity_margin must be in [0, 1.5) rad, got {self.singularity_margin}")
        obs = tuple(o if isinstance(o, Disc) else Disc(**o) for o in self.obstacles)
        object.__setattr__(self, "obstacles", obs)
        for k in ("workspace_lower", "workspace_upper"):
            v = getattr(self, k)
            if v is not None:
                object.__setattr__(self, k, tuple(float(a) for a in np.asarray(v, dtype=float).ravel()))

    @property
    def structure(self) -> tuple:
        """Everything except the reserve (which is an NLP parameter)."""
        return dataclasses.astuple(dataclasses.replace(self, torque_reserve=0.0))

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["obstacles"] = [{"center": list(o.center), "radius": o.radius} for o in self.obstacles]
        for k in ("workspace_lower", "workspace_upper"):
            if d[k] is not None:
                d[k] = list(d[k])
        # Fields added after libraries were shipped are written only when set, so the task keys
        # (hashes of this dict) of existing libraries stay the same.
        if d["joint_margin"] == 0.0:
            del d["joint_margin"]
        return {k: v for k, v in d.items() if v is not None}


@dataclass(frozen=True)
class SolverSettings:
    """IPOPT settings.

    Attributes
    ----------
    tol : float
        IPOPT's convergence tolerance.
    max_iter : int
    max_wall_time : float, s
    warm_mu : float
        Initial barrier parameter of a warm-started solve from a neighbour farther than
        ``near_distance`` (small: the warm point is near optimal).
    near_warm_mu : float
        Initial barrier parameter of a warm start from a neighbour within ``near_distance``.
        Below ``tol``, so the monotone update never lowers it: measured on planar3dof, minimum
        energy, N = 60, goal moved ~2 cm (nine neighbours), ``1e-5`` needed 5-6 iterations (two
        extra steps walk the barrier down to ``tol``), ``1e-9`` needs 3-4.  From a farther
        neighbour (library grid steps of 6-10 cm) the tiny barrier more often stalls and falls
        back cold: 1156 against 947 iterations over the first 42 warm solves of the shipped
        planar3dof spec, hence the two regimes.
    near_distance : float
        Largest change of any boundary-state component (task units: m, rad, m/s, rad/s) and of
        a fixed duration (s) between the neighbour and the request for which a warm start uses
        ``near_warm_mu``.  On that planar3dof library data the small barrier won every warm
        start with changes up to 0.04 and lost about half of those at 0.06-0.07.
    warm_max_iter : int
        Iteration cap of a warm-started solve.  A good neighbour converges in 3-6 iterations;
        a warm start that needs many more was measured to need 5-10x the iterations of a cold
        start (the active joint limits differ), so it stops early and
        :meth:`CollocationProblem.solve` retries cold.
    mu_strategy : {"adaptive", "monotone"}
        IPOPT's barrier update of cold solves.  ``"adaptive"`` was measured on planar3dof at
        N = 40 (five minimum-time and five minimum-energy problems) to need 513 iterations in all
        against 773 with ``"monotone"``, and to converge fully where monotone stopped at the
        acceptable level.  Warm starts always use a monotone update from ``warm_mu``.
    linear_solver : str
    print_level : int
        IPOPT's print level (0 silent).
    """

    tol: float = 1e-8
    max_iter: int = 1000
    max_wall_time: float = 60.0
    warm_mu: float = 1e-5
    near_warm_mu: float = 1e-9
    near_distance: float = 0.05
    warm_max_iter: int = 25
    mu_strategy: str = "adaptive"
    linear_solver: str = "mumps"
    print_level: int = 0

    def ipopt_options(self, warm: bool, near: bool = False) -> dict:
        """casadi ``nlpsol`` options of a cold solve, or of a warm start (``near``: from a
        neighbour within ``near_distance``)."""
        opts = {
            "ipopt.tol": self.tol,
            "ipopt.acceptable_tol": max(1e-6, 100 * self.tol),
            "ipopt.max_iter": int(self.max_iter),
            "ipopt.max_wall_time": float(self.max_wall_time),
            "ipopt.print_level": int(self.print_level),
            "ipopt.sb": "yes",
            "ipopt.linear_solver": self.linear_solver,
            "print_time": False,
            "error_on_fail": False,
            "calc_lam_p": False,  # the parameters' multipliers are never used
        }
        if not warm:
            opts["ipopt.mu_strategy"] = self.mu_strategy
        if warm:
            push = 1e-9
            opts.update(
                {
                    "ipopt.warm_start_init_point": "yes",
                    "ipopt.mu_init": self.near_warm_mu if near else self.warm_mu,
                    "ipopt.max_iter": int(min(self.warm_max_iter, self.max_iter)),
                    "ipopt.warm_start_bound_push": push,
                    "ipopt.warm_start_bound_frac": push,
                    "ipopt.warm_start_slack_bound_push": push,
                    "ipopt.warm_start_slack_bound_frac": push,
                    "ipopt.warm_start_mult_bound_push": push,
                    # IPOPT's gradient-based scaling costs one more constraint Jacobian per call
                    # and left the problem unscaled anyway (bit-identical warm
                    # solutions on planar3dof at N = 60; the same library entries on both robots at
                    # N = 40); a stalled warm start retries cold, with the scaling.
                    "ipopt.nlp_scaling_method": "none",
                }
            )
            if self.linear_solver == "mumps":
                # MUMPS' own (permuting) scaling of the KKT matrix is recomputed on every call, a
                # sixth of a warm solve when measured (planar3dof, N = 60); near the optimum
                # the KKT system is well conditioned without it (same iterations, same solutions).
                opts.update({"ipopt.mumps_permuting_scaling": 0, "ipopt.mumps_scaling": 0})
        return opts


# --------------------------------------------------------------------------------------------
# the dynamics the core sees
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class SecondOrderSystem:
    """A second-order system for the collocation core, as plain casadi functions.

    The collocated configuration is ``y`` (``dim``); the system may carry internal coordinates
    ``z`` (``n_z``, e.g. joint angles) with ``y = forward(z)``: then ``z, zd, zdd`` are the NLP
    variables and the Hermite–Simpson conditions act on ``y = forward(z, zd, zdd)``.

    Attributes
    ----------
    name : str
    dim : int
        Configuration dimension of ``y`` (the task dimension for a robot, 1 along a path).
    n_u : int
        Number of controls (joint torques).
    inverse_dynamics : casadi.Function
        ``(z, zd, zdd) -> u (n_u,)``.
    u_lower, u_upper : (n_u,) arrays
        Box limits of the controls (scaled by ``1 - reserve`` at solve time).
    forward : casadi.Function, optional
        ``(z, zd, zdd) -> (y, yd, ydd)``; ``None``: ``z = y``.
    n_z : int
        Dimension of ``z`` (``dim`` when ``forward`` is ``None``).
    z_lower, z_upper, zd_lower, zd_upper : (n_z,) arrays, optional
        Bounds of ``z`` and ``zd`` (joint position and speed limits), at grid points and centres.
    control_constraints : casadi.Function, optional
        ``(z, zd, u, scale) -> g`` with ``g <= 0`` required, ``scale = 1 - reserve``; for
        state-dependent limits such as the SCARA's speed-dependent torques.
    path_constraints : casadi.Function, optional
        ``(y, yd) -> g`` with ``path_lower <= g <= path_upper`` (obstacles, ...).
    path_lower, path_upper : arrays, optional
    y_lower, y_upper : (dim,) arrays, optional
        Box on ``y`` (workspace box).
    linear_controls : bool
        ``True`` (method.md §3, P5): controls piecewise linear, the centre control is the mean of
        its grid neighbours.  ``False``: the centre controls are free variables (piecewise
        quadratic controls), needed when ``n_u > dim`` (e.g. along a path, where one path
        acceleration cannot make every joint torque linear).
    symbolic : {"SX", "MX"}
        ``"SX"`` inlines every point's functions into one scalar graph (fastest to evaluate);
        ``"MX"`` keeps them as calls (much faster to build when the per-point functions are
        large, e.g. a spline path inside the inverse dynamics; for problems solved once).
    guess : callable, optional
        ``guess(start, goal, start_vel, goal_vel, duration, ts) -> (z, zd, zdd)`` each
        ``(len(ts), n_z)``: the cold-start point at times ``ts``.  Default (``z = y`` only): the
        cubic Hermite between the boundary states.
    key : str
        Identifies the system in problem caches (a robot's fingerprint).
    """

    name: str
    dim: int
    n_u: int
    inverse_dynamics: ca.Function
    u_lower: np.ndarray
    u_upper: np.ndarray
    forward: ca.Function | None = None
    n_z: int = 0
    z_lower: np.ndarray | None = None
    z_upper: np.ndarray | None = None
    zd_lower: np.ndarray | None = None
    zd_upper: np.ndarray | None = None
    control_constraints: ca.Function | None = None
    path_constraints: ca.Function | None = None
    path_lower: np.ndarray | None = None
    path_upper: np.ndarray | None = None
    y_lower: np.ndarray | None = None
    y_upper: np.ndarray | None = None
    linear_controls: bool = True
    symbolic: str = "SX"
    guess: object = None
    key: str = ""

    def __post_init__(self):
        if self.forward is None:
            object.__setattr__(self, "n_z", self.dim)
        elif self.n_z <= 0:
            raise InputError("a SecondOrderSystem with a forward map needs n_z > 0")

    @classmethod
    def double_integrator(cls, dim: int = 1, *, mass: float = 1.0, u_max: float = 1.0) -> "SecondOrderSystem":
        """``u = mass * ydd`` with ``|u| <= u_max`` per axis (analytic minimum time: bang-bang)."""
        y, yd, ydd = (ca.SX.sym(k, dim) for k in ("y", "yd", "ydd"))
        f = ca.Function("id_double_integrator", [y, yd, ydd], [mass * ydd], ["y", "yd", "ydd"], ["u"])
        return cls(
            name=f"double_integrator_{dim}",
            dim=dim,
            n_u=dim,
            inverse_dynamics=f,
            u_lower=-u_max * np.ones(dim),
            u_upper=u_max * np.ones(dim),
            key=f"double_integrator:{dim}:{mass!r}:{u_max!r}",
        )


def _torque_limit_parts(robot, qd, u, scale):
    """Torque limits of ``robot`` as a box plus smooth ``g <= 0`` rows (speed-dependent case).

    ``max(-peak, -stall - slope qd) <= tau <= min(peak, stall - slope qd)`` is the box
    ``|tau| <= peak`` together with ``|tau + slope qd| <= stall``; written that way every
    constraint is smooth (``fmin``/``fmax`` of :meth:`TorqueLimits.symbolic` are not), and the
    reserve scales every limit value: ``(1 - r) * lo <= tau <= (1 - r) * hi``.
    """
    lim = robot.limits.torque
    if lim.type == "box":
        return -np.asarray(lim.max, float), np.asarray(lim.max, float), None
    if lim.type == "speed_dependent":
        slope, stall = ca.DM(lim.slope), ca.DM(lim.stall)
        g = ca.vertcat(u + scale * slope * qd - scale * stall, -u - scale * slope * qd - scale * stall)
        return -np.asarray(lim.peak, float), np.asarray(lim.peak, float), g
    # Any other limit type: the generic (possibly non-smooth) symbolic form.
    lo, hi = lim.symbolic(qd)
    return -lim.magnitude, lim.magnitude, ca.vertcat(u - scale * hi, scale * lo - u)


class _JointHermiteGuess:
    """Cold start of a robot problem: the cubic Hermite in joint space between the IK of the
    boundary states (stays on the elbow branch and inside the workspace, unlike a straight line
    in task space)."""

    def __init__(self, robot):
        self.robot = robot

    def __call__(self, start, goal, v0, v1, duration, ts):
        r = self.robot
        q0, q1 = r.inverse_kinematics(start, check_limits=False), r.inverse_kinematics(goal, check_limits=False)
        qd0, qd1 = r.inverse_velocity(q0, v0), r.inverse_velocity(q1, v1)
        return _hermite_eval(np.array([0.0, duration]), np.stack([q0, q1]), np.stack([qd0, qd1]), ts)


def robot_system(robot, constraints: Constraints | None = None) -> SecondOrderSystem:
    """The task-space dynamics of ``robot`` as a :class:`SecondOrderSystem`.

    ``y = x`` (task pose), ``z = q`` (joints), ``forward = (fk(q), J qd, J qdd + Jd qd)`` and the
    joint-space inverse dynamics ``robot.smooth_functions.tau`` (tanh Coulomb friction).  Joint
    variables keep every constraint function free of the IK's ``acos``/``atan2`` and of the
    Jacobian inverse, which makes the NLP's Hessian several times cheaper than with
    ``tau_task(x, xd, xdd)``; the elbow branch is fixed by the bound on ``q2``.

    Joint position limits, speed limits and the elbow's distance from the singular angles are
    variable bounds; disc obstacles (tool point outside) and the workspace box are constraints
    on the task pose.
    """
    c = constraints or Constraints()
    fns = robot.smooth_functions
    n, dim = robot.dof, robot.task_dim
    q, qd, qdd, u = (ca.SX.sym(k, n) for k in ("q", "qd", "qdd", "u"))
    scale = ca.SX.sym("scale")
    lo_u, hi_u, g_u = _torque_limit_parts(robot, qd, u, scale)
    cc = ca.Function("torque_limits", [q, qd, u, scale], [g_u], ["z", "zd", "u", "scale"], ["g"]) if g_u is not None else None
    J = fns.jacobian(q)
    fwd = ca.Function("forward", [q, qd, qdd], [fns.fk(q), J @ qd, J @ qdd + fns.jdot_qd(q, qd)], ["z", "zd", "zdd"], ["y", "yd", "ydd"])
    lim = robot.limits
    big = np.full(n, np.inf)
    z_lo = lim.q_min + c.joint_margin if c.joint_limits else -big
    z_hi = lim.q_max - c.joint_margin if c.joint_limits else big.copy()
    # The elbow branch: q2 strictly on its side (the margin also keeps J invertible).
    m = max(c.singularity_margin, 1e-6)
    if robot.kinematics.elbow > 0:
        z_lo[1], z_hi[1] = max(z_lo[1], m), min(z_hi[1], np.pi - m)
    else:
        z_lo[1], z_hi[1] = max(z_lo[1], -np.pi + m), min(z_hi[1], -m)
    zd_lo = -lim.qd_max if c.velocity_limits else -big
    zd_hi = lim.qd_max.copy() if c.velocity_limits else big.copy()

    x, xd = ca.SX.sym("x", dim), ca.SX.sym("xd", dim)
    rows, lo, hi = [], [], []
    for o in c.obstacles:
        rows.append((x[0] - o.center[0]) ** 2 + (x[1] - o.center[1]) ** 2)
        lo.append([o.radius**2])
        hi.append([np.inf])
    y_lo = np.asarray(c.workspace_lower, float) if c.workspace_lower is not None else None
    y_hi = np.asarray(c.workspace_upper, float) if c.workspace_upper is not None else None
    for nm, v in (("workspace_lower", y_lo), ("workspace_upper", y_hi)):
        if v is not None and v.shape != (dim,):
            raise InputError(f"{nm} must have {dim} entries ({', '.join(robot.task_names)}), got {v.shape}")
    pc = ca.Function("path_constraints", [x, xd], [ca.vertcat(*rows)], ["y", "yd"], ["g"]) if rows else None
    return SecondOrderSystem(
        name=robot.name,
        dim=dim,
        n_u=n,
        inverse_dynamics=fns.tau,
        u_lower=lo_u,
        u_upper=hi_u,
        forward=fwd,
        n_z=n,
        z_lower=z_lo,
        z_upper=z_hi,
        zd_lower=zd_lo,
        zd_upper=zd_hi,
        control_constraints=cc,
        path_constraints=pc,
        path_lower=np.concatenate([np.ravel(v) for v in lo]) if rows else None,
        path_upper=np.concatenate([np.ravel(v) for v in hi]) if rows else None,
        y_lower=y_lo,
        y_upper=y_hi,
        guess=_JointHermiteGuess(robot),
        key=robot.fingerprint(),
    )


# --------------------------------------------------------------------------------------------
# results
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class IntervalBounds:
    """Per-interval sups of the cubic Hermite interpolant's derivatives (method.md §4).

    Attributes
    ----------
    xd_norm, xdd_norm : (n-1,) arrays
        ``sup ||xd(t)||_2`` and ``sup ||xdd(t)||_2`` on each grid interval (units/s, units/s^2).
    xd_axis, xdd_axis : (n-1, dim) arrays
        ``sup |xd_i(t)|`` and ``sup |xdd_i(t)|`` per axis.
    """

    xd_norm: np.ndarray
    xdd_norm: np.ndarray
    xd_axis: np.ndarray
    xdd_axis: np.ndarray


def hermite_interval_bounds(t, x, xd) -> IntervalBounds:
    """Exact per-interval sups of the velocity and acceleration of the cubic Hermite through ``(t, x, xd)``.

    On each interval the velocity is a quadratic and the acceleration linear in time.  The
    acceleration's sups are attained at the interval ends (a norm of a linear function is
    convex); the velocity's per-axis sup is the quadratic's exact extremum
    (:func:`deformopt.bernstein.quadratic_abs_max`) and its norm sup the largest value of
    ``||xd||`` at the ends and at the real roots in ``(0, 1)`` of ``d/ds ||xd(s)||^2`` (a cubic).

    Parameters
    ----------
    t : (n,) array, s
    x, xd : (n, dim) arrays
        Positions (task units) and velocities (units/s) at the grid points.

    Returns
    -------
    IntervalBounds
    """
    t = np.asarray(t, float)
    x = np.asarray(x, float)
    xd = np.asarray(xd, float)
    h = np.diff(t)
    ctrl = hermite_to_bezier(x[:-1], xd[:-1], x[1:], xd[1:], h)  # (K, 4, dim)
    d1 = 3.0 * np.diff(ctrl, axis=1) / h[:, None, None]  # quadratic Bezier of xd, (K, 3, dim)
    d2 = 6.0 * np.diff(ctrl, n=2, axis=1) / (h * h)[:, None, None]  # linear Bezier of xdd, (K, 2, dim)
    xdd_axis = np.abs(d2).max(axis=1)
    xdd_norm = np.linalg.norm(d2, axis=2).max(axis=1)
    xd_axis = quadratic_abs_max(d1)
    # xd(s) = A s^2 + B s + C in power form; d/ds ||xd||^2 / 2 = (A s^2 + B s + C).(2 A s + B).
    b0, b1, b2 = d1[:, 0], d1[:, 1], d1[:, 2]
    A, B, C = b0 - 2 * b1 + b2, 2 * (b1 - b0), b0
    coef = np.stack(
        [2 * np.einsum("kd,kd->k", A, A), 3 * np.einsum("kd,kd->k", A, B), np.einsum("kd,kd->k", B, B) + 2 * np.einsum("kd,kd->k", A, C), np.einsum("kd,kd->k", B, C)],
        axis=1,
    )
    cand = [np.zeros(len(h)), np.ones(len(h))]
    lead = np.abs(coef[:, 0]) > 1e-14 * (np.abs(coef).max(axis=1) + 1e-300)
    roots = np.full((len(h), 3), 0.0)
    if np.any(lead):
        c = coef[lead] / coef[lead, :1]
        comp = np.zeros((c.shape[0], 3, 3))
        comp[:, 0, :] = -c[:, 1:]
        comp[:, 1, 0] = comp[:, 2, 1] = 1.0
        r = np.linalg.eigvals(comp)
        roots[lead] = np.where(np.abs(r.imag) < 1e-9, np.clip(r.real, 0.0, 1.0), 0.0)
    quad = ~lead & (np.abs(coef[:, 1]) > 0)
    if np.any(quad):  # A = 0: the velocity is linear, the stationary point of ||xd||^2 is -B.C / B.B
        bb = coef[quad, 2]
        roots[quad, 0] = np.clip(-coef[quad, 3] / np.where(bb == 0, 1, bb), 0, 1)
    cand = np.concatenate([np.stack(cand, axis=1), roots], axis=1)  # (K, 5)
    s = cand[:, :, None]
    vals = A[:, None, :] * s**2 + B[:, None, :] * s + C[:, None, :]
    xd_norm = np.linalg.norm(vals, axis=2).max(axis=1)
    return IntervalBounds(xd_norm=xd_norm, xdd_norm=xdd_norm, xd_axis=xd_axis, xdd_axis=xdd_axis)


@dataclass(frozen=True, eq=False)
class TrajectorySample:
    """The collocation interpolant evaluated at times ``t``.

    Attributes
    ----------
    t : (M,) array, s
    x, xd, xdd : (M, dim) arrays
        Task pose (m, rad), velocity, acceleration: the cubic Hermite, its derivative and second
        derivative (the acceleration is linear per interval and may jump at grid points).
    q, qd, qdd : (M, dof) arrays
        Joint counterpart (rad, rad/s, rad/s^2) through the robot's IK and inverse velocity.
    tau : (M, dof) array, N m
        The optimised torque: piecewise linear (P5), or piecewise quadratic along a path.
    """

    t: np.ndarray
    x: np.ndarray
    xd: np.ndarray
    xdd: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray
    tau: np.ndarray


@dataclass(frozen=True, eq=False)
class SolverState:
    """What a warm start needs: primal vector and the dual multipliers, plus the NLP they belong to."""

    nlp_key: str
    x: np.ndarray
    lam_x: np.ndarray
    lam_g: np.ndarray


@dataclass(frozen=True, eq=False)
class TrajectoryResult:
    """An optimal (or failed) trajectory: grid values, its interpolant, and the solver's report.

    Attributes
    ----------
    status : Status
    duration : float, s
    cost : float
        Objective value (nan if the solve failed before any evaluation).
    cost_name : str
    t : (n,) array, s
        Grid, ``t[0] = 0``, ``t[-1] = duration``.
    x, xd, xdd : (n, dim) arrays
        Task pose, velocity, acceleration at the grid points (``xdd`` is the collocation
        variable, consistent with ``tau`` through the inverse dynamics).
    q, qd, qdd : (n, dof) arrays
        Joint counterpart.
    tau : (n, dof) array, N m
        Joint torques at the grid points (piecewise linear in between).
    iterations : int
        IPOPT iterations.
    solve_time : float, s
        Wall time of the IPOPT call.
    start, goal, start_vel, goal_vel : (dim,) arrays
        The requested boundary states.
    xd_bound, xdd_bound : (n-1,) arrays
        Per-interval sups of ``||xd||_2`` and ``||xdd||_2`` of the interpolant (method.md §4).
    xd_bound_axis, xdd_bound_axis : (n-1, dim) arrays
        The same per axis.
    q_range : (n-1, dof, 2) array, rad
        Per-interval joint range, sampled at 9 points per interval (an estimate, not a bound).
    robot_name : str
    message : str
        IPOPT's return status.
    torque_reserve : float
        The reserve the plan was made with.
    xdd_centre : (n-1, dim) array
        Accelerations at the interval centres (collocation variables).
    tau_centre : (n-1, dof) array, optional
        Torques at the interval centres when the controls are piecewise quadratic
        (:func:`min_time_along_path`); ``None``: piecewise linear, the centre torque is the mean.
    """

    status: Status
    duration: float
    cost: float
    cost_name: str
    t: np.ndarray
    x: np.ndarray
    xd: np.ndarray
    xdd: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray
    tau: np.ndarray
    iterations: int
    solve_time: float
    start: np.ndarray
    goal: np.ndarray
    start_vel: np.ndarray
    goal_vel: np.ndarray
    xd_bound: np.ndarray
    xdd_bound: np.ndarray
    xd_bound_axis: np.ndarray
    xdd_bound_axis: np.ndarray
    q_range: np.ndarray
    robot_name: str
    message: str = ""
    torque_reserve: float = 0.0
    xdd_centre: np.ndarray | None = None
    tau_centre: np.ndarray | None = None
    solver_state: SolverState | None = field(default=None, repr=False)
    joint_map: object = field(default=None, repr=False)

    @property
    def ok(self) -> bool:
        """``status.ok``: converged (or acceptable)."""
        return self.status.ok

    @property
    def N(self) -> int:
        """Number of grid intervals."""
        return int(self.t.size - 1)

    def sample(self, t) -> TrajectorySample:
        """Evaluate the collocation interpolant at times ``t`` (s, within ``[0, duration]``).

        The task pose is the cubic Hermite through the grid values, ``xd`` its derivative and
        ``xdd`` its second derivative (the right-hand interval's at a grid point); joint values
        follow through the robot's IK (no extrapolation: times outside raise
        :class:`~deformopt.errors.InputError`).
        """
        ts = np.atleast_1d(finite_array("t", t)).ravel()
        tol = 1e-9 * max(1.0, self.duration)
        if ts.size and (ts.min() < self.t[0] - tol or ts.max() > self.t[-1] + tol):
            raise InputError(f"sample times must lie in [{self.t[0]}, {self.t[-1]}] s, got [{ts.min()}, {ts.max()}]")
        x, xd, xdd = _hermite_eval(self.t, self.x, self.xd, ts)
        j = np.clip(np.searchsorted(self.t, ts, side="right") - 1, 0, self.t.size - 2)
        w = ((ts - self.t[j]) / (self.t[j + 1] - self.t[j]))[:, None]
        if self.tau_centre is None:
            tau = (1 - w) * self.tau[j] + w * self.tau[j + 1]
        else:  # the quadratic through the grid and centre torques
            a, b, c = self.tau[j], self.tau_centre[j], self.tau[j + 1]
            tau = a * (1 - w) * (1 - 2 * w) + 4 * b * w * (1 - w) + c * w * (2 * w - 1)
        if self.joint_map is not None:
            q, qd, qdd = self.joint_map(x, xd, xdd)
        else:
            q, qd, qdd = x, xd, xdd
        return TrajectorySample(t=ts, x=x, xd=xd, xdd=xdd, q=q, qd=qd, qdd=qdd, tau=tau)


def _hermite_eval(t, x, xd, ts):
    j = np.clip(np.searchsorted(t, ts, side="right") - 1, 0, t.size - 2)
    h = (t[j + 1] - t[j])[:, None]
    u = (ts - t[j])[:, None] / h
    x0, x1, v0, v1 = x[j], x[j + 1], xd[j] * h, xd[j + 1] * h
    a2 = -3 * x0 - 2 * v0 + 3 * x1 - v1
    a3 = 2 * x0 + v0 - 2 * x1 + v1
    pos = x0 + u * (v0 + u * (a2 + u * a3))
    vel = (v0 + u * (2 * a2 + 3 * u * a3)) / h
    acc = (2 * a2 + 6 * u * a3) / h**2
    return pos, vel, acc


class _RobotJointMap:
    """``(x, xd, xdd) -> (q, qd, qdd)`` batches through the robot's symbolic task_to_joint."""

    def __init__(self, robot):
        self._robot = robot  # the casadi functions are built on first use (library loads stay fast)
        self.dof = robot.dof

    def __call__(self, x, xd, xdd):
        x, xd, xdd = (np.atleast_2d(np.asarray(a, float)) for a in (x, xd, xdd))
        out = self._robot.smooth_functions.task_to_joint(x.T, xd.T, xdd.T)
        return tuple(np.asarray(o, float).reshape(self.dof, -1).T for o in out)


def joint_map(robot) -> _RobotJointMap:
    """The (cached) task-to-joint map of ``robot`` used by :meth:`TrajectoryResult.sample`."""
    return _JOINT_MAPS.setdefault(robot.fingerprint(), _RobotJointMap(robot))


_JOINT_MAPS: dict = {}


def _q_range(jm, t, x, xd, samples: int = 9) -> np.ndarray:
    """Joint range per interval sampled at ``samples`` points (an estimate)."""
    k = t.size - 1
    s = np.linspace(0, 1, samples)
    ts = (t[:-1, None] + s[None, :] * np.diff(t)[:, None]).ravel()
    ts = np.minimum(ts, t[-1])
    xs, xds, xdds = _hermite_eval(t, x, xd, ts)
    q = jm(xs, xds, xdds)[0].reshape(k, samples, -1) if jm is not None else xs.reshape(k, samples, -1)
    return np.stack([q.min(axis=1), q.max(axis=1)], axis=-1)


def check_boundary_state(robot, pose, vel, *, constraints: Constraints | None = None, name: str = "state") -> None:
    """Raise a clear :class:`~deformopt.errors.InputError` if a task-space boundary state cannot be planned.

    Checks reachability on the configured elbow branch within the joint limits
    (:class:`UnreachableError`), the elbow's distance from the singular angles
    (:class:`SingularityError`) and the joint speeds the velocity needs against the speed limits.

    Parameters
    ----------
    robot : Robot
    pose, vel : (dim,) arrays
        Task pose (m, rad) and velocity (m/s, rad/s).
    constraints : Constraints, optional
    name : str
        What to call the state in messages (``"start"``, ``"goal"``).
    """
    c = constraints or Constraints()
    pose = np.asarray(pose, float)
    vel = np.asarray(vel, float)
    try:
        q = robot.inverse_kinematics(pose, check_limits=c.joint_limits)
    except UnreachableError as exc:
        raise type(exc)(f"{name}: {exc}", distance=exc.distance) from None
    elbow = robot.kinematics.elbow * q[1]
    if not c.singularity_margin <= elbow <= np.pi - c.singularity_margin:
        raise SingularityError(
            f"{name} pose {np.array2string(pose, precision=4)} has elbow angle q2 = {q[1]:.4f} rad, within "
            f"singularity_margin = {c.singularity_margin} rad of a singular configuration; choose a pose further inside the workspace"
        )
    qd = robot.inverse_velocity(q, vel)
    if c.velocity_limits and np.any(np.abs(qd) > robot.limits.qd_max + 1e-9):
        i = int(np.argmax(np.abs(qd) / robot.limits.qd_max))
        raise InputError(
            f"{name}_vel {np.array2string(vel, precision=4)} needs qd{i + 1} = {qd[i]:.3f} rad/s, beyond the "
            f"speed limit {robot.limits.qd_max[i]} rad/s; ask for a slower boundary velocity"
        )


# --------------------------------------------------------------------------------------------
# the NLP
# --------------------------------------------------------------------------------------------
class CollocationProblem:
    """A Hermite–Simpson NLP built once, solved many times.

    Parameters
    ----------
    system : Robot or SecondOrderSystem
        A robot (task-space dynamics through :func:`robot_system`) or any second-order system.
    N : int
        Number of grid intervals (``N + 1`` grid points), ``>= 2``.
    cost : str, dict or Cost
        See :class:`Cost`.  Its weights are defaults that :meth:`solve` may override with a
        cost of the same structure.
    constraints : Constraints, optional
        For robots only (a :class:`SecondOrderSystem` carries its own constraints).
    settings : SolverSettings, optional

    Notes
    -----
    The NLP parameters are ``p = (start, goal, start_vel, goal_vel, duration, weights (5),
    scale = 1 - reserve)``; building the IPOPT instance (symbolic derivatives included) happens
    once here; the warm-start instances (one for near neighbours, one for farther ones, see
    :class:`SolverSettings`) are built at their first use and share the derivative functions.
    """

    def __init__(self, system, N: int = 40, *, cost="energy", constraints: Constraints | None = None, settings: SolverSettings | None = None):
        if int(N) != N or N < 2:
            raise InputError(f"N (number of grid intervals) must be an integer >= 2, got {N!r}")
        self.N = int(N)
        self.cost = Cost.parse(cost)
        self.constraints = constraints or Constraints()
        self.settings = settings or SolverSettings()
        if isinstance(system, SecondOrderSystem):
            self.robot = None
            self.system = system
            self._joint_map = None
        else:
            self.robot = system
            self.system = robot_system(system, self.constraints)
            self._joint_map = joint_map(system)
        self.key = hashlib.sha256(
            repr((self.system.key, self.N, self.cost.structure, self.constraints.structure)).encode()
        ).hexdigest()[:16]
        t0 = time.perf_counter()
        self._build()
        self.build_time = time.perf_counter() - t0
        log.debug("built collocation NLP %s (%s, N=%d, cost %s): %d variables, %d constraints, %.2f s",
                  self.key, self.system.name, self.N, self.cost.name, self._nx, self._ng, self.build_time)

    # ---- construction ------------------------------------------------------------------------
    def _build(self):
        s, N, n = self.system, self.N, self.N + 1
        d, nz, m = s.dim, s.n_z, s.n_u
        sym = ca.MX.sym if s.symbolic == "MX" else ca.SX.sym
        ident = s.forward is None
        Z, Zd, Zdd = (sym(k, nz, n) for k in ("Z", "Zd", "Zdd"))
        Zddc = sym("Zddc", nz, N)
        Zc, Zdc = (None, None) if ident else (sym("Zc", nz, N), sym("Zdc", nz, N))
        U = sym("U", m, n)
        free = self.cost.free_time
        T = sym("T") if free else None
        P = sym("p", 4 * d + 1 + len(_COST_TERMS) + 1)
        p_start, p_goal, p_v0, p_v1 = (P[i * d:(i + 1) * d] for i in range(4))
        p_T = P[4 * d]
        w = P[4 * d + 1:4 * d + 1 + len(_COST_TERMS)]
        scale = P[-1]
        dur = T if free else p_T
        h = dur / N
        g, lbg, ubg = [], [], []

        def add(expr, lo, hi):
            expr = ca.vec(expr)
            g.append(expr)
            k = expr.shape[0]
            lbg.append(np.full(k, lo, float) if np.ndim(lo) == 0 else np.asarray(lo, float).ravel())
            ubg.append(np.full(k, hi, float) if np.ndim(hi) == 0 else np.asarray(hi, float).ravel())

        if ident:
            Y, Yd, Ydd = Z, Zd, Zdd
        else:
            fw = [s.forward(Z[:, j], Zd[:, j], Zdd[:, j]) for j in range(n)]
            Y, Yd, Ydd = (ca.horzcat(*[f[i] for f in fw]) for i in range(3))
        # Hermite midpoints of position (from the velocities) and of velocity (from the accelerations).
        yc = 0.5 * (Y[:, :-1] + Y[:, 1:]) + h / 8 * (Yd[:, :-1] - Yd[:, 1:])
        ydc = 0.5 * (Yd[:, :-1] + Yd[:, 1:]) + h / 8 * (Ydd[:, :-1] - Ydd[:, 1:])
        if ident:
            Zc, Zdc, Yddc = yc, ydc, Zddc
        else:
            fc = [s.forward(Zc[:, j], Zdc[:, j], Zddc[:, j]) for j in range(N)]
            Yc_, Ydc_, Yddc = (ca.horzcat(*[f[i] for f in fc]) for i in range(3))
            add(Yc_ - yc, 0.0, 0.0)
            add(Ydc_ - ydc, 0.0, 0.0)
        Uc = 0.5 * (U[:, :-1] + U[:, 1:]) if s.linear_controls else sym("Uc", m, N)
        add(Y[:, 1:] - Y[:, :-1] - h / 6 * (Yd[:, :-1] + 4 * ydc + Yd[:, 1:]), 0.0, 0.0)
        add(Yd[:, 1:] - Yd[:, :-1] - h / 6 * (Ydd[:, :-1] + 4 * Yddc + Ydd[:, 1:]), 0.0, 0.0)
        ID = s.inverse_dynamics
        add(U - ca.horzcat(*[ID(Z[:, j], Zd[:, j], Zdd[:, j]) for j in range(n)]), 0.0, 0.0)
        add(Uc - ca.horzcat(*[ID(Zc[:, j], Zdc[:, j], Zddc[:, j]) for j in range(N)]), 0.0, 0.0)
        add(Y[:, 0] - p_start, 0.0, 0.0)
        add(Y[:, -1] - p_goal, 0.0, 0.0)
        add(Yd[:, 0] - p_v0, 0.0, 0.0)
        add(Yd[:, -1] - p_v1, 0.0, 0.0)
        if s.control_constraints is not None:
            pts = [(Z[:, j], Zd[:, j], U[:, j]) for j in range(n)] + [(Zc[:, j], Zdc[:, j], Uc[:, j]) for j in range(N)]
            add(ca.horzcat(*[s.control_constraints(a, b, u, scale) for a, b, u in pts]), -np.inf, 0.0)
        task_pts = [(Y[:, j], Yd[:, j]) for j in range(n)] + [(yc[:, j], ydc[:, j]) for j in range(N)]
        if s.path_constraints is not None:
            rows = ca.horzcat(*[s.path_constraints(a, b) for a, b in task_pts])
            k = rows.shape[1]
            add(rows, np.tile(s.path_lower, k), np.tile(s.path_upper, k))
        if not ident and (s.y_lower is not None or s.y_upper is not None):
            lo = s.y_lower if s.y_lower is not None else np.full(d, -np.inf)
            hi = s.y_upper if s.y_upper is not None else np.full(d, np.inf)
            add(ca.horzcat(Y, yc), np.tile(lo, 2 * n - 1), np.tile(hi, 2 * n - 1))

        # Cost terms, exact for the interpolant (torques piecewise linear, positions piecewise cubic).
        J = 0
        c = self.cost
        if c.time > 0:
            J = J + w[0] * dur
        a, b = U[:, :-1], U[:, 1:]
        if c.energy > 0 and s.linear_controls:
            J = J + w[1] * h / 3 * ca.sum1(ca.sum2(a * a + a * b + b * b))
        elif c.energy > 0:  # quadratic controls: Simpson is exact for the quartic u^2
            J = J + w[1] * h / 6 * ca.sum1(ca.sum2(a * a + 4 * Uc * Uc + b * b))
        if c.torque_rate > 0 and s.linear_controls:
            du = b - a
            J = J + w[2] * ca.sum1(ca.sum2(du * du)) / h
        elif c.torque_rate > 0:  # du/ds is linear: Simpson on its square is exact
            d0, dm, d1 = -3 * a + 4 * Uc - b, b - a, a - 4 * Uc + 3 * b
            J = J + w[2] / (6 * h) * ca.sum1(ca.sum2(d0 * d0 + 4 * dm * dm + d1 * d1))
        if c.jerk > 0:
            jerk = (12 * (Y[:, :-1] - Y[:, 1:]) + 6 * h * (Yd[:, :-1] + Yd[:, 1:])) / h**3
            J = J + w[3] * h * ca.sum1(ca.sum2(jerk * jerk))
        if c.custom > 0:
            L = c.custom_fn
            ln = ca.horzcat(*[L(Y[:, j], Yd[:, j], Ydd[:, j], U[:, j]) for j in range(n)])
            lc = ca.horzcat(*[L(yc[:, j], ydc[:, j], Yddc[:, j], Uc[:, j]) for j in range(N)])
            J = J + w[4] * h / 6 * (ca.sum2(ln[:, :-1] + ln[:, 1:]) + 4 * ca.sum2(lc))

        blocks = [("Z", Z), ("Zd", Zd), ("Zdd", Zdd), ("Zddc", Zddc)]
        if not ident:
            blocks += [("Zc", Zc), ("Zdc", Zdc)]
        blocks.append(("U", U))
        if not s.linear_controls:
            blocks.append(("Uc", Uc))
        X = ca.vertcat(*[ca.vec(b) for _, b in blocks] + ([T] if free else []))
        # Common-subexpression elimination: the inlined forward maps and inverse dynamics share
        # trigonometric terms of q; merging them roughly halves the cost of the derivatives.
        G = ca.cse(ca.vertcat(*g))
        J = ca.cse(J)
        self._nlp = {"x": X, "p": P, "f": J, "g": G}
        self._lbg = np.concatenate(lbg)
        self._ubg = np.concatenate(ubg)
        self._nx, self._ng = X.shape[0], G.shape[0]
        self._blocks = [(nm, b.shape) for nm, b in blocks]
        self._free = free
        self._ident = ident
        self._task_fun = ca.Function("task_nodes", [X, P], [Y, Yd, Ydd, Yddc])
        self._solvers = {}
        self._solver("cold")

    def _solver(self, kind: str):
        """The IPOPT instance of ``kind`` ("cold", "warm", "near"), built on first use."""
        if kind not in self._solvers:
            t0 = time.perf_counter()
            opts = self.settings.ipopt_options(kind != "cold", near=kind == "near")
            other = self._solvers.get("cold")
            if other is not None:
                # Reuse the derivative functions of the cold instance: generating them is most of the build.
                opts.update({k: other.get_function(f) for k, f in (("hess_lag", "nlp_hess_l"), ("jac_g", "nlp_jac_g"), ("grad_f", "nlp_grad_f"))})
            self._solvers[kind] = ca.nlpsol(f"dircol_{self.key}_{kind}", "ipopt", self._nlp, opts)
            log.debug("IPOPT instance (%s) built in %.2f s", kind, time.perf_counter() - t0)
        return self._solvers[kind]

    def _bounds(self, scale: float):
        s = self.system
        inf = np.inf
        pos_lo = s.z_lower if s.z_lower is not None else np.full(s.n_z, -inf)
        pos_hi = s.z_upper if s.z_upper is not None else np.full(s.n_z, inf)
        if self._ident:
            pos_lo = np.maximum(pos_lo, s.y_lower) if s.y_lower is not None else pos_lo
            pos_hi = np.minimum(pos_hi, s.y_upper) if s.y_upper is not None else pos_hi
        vel_lo = s.zd_lower if s.zd_lower is not None else np.full(s.n_z, -inf)
        vel_hi = s.zd_upper if s.zd_upper is not None else np.full(s.n_z, inf)
        per = {"Z": (pos_lo, pos_hi), "Zc": (pos_lo, pos_hi), "Zd": (vel_lo, vel_hi), "Zdc": (vel_lo, vel_hi),
               "Zdd": (None, None), "Zddc": (None, None), "U": (scale * s.u_lower, scale * s.u_upper),
               "Uc": (scale * s.u_lower, scale * s.u_upper)}
        lo, hi = [], []
        for nm, (rows, cols) in self._blocks:
            a, b = per[nm]
            lo.append(np.tile(a, cols) if a is not None else np.full(rows * cols, -inf))
            hi.append(np.tile(b, cols) if b is not None else np.full(rows * cols, inf))
        if self._free:
            lo.append([self.constraints.min_duration])
            hi.append([self.constraints.max_duration])
        return np.concatenate(lo), np.concatenate(hi)

    def _unpack(self, xv) -> dict:
        out, k = {}, 0
        for nm, (rows, cols) in self._blocks:
            out[nm] = xv[k:k + rows * cols].reshape(cols, rows)  # casadi's vec is column-major: one column per point
            k += rows * cols
        out["T"] = float(xv[k]) if self._free else None
        return out

    # ---- initial guess -----------------------------------------------------------------------
    def _guess(self, start, goal, v0, v1, T):
        """Cold-start point: the system's guess (robots: a joint-space cubic Hermite) or the task-space cubic Hermite."""
        n, N = self.N + 1, self.N
        t = np.linspace(0, T, n)
        ts = np.concatenate([t, 0.5 * (t[:-1] + t[1:])])
        if self.system.guess is not None:
            z, zd, zdd = self.system.guess(start, goal, v0, v1, T, ts)
        else:
            z, zd, zdd = _hermite_eval(np.array([0.0, T]), np.stack([start, goal]), np.stack([v0, v1]), ts)
        ID = self.system.inverse_dynamics
        u = np.asarray(ID(z.T, zd.T, zdd.T), float).reshape(self.system.n_u, -1).T
        vals = {"Z": z[:n], "Zd": zd[:n], "Zdd": zdd[:n], "Zddc": zdd[n:], "Zc": z[n:], "Zdc": zd[n:], "U": u[:n], "Uc": u[n:]}
        parts = [vals[nm].ravel() for nm, _ in self._blocks]
        if self._free:
            parts.append([T])
        return np.concatenate(parts)


    # ---- solving -----------------------------------------------------------------------------
    def _check(self, start, goal, start_vel, goal_vel, duration):
        d = self.system.dim
        start = finite_array("start", start, shape=(d,))
        goal = finite_array("goal", goal, shape=(d,))
        v0 = np.zeros(d) if start_vel is None else finite_array("start_vel", start_vel, shape=(d,))
        v1 = np.zeros(d) if goal_vel is None else finite_array("goal_vel", goal_vel, shape=(d,))
        if duration is None:
            if not self._free:
                raise InputError(f"cost {self.cost.name!r} has a fixed duration: pass duration (s)")
            duration = 1.0
        duration = float(duration)
        if not (np.isfinite(duration) and duration > 0):
            raise InputError(f"duration must be a positive number of seconds, got {duration!r}")
        if self._free:
            c = self.constraints
            duration = float(np.clip(duration, c.min_duration, c.max_duration))
        if self.robot is not None:
            for nm, pose, vel in (("start", start, v0), ("goal", goal, v1)):
                check_boundary_state(self.robot, pose, vel, constraints=self.constraints, name=nm)
        return start, goal, v0, v1, duration

    def solve(self, start, goal, start_vel=None, goal_vel=None, duration=None, *, warm: "TrajectoryResult | None" = None,
              cost: Cost | None = None, torque_reserve: float | None = None) -> TrajectoryResult:
        """Solve for one pair of boundary states.

        Parameters
        ----------
        start, goal : (dim,) arrays
            Boundary poses (task units; m and rad).
        start_vel, goal_vel : (dim,) arrays, optional
            Boundary velocities (units/s); default at rest.
        duration : float, s
            Motion time for fixed-time costs; the initial guess for free-time costs (default 1 s).
        warm : TrajectoryResult, optional
            A neighbour solved by this same problem: its primal and dual solution start IPOPT.
            A result from another NLP (or without duals) is ignored: the solve starts cold.
        cost : Cost, optional
            Other weights with the same terms as the problem's cost.
        torque_reserve : float, optional
            Overrides ``constraints.torque_reserve``.

        Returns
        -------
        TrajectoryResult
            Also when IPOPT fails (see ``status``).

        Raises
        ------
        InputError
            NaN/inf, wrong shapes, a boundary pose outside the workspace
            (:class:`UnreachableError`) or too close to a singularity, a boundary velocity beyond
            the speed limits, a missing duration — all before IPOPT is called.
        """
        start, goal, v0, v1, duration = self._check(start, goal, start_vel, goal_vel, duration)
        c = self.cost if cost is None else Cost.parse(cost)
        if c.structure != self.cost.structure:
            raise InputError(f"cost {c.name!r} has other terms than the problem's cost {self.cost.name!r}; build another CollocationProblem")
        reserve = self.constraints.torque_reserve if torque_reserve is None else float(torque_reserve)
        if not 0 <= reserve < 1:
            raise InputError(f"torque_reserve must be in [0, 1), got {reserve}")
        p = np.concatenate([start, goal, v0, v1, [duration], c.weights(), [1.0 - reserve]])
        lbx, ubx = self._bounds(1.0 - reserve)
        use_warm = warm is not None and warm.solver_state is not None and warm.solver_state.nlp_key == self.key
        if warm is not None and not use_warm:
            log.debug("warm start ignored: result comes from another NLP or has no duals; solving cold")
        args = {"p": p, "lbx": lbx, "ubx": ubx, "lbg": self._lbg, "ubg": self._ubg}
        if use_warm:
            st = warm.solver_state
            args.update(x0=st.x, lam_x0=st.lam_x, lam_g0=st.lam_g)
        else:
            args["x0"] = np.clip(self._guess(start, goal, v0, v1, duration), lbx, ubx)
        kind = "cold"
        if use_warm:
            change = np.concatenate([start - warm.start, goal - warm.goal, v0 - warm.start_vel, v1 - warm.goal_vel,
                                     [0.0 if self._free else duration - warm.duration]])
            kind = "near" if np.max(np.abs(change)) <= self.settings.near_distance else "warm"
        solver = self._solver(kind)  # (building a warm instance is not solve time)
        t1 = time.perf_counter()
        sol = _call_ipopt(solver, args)
        stats = solver.stats()
        iters = int(stats.get("iter_count", -1))
        if use_warm and not stats.get("success", False):
            # The neighbour was too far: a cold start is cheaper than continuing (see warm_max_iter).
            log.debug("warm start stopped after %d iterations (%s); retrying cold", iters, stats.get("return_status"))
            args = {k: v for k, v in args.items() if k not in ("x0", "lam_x0", "lam_g0")}
            args["x0"] = np.clip(self._guess(start, goal, v0, v1, duration), lbx, ubx)
            solver = self._solver("cold")
            sol = _call_ipopt(solver, args)
            stats = solver.stats()
            iters += int(stats.get("iter_count", 0))
        wall = time.perf_counter() - t1
        ret = stats.get("return_status", "unknown")
        status = Status.from_ipopt(stats)
        xv = np.asarray(sol["x"], float).ravel()
        state = SolverState(self.key, xv, np.asarray(sol["lam_x"], float).ravel(), np.asarray(sol["lam_g"], float).ravel())
        if not np.all(np.isfinite(xv)):
            status = Status.SOLVER_ERROR
        res = self._result(xv, p, state, status, float(sol["f"]), c.name, iters, wall, ret,
                           start, goal, v0, v1, duration, reserve)
        log.debug("solve %s: %s in %d iterations, %.1f ms (%s)", self.key, res.status.value, res.iterations, 1e3 * wall,
                  kind)
        return res

    def _result(self, xv, p, state, status, cost, cost_name, iters, wall, ret, start, goal, v0, v1, duration, reserve):
        v = self._unpack(xv)
        dur = v["T"] if self._free else duration
        t = np.linspace(0.0, dur, self.N + 1)
        Y, Yd, Ydd, Yddc = (np.asarray(a, float).T for a in self._task_fun(xv, p))
        finite = bool(np.all(np.isfinite(xv)))
        jm = self._joint_map
        b = hermite_interval_bounds(t, Y, Yd)
        return TrajectoryResult(
            status=status, duration=float(dur), cost=float(cost), cost_name=cost_name, t=t, x=Y, xd=Yd, xdd=Ydd,
            q=v["Z"], qd=v["Zd"], qdd=v["Zdd"], tau=v["U"], iterations=iters, solve_time=wall, start=start, goal=goal,
            start_vel=v0, goal_vel=v1, xd_bound=b.xd_norm, xdd_bound=b.xdd_norm, xd_bound_axis=b.xd_axis,
            xdd_bound_axis=b.xdd_axis,
            q_range=_q_range(jm, t, Y, Yd) if finite else np.full((self.N, self.system.n_z, 2), np.nan),
            robot_name=self.system.name, message=ret, torque_reserve=reserve, xdd_centre=Yddc, solver_state=state,
            joint_map=jm, tau_centre=v.get("Uc"),
        )


# --------------------------------------------------------------------------------------------
# convenience entry points
# --------------------------------------------------------------------------------------------
_PROBLEMS: dict = {}


def get_problem(robot, N: int = 40, *, cost="energy", constraints: Constraints | None = None,
                settings: SolverSettings | None = None) -> CollocationProblem:
    """A :class:`CollocationProblem` from a per-process cache (built on first use)."""
    c = Cost.parse(cost)
    cons = constraints or Constraints()
    sett = settings or SolverSettings()
    sys_key = robot.key if isinstance(robot, SecondOrderSystem) else robot.fingerprint()
    key = (sys_key, int(N), c.structure, cons.structure, sett)
    prob = _PROBLEMS.get(key)
    if prob is None:
        prob = _PROBLEMS[key] = CollocationProblem(robot, N, cost=c, constraints=cons, settings=sett)
    return prob


def solve(robot, start, goal, *, start_vel=None, goal_vel=None, cost="energy", duration=None, N: int = 40,
          constraints: Constraints | None = None, settings: SolverSettings | None = None,
          warm: TrajectoryResult | None = None) -> TrajectoryResult:
    """One optimal task-space trajectory of ``robot`` between two boundary states.

    Parameters
    ----------
    robot : Robot or str
        A robot model or a shipped robot's name.
    start, goal : (dim,) arrays
        Task poses (m, m[, rad]).
    start_vel, goal_vel : (dim,) arrays, optional
        Boundary velocities; default at rest.
    cost : str, dict or Cost
        ``"energy"`` (default), ``"time"`` (frees the duration), ``"torque_rate"``, ``"jerk"``, a
        dict of weights or a :class:`Cost`.
    duration : float, s
        Required for fixed-time costs; initial guess for free-time costs.
    N : int
        Number of grid intervals.
    constraints, settings
        See :class:`Constraints`, :class:`SolverSettings`.
    warm : TrajectoryResult, optional
        Warm start (primal + dual) from a result of the same problem.

    Returns
    -------
    TrajectoryResult

    Notes
    -----
    The problem is built on the first call for a given (robot, N, cost terms, constraints) and
    cached in the process; later calls reuse it.
    """
    if isinstance(robot, str):
        from .models import load_robot

        robot = load_robot(robot)
    cons = constraints or Constraints()
    prob = get_problem(robot, N, cost=cost, constraints=cons, settings=settings)
    return prob.solve(start, goal, start_vel, goal_vel, duration, warm=warm, cost=Cost.parse(cost), torque_reserve=cons.torque_reserve)


# --------------------------------------------------------------------------------------------
# path-constrained minimum time
# --------------------------------------------------------------------------------------------
def _path_spline(path):
    """The cubic spline of a :class:`~deformopt.path.GeometricPath` as casadi SX of ``s``."""
    knots, coef = path.knots, path.spline.c
    s = ca.SX.sym("s")
    expr = None
    # Nested if_else from the last piece down: piece k covers [knots[k], knots[k+1]).
    for k in range(len(knots) - 2, -1, -1):
        c = coef[:, k, :]  # (4, dim), highest power first
        ds = s - knots[k]
        poly = ca.DM(c[3]) + ds * (ca.DM(c[2]) + ds * (ca.DM(c[1]) + ds * ca.DM(c[0])))
        expr = poly if expr is None else ca.if_else(s < knots[k + 1], poly, expr)
    return s, expr


def min_time_along_path(robot, waypoints, *, N: int | None = None, torque_reserve: float = 0.0, settings=None,
                        velocity_limits: bool = True, space: str = "task", start_speed: float = 0.0, end_speed: float = 0.0,
                        qdd_max=None, method: str = "grid") -> TrajectoryResult:
    """Minimum-time motion along a fixed path through ``waypoints`` under the robot's limits.

    The path is the natural C2 cubic spline through the waypoints in chord-length
    parametrisation, ``s in [0, S]`` (:class:`deformopt.path.GeometricPath`).

    Parameters
    ----------
    robot : Robot or str
    waypoints : (K, dim) array
        At least 2 task poses (``space="task"``) or joint angles (``space="joint"``).
    N : int, optional
        ``method="grid"``: intervals of the grid of the path coordinate (default
        ``PathSettings().grid``, 1000).  ``method="collocation"``: intervals of the time grid
        (default 60).
    torque_reserve : float
        Fraction of the torque limits held back.
    settings : PathSettings or SolverSettings, optional
        The numerics of the chosen method.
    velocity_limits : bool
        Also enforce the joint speed limits.
    space : {"task", "joint"}
    start_speed, end_speed : float
        Path speed at the ends (path units/s; 0: at rest).
    qdd_max : (dof,) array, optional
        Joint acceleration limits, rad/s^2 (grid method only).
    method : {"grid", "collocation"}
        ``"grid"`` (default, :func:`deformopt.path.time_optimal`): the convex path-coordinate
        form on a fixed grid of ``s``; its cost does not depend on the number of waypoints,
        and the result is sampled at the controller rate and checked there.  ``"collocation"``:
        Hermite–Simpson collocation of the path coordinate in time with the spline inside the
        NLP (its cost grows with the waypoints; task-space waypoints only; kept for friction
        laws beyond viscous and Coulomb, which the grid method rejects).

    Returns
    -------
    TrajectoryResult
        ``method="grid"``: at the controller rate (``PathSettings.rate_hz``), ``tau`` the
        robot's inverse dynamics at the samples.  ``"collocation"``: on the uniform time grid.

    Raises
    ------
    InfeasibleGoal
        The grid method found no speed profile (e.g. an end speed too high to stop within the
        path).

    Notes
    -----
    On the thesis's SCARA circle (§2.5.1, published time-optimal ``t_f = 3.683 s`` by PMP
    shooting, 3.727 s by its dynamic programming) the grid method gives 3.6896, 3.6829, 3.6796,
    3.6778 s for grids of 250, 500, 1000, 2000 intervals (first-order convergence from above:
    every grid's answer holds the limits); the collocation route gives 3.660, 3.678, 3.6755,
    3.6757 s for N = 25, 50, 100, 200 time intervals.
    """
    from .path import GeometricPath, PathSettings, time_optimal  # path builds on this module

    if method == "grid":
        if settings is not None and not isinstance(settings, PathSettings):
            raise InputError(f"method='grid' takes PathSettings, got {type(settings).__name__}")
        sett = settings or PathSettings()
        if N is not None:
            sett = dataclasses.replace(sett, grid=N)
        res = time_optimal(robot, GeometricPath.through(waypoints, space), start_speed=start_speed, end_speed=end_speed,
                           torque_reserve=torque_reserve, velocity_limits=velocity_limits, qdd_max=qdd_max, settings=sett)
        if res.trajectory is None:
            raise InfeasibleGoal(f"no motion along the path: {res.message}")
        return res.trajectory
    if method != "collocation":
        raise InputError(f"method must be 'grid' or 'collocation', got {method!r}")
    if space != "task" or qdd_max is not None:
        raise InputError("method='collocation' takes task-space waypoints without qdd_max; use method='grid'")
    if settings is not None and not isinstance(settings, SolverSettings):
        raise InputError(f"method='collocation' takes SolverSettings, got {type(settings).__name__}")
    return _min_time_collocation(robot, GeometricPath.through(waypoints, "task"), 60 if N is None else N, torque_reserve,
                                 settings, velocity_limits, float(start_speed), float(end_speed))


def _min_time_collocation(robot, path, N, torque_reserve, settings, velocity_limits, v0, v1) -> TrajectoryResult:
    """The collocation route: the collocation core on ``y = s`` with the path dynamics
    ``tau = ID(p(s), p'(s) sd, p'(s) sdd + p''(s) sd^2)`` (TOPP-style), the torque limits
    (speed-dependent ones included), joint speed limits and the torque reserve.  Along a path
    the one path acceleration cannot make every joint torque linear, so the controls are
    piecewise quadratic (``linear_controls=False``); torque switches are resolved to one grid
    interval."""
    if isinstance(robot, str):
        from .models import load_robot

        robot = load_robot(robot)
    wp = path.waypoints
    dim = robot.task_dim
    if wp.shape[1] != dim:
        raise InputError(f"waypoints must have shape (K, {dim}), got {wp.shape}")
    s, p_expr = _path_spline(path)
    S = path.length
    # Reachability of the whole path before IPOPT (dense check: UnreachableError, SingularityError).
    path.joint(robot, np.linspace(0, S, 40 * (len(wp) - 1) + 1))
    sd, sdd = ca.SX.sym("sd"), ca.SX.sym("sdd")
    dp = ca.jacobian(p_expr, s)
    ddp = ca.jacobian(dp, s)
    x, xd, xdd = p_expr, dp * sd, dp * sdd + ddp * sd**2
    fns = robot.smooth_functions
    tau = fns.tau_task(x, xd, xdd)
    q, qd, _ = fns.task_to_joint(x, xd, ca.SX.zeros(dim))
    u, scale = ca.SX.sym("u", robot.dof), ca.SX.sym("scale")
    lo_u, hi_u, g_u = _torque_limit_parts(robot, qd, u, scale)
    ys, yds, ydds = (ca.SX.sym(k, 1) for k in ("y", "yd", "ydd"))
    sub = lambda e: ca.substitute(ca.substitute(ca.substitute(e, s, ys), sd, yds), sdd, ydds)  # noqa: E731
    ID = ca.Function("id_path", [ys, yds, ydds], [sub(tau)], ["y", "yd", "ydd"], ["u"])
    cc = ca.Function("torque_limits", [ys, yds, u, scale], [sub(g_u)], ["y", "yd", "u", "scale"], ["g"]) if g_u is not None else None
    pc, plo, phi = None, None, None
    if velocity_limits:
        pc = ca.Function("path_constraints", [ys, yds], [sub(qd)], ["y", "yd"], ["g"])
        plo, phi = -robot.limits.qd_max, robot.limits.qd_max
    key = hashlib.sha256((robot.fingerprint() + wp.tobytes().hex() + str(velocity_limits)).encode()).hexdigest()
    system = SecondOrderSystem(
        name=robot.name, dim=1, n_u=robot.dof, inverse_dynamics=ID, u_lower=lo_u, u_upper=hi_u, control_constraints=cc,
        path_constraints=pc, path_lower=plo, path_upper=phi, y_lower=np.array([0.0]), y_upper=np.array([S]), key=key,
        linear_controls=False, symbolic="MX",
    )
    prob = CollocationProblem(system, N, cost="time", settings=settings)
    # A slow initial guess (about 3 s per metre of path): feasible torques, IPOPT shortens it.
    T0 = max(0.5, 3.0 * S)
    raw = prob.solve([0.0], [S], [v0], [v1], T0, torque_reserve=torque_reserve)
    sv, sdv = raw.x[:, 0], raw.xd[:, 0]
    sddv = raw.xdd[:, 0]
    pfun = ca.Function("p", [s], [p_expr, dp, ddp])
    P, dP, ddP = (np.asarray(a, float).reshape(dim, -1).T for a in pfun(sv[None, :]))
    X = P
    Xd = dP * sdv[:, None]
    Xdd = dP * sddv[:, None] + ddP * (sdv**2)[:, None]
    jm = joint_map(robot)
    ok = np.all(np.isfinite(X))
    q, qd, qdd = jm(X, Xd, Xdd) if ok else (X, Xd, Xdd)
    b = hermite_interval_bounds(raw.t, X, Xd)
    return dataclasses.replace(
        raw, x=X, xd=Xd, xdd=Xdd, q=q, qd=qd, qdd=qdd, start=wp[0].copy(), goal=wp[-1].copy(), start_vel=Xd[0].copy(),
        goal_vel=Xd[-1].copy(), xd_bound=b.xd_norm, xdd_bound=b.xdd_norm, xd_bound_axis=b.xd_axis, xdd_bound_axis=b.xdd_axis,
        q_range=_q_range(jm, raw.t, X, Xd) if ok else raw.q_range, cost_name="time_along_path", joint_map=jm, xdd_centre=None,
        solver_state=None,
    )
