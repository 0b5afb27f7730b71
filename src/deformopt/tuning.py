"""Minimax PD-gain re-tuning (paper (P37)): the first fallback when the feasibility check fails.

Problem (per joint ``kp_i`` in ``[kp_min_i, kp_max_i]``, ``kv_i = 2 sqrt(kp_i)``)::

    minimise over kp   max_{k, i} tau_bound_{k,i}(kp) / tau_limit_{k,i}(kp)
    subject to         tau_bound <= tau_limit on every interval and joint

Normalising by the limit makes the joints comparable (the paper's ``max_i tau_i,bound`` with
``tau_i,bound <= tau_max`` is the same problem when all limits are equal), and the
constraint is then simply "optimum <= 1".

Structure exploited
-------------------
Everything that does not depend on the gains (robot constants per interval, joint speed and
acceleration bounds of the desired motion) is computed once by
:meth:`FeasibilityChecker.prepare_deformed`; the gains enter only through the error bounds
of :mod:`deformopt.feasibility`, which are closed forms in ``omega_i = sqrt(kp_i)``:

* ``linf`` mode: ``|e_i| <= delta_i / kp_i`` and ``|ed_i| <= 2 delta_i / (e omega_i)`` fall,
  ``|u_i| <= 1.27 delta_i`` is constant in continuous time, so there the optimum is
  ``kp_max``; for a sampled controller (``rate_hz``) ``|u_i|`` grows with ``omega_i dt``
  (:func:`deformopt.feasibility.sampled_ratio`), a trade-off again.
* ``omega dt`` rule: the sampled-data bounds are proven for ``sqrt(kp) dt <= OMEGA_DT_MAX``
  only, so ``kp_max`` is capped at ``(OMEGA_DT_MAX rate_hz)^2``; when even ``kp_min`` is above
  that the search is refused (``NOT_APPLICABLE``), and :attr:`TuningResult.note` says why.
* ``paper`` mode: ``|u_i| ~ omega_i^1/2`` grows while ``|e_i|``, ``|ed_i|`` fall: a genuine
  trade-off between the feedback term and the Coriolis / friction / inflation terms.
* an initial error, or a switch away from the holding gains, makes the feedback term grow
  like ``kp`` in both modes.

Joint ``i``'s gain enters the other joints' bounds only through the norms ``||u||`` and
``||ed||``, so the search is a coordinate descent: for each joint in turn, all other gains
fixed, the objective is evaluated on a log-spaced grid of ``kp_i`` in one vectorised batch
(the bound arithmetic is broadcast over candidates), then on a finer grid around the best
candidate; sweeps repeat until the objective stops improving.  The coordinate descent is a
heuristic for the (non-convex) minimax, but soundness does not depend on it: the returned
report is the real check at the returned gains.
"""

from __future__ import annotations

import enum
import logging
import math
import time
from dataclasses import dataclass

import numpy as np

from ._validate import finite_array
from .errors import InputError, TuningError
from .feasibility import OMEGA_DT_MAX, DisturbanceBound, FeasibilityChecker, FeasibilityReport, FeasibilityStatus, max_kp_for_rate

__all__ = ["TuningStatus", "TuningSettings", "TuningResult", "retune"]

logger = logging.getLogger(__name__)


class TuningStatus(enum.Enum):
    """Outcome of the re-tuning."""

    #: Gains in range were found that make every bound <= its limit.
    FEASIBLE = "feasible"
    #: The best gains in range still leave some bound above its limit.
    INFEASIBLE = "no gains in range make this feasible"
    #: The motion cannot be fixed by gains (singular pose or outside the constants' region).
    NOT_APPLICABLE = "gains cannot fix this motion"


@dataclass(frozen=True)
class TuningSettings:
    """Settings of the coordinate-descent search.

    Attributes
    ----------
    grid : int
        Log-spaced candidates per joint and sweep (>= 3).
    refine : int
        Candidates of the finer grid around the best one (0 to skip).
    sweeps : int
        Maximum number of coordinate sweeps.
    tol : float
        Stop when a sweep improves the objective by less than this (relative).
    """

    grid: int = 16
    refine: int = 8
    sweeps: int = 4
    tol: float = 1e-4

    def __post_init__(self):
        if int(self.grid) != self.grid or self.grid < 3:
            raise InputError(f"grid must be an integer >= 3, got {self.grid!r}")
        if int(self.refine) != self.refine or self.refine < 0:
            raise InputError(f"refine must be a non-negative integer, got {self.refine!r}")
        if int(self.sweeps) != self.sweeps or self.sweeps < 1:
            raise InputError(f"sweeps must be a positive integer, got {self.sweeps!r}")
        if not (np.isfinite(self.tol) and self.tol >= 0):
            raise InputError(f"tol must be >= 0, got {self.tol!r}")


