"""The plant simulator: a robot tracking a reference under computed-torque + PD control.

:func:`simulate` integrates a *plant* model with fixed-step RK4 (default 1 kHz) while a
computed-torque controller that uses a possibly different *controller* model (method.md §6)

    tau_cmd = M_c(q_m) (qdd_ref + kv (qd_ref - qd_m) + kp (q_ref - q_m)) + N_c(q_m, qd_m)

tracks a joint-space reference.  The commanded torque is saturated at the plant's torque limits
(at the true joint speed, since the amplifiers see the motor's speed), passes the plant's
actuator delay and torque gain, and is held constant over each control period (zero-order hold).
An optional disturbance ``w`` is added to the plant's joint acceleration,
``qdd = FD_plant(q, qd, tau) + w`` — the "modelling error as joint-acceleration disturbance" of
the thesis, the class the feasibility bounds assume.  Sensor models (encoder quantisation,
position, velocity and torque noise, seeded) make the log look like measurements.

This is how deformopt produces measurement logs from a plant with hidden effects, and how the
feasibility bounds are checked in closed loop.
"""

from __future__ import annotations

import enum
import logging
import math
import weakref
from dataclasses import dataclass, field
from typing import Callable

import casadi as ca
import numpy as np

from ._validate import finite_array, increasing_grid
from .errors import InputError
from .feasibility import held_loop_rows
from .models.robot import Robot

__all__ = [
    "Disturbance",
    "DisturbanceKind",
    "Integrator",
    "Reference",
    "SensorModel",
    "SimulationLog",
    "SimulationSettings",
    "simulate",
    "simulate_open_loop",
    "linearised_worst_torque",
    "worst_initial_error",
    "TorqueRatios",
    "torque_ratios",
    "worst_case_ratios",
    "intersample_disturbance",
]

log = logging.getLogger(__name__)


# ------------------------------------------------------------------------------------------------
# Reference
# ------------------------------------------------------------------------------------------------
def _quintic_hermite(t_nodes, y, yd, ydd, t):
    """C2 quintic Hermite through values, slopes and curvatures at the nodes, at times ``t``."""
    idx = np.clip(np.searchsorted(t_nodes, t, side="right") - 1, 0, len(t_nodes) - 2)
    h = (t_nodes[idx + 1] - t_nodes[idx])[:, None]
    s = ((t - t_nodes[idx])[:, None]) / h
    y0, y1 = y[idx], y[idx + 1]
    v0, v1 = yd[idx] * h, yd[idx + 1] * h
    a0, a1 = ydd[idx] * h**2, ydd[idx + 1] * h**2
    # Coefficients of p(s) = c0 + c1 s + ... + c5 s^5 matching p, p', p'' at s = 0 and 1.
    c0, c1, c2 = y0, v0, a0 / 2
    d = y1 - (c0 + c1 + c2)
    e = v1 - (c1 + 2 * c2)
    f = a1 - 2 * c2
    c3 = 10 * d - 4 * e + f / 2
    c4 = -15 * d + 7 * e - f
    c5 = 6 * d - 3 * e + f / 2
    p = c0 + s * (c1 + s * (c2 + s * (c3 + s * (c4 + s * c5))))
    dp = c1 + s * (2 * c2 + s * (3 * c3 + s * (4 * c4 + s * 5 * c5)))
    ddp = 2 * c2 + s * (6 * c3 + s * (12 * c4 + s * 20 * c5))
    return p, dp / h, ddp / h**2


@dataclass(frozen=True)
class Reference:
    """A joint-space reference ``q_ref(t)`` with its derivatives, on ``[t0, t1]``.

    Build one with :meth:`from_joint`, :meth:`from_task` or :meth:`from_function`.  Beyond
    ``t1`` the reference holds its final position with zero velocity and acceleration.
    """

    t0: float
    t1: float
    dof: int
    _fn: Callable = field(repr=False)

    def evaluate(self, t) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(q, qd, qdd)`` at times ``t`` (N,): each ``(N, dof)`` in rad, rad/s, rad/s^2."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        inside = np.clip(t, self.t0, self.t1)
        q, qd, qdd = self._fn(inside)
        # (a rounding tolerance: the simulator's clock dt * k and a sampler's k / rate may differ
        # by an ulp at the final instant, which must not count as "after the end")
        after = t > self.t1 + 1e-12 * max(1.0, abs(self.t1))
        if np.any(after):
            qd = np.where(after[:, None], 0.0, qd)
            qdd = np.where(after[:, None], 0.0, qdd)
        return q, qd, qdd

    @classmethod
    def from_joint(cls, t, q, qd, qdd) -> "Reference":
        """A reference through joint samples, C2 quintic Hermite between them.

        Parameters
        ----------
        t : (N,) array, s, strictly increasing
        q, qd, qdd : (N, dof) arrays, rad, rad/s, rad/s^2
        """
        t = increasing_grid("t", t)
        q = finite_array("q", q, shape=(len(t), None))
        dof = q.shape[1]
        qd = finite_array("qd", qd, shape=(len(t), dof))
        qdd = finite_array("qdd", qdd, shape=(len(t), dof))
        return cls(float(t[0]), float(t[-1]), dof, lambda tt: _quintic_hermite(t, q, qd, qdd, tt))

    @classmethod
    def from_task(cls, robot: Robot, t, x, xd, xdd, *, check_limits: bool = True) -> "Reference":
        """A reference from task-space samples, converted with the robot's IK.

        Between samples the joint reference is the quintic Hermite of the converted samples,
        which agrees with the IK of the task interpolant to the sampling's interpolation error.
        ``check_limits`` checks the joint position limits (off for motions whose limits were
        verified with a tolerance, such as optima that ride an active joint limit).
        """
        q, qd, qdd = robot.task_to_joint(x, xd, xdd, check_limits=check_limits)
        return cls.from_joint(t, q, qd, qdd)

    @classmethod
    def from_function(cls, fn: Callable, t0: float, t1: float, dof: int) -> "Reference":
        """A reference from ``fn(t: float) -> (q, qd, qdd)`` (each ``(dof,)``)."""

        def batch(tt):
            rows = [fn(float(s)) for s in tt]
            return tuple(np.array([r[i] for r in rows], dtype=float) for i in range(3))

        if not t1 > t0:
            raise InputError(f"reference interval must have t1 > t0, got [{t0}, {t1}]")
        return cls(float(t0), float(t1), int(dof), batch)


