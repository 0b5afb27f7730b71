"""Shared machinery: a log prepared for model evaluation, and the model's prediction of it.

What the drives log is compared with the model at the right instant.  With a zero-order-hold
drive (``torque_hold: zoh``, the default) sample ``k`` is applied over ``[t_k, t_k+1)``: it is the
torque of the interval's midpoint.  The model is therefore evaluated at the states of the
midpoint, the mean of samples ``k`` and ``k + 1`` (a linear interpolation, exact to
``dt^2 q'' / 8``).  An ``actuator_delay`` ``d`` (applied torque = command ``d`` seconds earlier)
makes the log lead the model further, ``tau_log(t) = tau_model(t + d)``: the model torque is
linearly interpolated at the shifted times, joint by joint (delays differ per joint).

With a low-pass (the default, :mod:`deformopt.validation.signal`) the log is put on a uniform
grid per segment, the torque and the positions are filtered, the states come from the filtered
positions, and every model torque is filtered the same way (:meth:`Prepared.filter`).  The
filter's edge samples stay in the arrays (they are needed to filter the model's torque) but are
left out of every statistic (:attr:`Prepared.core`).

Long logs are decimated for diagnosis and fitting (at most ``max_samples`` evenly spaced
samples, after the derivative filter has used the full rate): the torque noise is white, so this
costs only statistical efficiency, and it bounds the run time whatever the log's length.
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass

import numpy as np
from scipy.signal import savgol_coeffs, savgol_filter

from ..errors import LogFormatError
from ..models.robot import Robot
from .log import POLYORDER, DerivativeEstimate, MeasurementLog, TorqueHold, derivative_windows, estimate_derivatives, position_noise
from .signal import Lowpass, SignalSettings, check_cutoff, choose_cutoff, psd_level, to_grid, too_short

logger = logging.getLogger(__name__)

__all__ = ["Prepared", "delay_of", "disturbance_samples", "gain_of", "lead", "predict", "prepare", "prepare_many", "shift"]


@dataclass(frozen=True, eq=False)
class Prepared:
    """A log trimmed of the filter's edge samples, with the states the model needs.

    Attributes
    ----------
    t : (N,) array, s
        Sample times of the logged torques.
    q, qd, qdd : (N, dof) arrays
        The states at which the model is evaluated (the hold interval's midpoint for a
        zero-order-hold drive), rad, rad/s, rad/s^2.
    tau : (N, dof) array, N m (measured)
    hold : float, s
        Half the sample period for a zero-order-hold drive, else 0 (already in the states).
    sample_period : float, s
        Of the original log.
    stride : int
        Decimation (1 = every sample).
    derivatives : DerivativeEstimate
        Of the untrimmed log.
    trim : int
        Samples dropped at each end (raw-rate method) or left out of the statistics at each end of
        every segment (low-pass method).
    lowpass : Lowpass or None
        The filter applied to the torques (``None``: raw-rate method).
    core : (N,) bool array
        Samples used in statistics (the low-pass method keeps edge samples for filtering only).
    torque_psd : (dof,) array, N^2 m^2 / Hz
        Torque noise level outside the motion band (low-pass method; NaN otherwise).
    qdd_noise : (dof,) array, (rad/s^2)^2
        Variance of the filtered acceleration due to position noise (low-pass method).
    cutoff : float, Hz
        The low-pass cutoff (0: raw-rate method).
    """

    t: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray
    tau: np.ndarray
    hold: float
    sample_period: float
    stride: int
    derivatives: DerivativeEstimate
    trim: int
    lowpass: Lowpass | None = None
    core: np.ndarray | None = None
    torque_psd: np.ndarray | None = None
    qdd_noise: np.ndarray | None = None
    cutoff: float = 0.0

    def __post_init__(self):
        if self.core is None:
            object.__setattr__(self, "core", np.ones(self.t.size, bool))

    def filter(self, series: np.ndarray) -> np.ndarray:
        """A model torque or regressor (N, dof, ...) filtered as the measured torque was."""
        return series if self.lowpass is None else self.lowpass.apply(series)

    def rows(self, keep: np.ndarray) -> "Prepared":
        """The samples ``keep`` (bool or indices) as a prepared log that is filtered no further."""
        pick = {k: getattr(self, k)[keep] for k in ("t", "q", "qd", "qdd", "tau")}
        return dataclasses.replace(self, **pick, lowpass=None, core=None)

    @property
    def n(self) -> int:
        return int(self.t.size)

    @property
    def dof(self) -> int:
        return int(self.q.shape[1])


RAW_FLOOR_LIMIT = 0.25
"""``lowpass="auto"`` keeps the raw-rate method when the noise that differentiating at the full
rate puts into the model's torque (:func:`derivative_floor`) is below this fraction of the
torque's standard deviation on every joint (simulated logs of the shipped robots: at most 0.1);
above it (0.54-1.8 on the real double-pendulum logs: 16-bit encoders at 500 Hz) the comparison is
made in the motion band with the low-pass."""


def prepare(robot: Robot, mlog: MeasurementLog, *, half_width: int | None = None, max_samples: int | None = None,
            signal: SignalSettings = SignalSettings()) -> Prepared:
    """Filter (or differentiate at the raw rate), move the states to the hold midpoint, trim, decimate.

    Parameters
    ----------
    robot : Robot
    mlog : MeasurementLog
    half_width : int or (dof,) int array, optional
        Force the raw-rate derivative filter's half-width (samples; raw-rate method only).
    max_samples : int, optional
        Decimate to at most this many samples (default: keep all).
    signal : SignalSettings
        ``lowpass="auto"`` (default): the raw-rate method where it works (:data:`RAW_FLOOR_LIMIT`),
        else the low-pass with the cutoff from the motion band; a cutoff in Hz; ``None``: raw rate.

    Raises
    ------
    LogFormatError
        The log's dof differs from the robot's, or it is too short.
    """
    if mlog.dof != robot.dof:
        raise LogFormatError(f"the log has {mlog.dof} joints but robot {robot.name!r} has {robot.dof}; use the matching robot")
    segments = mlog.segments()
    if signal.lowpass == "auto" and len(segments) == 1:
        # The raw-rate method's derivative noise, cheaply: does differentiating at the full rate work here?
        windows, sigma_q = derivative_windows(mlog, half_width, quick=True)
        floor = np.zeros(mlog.dof) if mlog.qdd is not None else derivative_floor(robot, mlog.q, sigma_q, windows, mlog.sample_period)
        spread = np.std(mlog.tau, axis=0)
        if np.all(floor < RAW_FLOOR_LIMIT * np.where(spread > 0, spread, np.inf)):
            return prepare(robot, mlog, half_width=windows, max_samples=max_samples, signal=SignalSettings(lowpass=None))
        logger.info("raw-rate derivative noise %s is %.2g of the torque spread: low-pass method", floor.tolist(), float(np.max(floor / spread)))
    if signal.lowpass is not None:
        return _prepare_lowpass(mlog, max_samples, signal)
    if len(segments) > 1:
        gaps = ", ".join(f"{mlog.t[s - 1]:.3f}-{mlog.t[s]:.3f} s" for s, _ in segments[1:4])
        raise LogFormatError(
            f"the log has {len(segments) - 1} time gap(s) ({gaps}); the raw-rate method (lowpass=None) needs one "
            "continuous log: use the default low-pass method, which processes each segment separately, or cut the log"
        )
    der = estimate_derivatives(mlog, half_width=half_width)
    trim = int(np.max(der.half_width)) if not (der.qd_logged and der.qdd_logged) else 1
    if mlog.n_samples - 2 * trim < 64:
        raise LogFormatError(f"the log has {mlog.n_samples} samples; at least {2 * trim + 64} are needed for the derivative filter and statistics")
    states = [mlog.q, der.qd, der.qdd]
    zoh = mlog.torque_hold is TorqueHold.ZOH
    if zoh:
        states = [np.vstack([0.5 * (x[:-1] + x[1:]), x[-1:]]) for x in states]  # the last sample is trimmed
    n_kept = mlog.n_samples - 2 * trim
    stride = max(1, int(np.ceil(n_kept / max_samples))) if max_samples else 1
    sl = slice(trim, mlog.n_samples - trim, stride)
    q, qd, qdd = (x[sl] for x in states)
    return Prepared(
        t=mlog.t[sl], q=q, qd=qd, qdd=qdd, tau=mlog.tau[sl],
        hold=0.5 * mlog.sample_period if zoh else 0.0, sample_period=mlog.sample_period, stride=stride,
        derivatives=der, trim=trim,
    )


def _prepare_lowpass(mlog: MeasurementLog, max_samples: int | None, signal: SignalSettings) -> Prepared:
    """The low-pass method (:mod:`deformopt.validation.signal`), segment by segment."""
    hold = 0.5 if mlog.torque_hold is TorqueHold.ZOH else 0.0
    rate = 1.0 / mlog.sample_period
    pieces = []
    for s, e in mlog.segments():
        if e - s < 16:
            logger.warning("a segment of %d samples (%.3f-%.3f s) between time gaps is too short to filter: left out", e - s, mlog.t[s], mlog.t[e - 1])
            continue
        pick = lambda a: None if a is None else a[s:e]  # noqa: E731
        pieces.append(to_grid(mlog.t[s:e], mlog.q[s:e], mlog.tau[s:e], hold, [pick(mlog.qd), pick(mlog.qdd)]))
    if not pieces:
        raise too_short(0, 0)
    cutoff = choose_cutoff([p[1] for p in pieces], rate) if signal.lowpass == "auto" else check_cutoff(float(signal.lowpass), rate)
    # With max_samples (diagnosis, fits) decimate after filtering as far as the grid stays 20x
    # faster than the cutoff: the filtered signals hold nothing above it, and every fit is cheaper.
    n_all = sum(p[0].size for p in pieces)
    stride = int(max(1, np.floor(rate / (20.0 * cutoff)))) if max_samples else 1
    full = Lowpass(cutoff, rate, ((0, 0),))
    edge = full.edge()
    states = Lowpass(min(STATE_FACTOR * cutoff, 0.25 * rate), rate, ((0, 0),))
    parts = {k: [] for k in ("t", "q", "qd", "qdd", "tau", "core")}
    spans, psd_w, weight, start = [], 0.0, 0, 0
    for tg, qg, taug, qd_log, qdd_log in pieces:
        dt = float(tg[1] - tg[0])
        qf = states.filter(qg)  # the states: flat through the motion band (see STATE_FACTOR)
        tauf = full.filter(taug)
        if qdd_log is not None:  # exact logged states (a model-computed log): filter them alike
            qd, qdd = full.filter(qd_log), full.filter(qdd_log)
        else:  # 5-point central differences (exact for quartics; error (w dt)^4 / 30 on the band-limited q)
            qd = savgol_filter(qf, 5, 4, deriv=1, delta=dt, axis=0, mode="interp")
            qdd = savgol_filter(qf, 5, 4, deriv=2, delta=dt, axis=0, mode="interp")
        psd_w = psd_w + psd_level(taug, rate, cutoff, 4.0 * cutoff) * tg.size
        weight += tg.size
        core = np.zeros(tg.size, bool)
        core[edge : tg.size - edge] = True
        if not core.any():
            logger.warning("a segment of %.3f s (%.3f-%.3f s) is shorter than the filter's edges (2 x %.3f s): used for nothing", tg[-1] - tg[0], tg[0], tg[-1], edge / rate)
        sel = slice(0, tg.size, stride)
        for k, v in zip(parts, (tg, qf, qd, qdd, tauf, core)):
            parts[k].append(v[sel])
        m = parts["t"][-1].size
        spans.append((start, start + m))
        start += m
    t, q, qd, qdd, tau, core = (np.concatenate(parts[k]) for k in parts)
    if np.count_nonzero(core) < 64:
        raise too_short(n_all, edge)
    sigma_q = np.sqrt(np.mean([position_noise(p[0], p[1]) ** 2 for p in pieces], axis=0))
    lowpass = Lowpass(cutoff, rate / stride, tuple(spans))
    # White position noise of variance sigma^2 has the one-sided PSD 2 sigma^2 / rate.
    qdd_noise = 2.0 * sigma_q**2 / rate * full.power_integral(4)
    der = DerivativeEstimate(
        qd=qd, qdd=qdd, qd_logged=False, qdd_logged=mlog.qdd is not None,
        half_width=np.zeros(mlog.dof, int), window=np.full(mlog.dof, 1.0 / cutoff), position_noise=sigma_q,
    )
    logger.info("low-pass %.3g Hz (motion band), %d segment(s), %d samples (stride %d), %d at the edges left out", cutoff, len(spans), t.size, stride, int(np.sum(~core)))
    return Prepared(
        t=t, q=q, qd=qd, qdd=qdd, tau=tau, hold=0.0, sample_period=mlog.sample_period, stride=stride,
        derivatives=der, trim=edge, lowpass=lowpass, core=core, torque_psd=psd_w / weight, qdd_noise=qdd_noise, cutoff=cutoff,
    )


STATE_FACTOR = 3.0
"""The states come from ``q`` low-passed at this many cutoffs (at most a quarter of the rate): flat
through the motion band (the torque's filter droops there: 3 % at half the cutoff, 16 % at the
band's top), so ``tau_model(states)`` is the model's torque of the motion, which is then filtered
like the measured torque; the noise this lets into the states is removed by that filter."""

_JOIN_PERIODS = 1000  # joined logs are placed this many sample periods apart (a gap between segments)


def noise_floor(robot: Robot, data: Prepared, residual: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(floor, white part, derivative part)`` per joint (N m); see :mod:`deformopt.validation.compare`.

    With the low-pass method (``data.torque_psd`` set) the parts come from the torque's content
    outside the motion band and the position noise, both passed through the filter
    (:mod:`deformopt.validation.signal`); ``residual`` is then not used.
    """
    if data.torque_psd is not None:
        full = Lowpass(data.cutoff, 1.0 / data.sample_period, ((0, 0),))
        white = np.sqrt(data.torque_psd * full.power_integral(0))
        step = max(1, data.n // 2000)
        M2 = np.mean(robot.mass_matrix(data.q[::step]) ** 2, axis=0)
        deriv = np.sqrt(M2 @ data.qdd_noise) / gain_of(robot)
        return np.sqrt(white**2 + deriv**2), white, deriv
    d2 = np.diff(residual, n=2, axis=0)
    white = np.median(np.abs(d2 - np.median(d2, axis=0)), axis=0) / 0.6745 / np.sqrt(6.0)
    der = data.derivatives
    deriv = np.zeros(robot.dof) if der.qdd_logged else derivative_floor(robot, data.q, der.position_noise, der.half_width, data.sample_period)
    return np.sqrt(white**2 + deriv**2), white, deriv


def derivative_floor(robot: Robot, q: np.ndarray, sigma_q: np.ndarray, half_width: np.ndarray, dt: float) -> np.ndarray:
    """Position noise through the Savitzky-Golay acceleration and the mass matrix, per joint (N m).

    ``sqrt(sum_i mean(M_ji^2) sigma_q,i^2 sum_k c_k^2) / gain_j`` (:mod:`deformopt.validation.compare`).
    """
    var_qdd = np.array([sigma_q[i] ** 2 * float(np.sum(savgol_coeffs(2 * m + 1, POLYORDER, deriv=2, delta=dt) ** 2)) for i, m in enumerate(half_width)])
    step = max(1, q.shape[0] // 2000)  # the mean of M^2 over a subsample is plenty
    M2 = np.mean(robot.mass_matrix(q[::step]) ** 2, axis=0)
    return np.sqrt(M2 @ var_qdd) / gain_of(robot)


def prepare_many(robot: Robot, logs, *, max_samples: int | None = None, signal: SignalSettings = SignalSettings()) -> Prepared:
    """Several logs of one robot prepared alike and joined (fits on several runs).

    With ``lowpass="auto"`` every log is filtered at the highest of their cutoffs (one filter for
    all, so that one model is compared alike everywhere).  The logs' times are shifted to follow
    each other; each log's segments stay separate segments.

    Raises
    ------
    LogFormatError
        Logs with different sample rates (more than 1 %) or torque-hold conventions, or no log.
    """
    logs = list(logs)
    if not logs:
        raise LogFormatError("give at least one log")
    if len(logs) == 1:
        return prepare(robot, logs[0], max_samples=max_samples, signal=signal)
    rates = np.array([lg.sample_period for lg in logs])
    if np.max(rates) > 1.01 * np.min(rates):
        raise LogFormatError(f"the logs have different sample periods {rates.tolist()} s; resample them to one rate first")
    per = None if max_samples is None else max(64, max_samples // len(logs))
    parts = [prepare(robot, lg, max_samples=per, signal=signal) for lg in logs]
    if any(p.lowpass is not None for p in parts):
        # One filter for all: the numeric cutoff given, or the highest of the logs' own.
        cut = signal.lowpass if signal.lowpass not in (None, "auto") else max(p.cutoff for p in parts if p.lowpass is not None)
        parts = [p if p.lowpass is not None and p.cutoff == cut else prepare(robot, lg, max_samples=per, signal=SignalSettings(lowpass=cut)) for p, lg in zip(parts, logs)]
        if len({p.lowpass.rate for p in parts}) > 1:  # decimated differently: one grid rate for one filter
            parts = [prepare(robot, lg, signal=SignalSettings(lowpass=cut)) for lg in logs]
    offset, spans, start = 0.0, [], 0
    ts = []
    for p in parts:
        ts.append(p.t - p.t[0] + offset)
        offset = ts[-1][-1] + _JOIN_PERIODS * p.sample_period
        spans += [(a + start, b + start) for a, b in (p.lowpass.segments if p.lowpass is not None else ((0, p.n),))]
        start += p.n
    cat = lambda k: np.concatenate([getattr(p, k) for p in parts])  # noqa: E731
    weights = np.array([p.n for p in parts], float)
    first = parts[0]
    if first.lowpass is None:
        return dataclasses.replace(first, t=np.concatenate(ts), q=cat("q"), qd=cat("qd"), qdd=cat("qdd"), tau=cat("tau"), core=None)
    return dataclasses.replace(
        first, t=np.concatenate(ts), q=cat("q"), qd=cat("qd"), qdd=cat("qdd"), tau=cat("tau"), core=cat("core"),
        lowpass=Lowpass(first.cutoff, first.lowpass.rate, tuple(spans)),
        torque_psd=np.average([p.torque_psd for p in parts], axis=0, weights=weights),
        qdd_noise=np.average([p.qdd_noise for p in parts], axis=0, weights=weights),
    )


def shift(t: np.ndarray, series: np.ndarray, lead_s) -> np.ndarray:
    """``series`` (N, dof, ...) evaluated at ``t + lead_s[j]`` for joint ``j`` (linear interpolation).

    Beyond the ends the first/last value is held (the edges carry little weight).
    """
    lead_s = np.broadcast_to(np.asarray(lead_s, dtype=float), (series.shape[1],))
    out = np.empty_like(series)
    for j, d in enumerate(lead_s):
        if d == 0.0:
            out[:, j] = series[:, j]
            continue
        tt = np.clip(t + d, t[0], t[-1])
        k = np.clip(np.searchsorted(t, tt, side="right") - 1, 0, t.size - 2)
        w = (tt - t[k]) / (t[k + 1] - t[k])
        w = w.reshape((-1,) + (1,) * (series.ndim - 2))
        out[:, j] = series[k, j] * (1 - w) + series[k + 1, j] * w
    return out


def gain_of(robot: Robot) -> np.ndarray:
    return np.asarray(robot.effect("torque_gain").gain, float) if robot.has_effect("torque_gain") else np.ones(robot.dof)


def delay_of(robot: Robot) -> np.ndarray:
    return np.asarray(robot.effect("actuator_delay").delay, float) if robot.has_effect("actuator_delay") else np.zeros(robot.dof)


def lead(robot: Robot, data: Prepared) -> np.ndarray:
    """Per-joint lead (s) of the log over the model states: the actuator delay (the hold is in the states)."""
    return delay_of(robot)


def predict(robot: Robot, data: Prepared) -> np.ndarray:
    """The torque the drives should have logged according to ``robot`` (N, dof), N m."""
    return data.filter(shift(data.t, robot.inverse_dynamics(data.q, data.qd, data.qdd), lead(robot, data)))


def disturbance_samples(robot: Robot, data: Prepared, residual: np.ndarray) -> np.ndarray:
    """``w = M(q)^-1 (gain * r)`` (N, dof), rad/s^2: the residual as a joint-acceleration disturbance."""
    M = robot.mass_matrix(data.q)
    return np.linalg.solve(M, (gain_of(robot) * residual)[..., None])[..., 0]
