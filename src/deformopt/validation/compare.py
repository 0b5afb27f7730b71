"""See where the model fails: predicted vs measured torque (issue 7, method.md §8).

Residual ``r = tau_measured - tau_model(q, qd, qdd)`` per joint, with the model evaluated at the
instant the drive's torque acted (see :mod:`deformopt.validation._model`).

Noise floor
-----------
The RMS residual a *perfect* model would leave on this log, per joint, from two independent parts:

* ``sigma_hf``: the white part (torque-sensor noise and the controller's reaction to encoder and
  velocity noise) from second differences of the residual — the model terms are smooth, so
  ``Delta^2 r`` is noise with ``var = 6 sigma^2``; the median absolute deviation
  (``sigma = MAD / 0.6745``) ignores the few samples where Coulomb friction jumps;
* ``sigma_deriv``: the position noise propagated through the acceleration estimate,
  ``sqrt(sum_i mean(M_ji^2) sigma_q,i^2 sum_k c_k^2) / gain_j`` with the Savitzky–Golay
  coefficients ``c_k`` of :mod:`deformopt.validation.log` (zero when ``ddq`` is logged).

``noise_floor = sqrt(sigma_hf^2 + sigma_deriv^2)``.

That is the raw-rate method.  A real log is usually compared in its motion band instead
(:mod:`deformopt.validation.signal`, chosen by ``SignalSettings(lowpass="auto")`` when the
raw-rate derivative noise exceeds a quarter of the torque's spread): both torques are low-passed
alike, and ``sigma_hf`` is the measured torque's content just above the band, passed through the
filter; ``sigma_deriv`` the position noise through the filtered acceleration.  ``status`` is "at
the noise floor" only when every joint's RMS is within :data:`FLOOR_FACTOR` floors, so a residual
several times the measurement noise is never reported as at the floor.

Where it fails
--------------
The residual is smoothed by a centred moving average (``CompareSettings.smoothing``, which only
lowers its noise) and a window is reported wherever ``|r_smooth| > band * noise_floor`` (default
3) for at least ``min_duration``; each window lists the state at its peak (a velocity reversal
within ``min_duration``, acceleration or speed above 70 % of the log's maximum) and its mean pose — the views in which the effects show themselves.

Whiteness
---------
Sample autocorrelation of each joint's residual at lags ``1..max_lag`` with the 95 % bounds
``+-1.96 / sqrt(N)`` of white noise.  Lags inside the derivative filter's window are correlated
even for a perfect model (the filter's memory), so the verdict uses only lags beyond the window:
white when at most 10 % of those leave the bounds.

Disturbance bound
-----------------
``w = M(q)^-1 (gain r_s)`` per sample, with ``r_s`` the residual smoothed by a centred moving
average over ``DELTA_SMOOTHING = 0.02`` s, and
``delta_j = (1 + DELTA_MARGIN) * quantile(|w_j|, DELTA_QUANTILE)`` with ``DELTA_QUANTILE = 0.999``
and ``DELTA_MARGIN = 0.2``.  The smoothing removes the white measurement noise (torque-sensor and
derivative noise act on the log, not on the arm) by the factor ``sqrt(rate * 0.02)`` while it
passes every disturbance the computed-torque loops can respond to: their bandwidth
``sqrt(kp) / (2 pi)`` is 1.6-6 Hz for the shipped robots, the average's first zero 50 Hz.  The
high percentile is robust to single spikes; the margin covers motions the log did not visit.  This
is the ``linf`` disturbance of method.md §6 that the feasibility check consumes.
"""

from __future__ import annotations

import enum
import logging
from dataclasses import dataclass

import numpy as np

from ..models.robot import Robot
from ._model import Prepared, disturbance_samples, gain_of, noise_floor, predict, prepare
from .log import MeasurementLog
from .signal import SignalSettings

__all__ = [
    "DELTA_MARGIN",
    "DELTA_QUANTILE",
    "DELTA_SMOOTHING",
    "ComparisonReport",
    "CompareSettings",
    "FLOOR_FACTOR",
    "MotionState",
    "ResidualStatus",
    "ResidualWindow",
    "Whiteness",
    "compare",
    "disturbance_bound",
    "noise_floor",
]

logger = logging.getLogger(__name__)

