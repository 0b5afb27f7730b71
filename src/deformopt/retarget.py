"""Online retargeting: deform a stored optimal trajectory to new boundary states, check it, move.

:class:`Retargeter` is built once (library loaded, robot constants ready, spline deformers
cached per library entry and segment count); calling it runs the pipeline of method.md §7 as
a chain of steps whose order is data (:attr:`RetargetSettings.order`, a tuple of
:class:`FallbackKind`), run by one short loop:

* ``DIRECT``: deform the nearest entry (:meth:`deformopt.library.Library.nearest_states`)
  with the closed-form LTE spline deformation (:class:`deformopt.lte.SplineDeformer`) and
  check it segment-wise (:class:`deformopt.feasibility.FeasibilityChecker`);
* ``NEXT_ENTRY``: the same for the next nearest entries;
* ``SLOWER``: the shortest time scale ``sigma >= 1`` at which an entry passes (a search over
  the duration, see :class:`RetargetSettings`);
* ``RETIME``: that slower motion retimed along its path, faster where its torque bound leaves
  room and slower where it does not (:func:`deformopt.lte.retime`), each retiming checked;
* ``SEGMENTS``: the failing intervals re-bounded on finer Bernstein pieces (de Casteljau
  subdivision: tighter bounds, more computation);
* ``RETUNE``: minimax re-tuning of the PD gains (:func:`deformopt.tuning.retune`);
* ``RESOLVE`` (opt-in): a DirCol re-solve warm-started from the nearest entry.

Each step is a sequence of small units (one deformation and check, one re-tuning, one probe of
the duration); the loop starts a unit only before the deadline (and only if the unit's recent
worst cost fits in the time left), so a call takes at most its deadline plus one unit.
Otherwise the request is rejected: the motion must not be executed.

A :class:`RetargetResult` says which of these happened.  An accepted result carries the
trajectory (task and joint space, evaluable at any time and sampled at the controller rate)
and the gains to use; a rejected one carries no trajectory at all (its sampled arrays are
``None``), only the reason, with the term that dominated the torque bound, and the shortest
feasible duration when one was found (:attr:`RetargetResult.feasible_duration`).

``deformopt.retarget`` (the package attribute) is the function :func:`retarget`; this module's
names are imported with ``from deformopt.retarget import Retargeter, ...``.
"""

from __future__ import annotations

import collections
import enum
import functools
import logging
import math
import numbers
import pathlib
import threading
import time
import dataclasses
from dataclasses import dataclass, field

import numpy as np

from ._validate import finite_array
from .errors import DeformoptError, InputError, LibraryError
from .models import Robot, load_robot
from .retarget_front import RequestFront, boundary_states, duration_value, explain_states

__all__ = [
    "DEFAULT_ORDER",
    "FAST_ORDER",
    "Fallback",
    "FallbackKind",
    "GainSet",
    "RetargetResult",
    "RetargetSettings",
    "RetargetStatus",
    "Retargeter",
    "Timings",
    "retarget",
]

log = logging.getLogger(__name__)


#: A step none of whose recent unit costs fits in the time a call has left is skipped; after this
#: many skips in a row it forgets its oldest cost and may run again (a cost measured under a
#: passing load spike, or on a first use, must not bar the step for good).  Each retry that
#: still does not fit doubles the skips before the next (up to 2**16 of them): a step that never
#: fits the deadline (a re-tuning takes several deadlines) is retried ever more rarely.  A retry
#: that forgot the step's last recorded cost starts only while at least
#: :data:`UNKNOWN_COST_SHARE` of the call's deadline is left, so it overruns the deadline only by
#: what its unit costs beyond that share.
RETRY_SKIPS = 64

#: The share of a call's deadline that must be left to start a retried unit whose step has no
#: recorded cost left.  A retried 5.5 ms re-tuning unit started with 0.3 ms left overran a
#: 10 ms deadline by 5 ms (the planar arm's acceptance grid); with half the deadline left it fits.
UNKNOWN_COST_SHARE = 0.5


class FallbackKind(enum.Enum):
    """The steps of the pipeline (their order is :attr:`RetargetSettings.order`)."""

    DIRECT = "direct"  # deform the nearest entry and check with the given gains
    NEXT_ENTRY = "next_entry"  # another library entry, at the same duration
    SLOWER = "slower"  # one probe of the duration search: the entry at sigma x its duration
    RETIME = "retime"  # one non-uniform retiming of the slower motion along its path, checked
    SEGMENTS = "segments"  # more segments: failing intervals re-bounded on finer pieces
    RETUNE = "retune"  # minimax re-tuning of the PD gains
    RESOLVE = "resolve"  # opt-in: a DirCol re-solve warm-started from the nearest entry


#: The default chain, measured on the acceptance grid of ``benchmarks/bench_retarget.py`` (both
#: robots).  Each step alone after a failed direct check, without a deadline, the next entries
#: give the most accepts per millisecond on the planar arm (most of its failures are
#: deformations crossing a joint limit), the duration search on the SCARA (most of its failures
#: are too fast for the drives), then finer pieces, then re-tuning.  At the default deadline the
#: two orders miss about as many goals with 12 entries, but with more entries the next entries
#: use up the SCARA's time before its search, so the search comes first.  The retiming of the
#: search's motion follows it (it only shortens a motion already found).  With the minimum-time
#: entries as the search's bases (``RetargetSettings.time_entries``) the search passes nearly
#: every goal the direct check fails, and it stays first: with the next entries first, at the
#: default deadline the SCARA missed 1-29 of its 185 oracle-feasible goals (0-7 with the search
#: first, three runs with other jobs on the machine) and the planar arm 5 of 271 (4), and the
#: planar goals the next entries accepted took their 1 s (about 4x the shortest motion).
#:
#: The retiming is not in the default order, and the minimum-time entries are no bases by default
#: (``RetargetSettings.time_entries = 0``): their motions ride the limits with fast torque changes,
#: which a sampled controller follows late.  On the planar arm at 1 kHz such a motion needs up to
#: about 1.5 times the disturbance bound on top of it (the proven intersample bound,
#: :func:`deformopt.feasibility.certify_sampled`), where the library's energy motions need a few
#: percent (README, "Guarantees").  :data:`FAST_ORDER` with ``time_entries = 4`` gives the
#: shorter motions; certify each one at the controller's rate before running it.
DEFAULT_ORDER = (FallbackKind.DIRECT, FallbackKind.SLOWER, FallbackKind.NEXT_ENTRY, FallbackKind.SEGMENTS, FallbackKind.RETUNE,
                 FallbackKind.RESOLVE)
#: The order with the retiming of the duration search's motion (see :data:`DEFAULT_ORDER`).
FAST_ORDER = DEFAULT_ORDER[:2] + (FallbackKind.RETIME,) + DEFAULT_ORDER[2:]


#: The duration search's coarse probes stop at this many times ``RetargetSettings.slower_tolerance``
#: when the fully refined probes follow (they close the bracket to the tolerance, between 1 and
#: the coarse result, and the full check passes a few per cent below the coarse one anyway).  On
#: the acceptance grid at the default deadline 3 instead of 1 left more time for the retiming:
#: the slowed goals' median fell from 1.59-1.61x to 1.53x of the oracle's minimum (planar3dof)
#: and from 1.38x to 1.36x (scara), two interleaved runs; without a deadline it is unchanged.
COARSE_TOLERANCE = 3.0


#: The steps whose last unit returns the slower motion found (when the request allows it).
_ENDS_WITH_SLOWER = (FallbackKind.SLOWER, FallbackKind.RETIME)


class RetargetStatus(enum.Enum):
    """The verdict of one retarget call."""

    ACCEPTED = "accepted"  # a checked motion to execute (possibly slower: see time_scale)
    REJECTED = "rejected"  # the whole chain ran and nothing passed
    DEADLINE = "deadline"  # the deadline ended the search before anything passed
    BOUNDARY = "boundary"  # a boundary velocity beyond the joint limits: no motion exists


@dataclass(frozen=True, slots=True)
class Fallback:
    """One attempt of the pipeline and its outcome.

    ``accepted`` says the attempt passed the check (a duration probe may pass and still not be
    returned, when slowing down is not allowed); ``time_scale`` is the duration the attempt
    used as a multiple of the requested one (the entry's when no duration was given).
    """

    kind: FallbackKind
    entry: int
    pieces: int  # Bernstein pieces per interval the check used (up to, for the refined check)
    accepted: bool
    worst_ratio: float  # largest bound / limit over segments and joints (< 1 accepts)
    detail: str
    seconds: float
    time_scale: float = 1.0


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


def _deadline_value(value, name: str = "deadline") -> float:
    """A deadline (s): a positive real number, ``math.inf`` for none; None means none too."""
    if value is None:
        return math.inf
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real) or not float(value) > 0:
        raise InputError(f"{name} must be a positive number of seconds (math.inf or None for no deadline), got {value!r}")
    return float(value)


