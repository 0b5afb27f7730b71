""":class:`FeasibilityChecker`: the checker built once per robot, gains and disturbance, and
:func:`check_feasibility`.
"""

from __future__ import annotations

import copy
import math
import threading
import time

import numpy as np

from .._validate import finite_array
from ..compiled import RowEvaluator
from ..errors import InputError
from .bound import _compiled, _entries_for, _fused_function, _kernel_for, _piece_layout, _screen_function, fused_layout
from .constants import RobotConstants, _columns, _friction_params, compute_constants
from .disturbance import DisturbanceBound, ErrorBounds, _check_gains, _check_omega_dt, _disturbance_amplitude, _forced, _initial_error_bounds, _initial_terms, _initial_terms_sampled, _period
from .interval_ik import ik_evaluator
from .numeric import _Prepared, _StepByStep
from .refine import _Refinement
from .report import FeasibilityReport, FeasibilityStatus, _ACCEPTED, _torque_reason


_FORMS = ("per_joint", "paper")


_SCOPES = ("segment", "cells", "region")


def joint_limit_thresholds(limits, tol: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """What a joint speed bound and a joint range are compared with: the speed limit with a
    1e-9 relative rounding allowance (rad/s), and the position limits widened by ``tol`` (rad),
    each (dof,)."""
    return limits.qd_max * (1 + 1e-9), limits.q_min - tol, limits.q_max + tol


class FeasibilityChecker(_Refinement, _StepByStep):
    """The online torque-feasibility check, with everything motion-independent precomputed.

    Parameters
    ----------
    robot : Robot
        The controller's model (torque limits and friction come from it).
    constants : RobotConstants
        From :func:`compute_constants` for this robot (checked by fingerprint).
    kp, kv : array_like, shape (dof,)
        Positive, critically damped PD gains (1/s^2, 1/s).
    disturbance : DisturbanceBound
    form : {"per_joint", "paper"}
        The tighter per-joint bound or the paper's all-joint bound (P34).
    scope : {"segment", "cells", "region"}
        Where the robot constants come from: ``"segment"`` evaluates them on every
        superimposed interval's own joint box (interval IK of its task range, one batched
        model evaluation: tightest, and the costliest); ``"cells"`` looks them up in the
        precomputed task-cell table (a gather: fastest, looser); ``"region"`` uses the
        maxima over the whole region (the paper's workspace constants).
    initial_error : tuple of array_like (e0, ed0), optional
        Per-joint bounds ``|e_i(0)| <= e0_i`` (rad), ``|ed_i(0)| <= ed0_i`` (rad/s) of the
        tracking error at the first grid time, on top of what ``holding_kp`` implies; default
        zero.  Its decaying response at the checker's gains is added to the forced bounds.
    rate_hz : float, optional
        Rate (Hz) of the zero-order-hold controller that executes the motion (state and
        reference sampled at its instants, the torque held over each period, as
        :func:`deformopt.simulate.simulate` models it): the error bounds are then those of the
        sampled-data loop (module docstring, "Sampled-data controller").  ``None`` or ``inf``:
        the continuous-time loop.  Gains with ``sqrt(kp) / rate_hz > OMEGA_DT_MAX`` are
        refused (no bound is proven there).
    holding_kp : array_like, shape (dof,), optional
        The robot is held at (or tracks up to) the start by a critically damped PD loop with
        these gains, under the same disturbance class and at the same rate, unsaturated and
        long enough for its own start-up transient to have decayed.  At gains equal to
        ``holding_kp`` this adds nothing (the loop runs on unchanged: its error is the forced
        response since the start of holding, inside the forced bounds).  At other gains the
        switch starts from an error inside the holding loop's forced bounds, whose decaying
        response is added.  ``None``: the error is zero at the start (or ``initial_error``);
        the caller guarantees it.
    sigma_tol : float
        Intervals whose ``sigma_min`` lower bound is below this are rejected as singular.
    subdivide : int
        Split every superimposed interval into this many equal pieces (de Casteljau on the
        deformed cubic; only with ``deformed.ctrl``) for the task and joint ranges: smaller joint
        boxes give smaller Lipschitz margins, at ``subdivide`` times the cost.  The default 2
        is within about 1 % of 4 at the median interval (``benchmarks/bench_feasibility.py``)
        at half the cost of the online check.
    max_subdivide : int
        Intervals whose bound exceeds the limit (or that look singular) are re-bounded on
        4x finer pieces (only the pieces that still fail, on the compiled route), repeatedly
        down to ``1 / max_subdivide`` of the interval, before the verdict (needs
        ``deformed.ctrl``; ``max_subdivide = subdivide`` switches it off).
    screen : bool
        On the compiled route, bound every interval on one piece first and compute the
        ``subdivide``-piece bounds only where that fails or the joint range touches the joint
        limits (:func:`_screen_function`).  The verdict is the same; the report then holds the
        one-piece bound (sound; measured a median 2-4 %, at most 11 % looser) where it
        sufficed, at 65-75 % of the cost.  ``False`` gives the tightest bounds everywhere.
    joint_tolerance : float
        rad by which a joint range may leave the position limits in the compiled route's
        :attr:`FeasibilityReport.extremes` (the check's verdict is about torque only).

    Raises
    ------
    InputError
        Non-positive or not critically damped gains, a bad disturbance bound, constants of
        another robot, or a model with an effect whose part in the torque bound is
        undeclared or not covered by the proof (:func:`deformopt.models.effects.bound_part`).

    Notes
    -----
    A checker never changes after construction (:meth:`with_gains` returns a new one), and a
    check keeps its state per call (or per thread: the compiled kernels' buffers, see
    :mod:`deformopt.compiled`), so one checker may be shared by threads and used in forked
    processes.
    """

    def __init__(
        self,
        robot,
        constants: RobotConstants,
        kp,
        kv,
        disturbance: DisturbanceBound,
        *,
        form: str = "per_joint",
        scope: str = "segment",
        initial_error=None,
        rate_hz=None,
        holding_kp=None,
        sigma_tol: float = 1e-6,
        subdivide: int = 2,
        max_subdivide: int = 64,
        screen: bool = True,
        joint_tolerance: float = 0.0,
    ):
        n = robot.dof
        _friction_params(robot)  # refuses an effect the proof does not cover, before anything else
        if not isinstance(constants, RobotConstants):
            raise InputError("constants must be a RobotConstants (see compute_constants)")
        if constants.fingerprint != robot.fingerprint():
            raise InputError(
                f"the constants were computed for another model of {constants.robot_name!r} "
                "(fingerprint differs); recompute them with compute_constants(robot)"
            )
        if form not in _FORMS:
            raise InputError(f"form must be one of {_FORMS}, got {form!r}")
        if scope not in _SCOPES:
            raise InputError(f"scope must be one of {_SCOPES}, got {scope!r}")
        if not (np.isfinite(sigma_tol) and sigma_tol > 0):
            raise InputError(f"sigma_tol must be positive, got {sigma_tol}")
        if int(subdivide) != subdivide or subdivide < 1:
            raise InputError(f"subdivide must be a positive integer, got {subdivide!r}")
        if int(max_subdivide) != max_subdivide or max_subdivide < subdivide:
            raise InputError(f"max_subdivide must be an integer >= subdivide = {int(subdivide)}, got {max_subdivide!r}")
        if not (math.isfinite(joint_tolerance) and joint_tolerance >= 0):
            raise InputError(f"joint_tolerance must be a finite number >= 0 (rad), got {joint_tolerance!r}")
        self.robot, self.constants, self.disturbance = robot, constants, disturbance
        self._delta = _disturbance_amplitude(disturbance, n)
        self.form, self.scope, self.sigma_tol = form, scope, float(sigma_tol)
        self.subdivide, self.max_subdivide, self.screen = int(subdivide), int(max_subdivide), bool(screen)
        self.rate_hz = None if _period(rate_hz) == 0 else float(rate_hz)
        self._dt = _period(rate_hz)
        self._e0_user = _initial_error_bounds(initial_error, n)
        self._hold = None if holding_kp is None else self._holding(holding_kp)
        self._e0 = None
        self._set_limits(joint_tolerance)
        self._v, self._k, self._gain = constants.viscous, constants.coulomb, constants.gain
        self._cols = _columns(n)
        self._layout = _piece_layout(n)
        self._kernel = None
        self._term_cols = 1 + np.arange(5)[:, None] * n + np.arange(n)[None, :]  # (5, n) in the fused rows
        self._split_cache: dict = {}
        self._core_ev = None
        # Built now, not in the first (timed, online) check that takes the step-by-step route or
        # a reject's kinematic detail: the bound graph, the interval IK and the model's entries.
        self._core_evaluator()
        for ev in (ik_evaluator(robot), _entries_for(robot)):
            ev.kernel()  # their compiled code (the others load theirs in with_fixed)
        if scope == "segment":
            self._kernel_fixed = np.concatenate([constants.lipschitz.ravel(), constants.task_box.ravel(), [self.sigma_tol]])
            self._kernel = _kernel_for(robot).with_fixed(self._kernel_fixed)
        self._set_gains(kp, kv)

    def _holding(self, holding_kp):
        """``(kh, e, ed)``: the holding gains and the forced error bounds of the loop that held the
        robot before the motion (``holding_kp``)."""
        n = self.robot.dof
        kh, _ = _check_gains(holding_kp, 2.0 * np.sqrt(np.abs(finite_array("holding_kp", holding_kp))), n)
        _check_omega_dt(kh, self._dt)
        eh, edh, _, _ = _forced(kh, self.disturbance.mode, self._delta, self.constants.minv, self._dt)
        return kh, np.broadcast_to(eh, (n,)).copy(), np.broadcast_to(edh, (n,)).copy()

    def _set_limits(self, joint_tolerance: float) -> None:
        """The torque limit's parameters and the joint limits the compiled verdict compares with."""
        tl = self.robot.limits.torque
        self._speed_dep = tl.type != "box"
        if self._speed_dep:
            self._peak, self._stall, self._slope = (np.asarray(a, float) for a in (tl.peak, tl.stall, tl.slope))
            self._torque_curve = np.concatenate([self._peak, self._stall, self._slope])  # for the compiled verdict
        else:
            self._tau_max = np.asarray(tl.max, float)
            with np.errstate(divide="ignore"):
                self._inv_tau_max = np.where(self._tau_max > 0, 1.0 / np.where(self._tau_max > 0, self._tau_max, 1.0), np.inf)
            self._torque_curve = np.zeros(0)
        self._joint_limits = np.concatenate(joint_limit_thresholds(self.robot.limits, joint_tolerance))

    # ---- gains ---------------------------------------------------------------------------------
    def with_gains(self, kp, kv) -> "FeasibilityChecker":
        """This checker at other PD gains: a new checker (``self`` is not changed).

        It shares with ``self`` only what is immutable or safe to share (robot, constants,
        compiled code, idempotent caches); its gain-dependent state (error bounds, inflation,
        the initial-error box of a gain switch, the compiled check's fixed inputs) is its own.
        Cheaper than a new :class:`FeasibilityChecker`: nothing is compiled.

        Parameters
        ----------
        kp, kv : array_like, shape (dof,)
            Positive, critically damped gains (1/s^2, 1/s).

        Raises
        ------
        InputError
            Gains that are not positive and critically damped, or whose ``omega dt`` at the
            checker's ``rate_hz`` exceeds :data:`OMEGA_DT_MAX`.
        """
        other = copy.copy(self)
        other._set_gains(kp, kv)
        return other

    def _set_gains(self, kp, kv) -> None:
        """The gain-dependent state; only ever called on a checker nobody else holds yet (its
        constructor and :meth:`with_gains`), so a checker never changes after it is built."""
        kp, kv = (np.array(a, float) for a in _check_gains(kp, kv, self.robot.dof))  # own copies, read-only
        _check_omega_dt(kp, self._dt)
        kp.flags.writeable = kv.flags.writeable = False
        self.kp, self.kv = kp, kv
        # The last (prep, core) of _own_core, per thread: threads sharing this checker must
        # not read each other's.
        self._memo = threading.local()
        e, ed, u, up = _forced(kp, self.disturbance.mode, self._delta, self.constants.minv, self._dt)
        self.errors = ErrorBounds(e=e, ed=ed, u=u, u_paper=up)
        self._infl = self.constants.inflation(e)
        # With an initial error the inflation depends on the grid: computed per check.
        self._e0 = self._initial_box(kp)
        self._fused = None
        self._bound_check = None
        if self._fused_evaluator() is not None:  # None with an initial error (the numpy route)
            self._bound_check = self._bind_first_pass()  # bound once: the online call only runs it

    def _initial_box(self, kp: np.ndarray):
        """Bounds ``(e0, ed0)`` (shape of ``kp``: (dof,) or (B, dof)) of the error at the start
        for gains ``kp``, or None when it is zero for every row (see ``holding_kp``)."""
        parts = []
        if self._e0_user is not None:
            parts.append(self._e0_user)
        if self._hold is not None:
            kh, eh, edh = self._hold
            switched = np.any(kp != kh, axis=-1, keepdims=True)  # same gains: nothing is switched
            if np.any(switched):
                parts.append((eh * switched, edh * switched))
        if not parts:
            return None
        e0 = np.broadcast_to(sum(p[0] for p in parts), kp.shape)
        ed0 = np.broadcast_to(sum(p[1] for p in parts), kp.shape)
        return e0, ed0

    def _homogeneous(self, t_grid, kp, e0, ed0):
        """Per-interval bounds of the initial error's response (continuous or held loop)."""
        if self._dt > 0:
            return _initial_terms_sampled(t_grid, kp, e0, ed0, self._dt)
        return _initial_terms(t_grid, kp, e0, ed0)

    def _limit_params(self) -> tuple:
        """The torque limit's inputs of the bound graphs (``la``, ``lb``, ``lc``: peak, stall and
        slope; a box limit's ``max`` and two unused)."""
        n = self.robot.dof
        if self._speed_dep:
            return self._peak, self._stall, self._slope
        return self._tau_max, np.zeros(n), np.zeros(n)

    def _fused_fixed(self) -> np.ndarray:
        """The whole fixed input of :func:`_fused_function` at the current gains."""
        eb = self.errors
        parts = (eb.e, eb.ed, eb.u, self._infl, self._v, self._k, self._gain) + self._limit_params()  # the order of _CORE_FIXED
        core = np.concatenate([np.broadcast_to(np.asarray(a, float), (np.size(a),)) for a in parts])
        return np.concatenate([self._kernel_fixed, core])

    def _fused_evaluator(self) -> "RowEvaluator | None":
        """The compiled whole check of one piece (per-joint form, own gains, no initial error),
        or None (the first-pass screen, see :func:`_screen_function`, is ``self._fused[1]``)."""
        if self.form != "per_joint" or self._e0 is not None or self._kernel is None:
            return None
        if self._fused is None:
            fixed = self._fused_fixed()
            self._fused = tuple(
                _compiled(key, f"compiled check {key[0]}", self.robot, build).with_fixed(fixed)
                for key, build in ((("fused", self.robot.fingerprint()), lambda: _fused_function(self.robot)),
                                   (("screen", self.robot.fingerprint()), lambda: _screen_function(self.robot))))
        return self._fused[0]

    def error_envelope(self, t_grid) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Bounds of ``|e_i|``, ``|ed_i|`` and ``|u_i|`` on every interval of ``t_grid``.

        Parameters
        ----------
        t_grid : array_like, shape (K + 1,)
            Interval grid in s; the initial error acts at ``t_grid[0]``.

        Returns
        -------
        e, ed, u : numpy.ndarray, each shape (K, dof)
            rad, rad/s, rad/s^2: forced bounds plus the decaying initial-error response
            (``u`` is the direct bound, see the module docstring).
        """
        t_grid = finite_array("t_grid", t_grid)
        kk = t_grid.size - 1
        e, ed, u = (np.broadcast_to(a, (kk, a.size)).copy() for a in (self.errors.e, self.errors.ed, self.errors.u))
        if self._e0 is not None:
            eh, edh, uh = self._homogeneous(t_grid, self.kp, *self._e0)
            e, ed, u = e + eh, ed + edh, u + uh
        return e, ed, u

    # ---- the check -------------------------------------------------------------------------------
    def check(self, deformed) -> FeasibilityReport:
        """Check a deformed trajectory.

        Parameters
        ----------
        deformed : DeformedTrajectory or any object with ``t_grid`` (K+1,), ``x_range``
            (K, dim, 2), ``xd_bound`` and ``xdd_bound`` (K,).  When it also has ``ctrl``
            (K, 4, dim), the Bezier control points of each interval, the refined kinematic
            bound, the subdivision and the refinement of failing intervals are used;
            without, the (looser, still sound) ``sigma_min`` bounds on whole intervals.

        Returns
        -------
        FeasibilityReport

        Notes
        -----
        With control points, the per-joint form, the checker's gains, no initial error and the
        translated kernels (:mod:`deformopt._native`, AVX2 or portable: wherever a C compiler
        is), the whole check is first one compiled call over all pieces (:func:`_fused_function`); when
        every piece passes, that is the report (``prepared`` is then None).  A piece that
        cannot pass (it fails at ``1 / max_subdivide`` of its interval, or its last cut
        improved it by less than its excess) ends the check there with a reject whose failing
        intervals are bounded as refined so far (``prepared`` None too).  Otherwise (a
        reduction that fails while every piece passes, a singular or unreachable interval,
        another form, gains or an initial error, or no translated kernels) the same bounds are
        computed step by step and the failing intervals refined, which gives the report its full
        detail; that route's verdicts are its own (sound, possibly looser; :meth:`_fused_check`).
        """
        t_start = time.perf_counter()
        ctrl = getattr(deformed, "ctrl", None)
        fused = self._fused_evaluator() if ctrl is not None else None
        refine = True
        if fused is not None:
            t_grid = np.asarray(deformed.t_grid, float)
            ctrl = np.asarray(ctrl, float)
            if t_grid.ndim == 1 and ctrl.shape == (t_grid.shape[0] - 1, 4, self.robot.dof):
                rep, refine = self._fused_check(t_grid, ctrl, t_start)
                if rep is not None:
                    return rep
        return self._report(self.prepare_deformed(deformed, refine=refine), t_start)

    def _fused_check(self, t_grid, ctrl, t_start) -> "tuple[FeasibilityReport | None, bool]":
        """The compiled first pass (``check.c``'s ``check_all``, bound by :meth:`_bind_first_pass`):
        the screen, then the flagged intervals refined from ``subdivide`` pieces each, piece by
        piece, in one call.  A piece that cannot pass stops it with a reject
        (:meth:`_stopped_report`).  Returns ``(report, refine)``: the report, or None for the
        step-by-step route (``refine``: with its refinement).  None when every piece passes but an
        interval's reduction fails even on its finest pieces (the refined step-by-step route may
        pass it), when the
        refinement stopped at a piece whose bound is not finite (singular or outside the region
        at the finest width, or a cut that did not help: the step-by-step route names it on the
        unrefined pieces, whose boxes contain the refined ones), and without translated kernels
        (no C compiler, casadi's VM, or casadi's JIT for a casadi version the translator was not
        tested on): the step-by-step route then gives its own verdicts, as sound and possibly
        looser (it takes the maxima of an interval's pieces' kinematic bounds before the torque
        bound, where the first pass bounds every piece by its own)."""
        run = self._first_pass()
        whole = None if run is None else run(np.ascontiguousarray(ctrl), np.ascontiguousarray(t_grid))
        if whole is None or whole[0] == 3:
            return None, True  # no compiled first pass (or out of memory): the step-by-step route
        if whole[0] == 5:  # a piece cannot pass: rejected
            return self._stopped_report(whole[1], t_grid, t_start), False
        if whole[0]:
            return None, True  # not finite, not increasing, or failing by the reduction: the step-by-step route
        return self._accepted_report(whole[1], t_grid, t_start, (float(whole[2][0]), bool(whole[2][1])), negated=True), False

    def _stopped_report(self, out: np.ndarray, t_grid, t_start) -> "FeasibilityReport | None":
        """The reject of a check whose refinement stopped at a piece that cannot pass, from its
        rows ``out`` (K, width; the kernel's -q_lo columns), which it takes over: every bound
        is sound, the failing intervals' as refined when the check stopped (their pieces were
        not all refined to the finest width).  None when a failing interval's bound is not
        finite or none exceeds its limit (singular or outside the region: the step-by-step
        route names it)."""
        n = self.robot.dof
        kk = out.shape[0]
        o = fused_layout(n)["bound"].start
        bound, limit = out[:, o : o + n], out[:, o + n : o + 2 * n]
        failing = out[:, 0] > 0
        if not (np.isfinite(bound[failing]).all() and np.isfinite(limit[failing]).all() and (bound > limit).any()):
            return None
        terms = out[:, 1:o].reshape(kk, 5, n).transpose(1, 0, 2)
        np.negative(out[:, o + 3 * n : o + 4 * n], out=out[:, o + 3 * n : o + 4 * n])
        q_range = out[:, o + 3 * n :].reshape(kk, 2, n).transpose(0, 2, 1)
        speed = out[:, o + 2 * n : o + 3 * n]
        reason = _torque_reason(t_grid, bound, limit, terms, speed) + " (the check stopped at a piece that cannot pass; failing intervals bounded as refined so far)"
        return self._new_report(FeasibilityStatus.TORQUE_LIMIT, reason, t_grid, bound, limit, terms, speed, t_start, None, q_range)

    def _first_pass(self):
        """The compiled first pass bound to this checker (``run(ctrl, t_grid)``), or None."""
        return self._bound_check

    def _bind_first_pass(self):
        """:meth:`RowEvaluator.bind_check` for this checker's evaluators and settings, or None
        (bound once per checker, by :meth:`_set_gains`).  The screen runs when it can spare
        work: with it on and ``subdivide`` > 1 (at 1 it is the refinement's first round)."""
        fused, screen = self._fused
        m0 = self.subdivide
        return fused.bind_check(screen, self.screen and m0 > 1, m0, self.max_subdivide,
                                self._refine_plan(m0), self.robot.dof, self._torque_curve, self._joint_limits)

    def _accepted_report(self, out: np.ndarray, t_grid, t_start, extremes=None, negated: bool = False) -> FeasibilityReport:
        """The report of a check whose every interval passed, from its rows ``out`` (K, width),
        which it takes over (its arrays are views of them); ``extremes`` as in the report;
        ``negated``: the kernel's -q_lo columns already hold q_lo."""
        n = self.robot.dof
        kk = out.shape[0]
        o = fused_layout(n)["bound"].start
        terms = out[:, 1:o].reshape(kk, 5, n).transpose(1, 0, 2)
        # The kernel's (-q_lo, q_hi) as (K, dof, 2) ranges: a view of ``out``, which the report owns.
        if not negated:
            np.negative(out[:, o + 3 * n : o + 4 * n], out=out[:, o + 3 * n : o + 4 * n])
        q_range = out[:, o + 3 * n :].reshape(kk, 2, n).transpose(0, 2, 1)
        return self._new_report(
            FeasibilityStatus.ACCEPTED, _ACCEPTED, t_grid, out[:, o : o + n], out[:, o + n : o + 2 * n], terms,
            out[:, o + 2 * n : o + 3 * n], t_start, None, q_range, extremes,
        )

    def _new_report(self, status, reason, t_grid, bound, limit, terms, speed, t_start, prep, q_range, extremes=None) -> FeasibilityReport:
        return FeasibilityReport(
            status=status,
            reason=reason,
            t_grid=t_grid,
            bound=bound,
            limit=limit,
            terms=terms,
            joint_speed=speed,
            mode=self.disturbance.mode,
            form=self.form,
            scope=self.scope,
            kp=self.kp,
            kv=self.kv,
            errors=self.errors,
            check_time=time.perf_counter() - t_start,
            prepared=prep,
            joint_range=q_range,
            extremes=extremes,
        )

    def check_arrays(self, t_grid, x_range, xd_bound, xdd_bound, *, ctrl=None) -> FeasibilityReport:
        """Check from plain per-interval arrays.

        Parameters
        ----------
        t_grid : array_like, shape (K + 1,)
            Interval grid (s), increasing.
        x_range : array_like, shape (K, dim, 2) or (K, S, dim, 2)
            Task-coordinate range on each interval (or on ``S`` pieces of each interval).
        xd_bound, xdd_bound : array_like, shape (K,)
            Upper bounds of ``||xd||_2`` and ``||xdd||_2`` on each interval.
        ctrl : array_like, shape (K, S, 4, dim), optional
            Bezier control points of the trajectory on each piece (interval duration / S).
            With ``scope="segment"`` they give the tighter kinematic bound
            ``||J^-1(q) xd|| <= max_k ||J^-1(p) a'_k|| + ||J^-1(q) - J^-1(p)|| ||xd||`` at the
            piece's joint-box centre ``p`` instead of ``||xd|| / sigma_min``.

        Returns
        -------
        FeasibilityReport
        """
        t_start = time.perf_counter()
        prep = self.prepare(*self._validated(t_grid, x_range, xd_bound, xdd_bound, ctrl))
        return self._report(prep, t_start)

    def report(self, prepared: "_Prepared", *, t_start: float | None = None) -> FeasibilityReport:
        """The report of a prepared check (:meth:`prepare_deformed`, :meth:`refine`) at this
        checker's gains.

        Parameters
        ----------
        prepared : the result of :meth:`prepare_deformed` or :meth:`prepare`
        t_start : float, optional
            ``time.perf_counter()`` at which the caller's check started (for
            :attr:`FeasibilityReport.check_time`); default now.
        """
        return self._report(prepared, time.perf_counter() if t_start is None else t_start)

    def bound_ratios(self, prepared: "_Prepared", kp) -> np.ndarray:
        """The largest ``bound / limit`` over every interval and joint, for a batch of gains.

        The check's own arithmetic (form, disturbance, initial error, speed-dependent limit) on
        the gain-independent part ``prepared``, vectorised over the candidates: what the gain
        tuner (:func:`deformopt.tuning.retune`) minimises.

        Parameters
        ----------
        prepared : the result of :meth:`prepare_deformed` or :meth:`prepare`
        kp : array_like, shape (B, dof)
            Candidate proportional gains (1/s^2), each with ``kv = 2 sqrt(kp)``.

        Returns
        -------
        numpy.ndarray, shape (B,)
            ``max_{k, i} bound / limit`` per candidate; ``inf`` where a bound is not finite
            (singular or unreachable intervals) or a limit is not positive.  A candidate is
            feasible exactly when its ratio is ``<= 1``.
        """
        kp = np.asarray(kp, float)
        if kp.ndim != 2 or kp.shape[1] != self.robot.dof or not (kp > 0).all():
            raise InputError(f"kp must be positive gains of shape (B, {self.robot.dof}), got shape {kp.shape}")
        _, bound, limit, _ = self._core(prepared, kp, with_terms=False)
        with np.errstate(divide="ignore", invalid="ignore"):
            if not self._speed_dep:
                # A box limit does not depend on the gains: multiply by its inverse (inf where the
                # limit is 0, so any positive bound is infeasible there; NaN -> inf below).
                ratio = bound * self._inv_tau_max
            else:
                ratio = np.where(limit > 0, bound / np.where(limit > 0, limit, 1.0), np.inf)
        ratio = ratio.reshape(kp.shape[0], -1)
        return np.where(np.isnan(ratio), np.inf, ratio).max(axis=1)


def check_feasibility(
    robot,
    deformed,
    *,
    constants: RobotConstants | None = None,
    kp=None,
    kv=None,
    disturbance: DisturbanceBound | None = None,
    form: str = "per_joint",
    scope: str = "segment",
) -> FeasibilityReport:
    """One-shot convenience: build a :class:`FeasibilityChecker` and check ``deformed``.

    Defaults: the robot's gains and documented ``linf`` disturbance; constants over the
    default region (computed here, seconds: pass precomputed ``constants`` online).
    """
    constants = compute_constants(robot) if constants is None else constants
    kp = robot.gains.kp if kp is None else kp
    kv = robot.gains.kv if kv is None else kv
    disturbance = DisturbanceBound.from_robot(robot, "linf") if disturbance is None else disturbance
    return FeasibilityChecker(robot, constants, kp, kv, disturbance, form=form, scope=scope).check(deformed)