# ------------------------------------------------------------------------------------------------
# Disturbances and sensors
# ------------------------------------------------------------------------------------------------
class DisturbanceKind(enum.Enum):
    BOUNDED = "bounded"
    BANG_BANG = "bang_bang"
    ENERGY = "energy"
    FUNCTION = "function"
    HELD = "held"


@dataclass(frozen=True)
class Disturbance:
    """A joint-acceleration disturbance ``w(t)`` (rad/s^2) added to the plant's ``qdd``.

    Use the constructors: :meth:`bounded`, :meth:`bang_bang`, :meth:`energy`, :meth:`function`.
    """

    kind: DisturbanceKind
    delta: np.ndarray | None = None
    hold: float = 0.05
    switch_times: tuple = ()
    signs: np.ndarray | None = None
    d: float = 0.0
    duration: float = 0.0
    seed: int = 0
    fn: Callable | None = field(default=None, repr=False)
    values: np.ndarray | None = field(default=None, repr=False)
    t0: float = 0.0

    @classmethod
    def bounded(cls, delta, *, seed: int = 0, hold: float = 0.05) -> "Disturbance":
        """Random, amplitude bounded: ``|w_i| <= delta_i``, uniform, piecewise constant over ``hold`` s."""
        delta = _nonneg("delta", delta)
        if not hold > 0:
            raise InputError(f"hold must be > 0 s, got {hold}")
        return cls(DisturbanceKind.BOUNDED, delta=delta, hold=float(hold), seed=int(seed))

    @classmethod
    def bang_bang(cls, delta, switch_times=(), signs=None) -> "Disturbance":
        """``w_i = ±delta_i``: starts at ``signs`` (default +1) and flips sign at each switch time.

        The worst case for the tracking error at a time ``T`` is ``w(t) = delta sign(g(T - t))``
        with ``g`` the error impulse response: constant for the position error of a critically
        damped loop, one switch at ``T - 1/omega`` for the velocity error.
        """
        delta = _nonneg("delta", delta)
        signs = np.ones_like(delta) if signs is None else finite_array("signs", signs, shape=delta.shape)
        return cls(DisturbanceKind.BANG_BANG, delta=delta, switch_times=tuple(sorted(float(s) for s in switch_times)), signs=np.sign(signs))

    @classmethod
    def energy(cls, d: float, duration: float, *, seed: int = 0, hold: float = 0.05) -> "Disturbance":
        """Random, energy bounded: ``sqrt(int |w|^2 dt) = d`` over ``[0, duration]``, zero after."""
        if not np.isfinite(d) or d < 0:
            raise InputError(f"energy bound d must be finite and >= 0, got {d}")
        if not duration > 0:
            raise InputError(f"duration must be > 0 s, got {duration}")
        return cls(DisturbanceKind.ENERGY, d=float(d), duration=float(duration), seed=int(seed), hold=float(hold))

    @classmethod
    def function(cls, fn: Callable) -> "Disturbance":
        """``fn(t, q, qd) -> w`` ((dof,) rad/s^2) from the true state."""
        if not callable(fn):
            raise InputError("Disturbance.function needs a callable fn(t, q, qd) -> w")
        return cls(DisturbanceKind.FUNCTION, fn=fn)

    @classmethod
    def held(cls, t0: float, period: float, values) -> "Disturbance":
        """``w(t) = values[j]`` on ``[t0 + j period, t0 + (j + 1) period)``, zero outside (rad/s^2).

        Parameters
        ----------
        t0 : float, s
        period : float, s
            Usually the control period, so that one value acts over each period.
        values : array_like, shape (J, dof)
        """
        values = finite_array("values", values)
        if values.ndim != 2:
            raise InputError(f"values must have shape (J, dof), got {values.shape}")
        if not (np.isfinite(period) and period > 0):
            raise InputError(f"period must be > 0 s, got {period}")
        values = values.copy()
        values.setflags(write=False)
        return cls(DisturbanceKind.HELD, values=values, hold=float(period), t0=float(t0))

    @classmethod
    def worst_case(cls, result, time: float, joint: int, direction: float = 1.0) -> "Disturbance":
        """The disturbance in the result's class that maximises the linearised commanded torque.

        For the controller the result is run with (zero-order hold at ``result.rate_hz``, the
        result's gains, zero error at the start), the commanded torque of ``joint`` at the
        control instant nearest ``time``, linearised about the reference, is
        ``tau_i = tau_ref,i + sum_j (A_ij e_j + B_ij ed_j)`` with ``A_ij = M_ij kp_j -
        dID_i/dq_j`` and ``B_ij = M_ij kv_j - dID_i/dqd_j``; each ``(e_j, ed_j)`` at the
        instant is a sum over the earlier periods of the held loop's kernel times ``w_j``
        there.  ``linf``: ``w_j = direction delta_j sign(kernel)`` on every period (bang-bang,
        held per period, as :func:`simulate` applies a disturbance).  ``paper``: the torque
        disturbance ``tau_d = M w`` aligned with its kernel (Cauchy-Schwarz), scaled to the
        energy bound ``d``.

        Parameters
        ----------
        result : deformopt.retarget.RetargetResult
            An accepted result (its samples, gains, disturbance bound, robot and rate).
        time : float, s
            When the torque should peak (snapped to a control instant of the motion).
        joint : int
            0-based joint index.
        direction : {+1, -1}
            Maximise (+1) or minimise (-1) the torque.

        Returns
        -------
        Disturbance
            A :meth:`held` disturbance, zero after ``time``.
        """
        values, _ = _worst_values(result, time, joint, direction)
        return cls.held(float(result.t[0]), 1.0 / float(result.rate_hz), values)

    def _schedule(self, times: np.ndarray, dof: int) -> np.ndarray | None:
        """Precomputed ``w`` at every control step (all kinds but FUNCTION)."""
        rng = np.random.default_rng(self.seed)
        if self.kind is DisturbanceKind.BOUNDED:
            _check_len("delta", self.delta, dof)
            slot = np.floor((times - times[0]) / self.hold).astype(int)
            values = rng.uniform(-1.0, 1.0, (slot.max() + 1, dof)) * self.delta
            return values[slot]
        if self.kind is DisturbanceKind.BANG_BANG:
            _check_len("delta", self.delta, dof)
            flips = np.searchsorted(np.asarray(self.switch_times), times, side="right")
            return self.delta * self.signs * np.where(flips % 2 == 0, 1.0, -1.0)[:, None]
        if self.kind is DisturbanceKind.HELD:
            _check_len("values' columns", self.values[0], dof)
            slot = np.floor((times - self.t0) / self.hold + 1e-9).astype(int)
            inside = (slot >= 0) & (slot < self.values.shape[0])
            return np.where(inside[:, None], self.values[np.clip(slot, 0, self.values.shape[0] - 1)], 0.0)
        if self.kind is DisturbanceKind.ENERGY:
            slot = np.floor((times - times[0]) / self.hold).astype(int)
            raw = rng.normal(size=(slot.max() + 1, dof))[slot]
            active = (times - times[0]) < self.duration
            raw[~active] = 0.0
            dt = np.diff(times).mean() if len(times) > 1 else 1.0
            energy = np.sqrt(np.sum(raw**2) * dt)
            return raw * (self.d / energy) if energy > 0 else raw
        return None