DELTA_QUANTILE = 0.999
DELTA_MARGIN = 0.2
DELTA_SMOOTHING = 0.02  # s


class ResidualStatus(enum.Enum):
    """Whether a model's residual is at the noise floor (every joint within 1.5 noise floors)."""

    AT_NOISE_FLOOR = "at the noise floor"
    ABOVE_NOISE_FLOOR = "above the noise floor"


FLOOR_FACTOR = 1.5
"""A residual RMS within this many noise floors counts as at the floor."""


class MotionState(enum.Enum):
    """What the robot was doing where the residual left the noise band."""

    VELOCITY_REVERSAL = "velocity reversal"
    HIGH_ACCELERATION = "high acceleration"
    HIGH_SPEED = "high speed"
    STEADY = "steady motion"


@dataclass(frozen=True)
class CompareSettings:
    """Settings of :func:`compare`.

    Attributes
    ----------
    band : float
        Noise band half-width in noise floors.
    smoothing : float, s
        Moving-average length applied before the band test.
    min_duration : float, s
        Shorter excursions are not reported.
    max_lag : int
        Autocorrelation lags (samples).
    signal : SignalSettings
        The low-pass applied to both sides (:mod:`deformopt.validation.signal`).
    """

    band: float = 3.0
    smoothing: float = 0.02
    min_duration: float = 0.01
    max_lag: int = 200
    signal: SignalSettings = SignalSettings()


@dataclass(frozen=True)
class ResidualWindow:
    """A time window where one joint's residual leaves the noise band.

    Attributes
    ----------
    joint : int
        1-based joint number.
    t_start, t_end : float, s
    peak : float, N m
        Largest smoothed residual (signed).
    states : tuple of MotionState
    pose : (dof,) array, rad
        Mean joint position in the window.
    mean_speed, mean_acceleration : float
        Mean |qd_j| (rad/s) and |qdd_j| (rad/s^2) of the joint in the window.
    """

    joint: int
    t_start: float
    t_end: float
    peak: float
    states: tuple
    pose: np.ndarray
    mean_speed: float
    mean_acceleration: float


@dataclass(frozen=True, eq=False)
class Whiteness:
    """Residual autocorrelation per joint.

    Attributes
    ----------
    lags : (L,) int array
    acf : (dof, L) array
    bound : float
        95 % bound of white noise, ``1.96 / sqrt(N)``.
    first_lag : int
        The first lag used for the verdict (beyond the derivative filter's window).
    fraction_outside : (dof,) array
    white : (dof,) bool array
    """

    lags: np.ndarray
    acf: np.ndarray
    bound: float
    first_lag: int
    fraction_outside: np.ndarray
    white: np.ndarray


