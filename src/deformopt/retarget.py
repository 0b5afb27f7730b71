"""Online retargeting: deform a stored optimal trajectory to new boundary states, check it, move.

:class:`Retargeter` is built once (library loaded, robot constants ready, spline deformers
cached per library entry and segment count); calling it runs the pipeline of method.md §7:

1. pick the nearest library entries to the requested boundary states
   (:meth:`deformopt.library.Library.nearest`);
2. deform the nearest entry with the closed-form LTE spline deformation
   (:class:`deformopt.lte.SplineDeformer`) and check it segment-wise
   (:class:`deformopt.feasibility.FeasibilityChecker`);
3. on failure, in order and each only if needed: minimax re-tuning of the PD gains
   (:func:`deformopt.tuning.retune`), more segments (the failing intervals re-bounded on
   finer Bernstein pieces by de Casteljau subdivision: tighter bounds, more computation),
   the next library entries;
4. otherwise reject: the motion must not be executed.

A :class:`RetargetResult` says which of these happened.  An accepted result carries the
trajectory (task and joint space, evaluable at any time and sampled at the controller rate)
and the gains to use; a rejected one carries no trajectory at all (its sampled arrays are
``None``), only the reason, with the term that dominated the torque bound.
"""

from __future__ import annotations

import enum
import functools
import logging
import math
import pathlib
import sys
import time
import types
from dataclasses import dataclass, field

import numpy as np

from ._validate import finite_array
from .errors import DeformoptError, InputError, LibraryError
from .models import Robot, load_robot

__all__ = ["Retargeter", "RetargetResult", "RetargetSettings", "Fallback", "FallbackKind", "GainSet", "Timings", "retarget"]

log = logging.getLogger(__name__)


class FallbackKind(enum.Enum):
    """The steps of the pipeline, in the order they are tried."""

    DIRECT = "direct"  # deform the entry and check with the given gains
    RETUNE = "retune"  # minimax re-tuning of the PD gains
    SEGMENTS = "segments"  # more segments: failing intervals re-bounded on finer pieces
    NEXT_ENTRY = "next_entry"  # another library entry
    RESOLVE = "resolve"  # opt-in: a DirCol re-solve warm-started from the nearest entry


@dataclass(frozen=True, slots=True)
class Fallback:
    """One attempt of the pipeline and its outcome."""

    kind: FallbackKind
    entry: int
    pieces: int  # Bernstein pieces per interval the check used (up to, for the refined check)
    accepted: bool
    worst_ratio: float  # largest bound / limit over segments and joints (< 1 accepts)
    detail: str
    seconds: float


@dataclass(frozen=True)
class GainSet:
    """PD gains per joint: ``kp`` (1/s^2) and ``kv`` (1/s)."""

    kp: np.ndarray
    kv: np.ndarray

    def to_dict(self) -> dict:
        return {"kp": [float(v) for v in self.kp], "kv": [float(v) for v in self.kv]}


@dataclass(frozen=True, slots=True)
class Timings:
    """Where the time of one call went (s)."""

    validate: float = 0.0
    query: float = 0.0
    deform: float = 0.0
    check: float = 0.0
    retune: float = 0.0
    resolve: float = 0.0
    total: float = 0.0

    def to_dict(self) -> dict:
        return {k: getattr(self, k) for k in ("validate", "query", "deform", "check", "retune", "resolve", "total")}