@dataclass(frozen=True, eq=False)
class TuningResult:
    """Result of :func:`retune`.

    Attributes
    ----------
    status : TuningStatus
    kp, kv : numpy.ndarray, shape (dof,)
        The best gains found (1/s^2, 1/s), ``kv = 2 sqrt(kp)``.
    report : FeasibilityReport
        The feasibility check at these gains.
    objective : float
        ``max bound / limit`` at these gains (feasible iff <= 1).
    initial_objective : float
        The same at the checker's gains before tuning.
    evaluations : int
        Gain vectors evaluated.
    elapsed : float
        Wall time (s).
    note : str
        Why the search range was narrowed or the search refused (the controller rate's
        ``omega dt`` rule), else empty.
    """

    status: TuningStatus
    kp: np.ndarray
    kv: np.ndarray
    report: FeasibilityReport
    objective: float
    initial_objective: float
    evaluations: int
    elapsed: float
    note: str = ""

    @property
    def feasible(self) -> bool:
        return self.status is TuningStatus.FEASIBLE

    def raise_for_status(self) -> "TuningResult":
        """Return self when feasible, else raise :class:`deformopt.errors.TuningError`."""
        if not self.feasible:
            raise TuningError(f"{self.status.value}: {self.report.reason}")
        return self


def _as_checker(checker_or_parts) -> FeasibilityChecker:
    if isinstance(checker_or_parts, FeasibilityChecker):
        return checker_or_parts
    if isinstance(checker_or_parts, (tuple, list)) and len(checker_or_parts) in (2, 3):
        robot, constants = checker_or_parts[:2]
        dist = checker_or_parts[2] if len(checker_or_parts) == 3 else DisturbanceBound.from_robot(robot, "linf")
        return FeasibilityChecker(robot, constants, robot.gains.kp, robot.gains.kv, dist)
    raise InputError(
        "retune needs a FeasibilityChecker or a tuple (robot, constants[, disturbance]); "
        f"got {type(checker_or_parts).__name__}"
    )