@dataclass(frozen=True, eq=False)
class ComparisonReport:
    """Predicted vs measured torque of one model on one log.

    Attributes
    ----------
    robot : str
    status : ResidualStatus
        ``AT_NOISE_FLOOR`` when every joint's residual RMS is within :data:`FLOOR_FACTOR` noise floors.
    t : (N,) array, s
        Sample times (the log without the derivative filter's edge samples).
    q, qd, qdd : (N, dof) arrays
        The states used (logged or estimated).
    measured, predicted, residual : (N, dof) arrays, N m
    rms, nrmse : (dof,) arrays
        Residual RMS (N m) and RMS divided by the standard deviation of the measured torque.
    noise_floor, noise_white, noise_derivative : (dof,) arrays, N m
        Noise floor and its two parts (module docstring).
    windows : tuple of ResidualWindow
    whiteness : Whiteness
    disturbance : (N, dof) array, rad/s^2
        ``M^-1 (gain r_s)`` with ``r_s`` the smoothed residual (module docstring).
    delta : (dof,) array, rad/s^2
        The joint-acceleration disturbance bound.
    cutoff : float, Hz
        The low-pass applied to both torques (0: the raw-rate method).
    """

    robot: str
    status: ResidualStatus
    t: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray
    measured: np.ndarray
    predicted: np.ndarray
    residual: np.ndarray
    rms: np.ndarray
    nrmse: np.ndarray
    noise_floor: np.ndarray
    noise_white: np.ndarray
    noise_derivative: np.ndarray
    windows: tuple
    whiteness: Whiteness
    disturbance: np.ndarray
    delta: np.ndarray
    cutoff: float = 0.0

    def to_json(self) -> dict:
        """The ``deformopt compare --json`` object (issue 14 contract; strict JSON, N m and s)."""
        num = lambda v: [float(x) if np.isfinite(x) else None for x in np.ravel(v)]  # noqa: E731
        return {
            "robot": self.robot,
            "dof": int(self.rms.size),
            "n_samples": int(self.t.size),
            "rms": num(self.rms),
            "noise_floor": num(self.noise_floor),
            "nrmse": num(self.nrmse),
            "status": self.status.name.lower(),
            "windows": [
                {"joint": w.joint, "t_start": w.t_start, "t_end": w.t_end, "peak": w.peak, "states": [s.name.lower() for s in w.states]}
                for w in self.windows
            ],
            "lowpass_hz": float(self.cutoff) if self.cutoff else None,
            "delta": num(self.delta),
            "white": [bool(x) for x in self.whiteness.white],
        }

    def summary(self) -> str:
        """A short text report (what ``deformopt compare`` prints)."""
        lines = [f"model {self.robot!r} on {self.t.size} samples ({self.t[-1] - self.t[0]:.2f} s)"]
        if self.cutoff:
            lines.append(f"torque and motion low-passed at {self.cutoff:.3g} Hz (zero phase, from the motion band); noise floor from the torque outside it")
        lines.append("joint  rms [N m]  nrmse   noise floor  rms/floor  white  delta [rad/s^2]")
        for j in range(self.rms.size):
            lines.append(
                f"{j + 1:>5}  {self.rms[j]:9.4g}  {self.nrmse[j]:6.3f}  {self.noise_floor[j]:11.4g}  "
                f"{self.rms[j] / self.noise_floor[j]:9.2f}  {'yes' if self.whiteness.white[j] else 'no':>5}  {self.delta[j]:.4g}"
            )
        lines.append(f"status: {self.status.value}; {len(self.windows)} window(s) where the residual leaves the +-noise band")
        for w in self.windows[:12]:
            lines.append(
                f"  joint {w.joint}: {w.t_start:7.3f}-{w.t_end:7.3f} s  peak {w.peak:+.3g} N m  "
                f"{', '.join(s.value for s in w.states)}  |qd| {w.mean_speed:.3g}  |qdd| {w.mean_acceleration:.3g}"
            )
        if len(self.windows) > 12:
            lines.append(f"  ... {len(self.windows) - 12} more")
        return "\n".join(lines)


# ------------------------------------------------------------------------------------------------
def disturbance_bound(w: np.ndarray) -> np.ndarray:
    """``(1 + DELTA_MARGIN) * quantile(|w|, DELTA_QUANTILE)`` per joint, rad/s^2."""
    return (1.0 + DELTA_MARGIN) * np.quantile(np.abs(w), DELTA_QUANTILE, axis=0)


