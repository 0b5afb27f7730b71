"""The disturbance classes and the tracking-error bounds of the critically damped PD loop,
continuous and sampled (zero-order hold), with the initial error's decaying response.
"""

from __future__ import annotations

import enum
import functools
import logging
import math
from dataclasses import dataclass

import numpy as np

from .._validate import finite_array
from ..errors import InputError

logger = logging.getLogger(__name__)


_U_L1 = 1.0 + 2.0 * math.exp(-2.0)  # L1 norm of the impulse response of (kv s + kp) G, critical damping


_E = math.e


class DisturbanceMode(str, enum.Enum):
    """Disturbance class the error bounds assume."""

    #: Amplitude bound per joint on the joint-acceleration disturbance, rad/s^2.
    LINF = "linf"
    #: The paper's energy bound ``||tau_d||_2 <= d`` (N m s^1/2), ``||w||_2 <= minv d``.
    PAPER = "paper"


@dataclass(frozen=True, eq=False)
class DisturbanceBound:
    """The disturbance the feasibility check is proven for.

    Attributes
    ----------
    mode : DisturbanceMode
        ``"linf"`` or ``"paper"`` (a string is accepted).
    bound : numpy.ndarray or float
        ``linf``: (dof,) amplitude bound ``delta`` of ``w = M^-1 tau_d`` in rad/s^2 (a scalar
        is broadcast when the checker is built); ``paper``: the energy bound ``d`` of
        ``||tau_d||_2`` in N m s^1/2.
    """

    mode: DisturbanceMode
    bound: object

    def __post_init__(self):
        try:
            mode = DisturbanceMode(self.mode)
        except ValueError:
            raise InputError(f"disturbance mode must be 'linf' or 'paper', got {self.mode!r}") from None
        object.__setattr__(self, "mode", mode)
        try:
            b = np.asarray(self.bound, dtype=float)
        except (TypeError, ValueError):
            raise InputError(f"disturbance bound must be numeric, got {self.bound!r}") from None
        if np.any(np.isnan(b)) or np.any(~np.isfinite(b)):
            raise InputError(f"disturbance bound must be finite (not NaN/inf), got {self.bound!r}")
        if np.any(b < 0):
            raise InputError(f"disturbance bound must be >= 0, got {self.bound!r}")
        if mode is DisturbanceMode.PAPER:
            if b.ndim != 0:
                raise InputError(f"the paper-mode disturbance bound d is one number (N m s^1/2), got shape {b.shape}")
            object.__setattr__(self, "bound", float(b))
        else:
            if b.ndim > 1:
                raise InputError(f"the linf disturbance bound is (dof,) rad/s^2 or a scalar, got shape {b.shape}")
            b = b.copy()
            b.setflags(write=False)
            object.__setattr__(self, "bound", b)

    @classmethod
    def linf(cls, delta) -> "DisturbanceBound":
        """Amplitude-bounded joint-acceleration disturbance ``|w_i| <= delta_i`` (rad/s^2)."""
        return cls(DisturbanceMode.LINF, delta)

    @classmethod
    def paper(cls, d: float) -> "DisturbanceBound":
        """The paper's energy-bounded disturbance torque ``||tau_d||_2 <= d``."""
        return cls(DisturbanceMode.PAPER, d)

    @classmethod
    def from_robot(cls, robot, mode="linf") -> "DisturbanceBound":
        """The robot description's documented default for ``mode``."""
        mode = DisturbanceMode(mode)
        return cls(mode, robot.disturbance.linf if mode is DisturbanceMode.LINF else robot.disturbance.paper)

    def to_dict(self) -> dict:
        b = self.bound
        return {"mode": self.mode.value, "bound": float(b) if np.ndim(b) == 0 else [float(v) for v in b]}