@dataclass(frozen=True)
class RetargetSettings:
    """Settings of the pipeline.

    Attributes
    ----------
    entries : int
        How many nearest library entries may be tried (>= 1).  8 by default: on the acceptance
        grid of ``benchmarks/bench_retarget.py`` (planar3dof) 4 entries rejected 18 goals, 10
        of which a DirCol re-solve passes (the deformations of the nearest entries push joint 3
        past its limit); 8 entries accept 8 of those 18.  An entry whose failure no gains or
        finer pieces can fix (a joint speed beyond the speed or drive limit at a grid point)
        costs only its check, so the extra entries make most rejects only slightly slower.
    retune : bool
        Try minimax PD re-tuning when a check fails.
    pieces, max_pieces : int
        The check bounds each superimposed interval on ``pieces`` Bernstein pieces and
        re-bounds the failing ones on finer pieces (x4 per round, de Casteljau subdivision of
        the failing pieces' control points) down to ``1 / max_pieces`` of an interval.
    fallback_pieces : int
        The "more segments" fallback: the same re-bounding up to this many pieces (tighter
        bounds, more computation); ``fallback_pieces <= max_pieces`` switches it off.
        (Splitting the *deformation* itself into more spline segments adds nothing here: its
        bound is already taken per superimposed interval on the restricted control points.)
    rate_hz : float
        Rate (Hz) of the zero-order-hold controller that runs the motion: an accepted
        trajectory is sampled at it, and the torque proof is for that sampled loop (state and
        reference sampled at its instants, torque held over each period).  Re-tuning keeps
        ``sqrt(kp) / rate_hz <= feasibility.OMEGA_DT_MAX``.
    sampled_proof : bool
        False proves the torque bound for the continuous-time loop instead (a controller much
        faster than ``rate_hz``; the checker's ``rate_hz=None``).
    initial_error : "held", "zero" or (e0, ed0)
        What the check assumes about the tracking error at the start.  ``"held"`` (default):
        the robot was held at (or tracked up to) the start by PD gains ``holding_kp`` under
        the same disturbance class and controller rate, unsaturated and long enough for their
        start-up transient to have decayed; when the result's gains differ from them, the
        transient of the switch is in the bound.  ``"zero"``: the caller guarantees zero error
        at the start.  ``(e0, ed0)``: per-joint bounds (rad, rad/s) of ``|e(0)|``, ``|ed(0)|``.
    holding_kp : array_like, shape (dof,), optional
        The holding gains of ``"held"``; default the retargeter's gains.
    form : {"per_joint", "paper"}
        Torque-bound form of the checker (per-joint rows, or the paper's all-joint norms).
    scope : {"segment", "cells", "region"}
        Where the checker's robot constants come from (per-interval joint boxes: tightest).
    resolve : bool
        After every entry failed, solve DirCol for the requested states (the library's grid
        size, minimum energy, its torque reserve, ``2 joint_tolerance`` inside the joint
        limits), warm-started from the nearest entry, and check the optimum like any
        deformation (:meth:`Retargeter.check_optimum`): 0.1-0.3 s more for such requests, and
        the NLP is built with the retargeter (0.4-4 s).  Off by default (the pipeline of
        method.md section 7 rejects there): on the benchmark grid it accepts 6 of the 10
        planar3dof rejects (0 of the 30 SCARA ones, which are too fast for its drives).
    warm : bool
        Build every converged entry's deformer with the retargeter (about 2 ms an entry, 0.3-0.4
        s for the shipped libraries), so that no online call pays for one; False builds them on
        first use.
    joint_tolerance : float, rad
        How far the *bound* of a joint's range may pass its position limit.  Library
        trajectories ride on active joint limits (collocation enforces them at the nodes and
        centres), and the interval bound of a trajectory lying on its limit exceeds the limit by
        the bound's slack; 0.02 rad (about 1 degree) accepts that and nothing more.
    """

    entries: int = 8
    retune: bool = True
    pieces: int = 2
    max_pieces: int = 64
    fallback_pieces: int = 256
    rate_hz: float = 1000.0
    sampled_proof: bool = True
    initial_error: object = "held"
    holding_kp: object = None
    form: str = "per_joint"
    scope: str = "segment"
    joint_tolerance: float = 0.02
    resolve: bool = False
    warm: bool = True

    def __post_init__(self):
        if int(self.entries) < 1:
            raise InputError(f"entries must be >= 1, got {self.entries}")
        if int(self.pieces) < 1 or int(self.max_pieces) < int(self.pieces):
            raise InputError(f"need 1 <= pieces <= max_pieces, got pieces = {self.pieces}, max_pieces = {self.max_pieces}")
        if not (np.isfinite(self.rate_hz) and self.rate_hz > 0):
            raise InputError(f"rate_hz must be > 0, got {self.rate_hz}")
        if not (np.isfinite(self.joint_tolerance) and self.joint_tolerance >= 0):
            raise InputError(f"joint_tolerance must be >= 0 rad, got {self.joint_tolerance}")
        if isinstance(self.initial_error, str) and self.initial_error not in ("held", "zero"):
            raise InputError(f"initial_error must be 'held', 'zero' or a pair (e0, ed0) of bounds, got {self.initial_error!r}")


