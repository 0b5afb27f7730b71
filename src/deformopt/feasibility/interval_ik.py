"""Sound joint boxes of task boxes: interval inverse kinematics of the planar chain (numpy and the
same steps as casadi SX for the compiled kernel).
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np

from .._validate import finite_array
from ..errors import InputError
from .linalg import _sx_fmax, _sx_fmin


def _cos_range(lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exact range of ``cos`` over ``[lo, hi]`` (elementwise)."""
    two_pi = 2.0 * np.pi
    c_lo, c_hi = np.cos(lo), np.cos(hi)
    vmin, vmax = np.minimum(c_lo, c_hi), np.maximum(c_lo, c_hi)
    has_max = two_pi * np.ceil(lo / two_pi) <= hi
    has_min = np.pi + two_pi * np.ceil((lo - np.pi) / two_pi) <= hi
    return np.where(has_min, -1.0, vmin), np.where(has_max, 1.0, vmax)


def _dist_range(lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Range of ``|s|`` for ``s`` in ``[lo, hi]``."""
    dmin = np.maximum(0.0, np.maximum(lo, -hi))
    dmax = np.maximum(np.abs(lo), np.abs(hi))
    return dmin, dmax


def interval_ik(robot, box) -> tuple[np.ndarray, np.ndarray]:
    """Sound joint ranges of the set of task poses in a box (interval IK of a planar chain).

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
    l = kin.link_lengths
    if dof == 3:
        phi_lo, phi_hi = box[:, 2, 0], box[:, 2, 1]
        c_lo, c_hi = _cos_range(phi_lo, phi_hi)
        s_lo, s_hi = _cos_range(phi_lo - np.pi / 2, phi_hi - np.pi / 2)
        wx_lo, wx_hi = box[:, 0, 0] - l[2] * c_hi, box[:, 0, 1] - l[2] * c_lo
        wy_lo, wy_hi = box[:, 1, 0] - l[2] * s_hi, box[:, 1, 1] - l[2] * s_lo
    else:
        wx_lo, wx_hi, wy_lo, wy_hi = box[:, 0, 0], box[:, 0, 1], box[:, 1, 0], box[:, 1, 1]
    dx_min, dx_max = _dist_range(wx_lo, wx_hi)
    dy_min, dy_max = _dist_range(wy_lo, wy_hi)
    r2_lo, r2_hi = dx_min**2 + dy_min**2, dx_max**2 + dy_max**2
    den = 2.0 * l[0] * l[1]
    c2_lo, c2_hi = (r2_lo - l[0] ** 2 - l[1] ** 2) / den, (r2_hi - l[0] ** 2 - l[1] ** 2) / den
    reachable = (c2_lo <= 1.0) & (c2_hi >= -1.0)
    a2_lo = np.arccos(np.clip(c2_hi, -1.0, 1.0))  # |q2| range: acos is decreasing
    a2_hi = np.arccos(np.clip(c2_lo, -1.0, 1.0))
    if kin.elbow > 0:
        q2_lo, q2_hi = a2_lo, a2_hi
    else:
        q2_lo, q2_hi = -a2_hi, -a2_lo
    # Direction of the wrist point: a box not containing the base spans less than pi, with its
    # extreme directions at corners; relative to the centre direction there is no wrap.
    cx, cy = 0.5 * (wx_lo + wx_hi), 0.5 * (wy_lo + wy_hi)
    ac = np.arctan2(cy, cx)
    corners = [(wx_lo, wy_lo), (wx_lo, wy_hi), (wx_hi, wy_lo), (wx_hi, wy_hi)]
    rel = np.stack([np.angle(np.exp(1j * (np.arctan2(y, x) - ac))) for x, y in corners])
    contains = (wx_lo <= 0) & (wx_hi >= 0) & (wy_lo <= 0) & (wy_hi >= 0)
    al_lo = np.where(contains, ac - np.pi, ac + rel.min(axis=0))
    al_hi = np.where(contains, ac + np.pi, ac + rel.max(axis=0))
    # beta(q2) = atan2(l2 sin q2, l1 + l2 cos q2) is continuous on one elbow branch; stationary
    # where cos q2 = -l2 / l1.
    beta = lambda q2: np.arctan2(l[1] * np.sin(q2), l[0] + l[1] * np.cos(q2))  # noqa: E731
    cand = [beta(q2_lo), beta(q2_hi)]
    if l[1] <= l[0]:
        qs = kin.elbow * math.acos(-l[1] / l[0])
        inside = (q2_lo <= qs) & (qs <= q2_hi)
        bs = beta(np.full_like(q2_lo, qs))
        cand.append(np.where(inside, bs, cand[0]))
    cand = np.stack(cand)
    b_lo, b_hi = cand.min(axis=0), cand.max(axis=0)
    q1_lo, q1_hi = al_lo - b_hi, al_hi - b_lo
    cols = [(q1_lo, q1_hi), (q2_lo, q2_hi)]
    if dof == 3:
        # q1 + q2 = alpha + gamma(q2), gamma = q2 - beta(q2), stationary where cos q2 = -l1 / l2:
        # much tighter than adding the q1 and q2 ranges (they move together).
        gamma = lambda q2: q2 - beta(q2)  # noqa: E731
        gc = [gamma(q2_lo), gamma(q2_hi)]
        if l[0] <= l[1]:
            qs = kin.elbow * math.acos(-l[0] / l[1])
            inside = (q2_lo <= qs) & (qs <= q2_hi)
            gc.append(np.where(inside, gamma(np.full_like(q2_lo, qs)), gc[0]))
        gc = np.stack(gc)
        q12_lo, q12_hi = al_lo + gc.min(axis=0), al_hi + gc.max(axis=0)
        cols.append((phi_lo - q12_hi, phi_hi - q12_lo))
    q_box = np.stack([np.stack(c, axis=-1) for c in cols], axis=1)
    q_box[~reachable] = np.nan
    return q_box, reachable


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
    # A corner's direction relative to the centre's, wrapped to (-pi, pi] like numpy's
    # angle(exp(1j (atan2(y, x) - ac))), with one atan2 instead of four trig calls.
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