def _worst_values(result, time: float, joint: int, direction: float):
    """Per-period values (k + 1, dof) of :meth:`Disturbance.worst_case` and the linearised
    commanded torque (N m) they give at the control instant ``k`` nearest ``time``."""
    if not getattr(result, "accepted", False):
        raise InputError("worst_case needs an accepted retarget result (a rejected one has no motion)")
    robot = result.robot
    n = robot.dof
    if int(joint) != joint or not (0 <= int(joint) < n):
        raise InputError(f"joint must be an integer in [0, {n}), got {joint!r}")
    if direction not in (1, -1):
        raise InputError(f"direction must be +1 or -1, got {direction!r}")
    t = np.asarray(result.t, dtype=float)
    dt = 1.0 / float(result.rate_hz)
    k = int(np.clip(np.round((float(time) - t[0]) / dt), 0, t.size - 1))
    q, qd, qdd = result.q[k], result.qd[k], result.qdd[k]
    kernel = _torque_kernel(robot, q, qd, qdd, result.gains.kp, result.gains.kv, dt, k)[int(joint)]
    mode = getattr(result.disturbance.mode, "value", result.disturbance.mode)
    if mode == "linf":
        delta = np.broadcast_to(np.asarray(result.disturbance.bound, dtype=float), (n,))
        values = direction * delta * np.sign(kernel)  # (k, n): period p = 0 .. k-1
    elif k == 0:
        values = np.zeros((0, n))
    else:
        # tau_d = M w: tau_d's kernel is M^-T applied to w's, along the reference.
        minv = np.linalg.inv(robot.mass_matrix(result.q[:k]))
        kt = np.einsum("pji,pj->pi", minv, kernel)
        energy = float(np.sqrt(np.sum(kt**2) * dt))
        tau_d = direction * float(result.disturbance.bound) * kt / energy if energy > 0 else np.zeros_like(kt)
        values = np.einsum("pij,pj->pi", minv, tau_d)
    tau = float(robot.inverse_dynamics(q, qd, qdd)[int(joint)] + np.sum(kernel * values))
    return np.vstack([values, np.zeros((1, n))]), tau