@dataclass(frozen=True, eq=False)
class RetargetResult:
    """The outcome of one retarget call.

    Attributes
    ----------
    accepted : bool
        True only if the deformed trajectory passed the torque-feasibility check.
    reason : str
        Why it was accepted (which step) or rejected (with the dominating term).
    trajectory : deformopt.lte.DeformedTrajectory or None
        The accepted task-space trajectory, evaluable at any time; ``None`` when rejected.
    gains : GainSet
        The gains to run the motion with (re-tuned if that was needed).
    disturbance : deformopt.feasibility.DisturbanceBound
        The disturbance bound the check assumed (``mode`` and ``bound``).
    report : deformopt.feasibility.FeasibilityReport or None
        The report of the accepted check, or of the attempt that came closest when rejected.
    entry : int or None
        Index of the library entry used (or the closest one tried, when rejected); None when
        the motion is a DirCol re-solve (``RetargetSettings.resolve``) or the request was
        rejected before any entry was tried.
    fallbacks : tuple of Fallback
        Every attempt, in order.
    timings : Timings
    start, goal, start_vel, goal_vel : (dim,) arrays
        The requested boundary states.
    """

    accepted: bool
    reason: str
    trajectory: object
    gains: GainSet
    disturbance: object
    report: object
    entry: int | None
    fallbacks: tuple
    timings: Timings
    start: np.ndarray
    goal: np.ndarray
    start_vel: np.ndarray
    goal_vel: np.ndarray
    robot: Robot = field(repr=False)
    rate_hz: float = 1000.0

    @property
    def duration(self) -> float | None:
        return None if self.trajectory is None else self.trajectory.duration

    @functools.cached_property
    def _sampled(self):
        if not self.accepted:
            return None
        t, x, xd, xdd = self.trajectory.sample(self.rate_hz)
        # The check verified the joint limits with RetargetSettings.joint_tolerance.
        q, qd, qdd = self.robot.task_to_joint(x, xd, xdd, check_limits=False)
        return t, x, xd, xdd, q, qd, qdd

    def _get(self, i):
        s = self._sampled
        return None if s is None else s[i]

    # Sampled at the controller rate; None for a rejected result (nothing to execute).
    t = property(lambda self: self._get(0), doc="(M,) sample times, s; None when rejected")
    x = property(lambda self: self._get(1), doc="(M, dim) task positions; None when rejected")
    xd = property(lambda self: self._get(2), doc="(M, dim) task velocities; None when rejected")
    xdd = property(lambda self: self._get(3), doc="(M, dim) task accelerations; None when rejected")
    q = property(lambda self: self._get(4), doc="(M, dof) joint positions, rad; None when rejected")
    qd = property(lambda self: self._get(5), doc="(M, dof) joint velocities, rad/s; None when rejected")
    qdd = property(lambda self: self._get(6), doc="(M, dof) joint accelerations, rad/s^2; None when rejected")

    def evaluate(self, t):
        """Task ``(x, xd, xdd)`` at any times ``t`` inside the motion (accepted results only)."""
        if not self.accepted:
            raise InputError(f"this retarget was rejected ({self.reason}); it has no trajectory to evaluate")
        return self.trajectory.evaluate(t)

    def torque_bound_at(self, t) -> np.ndarray:
        """The per-segment torque bound (N m) of the report at times ``t`` (M,): ``(M, dof)``."""
        if not self.accepted:
            raise InputError(f"this retarget was rejected ({self.reason}); it has no bounds to execute against")
        grid = self.trajectory.t_grid
        k = np.clip(np.searchsorted(grid, np.asarray(t, dtype=float), side="right") - 1, 0, len(grid) - 2)
        return np.asarray(self.report.bound)[k]

    def simulate(self, *, disturbance=None, plant=None, seed: int = 0, initial_error=None):
        """Run the accepted motion in closed loop with the result's gains.

        Parameters
        ----------
        disturbance : deformopt.simulate.Disturbance, optional
            Default: :meth:`deformopt.simulate.Disturbance.worst_case` at
            :meth:`closest_to_limit`: the disturbance of the assumed class that drives the
            (linearised) commanded torque furthest where the bound comes closest to its limit.
        plant : Robot, optional
            The plant (default: the model itself).
        seed : int
            Unused by the default (deterministic) worst case; kept for existing callers.
        initial_error : pair of (dof,) arrays (e, ed), optional
            The plant starts at ``q(0) - e``, ``qd(0) - ed`` (rad, rad/s); default zero error
            (:func:`deformopt.simulate.worst_initial_error` gives the worst corner of a box).

        The controller runs at ``rate_hz`` (zero-order hold, RK4 plant).

        Returns
        -------
        deformopt.simulate.SimulationLog
        """
        from .simulate import Disturbance, Reference, SimulationSettings, simulate

        if not self.accepted:
            raise InputError(f"this retarget was rejected ({self.reason}); it must not be executed")
        if disturbance is None:
            time_, joint, direction = self.closest_to_limit()
            disturbance = Disturbance.worst_case(self, time_, joint, direction)
        ref = Reference.from_joint(self.t, self.q, self.qd, self.qdd)
        e, ed = (np.zeros(self.robot.dof), np.zeros(self.robot.dof)) if initial_error is None else initial_error
        return simulate(plant or self.robot, ref, controller=self.robot, kp=self.gains.kp, kv=self.gains.kv, disturbance=disturbance,
                        settings=SimulationSettings(dt=1.0 / self.rate_hz), q0=self.q[0] - np.asarray(e, float), qd0=self.qd[0] - np.asarray(ed, float))

    def closest_to_limit(self) -> tuple[float, int, float]:
        """``(time, joint, direction)`` where the report's bound comes closest to its limit.

        The interval and joint of the largest ``bound / limit``; within it, of up to 16 control
        instants spread over the interval, the instant and direction with the largest
        linearised commanded torque under :meth:`deformopt.simulate.Disturbance.worst_case`.
        """
        from .simulate import linearised_worst_torque

        if not self.accepted:
            raise InputError(f"this retarget was rejected ({self.reason}); it has no motion")
        rep = self.report
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = np.nan_to_num(np.asarray(rep.bound) / np.asarray(rep.limit), nan=np.inf)
        k, i = np.unravel_index(int(np.argmax(ratio)), ratio.shape)
        grid = self.trajectory.t_grid
        t = self.t
        inside = np.flatnonzero((t >= grid[k] - 1e-12) & (t <= grid[k + 1] + 1e-12))
        if inside.size == 0:
            inside = np.array([int(np.argmin(np.abs(t - grid[k])))])
        # At most 16 candidate instants, spread over the interval, its last one included.
        inside = inside[np.unique(np.round(np.linspace(0, inside.size - 1, min(16, inside.size))).astype(int))]
        # The worst case is symmetric: tau(-1) - ref = -(tau(+1) - ref), so the larger |tau| is
        # |ref| + (tau(+1) - ref), in the direction of ref.
        ref = self.robot.inverse_dynamics(self.q[inside], self.qd[inside], self.qdd[inside])[:, i]
        gain = np.array([linearised_worst_torque(self, t[j], int(i), 1.0) for j in inside]) - ref
        j = int(np.argmax(np.abs(ref) + gain))
        return float(t[inside[j]]), int(i), (1.0 if ref[j] >= 0 else -1.0)

    def to_dict(self, *, samples: bool = False) -> dict:
        """A JSON-ready summary (what ``deformopt retarget --json`` prints)."""
        rep = self.report
        out = {
            "robot": self.robot.name,
            "accepted": self.accepted,
            "reason": self.reason,
            "entry": self.entry,
            "duration": self.duration,
            "start": self.start.tolist(),
            "goal": self.goal.tolist(),
            "start_vel": self.start_vel.tolist(),
            "goal_vel": self.goal_vel.tolist(),
            "gains": self.gains.to_dict(),
            "disturbance": self.disturbance.to_dict() if hasattr(self.disturbance, "to_dict") else str(self.disturbance),
            "report": _report_dict(rep) if rep is not None else None,
            "fallbacks": [
                {"kind": f.kind.value, "entry": f.entry, "pieces": f.pieces, "accepted": f.accepted, "worst_ratio": f.worst_ratio, "detail": f.detail, "seconds": f.seconds}
                for f in self.fallbacks
            ],
            "timings": self.timings.to_dict(),
        }
        if samples and self.accepted:
            out["samples"] = {k: getattr(self, k).tolist() for k in ("t", "x", "xd", "xdd", "q", "qd", "qdd")}
        return out

    def to_csv(self, path) -> pathlib.Path:
        """Write the sampled trajectory (t, x.., xd.., xdd.., q.., qd.., qdd..) as CSV."""
        if not self.accepted:
            raise InputError(f"nothing to write: the retarget was rejected ({self.reason})")
        names = list(self.robot.task_names)
        n = self.robot.dof
        cols = ["t"] + names + [f"d{k}" for k in names] + [f"dd{k}" for k in names]
        cols += [f"q{i + 1}" for i in range(n)] + [f"dq{i + 1}" for i in range(n)] + [f"ddq{i + 1}" for i in range(n)]
        data = np.column_stack([self.t, self.x, self.xd, self.xdd, self.q, self.qd, self.qdd])
        path = pathlib.Path(path)
        header = f"# robot: {self.robot.name}\n# entry: {self.entry}\n# kp: {self.gains.kp.tolist()}\n# kv: {self.gains.kv.tolist()}\n" + ",".join(cols)
        np.savetxt(path, data, delimiter=",", header=header, comments="", fmt="%.10g")
        return path