def retune(
    checker_or_parts,
    deformed,
    *,
    kp_min=None,
    kp_max=None,
    settings: TuningSettings = TuningSettings(),
    report: FeasibilityReport | None = None,
    deadline: float | None = None,
) -> TuningResult:
    """Minimax re-tuning of the PD gains for one deformed trajectory (P37).

    Parameters
    ----------
    checker_or_parts : FeasibilityChecker or tuple (robot, constants[, disturbance])
        The checker whose robot, constants, disturbance, form and scope are used (it is not
        modified); a tuple builds one with the robot's gains and default ``linf`` disturbance.
    deformed : DeformedTrajectory
        The motion to make feasible.
    kp_min, kp_max : array_like, shape (dof,), optional
        Allowed range of ``kp`` (1/s^2); default the robot's ``gains.kp_min`` / ``kp_max``.
    settings : TuningSettings
    report : FeasibilityReport, optional
        The report of ``checker.check(deformed)`` just computed: its gain-independent part
        is reused (the re-tuning then costs only the search).
    deadline : float, optional
        A ``time.perf_counter()`` instant: no batch of candidates starts after it, so the
        search ends with the best gains found so far (the result's ``note`` says so).  The
        verdict at those gains, one check, is always computed.  Default: no deadline.

    Returns
    -------
    TuningResult
        Status FEASIBLE, INFEASIBLE ("no gains in range make this feasible") or
        NOT_APPLICABLE (singular pose / outside the region: no gains help).  Call
        :meth:`TuningResult.raise_for_status` for a :class:`TuningError` instead.

    Raises
    ------
    InputError
        A bad gain range.
    """
    t0 = time.perf_counter()
    if deadline is not None:
        try:
            deadline = float(deadline)
        except (TypeError, ValueError):
            raise InputError(f"deadline must be a time.perf_counter() instant in s (or None), got {deadline!r}") from None
        if math.isnan(deadline):
            raise InputError("deadline must be a time.perf_counter() instant in s (or None), got NaN")
    base = _as_checker(checker_or_parts)
    robot = base.robot
    n = robot.dof
    lo = finite_array("kp_min", robot.gains.kp_min if kp_min is None else kp_min, shape=(n,))
    hi = finite_array("kp_max", robot.gains.kp_max if kp_max is None else kp_max, shape=(n,))
    if np.any(lo <= 0) or np.any(hi < lo):
        raise InputError(f"need 0 < kp_min <= kp_max, got kp_min = {lo.tolist()}, kp_max = {hi.tolist()}")
    # The sampled-data bounds are proven for omega dt <= OMEGA_DT_MAX only: no faster gains.
    note = ""
    cap = max_kp_for_rate(base.rate_hz)
    if np.any(hi > cap):
        note = (
            f"kp capped at {cap:.4g} (omega dt <= {OMEGA_DT_MAX} at {base.rate_hz:g} Hz, where the sampled-data "
            "bounds are proven)"
        )
        hi = np.minimum(hi, cap)
        if np.any(lo > cap):
            note = (
                f"refused: kp_min = {lo.tolist()} exceeds {cap:.4g}, the largest kp whose sampled-data bounds are "
                f"proven at {base.rate_hz:g} Hz (omega dt <= {OMEGA_DT_MAX}); lower kp_min or raise the controller rate"
            )
            report = base.check(deformed) if report is None else report
            return TuningResult(TuningStatus.NOT_APPLICABLE, base.kp, base.kv, report, math.inf, math.inf, 0, time.perf_counter() - t0, note)
        logger.debug("retune: %s", note)
    # From scratch, the search runs on the unrefined bounds and only the result's failing
    # intervals are refined (refining those of the old gains first would be wasted work).
    reused = report is not None and report.prepared is not None
    prep = report.prepared if reused else base.prepare_deformed(deformed, refine=False)
    if not reused and (prep.outside.any() or prep.singular.any()):
        prep = base.refine(prep, deformed)  # finer pieces may clear a near-singular interval
    kp0 = np.clip(base.kp, lo, hi)
    initial = float(base.bound_ratios(prep, base.kp[None])[0])
    evaluations = 1
    if prep.outside.any() or prep.singular.any():
        report = base.with_gains(kp0, 2.0 * np.sqrt(kp0)).report(prep, t_start=t0)
        return TuningResult(TuningStatus.NOT_APPLICABLE, kp0, 2.0 * np.sqrt(kp0), report, initial, initial, evaluations, time.perf_counter() - t0, note)

    kp = kp0.copy()
    best = float(base.bound_ratios(prep, kp[None])[0])
    evaluations += 1
    log_lo, log_hi = np.log(lo), np.log(hi)
    late = False
    for sweep in range(settings.sweeps):
        start = best
        for i in range(n):
            late = deadline is not None and time.perf_counter() >= deadline
            if late:
                break
            if hi[i] == lo[i]:
                continue
            cand = np.exp(np.linspace(log_lo[i], log_hi[i], settings.grid))
            batch = np.repeat(kp[None], cand.size, axis=0)
            batch[:, i] = cand
            obj = base.bound_ratios(prep, batch)
            evaluations += cand.size
            j = int(np.argmin(obj))
            if settings.refine:
                step = (log_hi[i] - log_lo[i]) / (settings.grid - 1)
                fine = np.exp(np.clip(np.log(cand[j]) + np.linspace(-step, step, settings.refine), log_lo[i], log_hi[i]))
                fb = np.repeat(kp[None], fine.size, axis=0)
                fb[:, i] = fine
                fobj = base.bound_ratios(prep, fb)
                evaluations += fine.size
                if fobj.min() < obj[j]:
                    cand, obj, j = fine, fobj, int(np.argmin(fobj))
            if obj[j] < best:
                best = float(obj[j])
                kp[i] = cand[j]
        logger.debug("retune sweep %d: objective %.4g", sweep, best)
        if late or not start > best * (1.0 + settings.tol):
            break
    if late:
        stopped = f"the search stopped at its deadline after {evaluations} gain evaluations"
        note = f"{note}; {stopped}" if note else stopped
    kv = 2.0 * np.sqrt(kp)
    checker = base.with_gains(kp, kv)
    # The verdict is the real check at the new gains: refine what fails at them.
    report = checker.report(checker.refine(prep, deformed), t_start=t0)
    status = TuningStatus.FEASIBLE if report.status is FeasibilityStatus.ACCEPTED else TuningStatus.INFEASIBLE
    result = TuningResult(status, kp, kv, report, best, initial, evaluations, time.perf_counter() - t0, note)
    logger.info("retune: %s, objective %.4g -> %.4g, kp = %s", status.name, initial, best, np.round(kp, 1).tolist())
    return result
