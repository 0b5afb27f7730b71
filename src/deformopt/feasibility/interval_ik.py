"""Sound joint boxes of task boxes: interval inverse kinematics of the planar chain, written once
in casadi SX (the compiled kernel inlines it; :func:`interval_ik` evaluates it on arrays).
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np

from .._validate import finite_array
from ..errors import InputError
from .cache import _compiled
from .linalg import _sx_fmax, _sx_fmin


def interval_ik(robot, box) -> tuple[np.ndarray, np.ndarray]:
    """Sound joint ranges of the set of task poses in a box (interval IK of a planar chain).

    The compiled check's own steps (:func:`_sx_interval_ik`), evaluated on every box.

    Parameters
    ----------
    robot : Robot
        A planar 2R or 3R chain (task ``(x, y)`` or ``(x, y, phi)``).
    box : array_like, shape (N, dim, 2)
        Task-space boxes (m, m[, rad]): lower and upper bound per coordinate.

    Returns
    -------
    q_box : numpy.ndarray, shape (N, dof, 2)
        For every reachable pose ``x`` in box ``n``, ``IK(x)`` (on the configured elbow branch,
        up to multiples of 2 pi in ``q1`` and ``q3``) lies in ``q_box[n]`` (rad).
    reachable : numpy.ndarray of bool, shape (N,)
        False when no pose of the box is reachable (``q_box`` is NaN there).
    """
    kin = robot.kinematics
    box = finite_array("box", box)
    dof = kin.dof
    if box.ndim != 3 or box.shape[1:] != (dof, 2):
        raise InputError(f"box must have shape (N, {dof}, 2), got {box.shape}")
    out = ik_evaluator(robot)(box.reshape(box.shape[0], 2 * dof)) if box.shape[0] else np.zeros((0, 2 * dof + 1))
    reachable = out[:, -1] > 0
    q_box = np.stack([out[:, :dof], out[:, dof : 2 * dof]], axis=-1)
    q_box[~reachable] = np.nan
    return q_box, reachable


def ik_evaluator(robot):
    """The compiled :func:`interval_ik` of ``robot`` (built once per process and model)."""
    return _compiled(("interval_ik", robot.fingerprint()), "interval IK", robot, lambda: _ik_function(robot.kinematics))


def _ik_function(kin) -> ca.Function:
    """:func:`_sx_interval_ik` as a function of one box (dim, 2) row-major -> (q_lo, q_hi, reachable)."""
    z = ca.SX.sym("box", 2 * kin.dof)
    q_lo, q_hi, reach = _sx_interval_ik(kin, [z[2 * d] for d in range(kin.dof)], [z[2 * d + 1] for d in range(kin.dof)])
    return ca.Function("interval_ik", [z], [ca.vertcat(*q_lo, *q_hi, reach)], {"cse": True})


def _sx_cos_range(lo, hi):
    two_pi = 2.0 * np.pi
    c_lo, c_hi = ca.cos(lo), ca.cos(hi)
    has_max = two_pi * ca.ceil(lo / two_pi) <= hi
    has_min = np.pi + two_pi * ca.ceil((lo - np.pi) / two_pi) <= hi
    return ca.if_else(has_min, -1.0, ca.fmin(c_lo, c_hi)), ca.if_else(has_max, 1.0, ca.fmax(c_lo, c_hi))


def _sx_interval_ik(kin, lo, hi):
    """:func:`interval_ik` of one task box (lists of SX scalars): (q_lo, q_hi, reachable)."""
    n = kin.dof
    l = [float(v) for v in kin.link_lengths]
    if n == 3:
        c_lo, c_hi = _sx_cos_range(lo[2], hi[2])
        s_lo, s_hi = _sx_cos_range(lo[2] - np.pi / 2, hi[2] - np.pi / 2)
        wx_lo, wx_hi = lo[0] - l[2] * c_hi, hi[0] - l[2] * c_lo
        wy_lo, wy_hi = lo[1] - l[2] * s_hi, hi[1] - l[2] * s_lo
    else:
        wx_lo, wx_hi, wy_lo, wy_hi = lo[0], hi[0], lo[1], hi[1]

    def dist_range(a, b):
        return ca.fmax(0.0, ca.fmax(a, -b)), ca.fmax(ca.fabs(a), ca.fabs(b))

    dx_min, dx_max = dist_range(wx_lo, wx_hi)
    dy_min, dy_max = dist_range(wy_lo, wy_hi)
    den = 2.0 * l[0] * l[1]
    c2_lo = (dx_min**2 + dy_min**2 - l[0] ** 2 - l[1] ** 2) / den
    c2_hi = (dx_max**2 + dy_max**2 - l[0] ** 2 - l[1] ** 2) / den
    reachable = ca.logic_and(c2_lo <= 1.0, c2_hi >= -1.0)
    clip = lambda v: ca.fmin(ca.fmax(v, -1.0), 1.0)  # noqa: E731
    a2_lo, a2_hi = ca.acos(clip(c2_hi)), ca.acos(clip(c2_lo))
    q2_lo, q2_hi = (a2_lo, a2_hi) if kin.elbow > 0 else (-a2_hi, -a2_lo)
    cx, cy = 0.5 * (wx_lo + wx_hi), 0.5 * (wy_lo + wy_hi)
    ac = ca.atan2(cy, cx)
    # A corner's direction relative to the centre's, wrapped to (-pi, pi], with one atan2.
    rel = [ca.atan2(cx * y - cy * x, cx * x + cy * y) for x, y in ((wx_lo, wy_lo), (wx_lo, wy_hi), (wx_hi, wy_lo), (wx_hi, wy_hi))]
    contains = ca.logic_and(ca.logic_and(wx_lo <= 0, wx_hi >= 0), ca.logic_and(wy_lo <= 0, wy_hi >= 0))
    al_lo = ca.if_else(contains, ac - np.pi, ac + _sx_fmin(rel))
    al_hi = ca.if_else(contains, ac + np.pi, ac + _sx_fmax(rel))
    beta = lambda q2: ca.atan2(l[1] * ca.sin(q2), l[0] + l[1] * ca.cos(q2))  # noqa: E731
    cand = [beta(q2_lo), beta(q2_hi)]
    if l[1] <= l[0]:
        qs = kin.elbow * math.acos(-l[1] / l[0])
        cand.append(ca.if_else(ca.logic_and(q2_lo <= qs, qs <= q2_hi), beta(ca.SX(qs)), cand[0]))
    q_lo, q_hi = [al_lo - _sx_fmax(cand), q2_lo], [al_hi - _sx_fmin(cand), q2_hi]
    if n == 3:
        gamma = lambda q2: q2 - beta(q2)  # noqa: E731
        gc = [gamma(q2_lo), gamma(q2_hi)]
        if l[0] <= l[1]:
            qs = kin.elbow * math.acos(-l[0] / l[1])
            gc.append(ca.if_else(ca.logic_and(q2_lo <= qs, qs <= q2_hi), gamma(ca.SX(qs)), gc[0]))
        q_lo.append(lo[2] - (al_hi + _sx_fmax(gc)))
        q_hi.append(hi[2] - (al_lo + _sx_fmin(gc)))
    return q_lo, q_hi, reachable