@dataclass(frozen=True)
class RetargetSettings:
    """Settings of the pipeline.

    Attributes
    ----------
    order : tuple of FallbackKind
        The chain's steps in the order they are tried (strings such as ``"slower"`` are
        accepted); ``DIRECT`` first, each step at most once.  A step left out is never run.
        Default :data:`DEFAULT_ORDER`; changing the fallback order means changing this one
        setting.
    deadline : float or None, s
        The search stops when this much time has passed since the call began and returns the
        motion found so far, or a reject saying that the deadline ended it
        (:attr:`RetargetStatus.DEADLINE`).  The direct check always runs to its verdict (a
        deadline never turns away a motion the direct check accepts); every later unit of work
        (one check, one re-tuning, one duration probe) is started only while time is left and
        when the worst of its step's recent unit costs fits, so the call takes at most the
        longer of the direct check and the deadline plus one unit.  Default 10 ms: one cycle of a
        100 Hz planning or supervisory loop, long enough for the direct check, every next
        entry and a duration search on the shipped libraries.  ``None`` (or ``math.inf``): no
        deadline.  Per call: ``rt(..., deadline=0.002)``.
    allow_slower : bool
        With a requested ``duration``, accept a longer one (up to ``max_duration``) when the
        requested one is too fast.  Without a requested duration a slower motion is always
        acceptable (the caller fixed no time), up to ``max_duration`` if given.
    max_duration : float or None, s
        The longest duration a slower motion may take (required with ``allow_slower=True``).
    slower_tolerance : float
        The duration search stops when the passing time scale is within ``1 + slower_tolerance``
        of one that fails the same check (or of 1).  The torque bound of a rest-to-rest motion
        falls with the time scale (every term but gravity and the feedback term does, and the
        speed-dependent limits rise), but the check's verdict is not exactly monotone in it
        (its refinement adapts to the motion), so a passing scale may exist below a failing
        one: the result is the bracket's end, not a global minimum.  Default 0.02.  (The coarse
        probes, when fully refined ones follow, stop at :data:`COARSE_TOLERANCE` times it.)
    search_pieces : int
        The duration search's probes use the check refined down to ``1 / search_pieces`` of an
        interval (default 8): a probe that fails costs a fraction of a fully refined failing
        check, and one that passes is sound all the same (it may end a few per cent above the
        duration the full refinement would pass).
    retime_checks : int
        The most checks of the ``RETIME`` step (default 8; the step is in :data:`FAST_ORDER`, not
        the default order).  A uniformly slowed motion is as slow
        everywhere as its worst interval needs; the retiming moves it along the same path at a
        rate that varies, from the duration search's motion and its passing report: each
        interval's rate is set where the report's terms, scaled as the time scale acts on them
        (the inertial and Coriolis terms as ``1 / sigma^2``, the speed-dependent limits with
        the joint speeds), put its bound at ``retime_target`` of its limit; the rates are
        smoothed (their logarithm changes by at most ``2 retime_gamma a / v`` per second of
        path time, ``a`` and ``v`` the motion's largest acceleration and speed bounds), the
        motion retimed (:func:`deformopt.lte.retime`) and checked.  A retiming that fails is
        tried again halfway, then a quarter of the way, from the last passing one; a pass
        becomes the start of the next.  Rates at the ends are kept where the boundary
        velocity is not zero (so it stays the requested one), and the duration is a whole
        number of controller periods.  What is returned passed the same check as any motion.
    retime_target, retime_gamma : float
        See ``retime_checks`` (defaults 0.99 and 2).
    time_entries : int
        How many of the nearest minimum-time library entries (``cost = "time"``) the duration
        search may take as bases (0: none), after the tried entries: when no tried entry can be
        slowed down to a pass (most often on the planar arm, whose direct failures are mostly
        joint ranges that no duration changes), each is checked at the requested duration (its
        own when none was requested) with the probes' check; one that passes is a motion found
        (the retiming may shorten it), the others are searched like a tried entry, the smallest
        estimated duration first.  Minimum-time entries are never tried at their own duration
        as the nearest or next entries: on the shipped libraries one of them passes the check
        there for no grid goal (its torques ride the planned limits, and the check's bound is
        looser on such fast motions), so each would only cost a failing check; an undeformed
        minimum-time entry passes at a median 1.70x (planar3dof) / 1.37x (scara) of its own
        duration with a uniform time scale (``benchmarks/bench_retarget.py``).  Default 0 (none):
        a minimum-time motion's intersample effect at the controller rate is far beyond the
        disturbance share the default chain's motions keep (see :data:`DEFAULT_ORDER`).  With
        :data:`FAST_ORDER`, 4: on the acceptance grid 2 gave a longer median slowed duration
        (planar3dof), 8 more misses at the default deadline (the bases' checks take the time of
        the search).
    slower_bases : int
        How many bases the duration search runs to a passing duration (>= 1): the shortest
        passing motion is kept, and a later base's search stops below the shortest duration
        found so far.  Default 1: on the acceptance grid a second base shortened no median and
        cost retimings at the default deadline.
    max_time_scale : float
        The library's time scaling honours durations from ``1 / max_time_scale`` of its
        shortest entry to ``max_time_scale`` times its longest (default 20); a request outside
        is refused (:class:`~deformopt.errors.InputError`, with the limits), and the duration
        search goes no further.
    entries : int
        How many nearest library entries may be tried (>= 1; minimum-time entries are the
        duration search's bases instead, see ``time_entries``).  12 by default: on the acceptance
        grid of ``benchmarks/bench_retarget.py`` (planar3dof) most misses are deformations of
        the nearest entries that push joint 3 past its limit, which a farther entry avoids; at
        the default deadline 8 entries missed 7 of its 271 oracle-feasible goals, 12 missed 4
        and 16 missed 5 (the farther entries' checks then take the time of other steps).  An
        entry whose failure no gains or finer pieces can fix (a joint range, or a joint speed
        beyond the speed or drive limit at a grid point) costs only its check.
    retune : bool
        Allow the ``RETUNE`` step (minimax PD re-tuning) where it is in ``order``.
    pieces, max_pieces : int
        The check bounds each superimposed interval on ``pieces`` Bernstein pieces and
        re-bounds the failing ones on finer pieces (x4 per round, de Casteljau subdivision of
        the failing pieces' control points) down to ``1 / max_pieces`` of an interval.
    fallback_pieces : int
        The "more segments" step: the same re-bounding up to this many pieces (tighter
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
        Allow the ``RESOLVE`` step (it builds the NLP with the retargeter, 0.4-4 s): after
        every entry failed, solve DirCol for the requested states (the library's grid size,
        minimum energy, its torque reserve, ``2 joint_tolerance`` inside the joint limits),
        warm-started from the nearest entry, and check the optimum like any deformation
        (:meth:`Retargeter.check_optimum`).  Off by default (the pipeline of method.md
        section 7 rejects there); a re-solve takes longer than the default deadline, so use
        it with a longer one.
    certify : bool
        Accept only motions that :func:`deformopt.feasibility.certify_sampled` proves for the
        zero-order-hold controller at ``rate_hz``, its intersample effect included (a motion it
        refutes or does not cover is a failed attempt, recorded in ``fallbacks``, and the chain
        goes on; the certificate is the result's ``certificate``).  Off by default: the
        certificate is offline work (its cost per motion is in the README's table), so it needs
        ``deadline=None``.  With it, the motions returned are proven for what the controller
        runs, re-tuned gains with the default held start included (the gain switch is
        certified from the holding loop's bound, :func:`~deformopt.feasibility.holding_box`).
    warm : bool
        Build every converged entry's deformer with the retargeter (0.3-0.4 s for the shipped
        libraries), so that no online call pays for one; False builds them on first use.
    joint_tolerance : float, rad
        How far the *bound* of a joint's range may pass its position limit.  Library
        trajectories ride on active joint limits (collocation enforces them at the nodes and
        centres), and the interval bound of a trajectory lying on its limit exceeds the limit by
        the bound's slack; 0.02 rad (about 1 degree) accepts that and nothing more.
    """

    order: tuple = DEFAULT_ORDER
    deadline: float | None = 0.010
    allow_slower: bool = False
    max_duration: float | None = None
    slower_tolerance: float = 0.02
    search_pieces: int = 8
    retime_checks: int = 8
    retime_target: float = 0.99
    retime_gamma: float = 2.0
    time_entries: int = 0
    slower_bases: int = 1
    max_time_scale: float = 20.0
    entries: int = 12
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
    certify: bool = False
    warm: bool = True

    @classmethod
    def fast(cls, **changes) -> "RetargetSettings":
        """The fast chain: :data:`FAST_ORDER` with the 4 nearest minimum-time entries as the
        duration search's bases (``time_entries``), and any other field given.  Its motions are
        shorter and need certifying at the controller rate (:data:`DEFAULT_ORDER`)."""
        return cls(**{"order": FAST_ORDER, "time_entries": 4, **changes})

    def __post_init__(self):
        try:
            order = tuple(FallbackKind(k) if not isinstance(k, FallbackKind) else k for k in self.order)
        except (TypeError, ValueError):
            raise InputError(f"order must list steps of {[k.value for k in FallbackKind]}, got {self.order!r}") from None
        if not order or order[0] is not FallbackKind.DIRECT or len(set(order)) != len(order):
            raise InputError(f"order must start with 'direct' and name each step at most once, got {[k.value for k in order]}")
        object.__setattr__(self, "order", order)
        _deadline_value(self.deadline, "RetargetSettings.deadline")
        if self.max_duration is not None:
            duration_value(self.max_duration, "max_duration")
        if not (isinstance(self.slower_tolerance, numbers.Real) and 0 < self.slower_tolerance <= 0.5):
            raise InputError(f"slower_tolerance must be in (0, 0.5], got {self.slower_tolerance!r}")
        if int(self.retime_checks) < 0 or not (0 < self.retime_target <= 1) or not (self.retime_gamma > 0):
            raise InputError(f"need retime_checks >= 0, 0 < retime_target <= 1, retime_gamma > 0; got {self.retime_checks}, {self.retime_target}, {self.retime_gamma}")
        if not (isinstance(self.max_time_scale, numbers.Real) and 1 < self.max_time_scale < 1e6):
            raise InputError(f"max_time_scale must be in (1, 1e6), got {self.max_time_scale!r}")
        if int(self.time_entries) < 0 or int(self.slower_bases) < 1:
            raise InputError(f"need time_entries >= 0 and slower_bases >= 1, got {self.time_entries}, {self.slower_bases}")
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
        if self.certify and self.deadline is not None and math.isfinite(self.deadline):
            raise InputError("certify=True needs deadline=None: the certificate of a motion (certify_sampled) is offline work, "
                             "far beyond an online deadline")