def worst_initial_error(result, time: float, joint: int, direction: float, e0, ed0) -> tuple[np.ndarray, np.ndarray]:
    """The corner of the initial-error box ``|e(0)| <= e0``, ``|ed(0)| <= ed0`` (rad, rad/s)
    whose decaying response drives the linearised commanded torque of ``joint`` at the control
    instant nearest ``time`` furthest in ``direction`` (see :meth:`Disturbance.worst_case`).

    Returns
    -------
    e, ed : numpy.ndarray, shape (dof,)
        Start the plant at ``q_ref(0) - e``, ``qd_ref(0) - ed``.
    """
    robot = result.robot
    n = robot.dof
    e0 = np.abs(finite_array("e0", e0, shape=(n,)))
    ed0 = np.abs(finite_array("ed0", ed0, shape=(n,)))
    dt = 1.0 / float(result.rate_hz)
    t = np.asarray(result.t, dtype=float)
    k = int(np.clip(np.round((float(time) - t[0]) / dt), 0, t.size - 1))
    a_coef, b_coef = _torque_coefficients(robot, result.q[k], result.qd[k], result.qdd[k], result.gains.kp, result.gains.kv)
    x = np.sqrt(np.asarray(result.gains.kp, float)) * dt
    a, b = held_loop_rows((a_coef[int(joint)], b_coef[int(joint)] / dt), x, np.float64(k))
    return direction * np.sign(a) * e0, direction * np.sign(b) * ed0


@dataclass(frozen=True)
class TorqueRatios:
    """Peak commanded torque of a closed-loop run against the limit and the proven bound.

    Attributes
    ----------
    limit : float
        ``max |tau_cmd| / tau_limit`` over time and joints (the limit at the true speed).
    bound : float
        ``max |tau_cmd| / bound`` with the report's per-interval bound.
    """

    limit: float
    bound: float


def torque_ratios(result, log: "SimulationLog") -> TorqueRatios:
    """:class:`TorqueRatios` of ``log``, a run of the accepted ``result``."""
    lo, hi = result.robot.limits.torque.numeric(log.qd_true)
    tau = log.tau_cmd
    with np.errstate(divide="ignore", invalid="ignore"):
        lim = np.where(tau >= 0, tau / hi, tau / lo)
        bnd = np.abs(tau) / result.torque_bound_at(log.t)
    return TorqueRatios(limit=float(np.nanmax(lim)), bound=float(np.nanmax(bnd)))


def worst_case_ratios(result, initial_error=None) -> TorqueRatios:
    """One adversarial closed-loop run of an accepted result: :class:`TorqueRatios`.

    :meth:`Disturbance.worst_case` for the interval and joint closest to its limit
    (``result.closest_to_limit()``), from the corner of the initial-error box
    ``initial_error = (e0, ed0)`` (rad, rad/s; default zero error) that drives that torque
    furthest (:func:`worst_initial_error`), at the result's rate and gains.
    """
    t_peak, joint, direction = result.closest_to_limit()
    worst = Disturbance.worst_case(result, t_peak, joint, direction)
    start = None if initial_error is None else worst_initial_error(result, t_peak, joint, direction, *initial_error)
    return torque_ratios(result, result.simulate(disturbance=worst, initial_error=start))


def intersample_disturbance(result) -> np.ndarray:
    """A measured estimate (not a bound) of what the sampled controller adds between its instants
    on an accepted motion, as an equivalent joint-acceleration disturbance.

    The torque proof covers the zero-order hold's effect on the error loop, but leaves two
    ``O(dt)`` effects to the disturbance class: the reference acceleration changing within a
    control period (the controller holds ``qdd_d(t_k)``) and the plant's ``M^-1 (tau - N)``
    drifting within it (README, "Guarantees").  Run undisturbed, with the controller's own model
    as the plant and no initial error, the closed loop's PD output ``u = kp e + kv ed`` is due to
    them alone.  A disturbance ``|w_i| <= delta_i`` can drive ``|u_i|`` up to
    ``(1 + 2 / e^2) delta_i``, so ``max |u_i| / (1 + 2 / e^2)`` is the smallest amplitude that
    explains what the run shows.  Where it is not small against the checker's ``delta``, enlarge
    ``delta`` by it (or use a faster controller).

    Parameters
    ----------
    result : deformopt.retarget.RetargetResult
        An accepted motion (its gains and ``rate_hz`` are used).

    Returns
    -------
    numpy.ndarray, shape (dof,)
        rad/s^2 per joint.
    """
    log = result.simulate(disturbance=Disturbance.bounded(np.zeros(result.robot.dof)))
    u = result.gains.kp * log.error + result.gains.kv * log.error_rate
    return np.abs(u).max(axis=0) / (1.0 + 2.0 * math.exp(-2.0))


