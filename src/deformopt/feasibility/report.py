"""The verdict of a check: :class:`FeasibilityStatus` and :class:`FeasibilityReport`.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field

import numpy as np

from .._validate import finite_array
from .bound import TERMS
from .disturbance import DisturbanceMode, ErrorBounds


class FeasibilityStatus(enum.Enum):
    """Outcome of a feasibility check."""

    ACCEPTED = "accepted"
    TORQUE_LIMIT = "torque bound above the limit"
    SINGULAR = "near a singular pose"
    OUTSIDE_REGION = "outside the region of the robot constants"


@dataclass(frozen=True, eq=False, slots=True)
class FeasibilityReport:
    """Verdict of the torque-feasibility check on the superimposed grid.

    Attributes
    ----------
    status : FeasibilityStatus
    reason : str
        Human-readable explanation (which segment and joint, which term dominates).
    t_grid : numpy.ndarray, shape (K + 1,)
        Superimposed grid (s).
    bound : numpy.ndarray, shape (K, dof)
        Upper bound of ``|tau_i|`` (commanded, N m) on each interval; NaN where the constants
        are unavailable (rejected intervals).
    limit : numpy.ndarray, shape (K, dof)
        Torque limit magnitude (N m) on each interval (speed-dependent limits at the
        interval's joint-speed bound).
    terms : numpy.ndarray, shape (5, K, dof)
        The bound split into :data:`TERMS` (N m, before division by the torque gain).
    joint_speed : numpy.ndarray, shape (K, dof)
        Bound of the actual joint speed ``|qd_i|`` (rad/s).
    mode : DisturbanceMode
    form : str
        ``"per_joint"`` or ``"paper"``.
    scope : str
        ``"segment"`` or ``"region"`` constants.
    kp, kv : numpy.ndarray, shape (dof,)
    errors : ErrorBounds
        Forced error bounds the report used.
    check_time : float
        Wall time of the check (s).
    prepared : object
        The gain-independent intermediate results (private structure), so that
        :func:`deformopt.tuning.retune` called with ``report=`` does not redo them (None when
        the check took the one-call route of :meth:`FeasibilityChecker.check`).
    joint_range : numpy.ndarray, shape (K, dof, 2), or None
        A sound range of every joint angle on every interval (rad, shifted by multiples of
        2 pi towards the middle of the joint limits), from the kernel's interval IK; None on
        the paths without the kernel.
    extremes : (float, bool) or None
        Computed with the rows by the compiled check: :attr:`worst_ratio`, and whether every
        joint speed bound is within the speed limit (up to a 1e-9 rounding allowance) and every
        :attr:`joint_range` within the position limits widened by the checker's
        ``joint_tolerance``.  None on the other routes.
    """

    status: FeasibilityStatus
    reason: str
    t_grid: np.ndarray
    bound: np.ndarray
    limit: np.ndarray
    terms: np.ndarray
    joint_speed: np.ndarray
    mode: DisturbanceMode
    form: str
    scope: str
    kp: np.ndarray
    kv: np.ndarray
    errors: ErrorBounds
    check_time: float = 0.0
    prepared: object = field(default=None, repr=False, compare=False)
    joint_range: np.ndarray | None = field(default=None, repr=False, compare=False)
    extremes: tuple | None = field(default=None, repr=False, compare=False)

    @property
    def accepted(self) -> bool:
        """True when the motion is proven torque feasible."""
        return self.status is FeasibilityStatus.ACCEPTED

    @property
    def margin(self) -> np.ndarray:
        """``limit - bound`` (K, dof), N m (negative where infeasible)."""
        return self.limit - self.bound

    @property
    def normalised(self) -> np.ndarray:
        """``bound / limit`` (K, dof); feasible where <= 1."""
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(self.limit > 0, self.bound / self.limit, np.inf)

    @property
    def worst_ratio(self) -> float:
        """The largest :attr:`normalised` value (inf where a limit is not positive, a value NaN,
        or there is no interval): at most 1 for an accepted report."""
        if self.extremes is not None:
            return self.extremes[0]
        ratio = self.normalised
        return float(np.max(np.where(np.isnan(ratio), np.inf, ratio))) if ratio.size else math.inf

    @property
    def dominant(self) -> np.ndarray:
        """Name of the largest term per interval and joint, (K, dof) array of str."""
        return np.asarray(TERMS, dtype=object)[np.argmax(np.nan_to_num(self.terms, nan=-np.inf), axis=0)]

    @property
    def timings(self) -> dict:
        """``{"check_s": ...}``."""
        return {"check_s": self.check_time}

    def summary(self) -> str:
        """A short multi-line text: verdict and the tightest interval per joint."""
        lines = [f"{self.status.name}: {self.reason}"]
        ratio = self.normalised
        for i in range(self.bound.shape[1]):
            k = int(np.nanargmax(ratio[:, i])) if np.any(np.isfinite(ratio[:, i])) else 0
            lines.append(
                f"  joint {i + 1}: max bound/limit {ratio[k, i]:.3f} on interval {k} "
                f"(bound {self.bound[k, i]:.3g} N m, limit {self.limit[k, i]:.3g} N m, dominant {self.dominant[k, i]})"
            )
        return "\n".join(lines)


_ACCEPTED = "every interval's torque bound is within the limits"


def interval_maxima(t_grid, t, values) -> np.ndarray:
    """Largest ``|values|`` over the samples inside each interval (closed intervals).

    Parameters
    ----------
    t_grid : array_like, shape (K + 1,)
        Interval grid (s).
    t : array_like, shape (N,)
        Sample times (s).
    values : array_like, shape (N, dof)

    Returns
    -------
    numpy.ndarray, shape (K, dof)
        ``nan`` for intervals without samples.  A sample on a knot counts for both
        neighbouring intervals.
    """
    t_grid = finite_array("t_grid", t_grid)
    t = finite_array("t", t)
    v = np.abs(finite_array("values", values, shape=(t.size, None)))
    kk = t_grid.size - 1
    out = np.full((kk, v.shape[1]), -np.inf)
    tol = 1e-12 * max(1.0, abs(t_grid[-1]))
    right = np.clip(np.searchsorted(t_grid, t + tol, side="right") - 1, 0, kk - 1)
    left = np.clip(np.searchsorted(t_grid, t - tol, side="left") - 1, 0, kk - 1)
    inside = (t >= t_grid[0] - tol) & (t <= t_grid[-1] + tol)
    for idx in (left, right):
        np.maximum.at(out, idx[inside], v[inside])
    out[np.isneginf(out)] = np.nan
    return out


def _torque_reason(t_grid, bound, limit, terms, speed) -> str:
    """The reason of a torque failure: the interval and joint of the largest bound / limit, its
    dominant term, and how many interval-joint bounds exceed their limits."""
    margin = limit - bound
    ratio = np.where(limit > 0, bound / np.where(limit > 0, limit, 1.0), np.inf)
    k, i = np.unravel_index(int(np.argmax(np.nan_to_num(ratio, nan=np.inf))), ratio.shape)
    dom = TERMS[int(np.argmax(terms[:, k, i]))]
    if limit[k, i] <= 0:  # a speed-dependent limit that leaves no torque at this speed
        what = (
            f"the speed-dependent torque limit at the joint-speed bound {speed[k, i]:.3g} rad/s leaves no torque "
            f"({limit[k, i]:.4g} N m) against a bound of {bound[k, i]:.4g} N m (dominant term: {dom}): too fast for the drive"
        )
    else:
        what = f"torque bound {bound[k, i]:.4g} N m exceeds the limit {limit[k, i]:.4g} N m (dominant term: {dom})"
    return (
        f"interval {k} ([{t_grid[k]:.4g}, {t_grid[k + 1]:.4g}] s), joint {i + 1}: {what}; "
        f"{int((margin < 0).sum())} of {margin.size} interval-joint bounds exceed their limits"
    )