@dataclass(frozen=True, eq=False)
class RetargetResult:
    """The outcome of one retarget call.

    Attributes
    ----------
    accepted : bool
        True only if the deformed trajectory passed the torque-feasibility check.
    reason : str
        Why it was accepted (which step) or rejected (with the dominating term; for a deadline,
        how far the search got).
    trajectory : deformopt.lte.DeformedTrajectory, deformopt.lte.RetimedTrajectory or None
        The accepted task-space trajectory, evaluable at any time (retimed when the ``RETIME``
        step shortened a slower motion); ``None`` when rejected.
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
        Every attempt, in order (each duration probe with its ``time_scale``).
    timings : Timings
    start, goal, start_vel, goal_vel : (dim,) arrays
        The requested boundary states.
    status : RetargetStatus
    time_scale : float
        The accepted motion's duration over the requested one (the entry's when no duration
        was requested): 1 unless the request was slowed down (for a retimed motion the mean
        time scale).
    feasible_duration : float or None, s
        The shortest duration found to pass (within ``RetargetSettings.slower_tolerance``),
        also when it was not accepted (slowing down not allowed, or beyond ``max_duration``);
        None when no duration search passed or none ran.
    certificate : deformopt.feasibility.SampledCertificate or None
        With ``RetargetSettings.certify``: the accepted motion's certificate (``PROVEN``);
        otherwise None.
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
    status: RetargetStatus = RetargetStatus.REJECTED
    time_scale: float = 1.0
    feasible_duration: float | None = None
    certificate: object = None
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
            "status": self.status.value,
            "reason": self.reason,
            "time_scale": self.time_scale,
            "feasible_duration": self.feasible_duration,
            "certificate": None if self.certificate is None else self.certificate.status.value,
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
                {"kind": f.kind.value, "entry": f.entry, "pieces": f.pieces, "accepted": f.accepted, "worst_ratio": f.worst_ratio, "detail": f.detail, "seconds": f.seconds,
                 "time_scale": f.time_scale}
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


def _kinematic_violation(robot, deformed, report, tol: float) -> tuple[str, bool]:
    """Why the deformed motion breaks a joint position or speed limit ("" when it does not), and
    whether a longer duration can help (a speed bound falls with the time scale; the joint
    range of a rest-to-rest motion does not change with it).

    Sound: the joint speed is the checker's per-interval upper bound, and the joint range of
    each interval is the interval IK of the interval's task-space box (the convex hull of its
    Bezier control points), compared with the limits up to the 2 pi ambiguity of the angles
    (the limits span less than 2 pi, so at most one shift can fit).
    """
    extremes = getattr(report, "extremes", None)
    if extremes is not None and extremes[1]:
        # The compiled check found every bound inside the limits (its checker has this
        # retargeter's joint tolerance): the common case costs nothing here.
        return "", False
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
        ), True
    if q_box is None:  # a check without the kernel: interval IK of the whole intervals
        from .feasibility import interval_ik

        q_box, reach = interval_ik(robot, deformed.x_range)
        mid = 0.5 * (lim.q_min + lim.q_max)
        q_box = q_box + (2 * np.pi * np.round((mid - q_box.mean(axis=-1)) / (2 * np.pi)))[..., None]
    else:  # the checker's own sound ranges (its pieces' hull, already in the limits' branch)
        reach = np.isfinite(q_box).all(axis=(1, 2))  # NaN where unreachable
    if not reach.all():
        k = int(np.argmin(reach))
        return f"interval {k} leaves the workspace", False
    lo, hi = q_box[..., 0], q_box[..., 1]
    bad = (lo < q_lo) | (hi > q_hi)
    if bad.any():
        k, j = np.argwhere(bad)[0]
        return (
            f"joint {j + 1} may reach [{lo[k, j]:.2f}, {hi[k, j]:.2f}] rad on interval {k}, outside its limits "
            f"[{lim.q_min[j]:.2f}, {lim.q_max[j]:.2f}] rad"
        ), False
    return "", False


def _unit_late(recent, now: float, end: float, t_start: float, retry: bool) -> bool:
    """Whether a unit of a step must not start at ``now`` (s, ``time.perf_counter``) in a call
    that started at ``t_start`` and ends at ``end``: the worst of its step's ``recent`` unit costs
    (s) does not fit, or, for a retry that forgot the last of them, less than
    :data:`UNKNOWN_COST_SHARE` of the deadline is left.  A first use always starts (a step that
    is only ever reached late must get a cost; no deadline: ``end = inf``, never late)."""
    if recent:
        return now + max(recent) > end
    return retry and end - now < UNKNOWN_COST_SHARE * (end - t_start)


def _certain_speed_violation(robot, deformed, report=None) -> tuple[str, float]:
    """Why no gains and no finer pieces can make this motion pass ("" when that is not certain),
    and the largest exact speed over its cap (> 1 when certain): the time scale below which no
    slower copy of the motion can pass either, since the speeds fall as ``1 / sigma``.

    The exact joint speeds at the grid times (IK and ``J^-1 xd`` of the interval end points)
    are lower bounds of every per-interval speed bound the check uses, so a speed above the
    joint speed limit, or above the speed where a speed-dependent torque limit falls below zero
    (where every torque bound, being positive, exceeds it), fails every re-check.  Re-tuning and
    more pieces are then skipped (a reject is not made any earlier: other entries are tried).
    The check's ``report``, when given, bounds every joint speed on every interval, grid times
    included: where those bounds are within the caps, no exact speed can exceed them.
    """
    lim = robot.limits
    cap = _joint_thresholds(robot, 0.0)[0]
    tl = lim.torque
    if tl.type != "box":
        cap = np.minimum(cap, np.asarray(tl.stall, float) / np.asarray(tl.slope, float))
    if report is not None and (np.asarray(report.joint_speed) <= cap).all():
        return "", 1.0
    ctrl = np.asarray(deformed.ctrl, dtype=float)
    h = np.diff(deformed.t_grid)[:, None]
    x = np.concatenate([ctrl[:, 0], ctrl[-1:, 3]])
    xd = np.concatenate([3.0 * (ctrl[:, 1] - ctrl[:, 0]) / h, 3.0 * (ctrl[-1:, 3] - ctrl[-1:, 2]) / h[-1:]])
    try:
        speed = np.abs(robot.inverse_velocity(robot.inverse_kinematics(x, check_limits=False), xd))
    except DeformoptError:  # unreachable or singular end points: the check's reason stands
        return "", 1.0
    over = speed > cap
    if not over.any():
        return "", 1.0
    k, j = np.argwhere(over)[0]
    factor = float(np.max(speed / cap))
    return f"joint {j + 1} moves at {speed[k, j]:.2f} rad/s at t = {deformed.t_grid[k]:.3g} s, beyond {cap[j]:.2f} rad/s (speed or drive limit): no gains or finer pieces can help", factor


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

    Attributes
    ----------
    checker, refined_checker, search_checker : deformopt.feasibility.FeasibilityChecker
        The check of the entries (``max_pieces``), of the "more segments" step
        (``fallback_pieces``; None when off) and of the duration probes (``search_pieces``).
    front : deformopt.retarget_front.RequestFront
        The compiled request front (both ends' IK, joint speeds and limit flags in one call).
    duration_range : (float, float), s
        The durations a request may ask for (``RetargetSettings.max_time_scale``).

    A retargeter keeps no per-call state (the chain's state lives in the call), except the
    recent unit costs per step that the deadline rule reads.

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
        self.search_checker = checker(min(max(st.search_pieces, st.pieces), st.max_pieces))
        self._deformers: dict = {}
        self.front = RequestFront(self.robot)  # the compiled request front (per-retargeter buffers)
        # The durations the library's time scaling honours (RetargetSettings.max_time_scale).
        spans = [float(self.library[i].duration) for i in np.flatnonzero(self.library.converged)]
        if not spans:
            raise LibraryError(f"library {self.library.path} has no converged entry to deform")
        self.duration_range = (min(spans) / st.max_time_scale, max(spans) * st.max_time_scale)
        # The recent costs (s) of one unit of each step: a unit is started only if the worst of
        # them fits before the deadline.  A skip forgets the largest cost when the cheapest would
        # have fitted (a spike costs one skip), else the oldest after a number of skips in a row (a step
        # whose every recent unit is too long stays skipped, and is retried ever more rarely:
        # RETRY_SKIPS).  Per step: [skips in a row, skips before the next retry].
        self._unit_costs = {(kind, full): collections.deque(maxlen=16) for kind in FallbackKind for full in (False, True)}
        self._skips = {key: [0, RETRY_SKIPS] for key in self._unit_costs}
        self._retrying: set = set()  # steps whose record a retry emptied (UNKNOWN_COST_SHARE)
        self._cost_lock = threading.Lock()
        self._steps = {
            FallbackKind.DIRECT: self._direct_units,
            FallbackKind.NEXT_ENTRY: self._next_entry_units,
            FallbackKind.SLOWER: self._slower_units,
            FallbackKind.RETIME: self._retime_units,
            FallbackKind.SEGMENTS: self._segments_units,
            FallbackKind.RETUNE: self._retune_units,
            FallbackKind.RESOLVE: self._resolve_units,
        }
        self._zero = np.zeros(self.robot.task_dim)  # a boundary velocity left out (read only)
        # The minimum-time entries are bases of the duration search only (RetargetSettings.time_entries).
        converged = self.library.converged
        minimum_time = [rec["cost_name"] == "time" for rec in self.library.records]
        self._n_minimum_time = int(np.sum(converged & np.array(minimum_time, dtype=bool)))
        # (A library of minimum-time entries only keeps them all as candidates.)
        self._minimum_time = frozenset(i for i, t in enumerate(minimum_time) if t) if self._n_minimum_time < int(converged.sum()) else frozenset()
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
        kin = _kinematic_violation(self.robot, deformed, report, self.settings.joint_tolerance)[0] if report.accepted else ""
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
        ``RetargetSettings(warm=False)``).  The checkers build their compiled graphs themselves,
        when they are constructed."""
        for i in range(len(self.library)):
            if self.library[i].status.name == "CONVERGED":
                self.deformer(i)

    def _boundary_speed(self, qd) -> str:
        """Why a boundary state is beyond the joint speed limits ("" if it is not)."""
        over = np.abs(qd) > self.robot.limits.qd_max
        if not over.any():
            return ""
        i, j = np.argwhere(over)[0]
        return (
            f"rejected: the {'start' if i == 0 else 'goal'} velocity needs qd{j + 1} = {qd[i, j]:.2f} rad/s at that pose, "
            f"beyond the joint speed limit {self.robot.limits.qd_max[j]:.2f} rad/s (dominant term: joint speed); no motion can "
            "start or end in this state, at any duration: ask for a slower boundary velocity"
        )

    def _begin(self, t_start, values, duration, deadline, allow_slower, max_duration) -> "_Call":
        """The per-call state for a request, validated (else InputError / UnreachableError /
        SingularityError), before any library work."""
        dim, n = self._zero.size, self.robot.dof
        states = boundary_states(values, self._zero)
        # One compiled call for both ends' IK, joint speeds and limits; its flag also covers
        # NaN and inf.  Whatever it flags takes the checks below, which name the culprit.
        joint = self.front.joint_states(states) if states is not None else None
        if joint is None and not (states is not None and math.isfinite(states.sum())):
            explain_states(values, dim)
        st = self.settings
        if duration is not None:
            duration = duration_value(duration)
            lo, hi = self.duration_range
            if not lo <= duration <= hi:
                raise InputError(
                    f"duration {duration:.6g} s is outside what the library's time scaling honours, [{lo:.4g}, {hi:.4g}] s "
                    f"(1/{st.max_time_scale:g} of its shortest entry to {st.max_time_scale:g}x its longest; "
                    "RetargetSettings.max_time_scale): ask for a duration inside, or build a library for such motions"
                )
        if allow_slower is None:
            allow_slower = st.allow_slower
        elif not isinstance(allow_slower, (bool, np.bool_)):
            raise InputError(f"allow_slower must be True or False, got {allow_slower!r}")
        max_duration = st.max_duration if max_duration is None else duration_value(max_duration, "max_duration")
        if allow_slower and duration is not None and max_duration is None:
            raise InputError("allow_slower=True needs max_duration (the longest duration you accept, s)")
        if max_duration is not None and duration is not None and max_duration < duration:
            raise InputError(f"max_duration {max_duration:g} s is shorter than the requested duration {duration:g} s")
        limit = st.deadline if deadline is None else deadline
        if st.certify and limit is not None and math.isfinite(limit):
            raise InputError("this retargeter certifies its motions (RetargetSettings.certify): call it without a deadline")
        call = _Call(states, duration, t_start, t_start + _deadline_value(limit), bool(allow_slower), max_duration)
        call.deadline = limit
        if joint is not None:
            call.too_fast = "" if joint[4 * n + 1] == 0 else self._boundary_speed(joint[2 * n : 4 * n].reshape(2, n).copy())
        else:
            q = self.robot.inverse_kinematics(states[:2])
            # At rest the joint speeds are zero: no Jacobian solve (none raises at a singular pose).
            qd = self.robot.inverse_velocity(q, states[2:]) if states[2:].any() else np.zeros((2, n))
            call.too_fast = self._boundary_speed(qd)
        return call

    def __call__(self, start, goal, start_vel=None, goal_vel=None, duration=None, *, deadline=None, allow_slower=None, max_duration=None) -> RetargetResult:
        """Retarget to new boundary states.

        Parameters
        ----------
        start, goal : (dim,) arrays
            Task poses (m[, rad]); real and finite (complex values and masked arrays are refused).
        start_vel, goal_vel : (dim,) arrays, optional
            Task velocities; default zero (rest).
        duration : float, optional
            Motion time (s); default: the library entry's (a slower motion is then acceptable).
            Inside :attr:`duration_range`.
        deadline : float, optional
            This call's deadline (s; ``math.inf`` for none); default ``settings.deadline``.
        allow_slower : bool, optional
            Accept a longer duration than the requested one (needs ``max_duration``); default
            ``settings.allow_slower``.
        max_duration : float, optional
            The longest duration a slower motion may take (s); default ``settings.max_duration``.

        Returns
        -------
        RetargetResult

        Raises
        ------
        InputError, UnreachableError, SingularityError
            Malformed or unreachable requests, before any work.
        """
        t_start = time.perf_counter()
        call = self._begin(t_start, (start, goal, start_vel, goal_vel), duration, deadline, allow_slower, max_duration)
        call.t_val = time.perf_counter()
        if call.too_fast:  # no time scale helps: a boundary state itself is beyond the limits
            call.t_query = call.t_val
            return self._finish(call, RetargetStatus.BOUNDARY, call.too_fast, None, None, None)
        call.candidates = self._candidates(call.states, 1)  # the direct check's entry (the others when it fails)
        call.t_query = time.perf_counter()
        # The direct check always runs to its verdict, fully refined in one unit (as a coarse
        # check first it would only add the coarse cost where refinement is needed): a
        # deadline never turns away what the direct check accepts.
        out = self._certified(call, self._entry_attempt(call, 0, FallbackKind.DIRECT, self.checker))
        if out is not None:
            return out
        call.candidates = self._candidates(call.states)
        costs, steps, end = self._unit_costs, self._steps, call.deadline_at
        for kind in self.settings.order:
            for key, unit in steps[kind](call):
                recent = costs[key]
                now = time.perf_counter()
                if now >= end:
                    call.stopped = kind
                    return self._reject(call)
                with self._cost_lock:  # threads sharing this retargeter share its cost records
                    late = _unit_late(recent, now, end, call.t_start, key in self._retrying)
                    if late:
                        skips = self._skips[key]
                        skips[0] += 1
                        if recent and now + min(recent) <= end:  # a spike among units that fit: forget it
                            recent.remove(max(recent))
                            skips[:] = [0, RETRY_SKIPS]
                        elif recent and skips[0] >= skips[1]:  # none fits: retry, and wait twice as long if it still does not
                            recent.popleft()
                            if not recent:
                                self._retrying.add(key)
                            skips[:] = [0, min(2 * skips[1], 2**16)]
                if late:  # this step's units do not fit: try the next step's
                    call.skipped.append(kind)
                    if kind in _ENDS_WITH_SLOWER and call.slower is not None:
                        # The duration search or its retiming found a motion: it is the result
                        # (what the step's last unit would have returned), not the next step's.
                        out = self._certified(call, self._slower_result(call))
                        if out is not None:
                            return out
                    break
                out = self._certified(call, unit())
                with self._cost_lock:
                    cost = time.perf_counter() - now
                    recent.append(cost)
                    self._retrying.discard(key)
                    if now + cost <= end:  # a unit that fits: the step's retries start afresh
                        self._skips[key] = [0, RETRY_SKIPS]
                if out is not None:
                    return out
        return self._reject(call)

    def _certified(self, call, out):
        """``out`` (an accepted result or None), with ``settings.certify`` only when
        :func:`~deformopt.feasibility.certify_sampled` proves it, with its certificate; a motion
        it refutes or does not cover becomes a failed attempt in ``call.fallbacks`` (None: the
        chain goes on, and a slowed motion refuted is no longer the duration search's result)."""
        if out is None or not self.settings.certify or not out.accepted:
            return out
        from .feasibility import CertificateStatus, certify_sampled

        a = time.perf_counter()
        cert = certify_sampled(out, self)
        if cert.status is CertificateStatus.PROVEN:
            return dataclasses.replace(out, certificate=cert)
        last = out.fallbacks[-1]
        call.fallbacks.append(Fallback(last.kind, last.entry, last.pieces, False, cert.report.worst_ratio if cert.report is not None else math.inf,
                                       f"not certified for the sampled controller ({cert.status.value}): {cert.reason}", time.perf_counter() - a,
                                       last.time_scale))
        if call.slower is None or out.trajectory is not call.slower[2]:
            return None  # not the duration search's motion: that one stays as it is
        retimed = call.slower[5] and call.uniform is not None and call.uniform[2] is not out.trajectory
        retry, call.slower, call.uniform = (call.uniform if retimed else None), None, None
        if call.feasible_duration is not None and out.duration is not None and abs(call.feasible_duration - out.duration) < 1e-12:
            call.feasible_duration = None  # passing the check is not enough here
        if retry is not None:  # a refuted retiming: the duration search's own motion may still be proven
            call.slower, call.feasible_duration = retry, retry[0]
            return self._certified(call, self._slower_result(call))
        return None

    def _candidates(self, states, k: int | None = None) -> list:
        """The nearest ``k`` (default ``settings.entries``) entries that are not minimum-time ones
        (those are the duration search's bases), of the nearest twice as many (a library with a
        minimum-time twin of every entry still fills the list).  A shorter list than asked for
        is the first ``k`` of the default one's."""
        full = self.settings.entries
        k = full if k is None else k
        if not self._minimum_time:
            return self.library.nearest_states(states, k)
        skip = self._minimum_time
        near = self.library.nearest_states(states, 2 * k)
        got = [c for c in near if c[0] not in skip][:k]
        if len(got) < k and k < full:  # too few in the short query: the default one decides
            return self._candidates(states)[:k]
        return got or near[:k]

    # ---- the steps: each yields its units of work (callables: an accepted result or None) ----

    # (Each unit comes with the key of its cost record: the step, and whether it is a fully
    # refined check, which costs far more than the others when it fails.)

    def _direct_units(self, call):
        """Nothing left: the direct check ran before the loop (always, to its verdict, in one unit)."""
        return ()

    def _next_entry_units(self, call):
        for rank in range(1, len(call.candidates)):
            yield (FallbackKind.NEXT_ENTRY, False), functools.partial(self._entry_attempt, call, rank, FallbackKind.NEXT_ENTRY, self.search_checker)
            tried = call.tried[-1] if call.tried else None
            if tried is not None and tried.needs_full and tried.entry == call.candidates[rank][0]:
                yield (FallbackKind.NEXT_ENTRY, True), functools.partial(self._full_attempt, call, tried, FallbackKind.NEXT_ENTRY)

    def _segments_units(self, call):
        if self.refined_checker is not None:
            for tried in list(call.tried):
                if tried.fixable:
                    yield (FallbackKind.SEGMENTS, True), functools.partial(self._refined_attempt, call, tried)

    def _retune_units(self, call):
        if self.settings.retune:
            for tried in list(call.tried):
                if tried.fixable:
                    yield (FallbackKind.RETUNE, False), functools.partial(self._retune_attempt, call, tried)

    def _slower_units(self, call):
        """The duration search: first on the tried entries a longer duration may help, the most
        promising first (the smallest estimated time scale); then, while fewer than
        ``slower_bases`` searches found a duration, on the nearest minimum-time entries
        (``time_entries``, each first checked at the request's duration: :meth:`_base_attempt`),
        the smallest estimated duration first.  Each search runs first with the probes' coarse
        check, then, between 1 and the coarse result, with the fully refined check (which may
        pass a little sooner); a later search stops at the shortest duration found so far."""
        st = self.settings
        found = 0

        def search_all(targets):
            nonlocal found
            for tried in targets:
                if found >= st.slower_bases:
                    return
                base = call.duration if call.duration is not None else self._entry_duration(tried.entry)
                cap = self.duration_range[1] / base
                if call.feasible_duration is not None:  # only a shorter motion than the one found is of use
                    cap = min(cap, call.feasible_duration / base / (1.0 + st.slower_tolerance))
                    if tried.estimate >= cap:
                        continue
                # Probed durations are whole controller periods: the slower motion ends on a control
                # instant (a sampled controller cannot end it between two).
                coarse = st.slower_tolerance * (COARSE_TOLERANCE if self.search_checker is not self.checker else 1.0)
                search = _ScaleSearch(tried.ratio, tried.estimate, cap, coarse, 1.0 / (st.rate_hz * base))
                while not search.done:
                    yield (FallbackKind.SLOWER, False), functools.partial(self._probe, call, tried, base, search, self.search_checker)
                if not search.found:
                    continue
                found += 1
                self._found_slower(call, tried, base, search)
                if self.search_checker is not self.checker:
                    fine = search.within(1.0, tried.ratio if tried.full else math.inf, st.slower_tolerance)
                    while not fine.done:
                        yield (FallbackKind.SLOWER, True), functools.partial(self._probe, call, tried, base, fine, self.checker)
                    if fine.found:
                        self._found_slower(call, tried, base, fine)

        yield from search_all(sorted((t for t in call.tried if t.slower_helps), key=lambda t: t.estimate))
        if found < st.slower_bases and st.time_entries and self._n_minimum_time:
            start, goal, start_vel, goal_vel = call.states
            seen = {t.entry for t in call.tried}
            near = self.library.nearest(start, goal, start_vel, goal_vel, k=min(int(st.time_entries), self._n_minimum_time), cost_name="time")
            first = len(call.fallbacks)
            for idx, _ in near:
                if idx not in seen:
                    yield (FallbackKind.SLOWER, False), functools.partial(self._base_attempt, call, idx)
            found += sum(f.accepted for f in call.fallbacks[first:])  # a base that passes at the request's duration
            if call.duration is None:
                key = lambda t: t.estimate * self._entry_duration(t.entry)  # noqa: E731
            else:
                key = lambda t: t.estimate  # noqa: E731
            yield from search_all(sorted((t for t in call.bases if t.slower_helps), key=key))
        if call.slower is not None and FallbackKind.RETIME not in st.order:  # else the retiming ends with the result
            yield (FallbackKind.SLOWER, False), functools.partial(self._slower_result, call)

    def _retime_units(self, call):
        """Retimings of the duration search's motion along its path (``retime_checks`` at most,
        see :class:`RetargetSettings`), then the slower motion found, if it may be returned."""
        st = self.settings
        if call.slower is None:
            return
        found, entry, deformed, report, hi, _ = call.slower
        if call.duration is not None and found <= call.duration * (1.0 + 1e-12):  # at the requested duration: no retiming can be shorter
            yield (FallbackKind.RETIME, False), functools.partial(self._slower_result, call)
            return
        ends = (bool(call.states[2].any()), bool(call.states[3].any()))  # a non-zero boundary velocity keeps its rate
        state = _Retiming(deformed, report, self.robot, st.retime_target, st.retime_gamma, 1.0 / st.rate_hz, ends, call.duration)
        base = call.duration if call.duration is not None else self._entry_duration(entry)  # what the time scales are relative to
        recent = self._unit_costs[(FallbackKind.RETIME, False)]
        for _ in range(int(st.retime_checks)):
            # A retiming only shortens a motion already found: it starts only while the time left
            # holds two of its cheapest recent units, and the chain's rule applies as to any unit
            # (the worst recent one must fit; a spike is forgotten after one skip).  (Two of the
            # worst recent ones, a rule that never forgot a spike, left most of the planar arm's
            # slowed goals unretimed at the default deadline in some runs.)
            if state.done or (recent and time.perf_counter() + 2.0 * min(recent) > call.deadline_at):
                break
            yield (FallbackKind.RETIME, False), functools.partial(self._retime_probe, call, entry, base, state)
        yield (FallbackKind.RETIME, False), functools.partial(self._slower_result, call)

    def _resolve_units(self, call):
        if self._resolver is not None and call.candidates:
            yield (FallbackKind.RESOLVE, True), functools.partial(self._resolve_attempt, call)

    # ---- the units ----

    def _entry_duration(self, entry: int) -> float:
        t = self.deformer(entry).t_opt
        return float(t[-1] - t[0])

    def _attempt(self, call, kind, idx, deformed, report, pieces, seconds, time_scale=1.0, *, exact_speeds=True):
        """Record a check of ``deformed`` (its Fallback, and the closest attempt so far):
        ``(passed, whether no gains or finer pieces can fix it, whether a longer duration may,
        the exact speeds' largest excess over their caps, the worst bound / limit)``.  Without
        ``exact_speeds`` (a duration probe, which neither re-tunes nor refines) a failure's
        exact joint speeds are not computed: it is then not known to be unfixable."""
        ratio = report.worst_ratio
        if report.accepted:
            kin, slower_helps = _kinematic_violation(self.robot, deformed, report, self.settings.joint_tolerance)
            certain, factor = "", 1.0
        else:
            kin, slower_helps = "", True
            # A failure that neither re-tuning nor finer pieces can fix skips those steps.
            certain, factor = _certain_speed_violation(self.robot, deformed, report) if exact_speeds else ("", 1.0)
        passed = bool(report.accepted) and not kin
        detail = kin or (f"{_describe(report, ratio)}; {certain}" if certain else _describe(report, ratio))
        call.fallbacks.append(Fallback(kind, idx, pieces, passed, ratio, detail, seconds, time_scale))
        if not passed and (call.best is None or ratio < call.best[0]):
            call.best = (ratio, idx, report, detail)
        return passed, bool(kin or certain), slower_helps, factor, ratio

    def _entry_attempt(self, call, rank, kind, checker):
        """Deform entry ``rank`` of the nearest and check it with ``checker``.  The next entries
        are checked refined down to ``search_pieces`` first: a motion passing there passes the
        full check with the same computation (the refinement stops where every interval
        passes), and a motion failing there costs a fraction of a fully refined failing check;
        the full check is then a unit of its own (:meth:`_full_attempt`), run when finer pieces
        may still help and time is left."""
        idx = call.candidates[rank][0]
        a = time.perf_counter()
        deformed = self.deformer(idx).deform_states(call.states, call.duration)
        b = time.perf_counter()
        report = checker.check(deformed)
        c = time.perf_counter()
        call.spent_deform += b - a
        call.spent_check += c - b
        passed, certain, slower_helps, factor, ratio = self._attempt(call, kind, idx, deformed, report, checker.max_subdivide, c - b)
        if passed:
            return self._accepted_entry(call, kind, rank, idx, deformed, report)
        tried = _Tried(idx, rank, deformed, report, not certain, slower_helps, _estimate(ratio, factor), ratio)
        # Only a torque failure can change with finer pieces (a joint-range failure of a motion
        # within its torque limits is the full check's verdict too: no interval is refined).
        tried.needs_full = checker is not self.checker and not certain and not report.accepted
        tried.full = checker is self.checker
        call.tried.append(tried)
        return None

    def _full_attempt(self, call, tried, kind):
        """The fully refined check (``max_pieces``) of an entry whose coarse check failed."""
        b = time.perf_counter()
        report = self.checker.check(tried.deformed)
        c = time.perf_counter()
        call.spent_check += c - b
        passed, certain, slower_helps, factor, ratio = self._attempt(call, kind, tried.entry, tried.deformed, report, self.settings.max_pieces, c - b)
        if passed:
            return self._accepted_entry(call, kind, tried.rank, tried.entry, tried.deformed, report)
        tried.report, tried.ratio, tried.full, tried.needs_full = report, ratio, True, False
        tried.fixable, tried.slower_helps = not certain, slower_helps
        tried.estimate = _estimate(ratio, factor)
        return None

    def _accepted_entry(self, call, kind, rank, idx, deformed, report):
        why = "accepted directly" if kind is FallbackKind.DIRECT else f"accepted with library entry {idx} (rank {rank + 1} of the nearest)"
        return self._finish(call, RetargetStatus.ACCEPTED, why, deformed, report, idx)

    def _refined_attempt(self, call, tried):
        b = time.perf_counter()
        report = self.refined_checker.check(tried.deformed)
        c = time.perf_counter()
        call.spent_check += c - b
        pieces = self.settings.fallback_pieces
        if self._attempt(call, FallbackKind.SEGMENTS, tried.entry, tried.deformed, report, pieces, c - b)[0]:
            why = f"accepted after re-bounding the failing intervals on up to {pieces} pieces (entry {tried.entry})"
            return self._finish(call, RetargetStatus.ACCEPTED, why, tried.deformed, report, tried.entry)
        return None

    def _retune_attempt(self, call, tried):
        from .tuning import retune

        c = time.perf_counter()
        # The search stops at the call's deadline with the best gains so far; their verdict (one
        # check) still runs, so a re-tuning unit overruns the deadline by at most that check.
        tuned = retune(self.checker, tried.deformed, report=tried.report if tried.full else None, deadline=call.deadline_at)
        d = time.perf_counter()
        call.spent_retune += d - c
        tr = tuned.report
        if tr is None:
            detail = f"{tuned.status.value}; {tuned.note}" if tuned.note else str(tuned.status.value)
            call.fallbacks.append(Fallback(FallbackKind.RETUNE, tried.entry, self.settings.max_pieces, False, math.inf, detail, d - c))
            return None
        passed = self._attempt(call, FallbackKind.RETUNE, tried.entry, tried.deformed, tr, self.settings.max_pieces, d - c)[0]
        if tuned.note:  # the omega dt rule capped or refused the search: say so in the attempt
            last = call.fallbacks[-1]
            call.fallbacks[-1] = dataclasses.replace(last, detail=f"{last.detail}; {tuned.note}")
        if passed and tuned.feasible:
            why = f"accepted after re-tuning the PD gains (entry {tried.entry}, up to {self.settings.max_pieces} pieces per interval)"
            return self._finish(call, RetargetStatus.ACCEPTED, why, tried.deformed, tr, tried.entry, gains=GainSet(np.asarray(tuned.kp), np.asarray(tuned.kv)))
        return None

    def _probe(self, call, tried, base, search, checker):
        """One step of the duration search: the entry at ``search.next()`` times ``base``."""
        sigma = search.next()
        # A whole number of controller periods, as the controller's own clock counts it
        # (period * k), so that the motion's last sample is a control instant exactly.
        period = 1.0 / self.settings.rate_hz
        a = time.perf_counter()
        deformed = self.deformer(tried.entry).deform_states(call.states, period * round(sigma * base / period))
        b = time.perf_counter()
        report = checker.check(deformed)
        c = time.perf_counter()
        call.spent_deform += b - a
        call.spent_check += c - b
        scale = sigma * base / call.duration if call.duration is not None else sigma
        passed, _, slower_helps, _, ratio = self._attempt(call, FallbackKind.SLOWER, tried.entry, deformed, report, checker.max_subdivide, c - a, scale, exact_speeds=False)
        # A motion that leaves the region of the robot constants (or comes near a singular pose)
        # at a longer duration does not come back at a still longer one: a rest-to-rest path
        # does not change with the duration, and a boundary velocity carries it further out.
        left = report.status.name in ("OUTSIDE_REGION", "SINGULAR")
        search.update(sigma, passed, ratio, deformed, report, stuck=not passed and (not slower_helps or left))
        return None

    def _base_attempt(self, call, idx):
        """A minimum-time entry as a base of the duration search: deformed to the request's
        duration (its own when none was requested) and checked with the probes' check.  A pass
        is a motion found (time scale 1), and the result at once at a requested duration (no
        motion may be shorter); a failure that a longer duration may help is a base."""
        a = time.perf_counter()
        deformed = self.deformer(idx).deform_states(call.states, call.duration)
        b = time.perf_counter()
        report = self.search_checker.check(deformed)
        c = time.perf_counter()
        call.spent_deform += b - a
        call.spent_check += c - b
        passed, certain, slower_helps, factor, ratio = self._attempt(call, FallbackKind.SLOWER, idx, deformed, report, self.search_checker.max_subdivide, c - a)
        if passed:
            self._keep_slower(call, idx, deformed, report, 1.0, False)
            if call.duration is not None:  # a pass at the requested duration: nothing can be shorter
                return self._slower_result(call)
        else:
            call.bases.append(_Tried(idx, None, deformed, report, not certain, slower_helps, _estimate(ratio, factor), ratio))
        return None

    def _found_slower(self, call, tried, base, search) -> None:
        """Keep the shortest passing duration found so far (the call's feasible duration)."""
        self._keep_slower(call, tried.entry, search.hi_deformed, search.hi_report, search.hi, False)

    @staticmethod
    def _keep_slower(call, entry, deformed, report, scale, retimed) -> None:
        found = float(deformed.duration)
        if call.feasible_duration is None or found < call.feasible_duration:
            call.feasible_duration, call.feasible_entry = found, entry
            call.slower = (found, entry, deformed, report, scale, retimed)
        if not retimed:  # the duration search's own motion (what a refuted retiming falls back on)
            call.uniform = (found, entry, deformed, report, scale, retimed)

    def _retime_probe(self, call, entry, base, state):
        """One retiming of the slower motion (:class:`_Retiming`), checked like any motion."""
        a = time.perf_counter()
        retimed = state.next()
        b = time.perf_counter()
        report = self.checker.check(retimed)
        c = time.perf_counter()
        call.spent_deform += b - a
        call.spent_check += c - b
        scale = retimed.duration / base
        passed = self._attempt(call, FallbackKind.RETIME, entry, retimed, report, self.checker.max_subdivide, c - a, scale, exact_speeds=False)[0]
        if passed:
            self._keep_slower(call, entry, retimed, report, scale, True)
        state.update(passed, report)
        return None

    def _slower_result(self, call) -> "RetargetResult | None":
        """The slower motion found, accepted when the request allows it (else None)."""
        if call.slower is None:
            return None
        found, entry, deformed, report, hi, retimed = call.slower
        # A retiming may pass at the requested duration itself (it is then no slower: it is
        # returned whether slowing down is allowed or not).
        at_request = call.duration is not None and found <= call.duration * (1.0 + 1e-12)
        allowed = at_request or ((call.duration is None or call.allow_slower) and (call.max_duration is None or found <= call.max_duration))
        if not allowed:
            return None
        ratio = 1.0 if at_request else found / call.duration if call.duration is not None else hi
        of = "the requested duration" if call.duration is not None else f"entry {entry}'s duration"
        if at_request and not retimed:
            why = f"accepted with minimum-time entry {entry} at the requested duration (a base of the duration search)"
        elif at_request:
            why = ("accepted retimed at the requested duration: the motion moves along its path faster where the torque bound "
                   "left room and slower where it did not (uniformly timed, it is too fast)")
        elif hi <= 1.0 and not retimed:
            why = f"accepted with minimum-time entry {entry} at its own duration, {found:.4g} s (a base of the duration search)"
        elif retimed:
            why = (f"accepted retimed: {found:.4g} s, {ratio:.3f}x {of}: the shortest passing uniform time scale found, retimed "
                   "along its path (faster where the torque bound left room, slower where it did not)")
        else:
            why = (f"accepted slower: {found:.4g} s, {ratio:.3f}x {of} (the shortest passing time scale found, within "
                   f"{100 * self.settings.slower_tolerance:g} %)")
        if call.stopped is not None or call.skipped:
            why += "; the deadline ended the search before the last refinement"
        # A motion slowed (or retimed) to a pass rides its limit: its intersample effect at the
        # controller rate is the part of the proof the online check leaves to the disturbance class.
        why += "; it rides its torque limit: certify it at the controller rate (deformopt.feasibility.certify_sampled)"
        return self._finish(call, RetargetStatus.ACCEPTED, why, deformed, report, entry, time_scale=ratio)

    def _resolve_attempt(self, call):
        start, goal, start_vel, goal_vel = call.states
        a = time.perf_counter()
        near = call.candidates[0][0]
        entry = self.library[near]
        optimum = self._resolver.solve(start, goal, start_vel, goal_vel, call.duration or entry.duration, warm=entry if entry.cost_name == "energy" else None)
        ok, ratio, pieces, detail = False, math.inf, 0, f"DirCol re-solve did not converge ({optimum.status.name})"
        if optimum.ok:
            deformed, report, kin = self.check_optimum(optimum)
            ratio, pieces = report.worst_ratio, (self.refined_checker or self.checker).max_subdivide
            ok, detail = bool(report.accepted and not kin), kin or _describe(report, ratio)
        call.spent_resolve = time.perf_counter() - a
        call.fallbacks.append(Fallback(FallbackKind.RESOLVE, near, pieces, ok, ratio, detail, call.spent_resolve))
        call.resolved = True
        if ok:
            return self._finish(call, RetargetStatus.ACCEPTED, f"accepted: a DirCol re-solve warm-started from entry {near} passes the check", deformed, report, None)
        return None

    # ---- results ----

    def _finish(self, call, status, reason, deformed, report, entry, *, gains=None, time_scale=1.0) -> RetargetResult:
        total = time.perf_counter() - call.t_start
        timings = Timings(
            validate=call.t_val - call.t_start, query=call.t_query - call.t_val, deform=call.spent_deform, check=call.spent_check,
            retune=call.spent_retune, resolve=call.spent_resolve, total=total,
        )
        start, goal, start_vel, goal_vel = call.states
        accepted = status is RetargetStatus.ACCEPTED
        return RetargetResult(
            accepted=accepted,
            reason=reason,
            trajectory=deformed if accepted else None,
            gains=self.gains if gains is None else gains,
            disturbance=self.disturbance,
            report=report,
            entry=entry,
            fallbacks=tuple(call.fallbacks),
            timings=timings,
            start=start,
            goal=goal,
            start_vel=start_vel,
            goal_vel=goal_vel,
            robot=self.robot,
            rate_hz=self.settings.rate_hz,
            status=status,
            time_scale=time_scale,
            feasible_duration=call.feasible_duration,
        )

    def _reject(self, call) -> RetargetResult:
        """The reject once the chain ran out or the deadline ended it: how far it got, the
        closest attempt, and the feasible duration if one was found."""
        found = self._slower_result(call)  # a slower motion found before the deadline stands
        if found is not None:
            return found
        ran = collections.Counter(f.kind for f in call.fallbacks)
        tried = ", ".join(f"{k.value.replace('_', ' ')} x{ran[k]}" for k in self.settings.order if ran[k])
        elapsed = (time.perf_counter() - call.t_start) * 1e3
        parts = []
        if call.stopped is not None or call.skipped:
            missing = [k for k in self.settings.order if not ran[k] and k is not call.stopped]
            stop = [call.stopped.value.replace("_", " ")] if call.stopped is not None else []
            left = ", ".join(dict.fromkeys(stop + [k.value.replace("_", " ") for k in call.skipped + missing]))
            status = RetargetStatus.DEADLINE
            parts.append(
                f"rejected: the deadline ({call.deadline * 1e3:g} ms) ended the search after {len(call.fallbacks)} attempts in "
                f"{elapsed:.1f} ms ({tried or 'none'}); not run or not finished: {left or 'none'}; pass a longer deadline to search further"
            )
        else:
            status = RetargetStatus.REJECTED
            resolved = "; nor does the DirCol re-solve pass" if call.resolved else ""
            parts.append(f"rejected: no library entry could be deformed to a feasible motion ({len(call.fallbacks)} attempts: {tried}){resolved}")
        if call.feasible_duration is not None:
            d = call.feasible_duration
            if call.duration is not None and not call.allow_slower:
                parts.append(f"it passes at {d:.4g} s (entry {call.feasible_entry}): pass allow_slower=True with max_duration >= {d:.4g} to accept it")
            else:
                parts.append(f"it passes at {d:.4g} s (entry {call.feasible_entry}), beyond max_duration = {call.max_duration:g} s")
        if call.best is None:
            return self._finish(call, status, "; ".join(parts), None, None, None)
        ratio, idx, report, detail = call.best
        parts.append(f"closest: entry {idx}, {detail}")
        return self._finish(call, status, "; ".join(parts), None, report, idx)


