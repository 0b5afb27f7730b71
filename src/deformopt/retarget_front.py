"""The request front of :class:`deformopt.retarget.Retargeter`: a request's inputs checked and
turned into joint states before any library work.

Two parts, both run on every call:

* :func:`boundary_states` and :func:`duration_value` refuse what is not a real request with an
  :class:`~deformopt.errors.InputError` (complex or masked values, strings, booleans, wrong
  shapes, NaN, durations the library's time scaling cannot honour); nothing is silently
  converted or dropped.
* :class:`RequestFront` is one compiled call for both ends' closed-form IK, joint speeds and
  every limit flag (:func:`front_function`); whatever it flags takes the numpy route, which
  names the culprit.
"""

from __future__ import annotations

import numbers

import numpy as np

from ._validate import finite_array
from .errors import InputError

__all__ = ["RequestFront", "boundary_states", "duration_value", "front_function"]

_NAMES = ("start", "goal", "start_vel", "goal_vel")


def boundary_states(values: tuple, zero: np.ndarray) -> "np.ndarray | None":
    """The request's boundary states as a (4, dim) float array, or None when a value is not a
    real vector of shape ``(dim,)`` (the caller then calls :func:`explain_states`, which raises).

    ``values`` is ``(start, goal, start_vel, goal_vel)``; a velocity left ``None`` is ``zero``
    (rest).  Masked arrays and complex values are refused rather than converted: numpy would
    drop the mask or the imaginary part (the latter with only a warning).
    """
    parts = []
    for v in values:
        if isinstance(v, np.ma.MaskedArray):
            return None
        parts.append(zero if v is None else v)
    try:
        states = np.array(parts)
    except (TypeError, ValueError):
        return None
    if states.dtype.kind not in "iuf" or states.shape != (4, zero.size):
        return None
    return states if states.dtype.kind == "f" and states.dtype.itemsize == 8 else states.astype(float)


def explain_states(values: tuple, dim: int) -> None:
    """Raise the :class:`InputError` naming the first boundary value that is not a real, finite
    vector of shape ``(dim,)`` (complex, masked, text, booleans, NaN / inf, wrong shape)."""
    for name, value in zip(_NAMES, values):
        if value is None:
            continue
        if isinstance(value, np.ma.MaskedArray):
            raise InputError(f"{name} is a masked array: pass a plain array (np.ma.filled(...) or the unmasked values); a mask would be silently lost")
        arr = np.asarray(value)
        if arr.dtype.kind == "c":
            raise InputError(f"{name} is complex ({value!r}): task poses and velocities are real numbers")
        if arr.dtype.kind not in "iuf":
            raise InputError(f"{name} must be a vector of {dim} real numbers, got {value!r}")
        finite_array(name, arr, shape=(dim,))
    raise InputError(f"start, goal, start_vel and goal_vel must be finite real vectors of shape ({dim},)")


def duration_value(value, name: str = "duration") -> float:
    """A duration (s) given as a real, finite, positive number (a Python or numpy scalar or a
    0-d array); text, booleans, complex numbers, lists and arrays of other shapes are refused.
    Whether the library's time scaling can honour it is the retargeter's test."""
    if isinstance(value, (bool, np.bool_)):
        raise InputError(f"{name} must be a number of seconds, got the boolean {value!r}")
    if isinstance(value, numbers.Real):
        d = float(value)
    elif isinstance(value, np.ndarray) and value.shape == () and value.dtype.kind in "iuf":
        d = float(value)
    else:
        raise InputError(f"{name} must be a positive real number of seconds (a float), got {value!r} of type {type(value).__name__}")
    if not (np.isfinite(d) and d > 0):
        raise InputError(f"{name} must be a positive, finite number of seconds, got {value!r}")
    return d


def front_function(robot):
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


_COMPILED: dict = {}


class RequestFront:
    """:func:`front_function` compiled once per robot model and process
    (:class:`deformopt.compiled.RowEvaluator`, whose buffers are per thread: fronts and threads
    share it safely).

    Parameters
    ----------
    robot : Robot
    """

    def __init__(self, robot):
        from .compiled import RowEvaluator

        key = robot.fingerprint()
        if key not in _COMPILED:
            _COMPILED[key] = RowEvaluator(front_function(robot), jit=True)
        self.dof = robot.dof
        self._evaluator = _COMPILED[key]

    def joint_states(self, states: np.ndarray) -> "np.ndarray | None":
        """The front's row (q_start, q_goal, qd_start, qd_goal, flag, fast) for the boundary
        states (4, dim), a view of this thread's buffer valid until its next call, or None when
        it flags a pose (outside the workspace or the joint limits, near a singularity, or not
        finite)."""
        z, run, res = self._evaluator.batch(1)  # this thread's buffers (a shared retargeter is safe)
        z[0] = states.ravel()
        run()
        row = res[0]
        return None if row[4 * self.dof] != 0 else row