def _report_dict(rep) -> dict:
    """The feasibility report as JSON: per interval (K) and joint the bound, limit, margin and dominant term."""

    def rows(a):
        return [[None if not np.isfinite(v) else float(v) for v in row] for row in np.asarray(a, dtype=float)]

    return {
        "status": rep.status.name,
        "reason": rep.reason,
        "mode": getattr(rep.mode, "value", str(rep.mode)),
        "form": rep.form,
        "t_grid": [float(v) for v in rep.t_grid],
        "bound": rows(rep.bound),
        "limit": rows(rep.limit),
        "margin": rows(rep.margin),
        "joint_speed": rows(rep.joint_speed),
        "dominant": [list(map(str, row)) for row in np.asarray(rep.dominant)],
    }


def _describe(report, ratio: float) -> str:
    """One line: the checker's reason, with the worst bound/limit ratio."""
    return f"{report.reason} (max bound/limit {ratio:.2f})" if math.isfinite(ratio) else report.reason


@functools.lru_cache(maxsize=16)
def _joint_thresholds(robot, tol: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`deformopt.feasibility.joint_limit_thresholds` of the robot, once per tolerance."""
    from .feasibility import joint_limit_thresholds

    return joint_limit_thresholds(robot.limits, tol)


def _kinematic_violation(robot, deformed, report, tol: float) -> str:
    """Why the deformed motion breaks a joint position or speed limit ("" when it does not).

    Sound: the joint speed is the checker's per-interval upper bound, and the joint range of
    each interval is the interval IK of the interval's task-space box (the convex hull of its
    Bezier control points), compared with the limits up to the 2 pi ambiguity of the angles
    (the limits span less than 2 pi, so at most one shift can fit).
    """
    extremes = getattr(report, "extremes", None)
    if extremes is not None and extremes[1]:
        # The compiled check found every bound inside the limits (its checker has this
        # retargeter's joint tolerance): the common case costs nothing here.
        return ""
    lim = robot.limits
    speed = np.asarray(report.joint_speed, dtype=float)
    q_box = getattr(report, "joint_range", None)
    cap, q_lo, q_hi = _joint_thresholds(robot, tol)
    over = speed > cap
    if over.any():
        k, j = np.argwhere(over)[np.argmax((speed / lim.qd_max)[over])]
        return (
            f"joint {j + 1} speed bound {speed[k, j]:.2f} rad/s exceeds its limit {lim.qd_max[j]:.2f} rad/s on interval {k} "
            f"([{deformed.t_grid[k]:.3g}, {deformed.t_grid[k + 1]:.3g}] s); ask for a slower goal velocity or a longer duration"
        )
    if q_box is None:  # a check without the kernel: interval IK of the whole intervals
        from .feasibility import interval_ik

        q_box, reach = interval_ik(robot, deformed.x_range)
        mid = 0.5 * (lim.q_min + lim.q_max)
        q_box = q_box + (2 * np.pi * np.round((mid - q_box.mean(axis=-1)) / (2 * np.pi)))[..., None]
    else:  # the checker's own sound ranges (its pieces' hull, already in the limits' branch)
        reach = np.isfinite(q_box).all(axis=(1, 2))  # NaN where unreachable
    if not reach.all():
        k = int(np.argmin(reach))
        return f"interval {k} leaves the workspace"
    lo, hi = q_box[..., 0], q_box[..., 1]
    bad = (lo < q_lo) | (hi > q_hi)
    if bad.any():
        k, j = np.argwhere(bad)[0]
        return (
            f"joint {j + 1} may reach [{lo[k, j]:.2f}, {hi[k, j]:.2f}] rad on interval {k}, outside its limits "
            f"[{lim.q_min[j]:.2f}, {lim.q_max[j]:.2f}] rad"
        )
    return ""


def _certain_speed_violation(robot, deformed) -> str:
    """Why no gains and no finer pieces can make this motion pass ("" when that is not certain).

    The exact joint speeds at the grid times (IK and ``J^-1 xd`` of the interval end points)
    are lower bounds of every per-interval speed bound the check uses, so a speed above the
    joint speed limit, or above the speed where a speed-dependent torque limit falls below zero
    (where every torque bound, being positive, exceeds it), fails every re-check.  Re-tuning and
    more pieces are then skipped (a reject is not made any earlier: other entries are tried).
    """
    ctrl = np.asarray(deformed.ctrl, dtype=float)
    h = np.diff(deformed.t_grid)[:, None]
    x = np.concatenate([ctrl[:, 0], ctrl[-1:, 3]])
    xd = np.concatenate([3.0 * (ctrl[:, 1] - ctrl[:, 0]) / h, 3.0 * (ctrl[-1:, 3] - ctrl[-1:, 2]) / h[-1:]])
    try:
        speed = np.abs(robot.inverse_velocity(robot.inverse_kinematics(x, check_limits=False), xd))
    except DeformoptError:  # unreachable or singular end points: the check's reason stands
        return ""
    lim = robot.limits
    cap = _joint_thresholds(robot, 0.0)[0]
    tl = lim.torque
    if tl.type != "box":
        cap = np.minimum(cap, np.asarray(tl.stall, float) / np.asarray(tl.slope, float))
    over = speed > cap
    if not over.any():
        return ""
    k, j = np.argwhere(over)[0]
    return f"joint {j + 1} moves at {speed[k, j]:.2f} rad/s at t = {deformed.t_grid[k]:.3g} s, beyond {cap[j]:.2f} rad/s (speed or drive limit): no gains or finer pieces can help"


def _disturbance(value, mode: str, robot):
    """The :class:`~deformopt.feasibility.DisturbanceBound` from a bound, a number/array or None."""
    from .feasibility import DisturbanceBound

    if isinstance(value, DisturbanceBound):
        return value
    if value is None:
        return DisturbanceBound.from_robot(robot, mode)
    # paper mode takes one number d: a one-element array is accepted as that number
    return DisturbanceBound(mode, value if mode == "linf" else np.squeeze(value))


class Retargeter:
    """Online retargeting with a shipped or user library (build once, call many times).

    Parameters
    ----------
    library : deformopt.library.Library, path or robot name
        The trajectory library; a robot name loads its shipped library.
    robot : Robot, str or path, optional
        The robot model; default: the library's robot.  Its fingerprint must match the
        library's (else :class:`~deformopt.errors.LibraryError`).
    gains : GainSet or (kp, kv), optional
        PD gains per joint; default: the robot description's ``[control]`` gains.
    disturbance : deformopt.feasibility.DisturbanceBound, float or (dof,) array, optional
        The disturbance bound the check assumes: for ``mode="linf"`` the joint-acceleration
        amplitude per joint (rad/s^2), for ``mode="paper"`` the paper's energy bound ``d``;
        default: the robot description's ``[disturbance]``.
    mode : {"linf", "paper"}
        Which tracking-error bound the check uses.
    settings : RetargetSettings
    allow_model_update : bool
        Accept a robot model whose dynamics differ from the one the library was built for (a
        model identified from measurements, :func:`deformopt.validation.fit`), as long as the
        kinematics and limits are the same.  The stored trajectories are then no longer optimal
        for the model, but every deformation is still checked with *this* model, so an accept
        stays sound; the robot constants are recomputed for it (about a second).

    Notes
    -----
    Safe to share between threads (and to use in a ``fork``-ed child): a call keeps its state
    per call or per thread, and what it shares is immutable or an idempotent cache
    (README "Guarantees"; ``tests/test_threads.py``).
    """

    def __init__(
        self,
        library,
        robot=None,
        gains=None,
        disturbance=None,
        mode: str = "linf",
        settings: RetargetSettings = RetargetSettings(),
        allow_model_update: bool = False,
    ):
        from . import feasibility, lte, tuning  # noqa: F401  (imported here, not on the first call's clock)
        from .library import Library
        from .library import load as load_library

        t0 = time.perf_counter()
        self.library = library if isinstance(library, Library) else load_library(library)
        self.robot = load_robot(robot if robot is not None else self.library.robot_name)
        self.model_updated = self.robot.fingerprint() != self.library.robot_fingerprint
        if self.model_updated and allow_model_update:
            self._check_same_arm()
        elif self.model_updated:
            raise LibraryError(
                f"library {self.library.path} was built for robot {self.library.robot_name!r} with fingerprint "
                f"{self.library.robot_fingerprint[:12]}…, but the model given has {self.robot.fingerprint()[:12]}…; "
                "rebuild the library (deformopt build-library), pass the robot it was built for, or pass "
                "allow_model_update=True for a re-identified model of the same arm"
            )
        self.settings = settings
        if gains is None:
            self.gains = GainSet(self.robot.gains.kp, self.robot.gains.kv)
        else:
            kp, kv = (gains.kp, gains.kv) if isinstance(gains, GainSet) else gains
            self.gains = GainSet(finite_array("kp", kp, shape=(self.robot.dof,)), finite_array("kv", kv, shape=(self.robot.dof,)))
        self.disturbance = _disturbance(disturbance, mode, self.robot)
        self.constants = self._constants(feasibility)
        st = settings

        held = isinstance(st.initial_error, str) and st.initial_error == "held"
        start_error = None if isinstance(st.initial_error, str) else st.initial_error
        holding = (self.gains.kp if st.holding_kp is None else st.holding_kp) if held else None

        def checker(max_pieces):
            return feasibility.FeasibilityChecker(
                self.robot, self.constants, self.gains.kp, self.gains.kv, self.disturbance, form=st.form, scope=st.scope, subdivide=st.pieces,
                max_subdivide=max_pieces, joint_tolerance=st.joint_tolerance, rate_hz=st.rate_hz if st.sampled_proof else None,
                initial_error=start_error, holding_kp=holding,
            )

        # The "more segments" fallback is the same check with a finer refinement limit.
        self.checker = checker(st.max_pieces)
        self.refined_checker = checker(st.fallback_pieces) if st.fallback_pieces > st.max_pieces else None
        self._deformers: dict = {}
        self._front = _front_evaluator(self.robot)
        self._zero = np.zeros(self.robot.task_dim)  # a boundary velocity left out (read only)
        self._resolver = self._build_resolver() if st.resolve else None
        if st.warm:
            self.warm()
        self.setup_time = time.perf_counter() - t0
        log.info("retargeter for %s ready in %.3f s (%d entries)", self.robot.name, self.setup_time, len(self.library))

    def _check_same_arm(self) -> None:
        """A model update may change dynamics, not the arm: same kinematics and limits."""
        built = load_robot(self.library.robot_name)
        mine, theirs = self.robot.to_dict(), built.to_dict()
        for key in ("dof", "kinematics", "limits"):
            if mine[key] != theirs[key]:
                raise LibraryError(
                    f"the model given differs from the library's robot {self.library.robot_name!r} in its {key}; "
                    "a model update may only change dynamics (effects, rigid body): rebuild the library for this arm"
                )

    def _constants(self, feasibility):
        if self.model_updated:
            log.info("model differs from the library's: computing robot constants for it")
            return feasibility.compute_constants(self.robot, region=self.library.region)
        stored = self.library.extras.get("constants")
        if stored is not None:
            try:
                return feasibility.RobotConstants.from_dict(stored)
            except Exception as exc:  # a stale or foreign constants file must not be trusted
                raise LibraryError(f"library {self.library.path}: stored robot constants are unreadable ({exc}); recompute them with: deformopt constants ROBOT --library LIBRARY") from exc
        log.warning("library %s stores no robot constants; computing them over its region (once per process; store them with: deformopt constants %s --library %s)", self.library.path, self.robot.name, self.library.path)
        return feasibility.compute_constants(self.robot, region=self.library.region)

    def _build_resolver(self):
        """The DirCol problem of the opt-in re-solve: the library's grid and torque reserve."""
        from .collocation import CollocationProblem, Constraints

        spec = self.library.manifest.get("spec", {}) if isinstance(self.library.manifest, dict) else {}
        n_grid = int(spec.get("N", self.library[int(np.flatnonzero(self.library.converged)[0])].N))
        reserve = float(spec.get("constraints", {}).get("torque_reserve", 0.0))
        # Inside the joint limits by twice the tolerance the range check allows: the optimum
        # rides its active limits, and a range bound of it must not cross them by more.
        cons = Constraints(torque_reserve=reserve, joint_margin=2.0 * self.settings.joint_tolerance)
        return CollocationProblem(self.robot, n_grid, cost="energy", constraints=cons)

    def check_optimum(self, optimum):
        """Check a DirCol optimum like a deformation: ``(DeformedTrajectory, report, kinematic
        reason or "")``, with the finest checker.

        Parameters
        ----------
        optimum : deformopt.collocation.TrajectoryResult
            A converged solution for this robot.
        """
        from .lte import SplineDeformer

        d = SplineDeformer(optimum.t, optimum.x, optimum.xd, segments=1, xd_bound=optimum.xd_bound, xdd_bound=optimum.xdd_bound)
        deformed = d.deform(optimum.x[0], optimum.x[-1])  # no change: the optimum itself, with its bounds
        report = (self.refined_checker or self.checker).check(deformed)
        kin = _kinematic_violation(self.robot, deformed, report, self.settings.joint_tolerance) if report.accepted else ""
        return deformed, report, kin

    def deformer(self, entry: int):
        """The cached :class:`~deformopt.lte.SplineDeformer` of a library entry (one cubic segment:
        the LTE solution for boundary constraints)."""
        d = self._deformers.get(entry)
        if d is None:
            from .lte import SplineDeformer

            e = self.library[entry]
            d = SplineDeformer(e.t, e.x, e.xd, e.xdd, segments=1, xd_bound=e.xd_bound, xdd_bound=e.xdd_bound)
            self._deformers[entry] = d
        return d

    def warm(self) -> None:
        """Precompute the one-segment deformers of every entry (done by the constructor unless
        ``RetargetSettings(warm=False)``)."""
        for i in range(len(self.library)):
            if self.library[i].status.name == "CONVERGED":
                self.deformer(i)

    def _joint_states(self, states: np.ndarray) -> "np.ndarray | None":
        """The row of the compiled front (:func:`_front_function`: q_start, q_goal, qd_start,
        qd_goal, flag, fast) for the boundary states (4, dim: start, goal, start_vel,
        goal_vel), a view valid until the next call, or None when it flags a pose (outside the
        workspace or the joint limits, near a singularity, or not finite); the numpy route
        then decides, and raises with the details."""
        z, run, res = self._front.batch(1)  # this thread's buffers (a shared retargeter is safe)
        z[0] = states.ravel()
        run()
        row = res[0]
        return None if row[4 * self.robot.dof] != 0 else row

    def _validate(self, start, goal, start_vel, goal_vel, duration):
        """The boundary states (4, dim), finite and reachable (else InputError /
        UnreachableError), and why a boundary speed is beyond the limits ("" if none is)."""
        zero = self._zero
        dim = zero.size
        n = self.robot.dof
        try:
            states = np.array([start, goal, zero if start_vel is None else start_vel, zero if goal_vel is None else goal_vel], dtype=float)
            ok = states.shape == (4, dim)
        except (TypeError, ValueError):
            ok = False
        # One compiled call for both ends' IK, joint speeds and limits; its flag also covers
        # NaN and inf.  Whatever it flags takes the checks below, which name the culprit: the
        # finiteness of every state, then the numpy IK, which raises UnreachableError.
        joint = self._joint_states(states) if ok else None
        if joint is None and not (ok and math.isfinite(states.sum())):
            for name, value in (("start", start), ("goal", goal), ("start_vel", start_vel), ("goal_vel", goal_vel)):
                if value is not None:
                    finite_array(name, value, shape=(dim,))
            raise InputError(f"start, goal, start_vel and goal_vel must be finite vectors of shape ({dim},)")
        if duration is not None and not (np.isfinite(duration) and duration > 0):
            raise InputError(f"duration must be a positive number of seconds, got {duration!r}")
        if joint is not None:
            return states, "" if joint[4 * n + 1] == 0 else self._boundary_speed(joint[2 * n : 4 * n].reshape(2, n).copy())
        q = self.robot.inverse_kinematics(states[:2])
        # At rest the joint speeds are zero: no Jacobian solve (none raises at a singular pose).
        qd = self.robot.inverse_velocity(q, states[2:]) if states[2:].any() else np.zeros((2, n))
        return states, self._boundary_speed(qd)

    def _boundary_speed(self, qd) -> str:
        """Why a boundary state is beyond the joint speed limits ("" if it is not)."""
        over = np.abs(qd) > self.robot.limits.qd_max
        if not over.any():
            return ""
        i, j = np.argwhere(over)[0]
        return (
            f"rejected: the {'start' if i == 0 else 'goal'} velocity needs qd{j + 1} = {qd[i, j]:.2f} rad/s at that pose, "
            f"beyond the joint speed limit {self.robot.limits.qd_max[j]:.2f} rad/s (dominant term: joint speed); no motion can "
            "start or end in this state: ask for a slower boundary velocity"
        )

    def __call__(self, start, goal, start_vel=None, goal_vel=None, duration=None) -> RetargetResult:
        """Retarget to new boundary states.

        Parameters
        ----------
        start, goal : (dim,) arrays
            Task poses (m[, rad]).
        start_vel, goal_vel : (dim,) arrays, optional
            Task velocities; default zero (rest).
        duration : float, optional
            Motion time (s); default: the library entry's.

        Returns
        -------
        RetargetResult

        Raises
        ------
        InputError, UnreachableError, SingularityError
            Malformed or unreachable requests, before any work.
        """
        t_start = time.perf_counter()
        states, too_fast = self._validate(start, goal, start_vel, goal_vel, duration)
        start, goal, start_vel, goal_vel = states
        t_val = time.perf_counter()
        # (the states were validated above: the library's query without its own validation)
        candidates = [] if too_fast else self.library._nearest(states.ravel(), self.settings.entries)
        t_query = time.perf_counter()
        if not candidates and not too_fast:
            raise LibraryError(f"library {self.library.path} has no converged entry to deform")
        fallbacks = []
        best = None  # (worst ratio, entry, report, detail) of the attempt that came closest
        spent = {"deform": 0.0, "check": 0.0, "retune": 0.0, "resolve": 0.0}

        def finish(accepted, reason, deformed, gains, report, entry):
            total = time.perf_counter() - t_start
            timings = Timings(validate=t_val - t_start, query=t_query - t_val, total=total, **spent)
            return RetargetResult(
                accepted=accepted,
                reason=reason,
                trajectory=deformed if accepted else None,
                gains=gains,
                disturbance=self.disturbance,
                report=report,
                entry=entry,
                fallbacks=tuple(fallbacks),
                timings=timings,
                start=start,
                goal=goal,
                start_vel=start_vel,
                goal_vel=goal_vel,
                robot=self.robot,
                rate_hz=self.settings.rate_hz,
            )

        steps = [(FallbackKind.DIRECT, self.checker, self.settings.max_pieces)]
        if self.refined_checker is not None:
            steps.append((FallbackKind.SEGMENTS, self.refined_checker, self.settings.fallback_pieces))
        for rank, (idx, _dist) in enumerate(candidates):
            a = time.perf_counter()
            deformed = self.deformer(idx).deform_states(states, duration)
            spent["deform"] += time.perf_counter() - a
            for si, (step, checker, pieces) in enumerate(steps):
                kind = FallbackKind.NEXT_ENTRY if (step is FallbackKind.DIRECT and rank > 0) else step
                b = time.perf_counter()
                report = checker.check(deformed)
                c = time.perf_counter()
                spent["check"] += c - b
                ratio = report.worst_ratio
                kin = _kinematic_violation(self.robot, deformed, report, self.settings.joint_tolerance) if report.accepted else ""
                # A failure that neither re-tuning nor finer pieces can fix goes straight to the next entry.
                certain = "" if report.accepted else _certain_speed_violation(self.robot, deformed)
                detail = kin or (f"{_describe(report, ratio)}; {certain}" if certain else _describe(report, ratio))
                fallbacks.append(Fallback(kind, idx, pieces, bool(report.accepted and not kin), ratio, detail, time.perf_counter() - b))
                if report.accepted and not kin:
                    if kind is FallbackKind.DIRECT:
                        why = "accepted directly"
                    elif kind is FallbackKind.SEGMENTS:
                        why = f"accepted after re-bounding the failing intervals on up to {pieces} pieces"
                    else:
                        why = f"accepted with library entry {idx} (rank {rank + 1} of the nearest)"
                    return finish(True, why, deformed, self.gains, report, idx)
                if best is None or ratio < best[0]:
                    best = (ratio, idx, report, fallbacks[-1].detail)
                if kin or certain:  # gains or pieces cannot help; another entry may
                    break
                if self.settings.retune:
                    from .tuning import retune

                    tuned = retune(checker, deformed, report=report)
                    d = time.perf_counter()
                    spent["retune"] += d - c
                    tr = tuned.report
                    kin = _kinematic_violation(self.robot, deformed, tr, self.settings.joint_tolerance) if tuned.feasible else ""
                    ok = bool(tuned.feasible) and not kin
                    ratio_t = tr.worst_ratio if tr is not None else math.inf
                    detail = kin or (_describe(tr, ratio_t) if tr is not None else str(tuned.status.value))
                    if tuned.note:  # the omega dt rule capped or refused the search
                        detail = f"{detail}; {tuned.note}"
                    fallbacks.append(Fallback(FallbackKind.RETUNE, idx, pieces, ok, ratio_t, detail, d - c))
                    if ok:
                        return finish(True, f"accepted after re-tuning the PD gains (entry {idx}, up to {pieces} pieces per interval)", deformed, GainSet(np.asarray(tuned.kp), np.asarray(tuned.kv)), tr, idx)
                    if tr is not None and ratio_t < best[0]:
                        best = (ratio_t, idx, tr, detail)
        if too_fast:
            return finish(False, too_fast, None, self.gains, None, None)
        if self._resolver is not None:
            a = time.perf_counter()
            near = candidates[0][0]
            entry = self.library[near]
            optimum = self._resolver.solve(start, goal, start_vel, goal_vel, duration or entry.duration, warm=entry if entry.cost_name == "energy" else None)
            ok, ratio, pieces, detail = False, math.inf, 0, f"DirCol re-solve did not converge ({optimum.status.name})"
            if optimum.ok:
                deformed, report, kin = self.check_optimum(optimum)
                ratio, pieces = report.worst_ratio, (self.refined_checker or self.checker).max_subdivide
                ok, detail = bool(report.accepted and not kin), kin or _describe(report, ratio)
            spent["resolve"] = time.perf_counter() - a
            fallbacks.append(Fallback(FallbackKind.RESOLVE, near, pieces, ok, ratio, detail, spent["resolve"]))
            if ok:
                return finish(True, f"accepted: a DirCol re-solve warm-started from entry {near} passes the check", deformed, self.gains, report, None)
        ratio, idx, report, detail = best
        resolved = "; nor does the DirCol re-solve pass" if self._resolver is not None else ""
        reason = f"rejected: no library entry could be deformed to a feasible motion ({len(fallbacks)} attempts){resolved}; closest: entry {idx}, {detail}"
        return finish(False, reason, None, self.gains, report, idx)


