"""Signal processing that holds on real logs: a zero-phase low-pass on both sides of tau = Y theta.

Why
---
A real drive reports its torque with current ripple and quantisation far above the motion's
frequencies, and its encoders are quantised; differentiating them twice at the full rate makes the
acceleration noise dominate.  The comparison is therefore made in the log's *motion band*: the
measured torque and the model's torque are passed through the same zero-phase low-pass
(*parallel filtering*: a linear filter commutes with ``Y theta``, so every regressor is filtered
exactly as the torque is), and the states are taken from the low-passed positions.

Steps (per segment of the log between time gaps, see :meth:`MeasurementLog.segments`)
---------------------------------------------------------------------------------------
1. Resample onto a uniform grid at the median sample period: ``q`` by a cubic spline, the torque
   linearly (a zero-order-hold sample is placed at the midpoint of the interval it was applied,
   so the grid needs no further hold correction).
2. Motion band: per joint, the position's periodogram (computed as in
   :mod:`deformopt.validation.log`: that of ``Delta^2 q`` divided by the difference's gain), the
   bins 20 times above its noise level (the upper half of the band), weighted by ``f^2`` (the
   velocity's power).  The band's top ``f_m`` is where 99.8 % of that power lies below
   (:data:`BAND_FRACTION`; a periodic excitation's harmonics carry the rest, the arm's response to
   current ripple at tens of Hz much less).  The cutoff is ``fc = CUTOFF_FACTOR * max_j f_m``
   (1.5, at least :data:`MIN_CUTOFF` Hz and below a fifth of the Nyquist frequency).
3. Butterworth low-pass of order 3 (:data:`ORDER`), applied forward and backward
   (``scipy.signal.filtfilt``: zero phase, power response ``|B(f)|^4``) to the torque, and the
   same filter at three times the cutoff to ``q`` (:data:`deformopt.validation._model.STATE_FACTOR`:
   flat in the motion band, where the torque's filter droops, yet free of the encoder noise);
   ``qd`` and ``qdd`` are 5-point central differences of the filtered ``q`` (exact for quartics;
   relative error about ``(2 pi f dt)^4 / 30``, below 1e-6 in the band of a 500 Hz log; plain
   central differences, ``(2 pi f dt)^2 / 6``, bias a 20 N m torque by 0.02 N m).
4. The model's torque (and every regressor of the diagnosis) is filtered by the same filter on the
   same grid (:meth:`Lowpass.apply`).
5. The first and last ``EDGE_PERIODS / fc`` seconds of each segment are left out of every
   statistic (the filter's start-up transients); they are kept for filtering.

Noise floor
-----------
What no rigid-body effect can explain: the torque's content *outside* the motion band.  The
measured torque's one-sided power spectral density ``S_j`` is estimated over ``[fc, 4 fc]``
(robust mean from the median of the periodogram bins) and, taken as flat, passed through the
filter: ``floor_white_j^2 = S_j * integral |B(f)|^4 df``.  The position quantisation propagates
through the filtered acceleration, ``var(qdd) = S_q integral (2 pi f)^4 |B(f)|^4 df``, and then
through the mass matrix as in :mod:`deformopt.validation.compare`.  On white noise this is exactly
the variance the filtered residual of a perfect model has.
"""

from __future__ import annotations

import functools
import logging
from dataclasses import dataclass

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.signal import butter, filtfilt, freqz

from ..errors import InputError, LogFormatError
from .log import position_spectrum

__all__ = [
    "BAND_FRACTION",
    "CUTOFF_FACTOR",
    "EDGE_PERIODS",
    "MIN_CUTOFF",
    "ORDER",
    "Lowpass",
    "SignalSettings",
    "motion_band",
    "periodogram",
    "psd_level",
]

logger = logging.getLogger(__name__)

ORDER = 3
BAND_FRACTION = 0.998
CUTOFF_FACTOR = 1.5
MIN_CUTOFF = 1.0  # Hz: below, the edge trim would eat short logs
EDGE_PERIODS = 1.5  # cutoff periods trimmed at each end of a segment


@dataclass(frozen=True)
class SignalSettings:
    """How a log is filtered before the model is compared with it.

    Attributes
    ----------
    lowpass : "auto", float or None
        ``"auto"`` (default): cutoff from the log's motion band (module docstring); a number: the
        cutoff in Hz; ``None``: no low-pass (the raw-rate method of :mod:`.log`, Savitzky-Golay
        derivatives; for logs whose torque noise is white, e.g. from the simulator).
    """

    lowpass: str | float | None = "auto"

    def __post_init__(self):
        lp = self.lowpass
        if lp is None or lp == "auto":
            return
        if isinstance(lp, bool) or not isinstance(lp, (int, float)) or not np.isfinite(lp) or lp <= 0:
            raise InputError(f"lowpass must be 'auto', None or a cutoff in Hz > 0, got {lp!r}")