def linearised_worst_torque(result, time: float, joint: int, direction: float = 1.0) -> float:
    """The commanded torque (N m) of ``joint`` at the control instant nearest ``time`` under
    :meth:`Disturbance.worst_case`, linearised about the reference (what it maximises)."""
    return _worst_values(result, time, joint, direction)[1]


def _torque_coefficients(robot: Robot, q, qd, qdd, kp, kv):
    """``A, B`` (dof, dof): the linearised commanded torque ``tau = ID(q - e, qd - ed, qdd +
    kp e + kv ed) ~ tau_ref + A e + B ed`` at the reference state (central differences)."""
    n = robot.dof
    q, qd, qdd = (np.asarray(a, dtype=float) for a in (q, qd, qdd))
    kp, kv = np.asarray(kp, float), np.asarray(kv, float)
    h = 1e-6
    step = h * np.eye(n)
    zero = np.zeros((n, n))
    # One batched call: rows q + h e_j, q - h e_j, then the same for qd.
    qs = np.vstack([q + step, q - step, q + zero, q + zero])
    vs = np.vstack([qd + zero, qd + zero, qd + step, qd - step])
    tau = robot.inverse_dynamics(qs, vs, np.broadcast_to(qdd, qs.shape))
    dq = ((tau[:n] - tau[n : 2 * n]) / (2 * h)).T
    dv = ((tau[2 * n : 3 * n] - tau[3 * n :]) / (2 * h)).T
    m = robot.mass_matrix(q)
    return m * kp[None, :] - dq, m * kv[None, :] - dv


def _torque_kernel(robot: Robot, q, qd, qdd, kp, kv, dt: float, k: int) -> np.ndarray:
    """(dof, k, dof): the linearised commanded torque of each joint ``i`` at control instant
    ``k`` per unit held disturbance of joint ``j`` in period ``p = 0 .. k-1``.

    Uses the held loop's transition (:func:`deformopt.feasibility.held_loop_rows`, the one
    definition of it): the error after ``m`` more periods of a unit held ``w`` is
    ``-c^T Phi^m (1/2, 1) dt^2`` in the normalised state ``(e, ed dt)``.
    """
    n = robot.dof
    kp = np.asarray(kp, float)
    a_coef, b_coef = _torque_coefficients(robot, q, qd, qdd, kp, kv)
    x = np.sqrt(kp) * dt
    lag = np.arange(k - 1, -1, -1, dtype=float)[:, None]  # m = k - 1 - p for period p
    out = np.empty((n, k, n))
    for i in range(n):
        a, b = held_loop_rows((a_coef[i][None, :], b_coef[i][None, :] / dt), x[None, :], lag)
        out[i] = -(0.5 * a + b) * dt * dt
    return out


def _nonneg(name, value) -> np.ndarray:
    arr = finite_array(name, value)
    arr = np.atleast_1d(arr)
    if np.any(arr < 0):
        raise InputError(f"{name} must be >= 0, got {arr.tolist()}")
    return arr


def _check_len(name, arr, dof):
    if arr.shape != (dof,):
        raise InputError(f"{name} must have {dof} values (one per joint), got {arr.shape}")


@dataclass(frozen=True)
class SensorModel:
    """Measurement models (all seeded; zero means ideal).

    Attributes
    ----------
    encoder_resolution : float, rad
        Quantisation step of the joint encoders (``q_m = round(q / res) * res``).
    position_noise, velocity_noise : float
        Standard deviation of white noise on measured position (rad) and velocity (rad/s).
        The velocity is the true one plus noise (a tachometer or observer).
    torque_noise : float, N m
        Standard deviation of white noise on the torque the drives report.
    seed : int
    """

    encoder_resolution: float = 0.0
    position_noise: float = 0.0
    velocity_noise: float = 0.0
    torque_noise: float = 0.0
    seed: int = 0

    def __post_init__(self):
        for k in ("encoder_resolution", "position_noise", "velocity_noise", "torque_noise"):
            v = getattr(self, k)
            if not np.isfinite(v) or v < 0:
                raise InputError(f"SensorModel.{k} must be finite and >= 0, got {v}")


class Integrator(enum.Enum):
    RK4 = "rk4"
    EULER = "euler"