def _front_function(robot):
    """The request's boundary states (start, goal, start_vel, goal_vel: one row of 4 dim) to
    ``(q_start, q_goal, qd_start, qd_goal, flag, fast)`` as one casadi graph: the closed-form IK (q1
    wrapped into [-pi, pi) as :meth:`PlanarChain.inverse` does), ``qd = J^-1 xd``, and ``flag``
    nonzero where a joint is outside its limits or ``|sin q2|`` is below the singularity
    threshold or a value is not finite, and ``fast`` nonzero where a boundary joint speed exceeds
    its limit; outside the workspace the IK is NaN.  Its numbers equal the numpy route's up to
    libm rounding; a flagged or non-finite row sends the request down the numpy route."""
    import casadi as ca

    from .models.robot import IK_LIMIT_SLACK, MIN_SIN_Q2

    n, dim = robot.dof, robot.task_dim
    z = ca.SX.sym("z", 4 * dim)
    parts = [z[i * dim : (i + 1) * dim] for i in range(4)]
    lo, hi = robot.limits.q_min, robot.limits.q_max
    qs, qds, flag = [], [], 0
    for x, xd in ((parts[0], parts[2]), (parts[1], parts[3])):
        q = robot.kinematics.inverse_symbolic(x, wrap=True)
        qd = ca.solve(robot.functions.jacobian(q), xd)
        for j in range(n):
            flag = flag + (q[j] < lo[j] - IK_LIMIT_SLACK) + (q[j] > hi[j] + IK_LIMIT_SLACK)
        flag = flag + (ca.fabs(ca.sin(q[1])) < MIN_SIN_Q2)
        qs.append(q)
        qds.append(qd)
    fast = sum(ca.fabs(qd[j]) > robot.limits.qd_max[j] for qd in qds for j in range(n))
    # A NaN or infinite input or result (a NaN fails the comparison) is flagged too, so the
    # caller tests one number.
    flag = flag + ca.logic_not(ca.fabs(ca.sum1(ca.vertcat(*qs, *qds))) <= 1e300)
    return ca.Function("request_front", [z], [ca.vertcat(*qs, *qds, flag, fast)], ["states"], ["joint"])


