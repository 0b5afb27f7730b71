"""Bernstein polynomials and Bezier curves: evaluation, derivatives, subdivision and bounds.

This module holds the polynomial machinery of the online deformation stage
(method.md section 4, paper equations (P16)-(P20)):

* the Bernstein basis ``B_k^l(s)`` on the normalised time ``s in [0, 1]``;
* Bezier curves ``x(s) = sum_k a_k B_k^l(s)`` with control points ``a`` of shape
  ``(..., l + 1, dim)`` (a leading batch of curves is allowed everywhere);
* derivative control points (P18)-(P19): the derivative of a degree-``l`` curve is a
  degree-``l - 1`` curve with control points ``l (a_{k+1} - a_k)``;
* de Casteljau subdivision and restriction of a curve to a sub-interval
  ``[u0, u1]`` of its parameter range;
* sup-norm bounds from control points (P20): by non-negativity and partition of unity
  of the basis, ``sup_s ||x(s)|| <= max_k ||a_k||`` for any norm, and with the time
  scaling ``t = t0 + T s`` of a segment of duration ``T`` the order-``r`` time derivative
  is ``T**-r`` times the ``s``-derivative;
* cubic Hermite segments written as Bezier curves (the optimal trajectories of the
  library are cubic Hermite between collocation points);
* the superimposed grid: the union of the optimal trajectory's collocation grid and the
  deformation's segment grid, on which every interval is covered by exactly one cubic
  piece of each (paper Fig. 3).

Units: control points carry the unit of the curve (m or rad for positions); bounds of
time derivatives are in that unit per second (per second squared), segment durations in
seconds.  Nothing here imports matplotlib.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from math import comb

import numpy as np

from ._validate import increasing_grid
from .errors import InputError

__all__ = [
    "bernstein_basis",
    "bezier_evaluate",
    "derivative_control_points",
    "de_casteljau",
    "restrict",
    "restriction_matrices",
    "control_point_bound",
    "control_point_range",
    "hermite_to_bezier",
    "quadratic_abs_max",
    "SuperimposedGrid",
    "superimposed_grid",
]

logger = logging.getLogger(__name__)


def bernstein_basis(degree: int, s) -> np.ndarray:
    """Bernstein basis polynomials ``B_k^degree(s)``, ``k = 0..degree``.

    Parameters
    ----------
    degree : int
        Polynomial degree ``l >= 0``.
    s : array_like, shape (M,)
        Normalised times; values outside ``[0, 1]`` extrapolate the polynomials.

    Returns
    -------
    numpy.ndarray, shape (M, degree + 1)
        ``B[m, k] = C(l, k) s_m^k (1 - s_m)^(l - k)``.
    """
    if int(degree) != degree or degree < 0:
        raise InputError(f"degree must be a non-negative integer, got {degree!r}")
    degree = int(degree)
    s = np.atleast_1d(np.asarray(s, dtype=float))
    k = np.arange(degree + 1)
    binom = np.array([comb(degree, i) for i in k], dtype=float)
    return binom * s[:, None] ** k * (1.0 - s[:, None]) ** (degree - k)


def bezier_evaluate(ctrl, s) -> np.ndarray:
    """Evaluate a Bezier curve at normalised times.

    Parameters
    ----------
    ctrl : array_like, shape (l + 1, dim)
        Control points.
    s : array_like, shape (M,)
        Normalised times in ``[0, 1]``.

    Returns
    -------
    numpy.ndarray, shape (M, dim)
    """
    ctrl = np.asarray(ctrl, dtype=float)
    if ctrl.ndim != 2 or ctrl.shape[0] < 1:
        raise InputError(f"ctrl must have shape (l + 1, dim), got {ctrl.shape}")
    return bernstein_basis(ctrl.shape[0] - 1, s) @ ctrl


def derivative_control_points(ctrl, order: int = 1, duration: float = 1.0) -> np.ndarray:
    """Control points of the ``order``-th time derivative of a Bezier curve, (P18)-(P19).

    For ``x(t) = sum_k a_k B_k^l((t - t0) / T)`` the first derivative has control points
    ``(l / T) (a_{k+1} - a_k)`` and the second ``(l (l - 1) / T^2) (a_{k+2} - 2 a_{k+1} + a_k)``.

    Parameters
    ----------
    ctrl : array_like, shape (..., l + 1, dim)
        Control points (a leading batch of curves is allowed).
    order : int
        Derivative order ``0 <= order <= l``.
    duration : float or array_like, shape (...)
        Segment duration ``T`` in s (broadcast against the batch); ``1`` gives the
        derivative with respect to the normalised time ``s``.

    Returns
    -------
    numpy.ndarray, shape (..., l + 1 - order, dim)
        In the curve's unit per s**order.
    """
    d = np.asarray(ctrl, dtype=float)
    degree = d.shape[-2] - 1
    if not 0 <= order <= degree:
        raise InputError(f"order must be in [0, {degree}] for a degree-{degree} curve, got {order}")
    factor = 1.0
    for r in range(order):
        d = d[..., 1:, :] - d[..., :-1, :]
        factor *= degree - r
    scale = factor / np.asarray(duration, dtype=float) ** order
    return d * np.asarray(scale)[..., None, None]


def de_casteljau(ctrl, u) -> tuple[np.ndarray, np.ndarray]:
    """Split Bezier curves at normalised time ``u`` (de Casteljau's algorithm).

    Parameters
    ----------
    ctrl : array_like, shape (..., l + 1, dim)
        Control points.
    u : float or array_like, shape (...)
        Split parameter(s) in ``[0, 1]``, broadcast against the batch.

    Returns
    -------
    left, right : numpy.ndarray, each shape (..., l + 1, dim)
        Control points of the pieces on ``[0, u]`` and ``[u, 1]``, each reparametrised
        to ``[0, 1]``.  The loop runs over the degree only, never over samples.
    """
    b = np.asarray(ctrl, dtype=float)
    w = np.asarray(u, dtype=float)[..., None, None]
    left = [b[..., 0, :]]
    right = [b[..., -1, :]]
    for _ in range(b.shape[-2] - 1):
        b = (1.0 - w) * b[..., :-1, :] + w * b[..., 1:, :]
        left.append(b[..., 0, :])
        right.append(b[..., -1, :])
    return np.stack(left, axis=-2), np.stack(right[::-1], axis=-2)


def restrict(ctrl, u0, u1) -> np.ndarray:
    """Control points of Bezier curves restricted to ``[u0, u1]``, reparametrised to ``[0, 1]``.

    Parameters
    ----------
    ctrl : array_like, shape (..., l + 1, dim)
    u0, u1 : float or array_like, shape (...)
        ``0 <= u0 < u1 <= 1``.

    Returns
    -------
    numpy.ndarray, shape (..., l + 1, dim)
    """
    u0 = np.asarray(u0, dtype=float)
    u1 = np.asarray(u1, dtype=float)
    if np.any(u0 < 0) or np.any(u1 > 1) or np.any(u1 <= u0):
        raise InputError("restrict needs 0 <= u0 < u1 <= 1 for every curve")
    left, _ = de_casteljau(ctrl, u1)
    _, mid = de_casteljau(left, u0 / u1)
    return mid


def restriction_matrices(degree: int, u0, u1) -> np.ndarray:
    """Linear maps from control points to the control points of the restriction to ``[u0, u1]``.

    Restriction is linear in the control points, so for a fixed sub-interval pattern it
    is precomputed once and applied as a matrix product per call.

    Parameters
    ----------
    degree : int
    u0, u1 : array_like, shape (K,)
        Sub-intervals ``0 <= u0 < u1 <= 1``.

    Returns
    -------
    numpy.ndarray, shape (K, degree + 1, degree + 1)
        ``restrict(ctrl, u0[k], u1[k]) == R[k] @ ctrl``.
    """
    u0 = np.atleast_1d(np.asarray(u0, dtype=float))
    u1 = np.atleast_1d(np.asarray(u1, dtype=float))
    eye = np.broadcast_to(np.eye(degree + 1), (u0.shape[0], degree + 1, degree + 1))
    return restrict(eye, u0, u1)


def control_point_bound(ctrl, order: int = 0, duration=1.0, *, axis: bool = False) -> np.ndarray:
    """Upper bound (P20) of the sup-norm of a Bezier curve's ``order``-th time derivative.

    ``sup_t ||d^r x / dt^r|| <= (l! / (l - r)!) T^-r max_k ||Delta^r a_k||`` because the
    Bernstein basis is non-negative and sums to one.

    Parameters
    ----------
    ctrl : array_like, shape (..., l + 1, dim)
    order : int
        Derivative order ``r``.
    duration : float or array_like, shape (...)
        Segment duration ``T`` in s.
    axis : bool
        ``False``: bound of the Euclidean norm over ``dim``; ``True``: per-axis bound of
        ``|x_i|`` (tighter, never larger than the norm bound).

    Returns
    -------
    numpy.ndarray, shape (...) or (..., dim) when ``axis``
    """
    d = derivative_control_points(ctrl, order, duration)
    if axis:
        return np.abs(d).max(axis=-2)
    return np.sqrt((d * d).sum(axis=-1)).max(axis=-1)


def control_point_range(ctrl) -> np.ndarray:
    """Per-coordinate lower and upper bounds of Bezier curves (convex-hull property).

    Parameters
    ----------
    ctrl : array_like, shape (..., l + 1, dim)

    Returns
    -------
    numpy.ndarray, shape (..., dim, 2)
        ``[..., i, 0] <= x_i(s) <= [..., i, 1]`` for all ``s in [0, 1]``.
    """
    c = np.asarray(ctrl, dtype=float)
    return np.stack([c.min(axis=-2), c.max(axis=-2)], axis=-1)


def hermite_to_bezier(x0, xd0, x1, xd1, h) -> np.ndarray:
    """Cubic Hermite pieces as cubic Bezier control points.

    The cubic through ``(x0, xd0)`` at ``t0`` and ``(x1, xd1)`` at ``t0 + h`` has control
    points ``x0, x0 + h xd0 / 3, x1 - h xd1 / 3, x1``.

    Parameters
    ----------
    x0, xd0, x1, xd1 : array_like, shape (K, dim)
        End positions and velocities (velocities per s).
    h : array_like, shape (K,)
        Interval durations in s.

    Returns
    -------
    numpy.ndarray, shape (K, 4, dim)
    """
    h3 = np.asarray(h, dtype=float)[:, None] / 3.0
    return np.stack([x0, x0 + h3 * xd0, x1 - h3 * xd1, x1], axis=1)


def quadratic_abs_max(ctrl) -> np.ndarray:
    """Exact ``max_{s in [0, 1]} |q_i(s)|`` of quadratic Bezier curves, per coordinate.

    Parameters
    ----------
    ctrl : array_like, shape (..., 3, dim)

    Returns
    -------
    numpy.ndarray, shape (..., dim)
    """
    c = np.asarray(ctrl, dtype=float)
    b0, b1, b2 = c[..., 0, :], c[..., 1, :], c[..., 2, :]
    curv = b0 - 2.0 * b1 + b2
    safe = np.where(curv == 0.0, 1.0, curv)
    # The stationary point of q(s) = b0 (1-s)^2 + 2 b1 s (1-s) + b2 s^2; clipping to the
    # interval makes a boundary point of it harmless (the value is an endpoint value).
    s = np.clip((b0 - b1) / safe, 0.0, 1.0)
    s = np.where(curv == 0.0, 0.0, s)
    qs = b0 * (1 - s) ** 2 + 2 * b1 * s * (1 - s) + b2 * s * s
    return np.maximum(np.maximum(np.abs(b0), np.abs(b2)), np.abs(qs))


@dataclass(frozen=True, eq=False)
class SuperimposedGrid:
    """The union of an optimal trajectory's grid and a deformation's segment grid.

    Attributes
    ----------
    t : numpy.ndarray, shape (K + 1,)
        Strictly increasing times in s.
    opt_interval : numpy.ndarray of int, shape (K,)
        Index ``j`` of the optimal-grid interval ``[t_opt[j], t_opt[j+1]]`` containing
        each superimposed interval.
    segment : numpy.ndarray of int, shape (K,)
        Index of the deformation segment containing each superimposed interval.
    """

    t: np.ndarray
    opt_interval: np.ndarray
    segment: np.ndarray

    def local(self, t_coarse: np.ndarray, index: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Normalised ends ``(u0, u1)``, each (K,), of each interval inside its parent interval.

        Parameters
        ----------
        t_coarse : numpy.ndarray, shape (P + 1,)
            Parent grid (the optimal grid or the segment knots).
        index : numpy.ndarray of int, shape (K,)
            Parent interval of each superimposed interval (``opt_interval`` or ``segment``).
        """
        a = t_coarse[index]
        h = t_coarse[index + 1] - a
        u0 = np.clip((self.t[:-1] - a) / h, 0.0, 1.0)
        u1 = np.clip((self.t[1:] - a) / h, 0.0, 1.0)
        return u0, u1


def superimposed_grid(t_opt, knots, *, rtol: float = 1e-9) -> SuperimposedGrid:
    """Merge an optimal grid and a segment grid covering the same time span.

    Parameters
    ----------
    t_opt : array_like, shape (n,)
        Optimal trajectory's collocation grid in s, strictly increasing.
    knots : array_like, shape (m + 1,)
        Deformation segment grid in s, strictly increasing, with the same first and last
        time as ``t_opt`` (to ``rtol`` of the span).
    rtol : float
        Knots closer than ``rtol * (t_opt[-1] - t_opt[0])`` to a grid time are merged into
        it, so no sliver interval of rounding-error length appears.

    Returns
    -------
    SuperimposedGrid
    """
    t_opt = increasing_grid("t_opt", t_opt)
    knots = increasing_grid("knots", knots)
    span = t_opt[-1] - t_opt[0]
    tol = rtol * span
    if abs(knots[0] - t_opt[0]) > tol or abs(knots[-1] - t_opt[-1]) > tol:
        raise InputError(
            f"knots must span the optimal grid [{t_opt[0]}, {t_opt[-1]}] s, got [{knots[0]}, {knots[-1]}] s"
        )
    inner = knots[1:-1]
    pos = np.searchsorted(t_opt, inner)
    near = np.minimum(np.abs(t_opt[np.clip(pos, 0, t_opt.size - 1)] - inner), np.abs(t_opt[np.clip(pos - 1, 0, t_opt.size - 1)] - inner))
    extra = inner[near > tol]
    t = np.union1d(t_opt, extra)
    mid = 0.5 * (t[:-1] + t[1:])
    opt_interval = np.clip(np.searchsorted(t_opt, mid) - 1, 0, t_opt.size - 2)
    segment = np.clip(np.searchsorted(knots, mid) - 1, 0, knots.size - 2)
    logger.debug("superimposed grid: %d optimal + %d segment times -> %d intervals", t_opt.size, knots.size, t.size - 1)
    return SuperimposedGrid(t=t, opt_interval=opt_interval, segment=segment)
