"""Shared machinery: a log prepared for model evaluation, and the model's prediction of it.

What the drives log is compared with the model at the right instant.  With a zero-order-hold
drive (``torque_hold: zoh``, the default) sample ``k`` is applied over ``[t_k, t_k+1)``: it is the
torque of the interval's midpoint.  The model is therefore evaluated at the states of the
midpoint, the mean of samples ``k`` and ``k + 1`` (a linear interpolation, exact to
``dt^2 q'' / 8``).  An ``actuator_delay`` ``d`` (applied torque = command ``d`` seconds earlier)
makes the log lead the model further, ``tau_log(t) = tau_model(t + d)``: the model torque is
linearly interpolated at the shifted times, joint by joint (delays differ per joint).

Long logs are decimated for diagnosis and fitting (at most ``max_samples`` evenly spaced
samples, after the derivative filter has used the full rate): the torque noise is white, so this
costs only statistical efficiency, and it bounds the run time whatever the log's length.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import LogFormatError
from ..models.robot import Robot
from .log import DerivativeEstimate, MeasurementLog, TorqueHold, estimate_derivatives

__all__ = ["Prepared", "delay_of", "disturbance_samples", "gain_of", "lead", "predict", "prepare", "shift"]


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
        Samples dropped at each end.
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

    @property
    def n(self) -> int:
        return int(self.t.size)

    @property
    def dof(self) -> int:
        return int(self.q.shape[1])


def prepare(robot: Robot, mlog: MeasurementLog, *, half_width: int | None = None, max_samples: int | None = None) -> Prepared:
    """Estimate derivatives, move the states to the hold midpoint, trim the edges, decimate.

    Parameters
    ----------
    robot : Robot
    mlog : MeasurementLog
    half_width : int, optional
        Force the derivative filter's half-width (samples).
    max_samples : int, optional
        Decimate to at most this many samples (default: keep all).

    Raises
    ------
    LogFormatError
        The log's dof differs from the robot's, or it is too short.
    """
    if mlog.dof != robot.dof:
        raise LogFormatError(f"the log has {mlog.dof} joints but robot {robot.name!r} has {robot.dof}; use the matching robot")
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
    return shift(data.t, robot.inverse_dynamics(data.q, data.qd, data.qdd), lead(robot, data))


def disturbance_samples(robot: Robot, data: Prepared, residual: np.ndarray) -> np.ndarray:
    """``w = M(q)^-1 (gain * r)`` (N, dof), rad/s^2: the residual as a joint-acceleration disturbance."""
    M = robot.mass_matrix(data.q)
    return np.linalg.solve(M, (gain_of(robot) * residual)[..., None])[..., 0]