@dataclass(frozen=True)
class SimulationSettings:
    """Fixed-step settings.

    Attributes
    ----------
    dt : float, s
        Control period and integration step (default 1 ms = 1 kHz).
    integrator : Integrator
        ``RK4`` (default) or ``EULER`` (semi-implicit; for tests of the integrator only).
    substeps : int
        Integration steps per control period (torque held constant over the period).
    saturate : bool
        Clip the commanded torque at the plant's limits (the log marks saturated samples).
    duration : float or None, s
        Simulated time; ``None`` = the reference's length.
    """

    dt: float = 1e-3
    integrator: Integrator = Integrator.RK4
    substeps: int = 1
    saturate: bool = True
    duration: float | None = None

    def __post_init__(self):
        if not (np.isfinite(self.dt) and self.dt > 0):
            raise InputError(f"dt must be > 0 s, got {self.dt}")
        if not isinstance(self.integrator, Integrator):
            object.__setattr__(self, "integrator", Integrator(self.integrator))
        if int(self.substeps) < 1:
            raise InputError(f"substeps must be >= 1, got {self.substeps}")
        if self.duration is not None and not self.duration > 0:
            raise InputError(f"duration must be > 0 s, got {self.duration}")


@dataclass(frozen=True)
class SimulationLog:
    """What a simulation recorded, one row per control step.

    Attributes
    ----------
    t : (N,) array, s
    q, qd : (N, dof) arrays
        Measured position (rad) and velocity (rad/s), after the sensor models.
    q_true, qd_true, qdd_true : (N, dof) arrays
        The plant's true state and acceleration.
    q_ref, qd_ref, qdd_ref : (N, dof) arrays
        The reference.
    tau_cmd : (N, dof) array, N m
        Controller output before saturation.
    tau : (N, dof) array, N m
        The torque the drives report: the saturated command, plus torque noise.
    tau_applied : (N, dof) array, N m
        The physical joint torque: torque gain times the delayed saturated command.
    w : (N, dof) array, rad/s^2
        The injected joint-acceleration disturbance.
    saturated : (N, dof) bool array

    The measurement-log CSV format is owned by :mod:`deformopt.validation` (``write_log``,
    ``simulate_log``): a log holds only measured quantities, never this object's true state.
    """

    t: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    q_true: np.ndarray
    qd_true: np.ndarray
    qdd_true: np.ndarray
    q_ref: np.ndarray
    qd_ref: np.ndarray
    qdd_ref: np.ndarray
    tau_cmd: np.ndarray
    tau: np.ndarray
    tau_applied: np.ndarray
    w: np.ndarray
    saturated: np.ndarray
    robot_name: str = ""

    @property
    def error(self) -> np.ndarray:
        """Tracking error ``e = q_ref - q_true`` (N, dof), rad."""
        return self.q_ref - self.q_true

    @property
    def error_rate(self) -> np.ndarray:
        """``ed = qd_ref - qd_true`` (N, dof), rad/s."""
        return self.qd_ref - self.qd_true


# ------------------------------------------------------------------------------------------------
# Integration
# ------------------------------------------------------------------------------------------------
_STEP_CACHE: "weakref.WeakKeyDictionary[Robot, dict]" = weakref.WeakKeyDictionary()


def _step_function(robot: Robot, integrator: Integrator, substeps: int) -> ca.Function:
    """One control period of the plant: ``(q, qd, tau, w, dt) -> (q, qd)`` (built once per plant)."""
    cache = _STEP_CACHE.setdefault(robot, {})
    key = (integrator, substeps)
    if key in cache:
        return cache[key]
    n = robot.dof
    q, qd, tau, w = (ca.SX.sym(k, n) for k in ("q", "qd", "tau", "w"))
    dt = ca.SX.sym("dt")
    fd = robot.functions.qdd
    h = dt / substeps
    qk, vk = q, qd
    for _ in range(substeps):
        if integrator is Integrator.RK4:
            a1 = fd(qk, vk, tau) + w
            a2 = fd(qk + h / 2 * vk, vk + h / 2 * a1, tau) + w
            v2 = vk + h / 2 * a1
            v3 = vk + h / 2 * a2
            a3 = fd(qk + h / 2 * v2, v3, tau) + w
            v4 = vk + h * a3
            a4 = fd(qk + h * v3, v4, tau) + w
            qk, vk = qk + h / 6 * (vk + 2 * v2 + 2 * v3 + v4), vk + h / 6 * (a1 + 2 * a2 + 2 * a3 + a4)
        else:
            vk = vk + h * (fd(qk, vk, tau) + w)
            qk = qk + h * vk
    fn = ca.Function("plant_step", [q, qd, tau, w, dt], [qk, vk], ["q", "qd", "tau", "w", "dt"], ["q_next", "qd_next"])
    cache[key] = fn
    return fn


def _gains(robot: Robot, kp, kv):
    kp = robot.gains.kp if kp is None else finite_array("kp", kp, shape=(robot.dof,))
    kv = robot.gains.kv if kv is None else finite_array("kv", kv, shape=(robot.dof,))
    if np.any(kp <= 0) or np.any(kv <= 0):
        raise InputError(f"PD gains must be positive, got kp = {np.asarray(kp).tolist()}, kv = {np.asarray(kv).tolist()}")
    return np.asarray(kp, float), np.asarray(kv, float)