@dataclass(frozen=True, eq=False)
class ErrorBounds:
    """Forced-response tracking-error bounds per joint (no initial error).

    Attributes
    ----------
    e : numpy.ndarray, shape (dof,)
        ``sup |e_i|`` in rad.
    ed : numpy.ndarray, shape (dof,)
        ``sup |ed_i|`` in rad/s.
    u : numpy.ndarray, shape (dof,)
        ``sup |u_i|`` (PD output, rad/s^2) from the direct bound of ``(kv s + kp) G``.
    u_paper : numpy.ndarray, shape (dof,)
        The paper's looser ``kp_i sup|e_i| + kv_i sup|ed_i|`` (P33).
    """

    e: np.ndarray
    ed: np.ndarray
    u: np.ndarray
    u_paper: np.ndarray


def _check_gains(kp, kv, dof: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    kp = finite_array("kp", kp)
    kv = finite_array("kv", kv, shape=kp.shape)
    if kp.ndim != 1 or (dof is not None and kp.shape[0] != dof):
        raise InputError(f"kp and kv must have shape ({dof},), got {kp.shape}")
    if np.any(kp <= 0) or np.any(kv <= 0):
        raise InputError(f"PD gains must be positive, got kp = {kp.tolist()}, kv = {kv.tolist()}")
    crit = 2.0 * np.sqrt(kp)
    if np.any(np.abs(kv - crit) > 1e-6 * crit):
        raise InputError(
            f"the error bounds assume critically damped gains kv = 2 sqrt(kp): for kp = {kp.tolist()} "
            f"use kv = {crit.tolist()} (got {kv.tolist()})"
        )
    return kp, kv


def _forced(kp: np.ndarray, mode: DisturbanceMode, delta, minv: float, dt: float = 0.0):
    """Forced bounds (e, ed, u_direct, u_paper), broadcasting over leading axes of ``kp``.

    ``dt > 0``: the held (sampled-data) loop's bounds at the controller instants, the
    continuous-time ones times :func:`sampled_ratio`; ``inf`` where ``omega dt`` exceeds
    :data:`OMEGA_DT_MAX` (no bound is proven there, so such gains are never accepted).
    """
    w = np.sqrt(kp)
    if mode is DisturbanceMode.LINF:
        e = delta / kp
        ed = 2.0 * delta / (_E * w)
        u = _U_L1 * delta * np.ones_like(kp)
    else:
        s = minv * delta
        e = s / np.sqrt(4.0 * w**3)
        ed = s / np.sqrt(4.0 * w)
        u = s * np.sqrt(1.25 * w)
    if dt > 0:
        r = np.nan_to_num(sampled_ratio(w * dt, 0 if mode is DisturbanceMode.LINF else 1), nan=np.inf)
        e, ed, u = e * r[..., 0], ed * r[..., 1], u * r[..., 2]
    return e, ed, u, kp * e + 2.0 * w * ed


def error_bounds(kp, kv, disturbance: DisturbanceBound, *, minv: float = 1.0, rate_hz=None) -> ErrorBounds:
    """Tracking-error bounds of the critically damped PD loop under ``disturbance``.

    Parameters
    ----------
    kp, kv : array_like, shape (dof,)
        Gains (1/s^2, 1/s), ``kv = 2 sqrt(kp)``.
    disturbance : DisturbanceBound
    minv : float
        Upper bound of ``||M^-1||`` (paper mode only; :attr:`RobotConstants.minv`).
    rate_hz : float, optional
        Controller rate (Hz) of a zero-order-hold controller: the bounds are then those of the
        sampled-data loop (module docstring); ``None`` or ``inf``: continuous time.

    Returns
    -------
    ErrorBounds

    Raises
    ------
    InputError
        ``sqrt(kp) / rate_hz`` above :data:`OMEGA_DT_MAX` (no bound is proven there).
    """
    kp, kv = _check_gains(kp, kv)
    dt = _period(rate_hz)
    _check_omega_dt(kp, dt)
    delta = np.broadcast_to(disturbance.bound, kp.shape) if disturbance.mode is DisturbanceMode.LINF else disturbance.bound
    e, ed, u, up = _forced(kp, disturbance.mode, delta, float(minv), dt)
    return ErrorBounds(e=e, ed=ed, u=u, u_paper=up)


def _period(rate_hz) -> float:
    """Control period (s) of ``rate_hz``; 0.0 for continuous time (``None`` or ``inf``)."""
    if rate_hz is None:
        return 0.0
    try:
        r = float(rate_hz)
    except (TypeError, ValueError):
        raise InputError(f"rate_hz must be a number of Hz (or None for continuous time), got {rate_hz!r}") from None
    if math.isnan(r) or r <= 0:
        raise InputError(f"rate_hz must be > 0 Hz (or None / inf for continuous time), got {rate_hz!r}")
    return 0.0 if math.isinf(r) else 1.0 / r


def max_kp_for_rate(rate_hz) -> float:
    """Largest ``kp`` (1/s^2) whose sampled-data bounds are proven at ``rate_hz``: ``(OMEGA_DT_MAX rate_hz)^2``
    (``inf`` for continuous time)."""
    dt = _period(rate_hz)
    return math.inf if dt == 0 else (OMEGA_DT_MAX / dt) ** 2


def _check_omega_dt(kp: np.ndarray, dt: float) -> None:
    if dt > 0 and np.any(np.sqrt(kp) * dt > OMEGA_DT_MAX):
        raise InputError(
            f"kp = {np.round(kp, 1).tolist()} at {1.0 / dt:g} Hz gives omega dt = {np.round(np.sqrt(kp) * dt, 3).tolist()}; "
            f"the sampled-data torque bounds are proven for omega dt <= {OMEGA_DT_MAX} only: use kp <= "
            f"{(OMEGA_DT_MAX / dt) ** 2:.4g} or a faster controller"
        )


def _sup_abs_lin_exp(c: float, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``sup_{tau in [a, b]} |c - tau| e^-tau`` (stationary point at ``tau = c + 1``)."""
    f = lambda t: np.abs(c - t) * np.exp(-t)  # noqa: E731
    inside = (a <= c + 1.0) & (c + 1.0 <= b)
    return np.maximum(np.maximum(f(a), f(b)), np.where(inside, math.exp(-(c + 1.0)), 0.0))


def _sup_t_exp(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``sup_{tau in [a, b]} tau e^-tau`` (``a >= 0``)."""
    t = np.clip(1.0, a, b)
    return t * np.exp(-t)


def _initial_terms(t_grid: np.ndarray, kp: np.ndarray, e0: np.ndarray, ed0: np.ndarray):
    """Per-interval bounds (K, dof) of the homogeneous response to the initial error."""
    w = np.sqrt(kp)
    rel = t_grid - t_grid[0]
    a = rel[:-1, None] * w
    b = rel[1:, None] * w
    e0, ed0 = np.abs(e0), np.abs(ed0)
    te = _sup_t_exp(a, b)
    s1 = _sup_abs_lin_exp(1.0, a, b)
    e_h = e0 * (1.0 + a) * np.exp(-a) + ed0 * te / w
    ed_h = ed0 * s1 + w * e0 * te
    u_h = w * ed0 * _sup_abs_lin_exp(2.0, a, b) + w * w * e0 * s1
    return e_h, ed_h, u_h


#: Largest ``omega dt`` (``sqrt(kp) / rate_hz``) for which the sampled-data error bounds are
#: tabulated.  The held PD loop is stable up to ``omega dt ~ 1`` but its bounds grow fast
#: beyond 0.5 (the commanded-acceleration bound is 1.16x the continuous one at 0.5, 1.9x at
#: 0.7, unbounded near 1), and for ``omega dt < 2 - sqrt 2`` both closed-loop poles are real
#: and positive, which the closed forms below use.
OMEGA_DT_MAX = 0.5


# Tabulation grid of x = omega dt (log-spaced); below its first point the table's first value
# is used (the ratios rise monotonically from 1 at x = 0, checked when the table is built).
_X_GRID = np.geomspace(1e-3, OMEGA_DT_MAX, 400)


def _sampled_powers(x: np.ndarray, m: np.ndarray):
    """``s_m`` and ``det`` of the normalised held loop (``dt = 1``, ``omega = x``).

    The one-period transition of ``z = (e, ed dt)`` under the held PD output is
    ``Phi = [[1 - x^2/2, 1 - x], [-x^2, 1 - 2x]]`` with real eigenvalues
    ``l1 > l2 > 0`` (discriminant ``x^3 (2 + x/4)``), so by Cayley-Hamilton
    ``Phi^m = s_m Phi - det s_{m-1} I`` with ``s_m = (l1^m - l2^m) / (l1 - l2)``, evaluated
    without cancellation as ``l1^m (-expm1(m log(l2/l1))) / (l1 - l2)``.
    """
    tr = 2.0 - 2.0 * x - 0.5 * x * x
    det = 1.0 - 2.0 * x + 0.5 * x * x
    sep = x**1.5 * np.sqrt(2.0 + 0.25 * x)
    l1, l2 = 0.5 * (tr + sep), 0.5 * (tr - sep)
    with np.errstate(under="ignore"):
        s = np.exp(m * np.log(l1)) * -np.expm1(m * np.log(l2 / l1)) / sep
    return s, det, l1


def held_loop_rows(c, x, m):
    """``c^T Phi^m = (a_m, b_m)`` of the held PD loop, normalised to ``dt = 1``.

    Parameters
    ----------
    c : pair of array_like
        Row vector ``(c0, c1)`` acting on ``z = (e, ed dt)`` (broadcast with ``x`` and ``m``).
    x : array_like
        ``omega dt`` (``0 < x <= OMEGA_DT_MAX``).
    m : array_like
        Number of periods (``>= 0``).

    Returns
    -------
    a, b : numpy.ndarray
        The coefficients of ``e_0`` and ``ed_0 dt`` in ``c^T z_m`` for the unforced loop; a
        unit joint-acceleration disturbance held over one period enters ``z`` as
        ``-(1/2, 1) dt^2``.
    """
    return _rows_of(c, x, *_held_powers(x, m))


def _held_powers(x, m):
    """``s_m``, ``det s_{m-1}`` of :func:`_sampled_powers` for :func:`held_loop_rows` (``m >= 0``)."""
    s, det, _ = _sampled_powers(x, m)
    s1, _, _ = _sampled_powers(x, m - 1.0)
    s1 = np.where(m == 0, -1.0 / det, s1)  # s_{-1} = -1/det makes Phi^0 = I
    return s, det * s1


def _rows_of(c, x, s, ds1):
    """``c^T Phi^m`` from the powers ``s_m``, ``det s_{m-1}`` (linear in ``c``)."""
    c0, c1 = c
    p00, p01, p10, p11 = 1.0 - 0.5 * x * x, 1.0 - x, -x * x, 1.0 - 2.0 * x
    a = s * (c0 * p00 + c1 * p10) - ds1 * c0
    b = s * (c0 * p01 + c1 * p11) - ds1 * c1
    return a, b


def _abs_lin_integral(a, b):
    """``int_0^1 |a s + b| ds`` elementwise (exact)."""
    full = np.abs(0.5 * a + b)
    with np.errstate(divide="ignore", invalid="ignore"):
        s0 = np.where(a != 0, -b / np.where(a != 0, a, 1.0), -1.0)
    cross = (s0 > 0) & (s0 < 1)
    return np.where(cross, 0.5 * (np.abs(b) * s0 + np.abs(a + b) * (1.0 - s0)), full)


def _sampled_norms(x: float) -> np.ndarray:
    """Exact induced norms of the held loop at ``omega dt = x`` (normalised: ``dt = 1``).

    Returns (2, 3): rows L1 (induced L-infinity gain) and L2 (L2 -> L-infinity gain, the
    kernel's L2 norm), columns ``e_k``, ``ed_k dt``, ``u_k dt^2`` at the sample instants, for a
    disturbance ``|w| <= 1`` resp. ``||w||_2 <= 1`` of any shape (not only held ones).  The
    kernel of period ``k - 1 - m`` is ``c^T Phi^m (1 - s, 1)`` on ``s in [0, 1]``; the series is
    summed to ``M`` terms and its tail bounded with ``|s_m| <= m l1^(m-1)``.
    """
    m_count = int(math.ceil(60.0 / x)) + 8
    m = np.arange(m_count, dtype=float)
    out = np.empty((2, 3))
    s, det, l1 = _sampled_powers(np.float64(x), np.float64(m_count))
    # Tail: ||c^T Phi^m||_1 <= ||c||_1 (|s_m| ||Phi||_inf + det |s_{m-1}|), and
    # sum_{m >= M} m l^(m-1) = (M l^(M-1) (1 - l) + l^M) / (1 - l)^2.
    phi_inf = max(abs(1.0 - 0.5 * x * x) + abs(1.0 - x), x * x + abs(1.0 - 2.0 * x))
    geo = (m_count * l1 ** (m_count - 2) * (1.0 - l1) + l1 ** (m_count - 1)) / (1.0 - l1) ** 2
    tail_unit = (phi_inf + det) * geo
    for j, c in enumerate(((1.0, 0.0), (0.0, 1.0), (x * x, 2.0 * x))):
        a, b = held_loop_rows(np.array(c, dtype=float), np.float64(x), m)
        tail = (abs(c[0]) + abs(c[1])) * tail_unit  # bounds sum of int |a s + b| <= |a| + |b|
        out[0, j] = float(np.sum(_abs_lin_integral(a, b))) + tail
        out[1, j] = math.sqrt(float(np.sum(a * a / 3.0 + a * b + b * b)) + tail * tail)
    return out


@functools.cache
def _sampled_ratio_table() -> np.ndarray:
    """(400, 2, 3): sampled / continuous-time error bound on :data:`_X_GRID` (>= 1).

    Continuous-time values in the same normalisation: L1 ``1/x^2, 2/(e x), 1 + 2/e^2``;
    L2 ``(4 x^3)^-1/2, (4 x)^-1/2, (5 x / 4)^1/2``.
    """
    rows = []
    for x in _X_GRID:
        cont = np.array([[1.0 / x**2, 2.0 / (_E * x), _U_L1], [(4.0 * x**3) ** -0.5, (4.0 * x) ** -0.5, (1.25 * x) ** 0.5]])
        rows.append(_sampled_norms(float(x)) / cont)
    table = np.maximum(np.array(rows), 1.0)  # the sampled loop is never better than the continuous one
    # Upper envelope between grid points: for x in (x_{j-1}, x_j] use max(R_{j-1}, R_j); a ratio
    # that rises with x (verified here) is bounded by R_j there.
    if np.any(np.diff(table, axis=0) < -1e-9):
        logger.warning("sampled-data error-bound ratios are not monotone in omega dt on the table grid")
    return np.maximum(table, np.vstack([table[:1], table[:-1]]))


def sampled_ratio(x, norm: int) -> np.ndarray:
    """Factor by which the held loop's error bounds exceed the continuous-time ones.

    Parameters
    ----------
    x : array_like
        ``omega dt = sqrt(kp) / rate_hz`` (any shape), ``0 <= x <= OMEGA_DT_MAX``; 0 means
        continuous time (factor 1).
    norm : {0, 1}
        0: amplitude (``linf``) bounds; 1: energy (``paper``) bounds.

    Returns
    -------
    numpy.ndarray, shape ``x.shape + (3,)``
        Factors for ``|e|``, ``|ed|``, ``|u|`` (each >= 1); NaN where ``x > OMEGA_DT_MAX``.
    """
    x = np.asarray(x, dtype=float)
    table = _sampled_ratio_table()[:, norm, :]
    j = np.clip(np.searchsorted(_X_GRID, x, side="left"), 0, _X_GRID.size - 1)
    out = table[j]
    out = np.where((x == 0)[..., None], 1.0, out)
    return np.where((x > OMEGA_DT_MAX * (1.0 + 1e-12))[..., None], np.nan, out)


def _initial_terms_sampled(t_grid: np.ndarray, kp: np.ndarray, e0: np.ndarray, ed0: np.ndarray, dt: float):
    """:func:`_initial_terms` for the held loop: per-interval bounds (K, ...) at the controller
    instants ``t_grid[0] + j dt`` from ``floor`` of an interval's start to ``ceil`` of its end.

    ``|c^T Phi^j z0| <= |a_j| |e0| + |b_j| |ed0| dt`` exactly on the samples up to
    ``j_cut = 40 / (omega dt)`` (capped at the motion's end); past it the response is below
    ``||c||_1 (||Phi||_inf + det) j l1^(j-1) ||z0||_inf``, decreasing there, which is used as one
    constant for every later sample.
    """
    kp = np.asarray(kp, dtype=float)
    if kp.ndim == 3:  # a batch (B, 1, dof) of gains, as the tuner passes it: (B, K, dof) out
        e0, ed0 = (np.broadcast_to(a, kp.shape)[:, 0, :] for a in (e0, ed0))
        out = _initial_terms_sampled(t_grid, kp[:, 0, :], e0, ed0, dt)
        return tuple(np.moveaxis(a, 0, 1) for a in out)
    x = np.sqrt(kp) * dt
    e0 = np.abs(np.broadcast_to(e0, kp.shape))
    v0 = np.abs(np.broadcast_to(ed0, kp.shape)) * dt
    rel = (t_grid - t_grid[0]) / dt
    ka = np.floor(rel[:-1] + 1e-9).astype(np.int64)
    kb = np.ceil(rel[1:] - 1e-9).astype(np.int64)
    n_last = int(kb[-1])
    x_min = float(np.min(x))
    cut = min(n_last, int(math.ceil(40.0 / max(x_min, 1e-6))))
    # s_{j-1} for j = 0 .. cut + 1 in one evaluation (the costly part), shared by the three rows.
    s_all, det, _ = _sampled_powers(x, np.arange(-1.0, cut + 1.0).reshape((-1,) + (1,) * x.ndim))
    s_all[0] = -1.0 / det  # s_{-1} = -1/det makes Phi^0 = I
    powers = (s_all[1:], det * s_all[:-1])
    outs = []
    for c in ((1.0, 0.0), (0.0, 1.0), (x * x, 2.0 * x)):
        a, b = _rows_of(c, x, *powers)
        v = np.abs(a) * e0 + np.abs(b) * v0  # (cut + 1,) + kp.shape
        k_lo = np.minimum(ka, cut)
        peak = np.maximum(np.maximum.reduceat(v, k_lo, axis=0), v[np.minimum(kb, cut)])
        if cut < n_last:
            _, det, l1 = _sampled_powers(x, np.float64(cut))
            phi_inf = np.maximum(np.abs(1.0 - 0.5 * x * x) + np.abs(1.0 - x), x * x + np.abs(1.0 - 2.0 * x))
            env = (np.abs(c[0]) + np.abs(c[1])) * (phi_inf + det) * cut * l1 ** (cut - 1) * np.maximum(e0, v0)
            peak = np.where((kb > cut).reshape((-1,) + (1,) * x.ndim), np.maximum(peak, env), peak)
        outs.append(peak)
    e_h, v_h, u_h = outs
    return e_h, v_h / dt, u_h / (dt * dt)


def _disturbance_amplitude(disturbance, n: int):
    """The disturbance bound as the checker uses it: (n,) rad/s^2 (``linf``) or ``d`` (``paper``)."""
    if not isinstance(disturbance, DisturbanceBound):
        raise InputError("disturbance must be a DisturbanceBound (DisturbanceBound.linf(delta) or .paper(d))")
    if disturbance.mode is not DisturbanceMode.LINF:
        return float(disturbance.bound)
    delta = np.broadcast_to(disturbance.bound, (n,)) if np.ndim(disturbance.bound) == 0 else disturbance.bound
    if delta.shape != (n,):
        raise InputError(f"the linf disturbance bound must have shape ({n},), got {delta.shape}")
    return np.array(delta, float)


def _initial_error_bounds(initial_error, n: int):
    """``initial_error`` as magnitudes ``(|e0|, |ed0|)``, each (n,), or None when it is zero."""
    if initial_error is None:
        return None
    try:
        e0, ed0 = initial_error
    except (TypeError, ValueError):
        raise InputError("initial_error must be a pair (e0, ed0) of (dof,) bounds in rad and rad/s") from None
    # A signed error (one known initial state) bounds itself: its magnitudes are used.
    e0, ed0 = np.abs(finite_array("e0", e0, shape=(n,))), np.abs(finite_array("ed0", ed0, shape=(n,)))
    return (e0, ed0) if (np.any(e0 > 0) or np.any(ed0 > 0)) else None