def _whiteness(residual: np.ndarray, first_lag: int, max_lag: int) -> Whiteness:
    n, dof = residual.shape
    max_lag = int(min(max_lag, n // 4))
    first_lag = int(min(first_lag, max_lag))
    x = residual - residual.mean(axis=0)
    nfft = 1 << int(np.ceil(np.log2(2 * n)))
    f = np.fft.rfft(x, nfft, axis=0)
    ac = np.fft.irfft(f * np.conj(f), nfft, axis=0)[: max_lag + 1]
    ac = (ac / ac[0]).T
    lags = np.arange(1, max_lag + 1)
    acf = ac[:, 1:]
    bound = 1.96 / np.sqrt(n)
    tail = np.abs(acf[:, first_lag - 1 :]) > bound
    frac = tail.mean(axis=1)
    return Whiteness(lags=lags, acf=acf, bound=float(bound), first_lag=first_lag, fraction_outside=frac, white=frac <= 0.1)


def _moving_average(x: np.ndarray, k: int) -> np.ndarray:
    if k <= 1:
        return x
    kernel = np.ones(k) / k
    return np.stack([np.convolve(x[:, j], kernel, mode="same") for j in range(x.shape[1])], axis=1)


def _windows(data: Prepared, residual: np.ndarray, floor: np.ndarray, settings: CompareSettings) -> tuple:
    dt = float(np.median(np.diff(data.t)))
    smooth = _moving_average(residual, max(1, int(round(settings.smoothing / dt))))
    speed, acc = np.abs(data.qd), np.abs(data.qdd)
    vmax, amax = np.max(speed, axis=0), np.max(acc, axis=0)
    min_len = max(1, int(round(settings.min_duration / dt)))
    out = []
    for j in range(data.dof):
        outside = np.abs(smooth[:, j]) > settings.band * floor[j]
        edges = np.flatnonzero(np.diff(np.concatenate([[0], outside.astype(int), [0]])))
        for a, b in zip(edges[::2], edges[1::2]):
            if b - a < min_len:
                continue
            sl = slice(a, b)
            # The state is read where the excursion peaks: that is where the model fails most.
            k = a + int(np.argmax(np.abs(smooth[sl, j])))
            near = slice(max(0, k - min_len), min(data.n, k + min_len + 1))
            states = []
            if np.any(np.diff(np.sign(data.qd[near, j])) != 0) or speed[k, j] < 0.1 * vmax[j]:
                states.append(MotionState.VELOCITY_REVERSAL)
            if acc[k, j] > 0.7 * amax[j]:
                states.append(MotionState.HIGH_ACCELERATION)
            if speed[k, j] > 0.7 * vmax[j]:
                states.append(MotionState.HIGH_SPEED)
            out.append(
                ResidualWindow(
                    joint=j + 1,
                    t_start=float(data.t[a]),
                    t_end=float(data.t[b - 1]),
                    peak=float(smooth[k, j]),
                    states=tuple(states) or (MotionState.STEADY,),
                    pose=data.q[sl].mean(axis=0),
                    mean_speed=float(speed[sl, j].mean()),
                    mean_acceleration=float(acc[sl, j].mean()),
                )
            )
    return tuple(sorted(out, key=lambda w: (w.t_start, w.joint)))


def evaluate(robot: Robot, data: Prepared, settings: CompareSettings = CompareSettings()) -> ComparisonReport:
    """:func:`compare` on an already prepared log (statistics on its :attr:`~Prepared.core` samples)."""
    first_lag = int(np.ceil(data.lowpass.rate / data.lowpass.cutoff)) if data.lowpass is not None else None
    predicted = predict(robot, data)[data.core]
    data = data.rows(data.core)
    residual = data.tau - predicted
    rms = np.sqrt(np.mean(residual**2, axis=0))
    spread = np.std(data.tau, axis=0)
    nrmse = rms / np.where(spread > 0, spread, 1.0)
    floor, white, deriv = noise_floor(robot, data, residual)
    k = max(1, int(round(DELTA_SMOOTHING / float(np.median(np.diff(data.t))))))
    w = disturbance_samples(robot, data, _moving_average(residual, k))
    if first_lag is None:
        first_lag = int(np.ceil((2 * np.max(data.derivatives.half_width) + 1) / data.stride)) if not data.derivatives.qdd_logged else 1
    return ComparisonReport(
        robot=robot.name,
        status=ResidualStatus.AT_NOISE_FLOOR if np.all(rms <= FLOOR_FACTOR * floor) else ResidualStatus.ABOVE_NOISE_FLOOR,
        t=data.t,
        q=data.q,
        qd=data.qd,
        qdd=data.qdd,
        measured=data.tau,
        predicted=predicted,
        residual=residual,
        rms=rms,
        nrmse=nrmse,
        noise_floor=floor,
        noise_white=white,
        noise_derivative=deriv,
        windows=_windows(data, residual, floor, settings),
        whiteness=_whiteness(residual, first_lag, settings.max_lag),
        disturbance=w,
        delta=disturbance_bound(w),
        cutoff=data.cutoff,
    )


def compare(robot: Robot, log: MeasurementLog, settings: CompareSettings = CompareSettings()) -> ComparisonReport:
    """Compare the model's torque with a measurement log.

    Parameters
    ----------
    robot : Robot
        The model.
    log : MeasurementLog
        From :func:`~deformopt.validation.read_log` (or built in memory).
    settings : CompareSettings

    Returns
    -------
    ComparisonReport

    Raises
    ------
    LogFormatError
        The log's dof differs from the robot's, or it is too short for the derivative filter.
    """
    return evaluate(robot, prepare(robot, log, signal=settings.signal), settings)