def _closed_loop_step(plant: Robot, controller: Robot, settings: SimulationSettings, resolution: float, slots: int) -> ca.Function:
    """One control period of plant + controller as a casadi function (built once, mapped over time).

    State: true ``q, qd`` and a buffer of the last ``slots`` saturated commands (newest first,
    for the actuator delay).  Inputs per step: reference, disturbance, sensor noise, gains.
    Outputs: measured state, commanded / saturated / delayed torque, true acceleration.
    """
    n = plant.dof
    q, qd, qref, qdref, qddref, w, nq, nv, kp, kv = (ca.SX.sym(k, n) for k in ("q", "qd", "qref", "qdref", "qddref", "w", "nq", "nv", "kp", "kv"))
    buf = ca.SX.sym("buf", n * slots)
    qm = (ca.floor(q / resolution + 0.5) * resolution if resolution > 0 else q) + nq
    qdm = qd + nv
    u = kv * (qdref - qdm) + kp * (qref - qm)
    tau_cmd = controller.functions.tau(qm, qdm, qddref + u)
    lo, hi = plant.limits.torque.symbolic(qd)
    tau_sat = ca.fmin(ca.fmax(tau_cmd, lo), hi) if settings.saturate else tau_cmd
    hist = [tau_sat] + [buf[i * n : (i + 1) * n] for i in range(slots - 1)]
    delay = plant.effect("actuator_delay").delay if plant.has_effect("actuator_delay") else np.zeros(n)
    lag = delay / settings.dt
    tau_del = []
    for j in range(n):
        i0 = int(np.floor(lag[j]))
        frac = float(lag[j] - i0)
        a = hist[i0][j]
        tau_del.append(a if frac == 0 else a + frac * (hist[i0 + 1][j] - a))
    tau_del = ca.vertcat(*tau_del)
    step = _step_function(plant, settings.integrator, settings.substeps)
    q_next, qd_next = step(q, qd, tau_del, w, settings.dt)
    qdd = plant.functions.qdd(q, qd, tau_del) + w
    state = ca.vertcat(q, qd, buf)
    state_next = ca.vertcat(q_next, qd_next, *hist[:slots])
    outs = ca.vertcat(qm, qdm, tau_cmd, tau_sat, tau_del, qdd)
    return ca.Function(
        "closed_loop_step",
        [state, ca.vertcat(qref, qdref, qddref, w, nq, nv, kp, kv)],
        [state_next, outs],
        ["state", "inputs"],
        ["state_next", "outputs"],
    )