@dataclass(frozen=True, eq=False)
class Lowpass:
    """The zero-phase Butterworth low-pass of one prepared grid, applied segment by segment.

    Attributes
    ----------
    cutoff : float, Hz
    rate : float, Hz
        Sample rate of the grid it applies to.
    segments : tuple of (start, stop)
        Index ranges of the grid's segments (filtered independently).
    """

    cutoff: float
    rate: float
    segments: tuple

    @functools.cached_property
    def coefficients(self):
        """``(b, a)`` of the Butterworth filter (computed once per instance)."""
        return butter(ORDER, self.cutoff / (0.5 * self.rate))

    def filter(self, series: np.ndarray) -> np.ndarray:
        """``series`` (N, ...) as one stretch of samples, filtered along time, forward and backward."""
        b, a = self.coefficients
        return filtfilt(b, a, series, axis=0)

    def apply(self, series: np.ndarray) -> np.ndarray:
        """``series`` (N, ...) filtered along time, forward and backward, per segment."""
        out = np.empty_like(np.asarray(series, dtype=float))
        for s, e in self.segments:
            out[s:e] = self.filter(series[s:e])
        return out

    def power_integral(self, weight_power: int = 0, n: int = 4096) -> float:
        """``integral_0^{rate/2} (2 pi f)^weight_power |B(f)|^4 df`` (Hz, times (rad/s)^power)."""
        b, a = self.coefficients
        w, h = freqz(b, a, worN=n, fs=self.rate)
        g = np.abs(h) ** 4 * (2 * np.pi * w) ** weight_power
        return float(np.trapezoid(g, w))

    def edge(self) -> int:
        """Samples left out of the statistics at each end of a segment."""
        return int(np.ceil(EDGE_PERIODS * self.rate / self.cutoff))


def periodogram(x: np.ndarray, rate: float) -> tuple[np.ndarray, np.ndarray]:
    """``(f, S)``: one-sided PSD estimate (units^2 / Hz) of each column of ``x`` (N, dof), Hann taper."""
    n = x.shape[0]
    win = np.hanning(n)
    spec = np.abs(np.fft.rfft((x - x.mean(axis=0)) * win[:, None], axis=0)) ** 2 * 2.0 / (rate * np.sum(win**2))
    return np.fft.rfftfreq(n, 1.0 / rate), spec


def psd_level(x: np.ndarray, rate: float, f_lo: float, f_hi: float) -> np.ndarray:
    """One-sided PSD level (units^2 / Hz) of each column of ``x`` (N, dof) over ``[f_lo, f_hi]``.

    A robust mean: the median of the periodogram bins (Hann taper) divided by ln 2 (bins of a
    smooth spectrum are exponentially distributed), so isolated tones do not raise it.
    """
    f, spec = periodogram(x, rate)
    sel = (f >= f_lo) & (f <= f_hi)
    if np.count_nonzero(sel) < 4:
        sel = f >= f_lo
    return np.median(spec[sel], axis=0) / np.log(2.0)


def motion_band(q: np.ndarray, rate: float) -> np.ndarray:
    """Top of the motion band (Hz) per joint: below it lies :data:`BAND_FRACTION` of the
    velocity's power above the position noise (module docstring)."""
    top = np.zeros(q.shape[1])
    for j in range(q.shape[1]):
        f, spec, noise = position_spectrum(q[:, j], 1.0 / rate)
        # Bins 20x above the noise level are motion (a white-noise bin exceeds it with p = 2e-9).
        excess = np.where(spec > 20.0 * noise, spec - noise, 0.0) * f**2
        total = float(np.sum(excess))
        if total > 0:  # else no motion above the noise: the joint does not set the band
            top[j] = f[int(np.searchsorted(np.cumsum(excess) / total, BAND_FRACTION))]
    return top


def choose_cutoff(q_segments: list, rate: float) -> float:
    """The cutoff (Hz) from the motion band of the longest segment (module docstring)."""
    longest = max(q_segments, key=len)
    top = float(np.max(motion_band(longest, rate)))
    return float(np.clip(CUTOFF_FACTOR * top, MIN_CUTOFF, 0.1 * rate))


def to_grid(t: np.ndarray, q: np.ndarray, tau: np.ndarray, hold: float, extra: list) -> tuple:
    """One segment on a uniform grid at its median period: ``(t_grid, q, tau, extra...)``.

    ``hold``: 0.5 for a zero-order-hold torque (sample k acts over ``[t_k, t_k+1)``: it is placed at
    the interval's midpoint), else 0.  ``extra``: further (N, dof) series resampled like ``q``.
    """
    dt = float(np.median(np.diff(t)))
    n = int(np.floor((t[-1] - t[0]) / dt + 1e-9)) + 1
    tg = t[0] + dt * np.arange(n)
    steps = np.diff(t)
    t_tau = t + hold * np.append(steps, steps[-1])
    qg = CubicSpline(t, q, axis=0)(tg)
    taug = np.stack([np.interp(tg, t_tau, tau[:, j]) for j in range(tau.shape[1])], axis=1)
    others = [None if x is None else CubicSpline(t, x, axis=0)(tg) for x in extra]
    return (tg, qg, taug, *others)


def check_cutoff(cutoff: float, rate: float) -> float:
    if not 0 < cutoff < 0.5 * rate:
        raise InputError(f"lowpass cutoff {cutoff:g} Hz must lie between 0 and the Nyquist frequency {0.5 * rate:g} Hz of the log")
    return float(cutoff)


def too_short(n: int, edge: int) -> LogFormatError:
    return LogFormatError(
        f"after trimming {edge} samples at each end of every segment (the low-pass filter's transients) fewer than 64 samples "
        f"remain ({n} in all); use a longer log, a higher lowpass cutoff, or lowpass=None"
    )