def _estimate(ratio: float, factor: float) -> float:
    """The time scale a failed check suggests: ``sqrt(ratio)``, as the inertial and Coriolis
    terms fall as ``1 / sigma^2``; a limit already at zero (ratio inf) gives no estimate but
    the exact speeds' excess ``factor`` over their caps."""
    return max(math.sqrt(ratio) if math.isfinite(ratio) and ratio > 0 else 1.25, factor)


class _Tried:
    """An entry checked at the requested duration: what the later steps start from."""

    __slots__ = ("entry", "rank", "deformed", "report", "ratio", "fixable", "slower_helps", "estimate", "needs_full", "full")

    def __init__(self, entry, rank, deformed, report, fixable, slower_helps, estimate, ratio):
        self.entry, self.rank, self.deformed, self.report, self.ratio = entry, rank, deformed, report, ratio  # ratio: the report's worst
        self.fixable = fixable  # a torque failure finer pieces or other gains may fix
        self.slower_helps = slower_helps  # not a joint-range failure (which no time scale fixes)
        self.estimate = estimate  # the time scale the bound's 1 / sigma^2 terms suggest
        self.needs_full = False  # failed the coarse check where the full one may pass
        self.full = False  # the report is the fully refined check's


class _Call:
    """The state of one retarget call (the retargeter keeps none of it)."""

    __slots__ = ("states", "duration", "t_start", "deadline_at", "allow_slower", "max_duration", "deadline", "too_fast", "t_val", "t_query",
                 "candidates", "tried", "bases", "fallbacks", "best", "stopped", "skipped", "feasible_duration", "feasible_entry", "resolved", "slower",
                 "uniform", "spent_deform", "spent_check", "spent_retune", "spent_resolve")

    def __init__(self, states, duration, t_start, deadline_at, allow_slower, max_duration):
        self.states, self.duration, self.t_start, self.deadline_at = states, duration, t_start, deadline_at
        self.allow_slower, self.max_duration = allow_slower, max_duration
        self.candidates, self.tried, self.bases, self.fallbacks, self.skipped = (), [], [], [], []
        self.best = self.stopped = self.feasible_duration = self.feasible_entry = self.slower = self.uniform = None
        self.resolved = False
        self.spent_deform = self.spent_check = self.spent_retune = self.spent_resolve = 0.0