_FRONTS: dict = {}


def _front_evaluator(robot):
    """:func:`_front_function` compiled (once per robot model and process; its buffers are per
    thread, so retargeters and threads share it)."""
    from .compiled import RowEvaluator

    key = robot.fingerprint()
    if key not in _FRONTS:
        _FRONTS[key] = RowEvaluator(_front_function(robot), jit=True)
    return _FRONTS[key]


@functools.lru_cache(maxsize=4)
def _shipped(name: str) -> Retargeter:
    return Retargeter(name)


def retarget(robot: str, start, goal, start_vel=None, goal_vel=None, duration=None) -> RetargetResult:
    """Retarget with a shipped robot's library and default settings (the retargeter is cached).

    Parameters
    ----------
    robot : str
        ``"planar3dof"`` or ``"scara"``.
    start, goal, start_vel, goal_vel, duration
        As for :meth:`Retargeter.__call__`.
    """
    return _shipped(str(robot))(start, goal, start_vel, goal_vel, duration)


class _CallableModule(types.ModuleType):
    """``deformopt.retarget`` is both this module and the convenience function."""

    def __call__(self, robot: str, start, goal, start_vel=None, goal_vel=None, duration=None) -> RetargetResult:
        return retarget(robot, start, goal, start_vel, goal_vel, duration)


sys.modules[__name__].__class__ = _CallableModule