def simulate(
    plant: Robot,
    reference: Reference,
    *,
    controller: Robot | None = None,
    kp=None,
    kv=None,
    settings: SimulationSettings = SimulationSettings(),
    disturbance: Disturbance | None = None,
    sensors: SensorModel | None = None,
    q0=None,
    qd0=None,
) -> SimulationLog:
    """Simulate the plant tracking ``reference`` under computed-torque + PD control.

    Parameters
    ----------
    plant : Robot
        The "real" robot (all its effects act, including ``actuator_delay``).
    reference : Reference
        Joint-space reference.
    controller : Robot, optional
        The model inside the controller (default: the plant itself, i.e. a perfect model).
    kp, kv : (dof,) arrays, optional
        PD gains (1/s^2, 1/s); default: the controller's ``gains``.
    settings : SimulationSettings
    disturbance : Disturbance, optional
        Joint-acceleration disturbance added to the plant.
    sensors : SensorModel, optional
        Measurement models; the controller sees the measured state.
    q0, qd0 : (dof,) arrays, optional
        Initial true state; default: the reference at its start (zero initial error).

    Returns
    -------
    SimulationLog

    Notes
    -----
    The controller is sampled (zero-order hold at ``settings.dt``), so even with a perfect model
    the tracking error is not zero but ``O(dt)`` (the reference acceleration changes within a
    period); with a perfect model the error equation is linear, so the error under a
    disturbance is the continuous-time response plus this sampling error.  The whole run is one
    casadi ``mapaccum`` over the steps (fast); a :meth:`Disturbance.function` disturbance needs
    the true state at every step and runs step by step in Python (slower).
    """
    controller = plant if controller is None else controller
    n = plant.dof
    if controller.dof != n or reference.dof != n:
        raise InputError(f"plant ({n} joints), controller ({controller.dof}) and reference ({reference.dof}) must have the same dof")
    kp, kv = _gains(controller, kp, kv)
    dt = float(settings.dt)
    duration = settings.duration if settings.duration is not None else reference.t1 - reference.t0
    steps = int(round(duration / dt))
    if steps < 1:
        raise InputError(f"duration {duration} s is shorter than one step dt = {dt} s")
    N = steps + 1
    times = reference.t0 + dt * np.arange(N)
    q_ref, qd_ref, qdd_ref = reference.evaluate(times)
    q = q_ref[0].copy() if q0 is None else finite_array("q0", q0, shape=(n,)).copy()
    qd = qd_ref[0].copy() if qd0 is None else finite_array("qd0", qd0, shape=(n,)).copy()

    rng = np.random.default_rng(sensors.seed if sensors else 0)
    zeros = np.zeros((N, n))
    nq = rng.normal(0, sensors.position_noise, (N, n)) if sensors and sensors.position_noise > 0 else zeros
    nv = rng.normal(0, sensors.velocity_noise, (N, n)) if sensors and sensors.velocity_noise > 0 else zeros
    nt = rng.normal(0, sensors.torque_noise, (N, n)) if sensors and sensors.torque_noise > 0 else zeros
    resolution = sensors.encoder_resolution if sensors else 0.0
    delay = plant.effect("actuator_delay").delay if plant.has_effect("actuator_delay") else np.zeros(n)
    slots = int(np.floor(np.max(delay) / dt)) + 2
    fn = _closed_loop_step(plant, controller, settings, resolution, slots)

    # The delay buffer starts full of the first command: the drive held it before t0.
    first = np.asarray(fn(np.concatenate([q, qd, np.zeros(n * slots)]), np.concatenate([q_ref[0], qd_ref[0], qdd_ref[0], zeros[0], nq[0], nv[0], kp, kv]))[1]).ravel()
    buf0 = np.tile(first[3 * n : 4 * n], slots)
    state0 = np.concatenate([q, qd, buf0])
    gains = np.tile(np.concatenate([kp, kv]), (N, 1))

    if disturbance is None or disturbance.kind is not DisturbanceKind.FUNCTION:
        w = disturbance._schedule(times, n) if disturbance is not None else zeros
        inputs = np.hstack([q_ref, qd_ref, qdd_ref, w, nq, nv, gains]).T
        states, outs = fn.mapaccum("closed_loop", N)(state0, inputs)
        states = np.asarray(states, dtype=float).T
        outs = np.asarray(outs, dtype=float).T
        true = np.vstack([state0[None, : 2 * n], states[:-1, : 2 * n]])
    else:
        w = np.empty((N, n))
        true = np.empty((N, 2 * n))
        outs = np.empty((N, 6 * n))
        state = state0
        for k in range(N):
            true[k] = state[: 2 * n]
            w[k] = finite_array("w", disturbance.fn(times[k], state[:n], state[n : 2 * n]), shape=(n,))
            nxt, o = fn(state, np.concatenate([q_ref[k], qd_ref[k], qdd_ref[k], w[k], nq[k], nv[k], kp, kv]))
            state = np.asarray(nxt, dtype=float).ravel()
            outs[k] = np.asarray(o, dtype=float).ravel()
    if not np.all(np.isfinite(true)):
        k = int(np.argmax(~np.all(np.isfinite(true), axis=1)))
        raise InputError(f"simulation diverged at t = {times[k]:.4f} s; reduce dt or the gains")
    blocks = [outs[:, i * n : (i + 1) * n] for i in range(6)]
    qm, qdm, tau_cmd, tau_sat, tau_del, qdd = blocks
    lo, hi = plant.limits.torque.numeric(true[:, n:])
    saturated = ((tau_cmd < lo) | (tau_cmd > hi)) if settings.saturate else np.zeros((N, n), dtype=bool)
    gain = plant.effect("torque_gain").gain if plant.has_effect("torque_gain") else np.ones(n)
    return SimulationLog(
        t=times,
        q=qm,
        qd=qdm,
        q_true=true[:, :n],
        qd_true=true[:, n:],
        qdd_true=qdd,
        q_ref=q_ref,
        qd_ref=qd_ref,
        qdd_ref=qdd_ref,
        tau_cmd=tau_cmd,
        tau=tau_sat + nt,
        tau_applied=gain * tau_del,
        w=w,
        saturated=saturated,
        robot_name=plant.name,
    )


def simulate_open_loop(plant: Robot, duration: float, q0, qd0, *, tau=None, dt: float = 1e-3, integrator=Integrator.RK4, substeps: int = 1):
    """Integrate the plant under a given torque (no controller, no saturation).

    Parameters
    ----------
    tau : callable ``tau(t, q, qd) -> (dof,)``, or None for zero torque
    Returns
    -------
    t : (N,) array; q, qd : (N, dof) arrays
    """
    n = plant.dof
    q = finite_array("q0", q0, shape=(n,)).copy()
    qd = finite_array("qd0", qd0, shape=(n,)).copy()
    settings = SimulationSettings(dt=dt, integrator=integrator, substeps=substeps)
    step = _step_function(plant, settings.integrator, settings.substeps)
    steps = int(round(duration / dt))
    t = dt * np.arange(steps + 1)
    Q, V = np.empty((steps + 1, n)), np.empty((steps + 1, n))
    zero = np.zeros(n)
    for k in range(steps + 1):
        Q[k], V[k] = q, qd
        if k < steps:
            u = zero if tau is None else finite_array("tau", tau(t[k], q, qd), shape=(n,))
            qn, vn = step(q, qd, u, zero, dt)
            q, qd = np.asarray(qn, dtype=float).ravel(), np.asarray(vn, dtype=float).ravel()
    return t, Q, V