class _ScaleSearch:
    """The shortest passing time scale ``sigma`` in ``(1, cap]`` of one entry, given that 1 fails.

    First a bracket: from the estimate (the square root of the worst bound/limit ratio, the
    inertial and Coriolis terms falling as ``1 / sigma^2``), grown by the same rule until a scale
    passes.  Then the bracket ``(lo, hi]`` shrinks until ``hi / lo <= 1 + tol``: probes aimed
    just past the root of ``ratio(sigma) = a + b / sigma^2`` fitted through the bracket's ends
    (typically two probes), bisection (geometric) whenever that model misses or a model step
    does not halve the bracket.
    """

    def __init__(self, ratio: float, estimate: float, cap: float, tol: float, quantum: float = 0.0):
        self.lo, self.lo_ratio, self.cap, self.tol, self.quantum = 1.0, ratio, cap, tol, quantum
        self.hi = self.hi_ratio = self.hi_deformed = self.hi_report = None
        self._width = None  # log(hi / lo) before the last probe inside the bracket
        self.done, self.found = cap <= 1.0, False  # no room above the requested duration
        self._set_next(min(cap, max(estimate * (1.0 + tol), 1.0 + tol)))

    def _set_next(self, sigma: float) -> None:
        """The next probe, rounded up to a whole number of ``quantum`` (a controller period of
        the duration: the motion ends on a control instant); a bracket that no rounded scale
        fits inside is closed."""
        if self.quantum > 0:
            sigma = math.ceil(sigma / self.quantum - 1e-9) * self.quantum
        if sigma <= self.lo or (self.hi is not None and sigma >= self.hi) or (self.hi is None and sigma > self.cap):
            self.done, self.found = True, self.hi is not None
        self._next = sigma

    def next(self) -> float:
        return self._next

    def within(self, lo: float, lo_ratio: float, tol: float | None = None) -> "_ScaleSearch":
        """A search of ``(lo, hi]`` for this search's passing ``hi`` (kept), e.g. with a finer
        check, which passes wherever this one's check did (to ``tol``, default this one's)."""
        other = _ScaleSearch(lo_ratio, 1.0, self.cap, self.tol if tol is None else tol, self.quantum)
        other.lo, other.lo_ratio = lo, lo_ratio
        other.hi, other.hi_ratio, other.hi_deformed, other.hi_report = self.hi, self.hi_ratio, self.hi_deformed, self.hi_report
        other.done = other.found = other.hi / other.lo <= 1.0 + other.tol
        if not other.done:
            other._set_next(other._inside())
        return other

    def update(self, sigma, passed, ratio, deformed, report, *, stuck: bool) -> None:
        if passed:
            self.hi, self.hi_ratio, self.hi_deformed, self.hi_report = sigma, ratio, deformed, report
        else:
            self.lo, self.lo_ratio = sigma, ratio
        if stuck or (self.hi is None and sigma >= self.cap):
            self.done = True  # no longer duration helps (a joint range), or none up to the cap
            return
        if self.hi is None:
            grow = math.sqrt(ratio) * (1.0 + self.tol) if math.isfinite(ratio) and ratio > 1 else 2.0
            self._set_next(min(self.cap, sigma * max(grow, 1.25)))
            return
        if self.hi / self.lo <= 1.0 + self.tol:
            self.done = self.found = True
            return
        # A model step that did not halve the bracket (in log sigma) is followed by a bisection:
        # the ratio is not smooth in sigma (the refinement adapts), so the model may creep.
        width = math.log(self.hi / self.lo)
        bisect = self._width is not None and width > 0.5 * self._width
        self._width = width
        self._set_next(math.sqrt(self.lo * self.hi) if bisect else self._inside())

    def _inside(self) -> float:
        lo, hi, eps = self.lo, self.hi, self.tol / 2.5
        mid = math.sqrt(lo * hi)
        rl, rh = self.lo_ratio, self.hi_ratio
        if not (math.isfinite(rl) and math.isfinite(rh) and rl > 1.0 >= rh):
            return mid
        b = (rl - rh) / (1.0 / lo**2 - 1.0 / hi**2)
        a = rl - b / lo**2
        if b <= 0 or a >= 1.0:
            return mid
        root = math.sqrt(b / (1.0 - a))
        guess = root * (1.0 + eps) if hi / root > (1.0 + eps) ** 1.5 else root / (1.0 + eps)
        return guess if lo * (1.0 + eps / 4) < guess < hi / (1.0 + eps / 4) else mid


class _Retiming:
    """The ``RETIME`` step's state: path rates (squared, ``b``) at the grid points of a passing
    motion ``base``, relative to it, improved one checked retiming at a time.

    A proposal sets each interval's rate where the passing report's terms, scaled by the
    squared rate ``rho`` as a time scale acts on them (inertial and Coriolis terms ``x rho``,
    the others kept, the speed-dependent limit at the joint speed bound ``x sqrt(rho)``, the
    joint speeds within their caps), put its bound at ``target`` of its limit (``rho`` in
    [1/4, 4] per proposal); a grid point takes the smaller of its intervals' rates, and the
    rates are smoothed (``log b`` changes by at most ``2 gamma a / v`` per second of path time,
    forward and backward).  A proposal that fails is retried at half and a quarter of the way
    (in ``log b``) from the last passing rates; a pass that shortens the motion becomes the
    start of the next proposal; the step ends when none of the three passes, or one passes
    without shortening the motion by 0.1 %.  The terms of
    intervals that passed unrefined overstate their bound, so the proposal is cautious there.
    """

    LAMBDAS = (1.0, 0.5, 0.25)

    def __init__(self, base, report, robot, target: float, gamma: float, period: float, fixed_ends: tuple, shortest=None):
        self.base, self.target, self.period, self.fixed = base, target, period, fixed_ends
        self.shortest = 0.0 if shortest is None else float(shortest)  # a requested duration: never shorter
        self.h = np.diff(np.asarray(base.t_grid, float))
        xd, xdd = np.asarray(base.xd_bound, float), np.asarray(base.xdd_bound, float)
        self.alpha = gamma * float(xdd.max()) / max(float(xd.max()), 1e-12)
        tl = robot.limits.torque
        self.box = tl.type == "box"
        self.limits = (np.asarray(tl.max, float),) if self.box else (np.asarray(tl.peak, float), np.asarray(tl.stall, float), np.asarray(tl.slope, float))
        self.cap = _joint_thresholds(robot, 0.0)[0]
        self.b_pass = np.ones(self.h.size + 1)
        self.duration = float(base.duration)
        self.lam, self.done = 0, False
        self._propose(report)

    def _squared_rates(self, report) -> np.ndarray:
        """Per interval, the squared rate (relative to the passing motion) that puts the bound at
        ``target`` of its limit under the time-scale model of the report's terms, (K,)."""
        terms = np.asarray(report.terms, float)
        bound = np.asarray(report.bound, float)
        total = terms.sum(axis=0)
        with np.errstate(divide="ignore", invalid="ignore"):
            gain = np.where(total > 0, bound / total, 1.0)  # the bound over its terms (the torque gain)
            v = (terms[0] + terms[2]) * gain  # inertial and Coriolis: x rho
            f = (terms[1] + terms[3] + terms[4]) * gain  # feedback, gravity, friction: kept
            t = self.target
            w = np.asarray(report.joint_speed, float)
            if self.box:
                rho = (t * self.limits[0] - f) / v
            else:  # |tau| <= min(peak, stall - slope qd) (TorqueLimits.upper) with qd = w sqrt(rho)
                peak, stall, slope = self.limits
                bq = t * slope * w
                y = (-bq + np.sqrt(bq * bq + 4.0 * v * (t * stall - f))) / (2.0 * v)
                rho = np.minimum((t * peak - f) / v, np.where(y > 0, y * y, 0.0))
            rho = np.minimum(rho, np.where(w > 0, (0.999 * self.cap / w) ** 2, np.inf))
        rho = np.where(np.isfinite(bound) & ~np.isnan(rho), rho, 0.25)
        return np.clip(rho.min(axis=1), 0.25, 4.0)

    def _propose(self, report) -> None:
        b = self.b_pass
        inner = 0.5 * (b[:-1] + b[1:]) * self._squared_rates(report)
        prop = np.minimum(np.r_[inner[0], inner], np.r_[inner, inner[-1]])
        grow = np.exp(2.0 * self.alpha * self.h)
        first, last = self.fixed
        if first:
            prop[0] = 1.0
        if last:
            prop[-1] = 1.0
        for j in range(1, prop.size):
            prop[j] = min(prop[j], prop[j - 1] * grow[j - 1])
        for j in range(prop.size - 2, -1, -1):
            prop[j] = min(prop[j], prop[j + 1] * grow[j])
        if first:
            prop[0] = 1.0
        if last:
            prop[-1] = 1.0
        self.prop = prop

    def next(self):
        """The next retiming to check: a whole number of controller periods long, and not
        shorter than a requested duration."""
        from .lte import retime, retimed_durations

        lam = self.LAMBDAS[self.lam]
        r = np.sqrt(self.b_pass ** (1.0 - lam) * self.prop**lam)
        free = np.ones(r.size, bool)
        free[0], free[-1] = not self.fixed[0], not self.fixed[1]
        for _ in range(40):  # scale the free rates until the duration is whole periods (the fixed ones keep theirs)
            d = float(retimed_durations(self.h, r).sum())
            want = math.ceil(max(d, self.shortest) / self.period - 1e-9) * self.period
            if abs(d - want) <= 1e-14 * want:
                break
            r = np.where(free, r * d / want, r)
        self._r = r
        self.retimed = retime(self.base, r)
        return self.retimed

    def update(self, passed: bool, report) -> None:
        b = self._r**2
        d = float(self.retimed.duration)
        if passed and d < self.duration * (1.0 - 1e-3):
            self.b_pass, self.duration, self.lam = b, d, 0
            self._propose(report)
            return
        self.lam += 1
        # Done when none of the three passes, or when one passes without shortening the motion
        # (the model has nothing left to give).
        self.done = passed or self.lam >= len(self.LAMBDAS)


@functools.lru_cache(maxsize=4)
def _shipped(name: str) -> Retargeter:
    return Retargeter(name)


def retarget(robot: str, start, goal, start_vel=None, goal_vel=None, duration=None, *, deadline=None, allow_slower=None, max_duration=None) -> RetargetResult:
    """Retarget with a shipped robot's library and default settings (the retargeter is cached);
    the package exports it as ``deformopt.retarget(...)``.

    Parameters
    ----------
    robot : str
        ``"planar3dof"`` or ``"scara"``.
    start, goal, start_vel, goal_vel, duration, deadline, allow_slower, max_duration
        As for :meth:`Retargeter.__call__`.
    """
    return _shipped(str(robot))(start, goal, start_vel, goal_vel, duration, deadline=deadline, allow_slower=allow_slower, max_duration=max_duration)
