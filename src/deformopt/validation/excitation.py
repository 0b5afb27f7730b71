"""Exciting trajectories and simulated measurement logs (``deformopt simulate``).

The excitation is a finite Fourier series per joint (the standard choice for identification,
periodic and band-limited so derivatives are clean):

    q_j(t) = c_j + s_j sum_{l=1}^{L} (a_jl sin(l w t) - b_jl cos(l w t)) / (l w)

with random (seeded) coefficients ``a, b``, centre ``c_j`` the middle of the joint range and a
per-joint scale ``s_j`` that keeps the motion inside ``position_fraction`` of the joint range and
``speed_fraction`` of the speed limit.  A common factor then shrinks all joints until the nominal
model's torque stays within ``torque_fraction`` of the (speed-dependent) torque limits.  The many
velocity reversals, the spread of speeds and accelerations and the range of poses make every
effect of the vocabulary visible.

:func:`simulate_log` tracks that trajectory in closed loop (computed torque with the *nominal*
model as the controller's model) on a plant that has the hidden effects, with encoder
quantisation and torque noise, and returns the :class:`~deformopt.validation.log.MeasurementLog`
the drives would have recorded.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from ..errors import InputError
from ..models.robot import Robot
from .log import MeasurementLog, TorqueHold

__all__ = ["Excitation", "ExcitationSettings", "LogSettings", "fourier_excitation", "plant_with", "simulate_log"]

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class ExcitationSettings:
    """Shape of the Fourier excitation.

    Attributes
    ----------
    period : float, s
        Period of the Fourier series (fundamental ``1 / period``).
    harmonics : int
        Number of harmonics ``L``.
    position_fraction, speed_fraction, torque_fraction : float
        Fractions of the joint range (about its middle), speed limit and torque limit used.
    seed : int
    """

    period: float = 4.0
    harmonics: int = 5
    position_fraction: float = 0.7
    speed_fraction: float = 0.6
    torque_fraction: float = 0.6
    seed: int = 0

    def __post_init__(self):
        if not self.period > 0 or int(self.harmonics) < 1:
            raise InputError(f"period must be > 0 s and harmonics >= 1, got {self.period}, {self.harmonics}")
        for k in ("position_fraction", "speed_fraction", "torque_fraction"):
            if not 0 < getattr(self, k) <= 1:
                raise InputError(f"{k} must be in (0, 1], got {getattr(self, k)}")


@dataclass(frozen=True, eq=False)
class Excitation:
    """A Fourier excitation: ``q(t) = centre + sum_l (A_l sin(l w t) - B_l cos(l w t)) / (l w)``.

    Attributes
    ----------
    centre : (dof,) array, rad
    a, b : (L, dof) arrays, rad/s
        Scaled coefficients.
    omega : float, rad/s
        Fundamental angular frequency.
    """

    centre: np.ndarray
    a: np.ndarray
    b: np.ndarray
    omega: float

    def evaluate(self, t) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(q, qd, qdd)`` at times ``t`` (N,): each ``(N, dof)``, rad, rad/s, rad/s^2."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        lw = self.omega * np.arange(1, self.a.shape[0] + 1)
        ph = t[:, None] * lw[None, :]
        s, c = np.sin(ph), np.cos(ph)
        q = self.centre + (s / lw) @ self.a - (c / lw) @ self.b
        qd = c @ self.a + s @ self.b
        qdd = (-s * lw) @ self.a + (c * lw) @ self.b
        return q, qd, qdd


def fourier_excitation(robot: Robot, settings: ExcitationSettings = ExcitationSettings()) -> Excitation:
    """A random Fourier excitation inside the robot's position, speed and torque limits.

    Parameters
    ----------
    robot : Robot
        The nominal model (its limits and inverse dynamics set the scale).
    settings : ExcitationSettings

    Returns
    -------
    Excitation
    """
    rng = np.random.default_rng(settings.seed)
    L, n = int(settings.harmonics), robot.dof
    omega = 2 * np.pi / settings.period
    lim = robot.limits
    centre = 0.5 * (lim.q_min + lim.q_max)
    half = 0.5 * (lim.q_max - lim.q_min) * settings.position_fraction
    a = rng.normal(size=(L, n))
    b = rng.normal(size=(L, n))
    exc = Excitation(centre, a, b, omega)
    t = np.linspace(0.0, settings.period, 2000, endpoint=False)
    q, qd, _ = exc.evaluate(t)
    dev = np.max(np.abs(q - centre), axis=0)
    scale = np.minimum(half / dev, settings.speed_fraction * lim.qd_max / np.max(np.abs(qd), axis=0))
    for _ in range(60):
        exc = Excitation(centre, a * scale, b * scale, omega)
        q, qd, qdd = exc.evaluate(t)
        tau = robot.inverse_dynamics(q, qd, qdd)
        lo, hi = robot.torque_limits(qd)
        if np.all(tau <= settings.torque_fraction * hi) and np.all(tau >= settings.torque_fraction * lo):
            break
        scale = scale * 0.9
    else:  # pragma: no cover - only a robot too weak to hold itself against gravity gets here
        raise InputError(f"no excitation of robot {robot.name!r} stays inside {settings.torque_fraction:.0%} of its torque limits")
    return exc


@dataclass(frozen=True)
class LogSettings:
    """How :func:`simulate_log` records.

    Attributes
    ----------
    duration : float, s
    rate : float, Hz
        Control and logging rate.
    encoder_resolution : float, rad
        Encoder step (default 2 pi / 2^17, a 17-bit encoder).
    torque_noise : float or None, N m
        Torque noise standard deviation; default 0.1 % of the largest torque limit.
    velocity_noise : float, rad/s
        Noise of the velocity the controller sees (and the log records).
    velocities : bool
        Write ``dq`` columns.
    seed : int
        Seeds both the excitation and the sensor noise.
    excitation : ExcitationSettings or None
        Default: ``ExcitationSettings(seed=seed)``.
    """

    duration: float = 8.0
    rate: float = 1000.0
    encoder_resolution: float = 2 * np.pi / 2**17
    torque_noise: float | None = None
    velocity_noise: float = 5e-4
    velocities: bool = True
    seed: int = 0
    excitation: ExcitationSettings | None = None

    def __post_init__(self):
        if not (self.duration > 0 and self.rate > 0):
            raise InputError(f"duration and rate must be > 0, got {self.duration} s, {self.rate} Hz")


def plant_with(robot: Robot, hidden: dict) -> Robot:
    """``robot`` with the hidden effects ``{name: {param: value}}`` added (or changed)."""
    plant = robot
    for name, params in hidden.items():
        plant = plant.with_effect(name, **params)
    return plant


def simulate_log(robot: Robot, hidden: dict | None = None, settings: LogSettings = LogSettings()) -> MeasurementLog:
    """A measurement log from the plant ``robot + hidden`` tracked by a controller using ``robot``.

    Parameters
    ----------
    robot : Robot
        The nominal model (the controller's model).
    hidden : dict, optional
        ``{effect name: {parameter: value}}`` present in the plant only, e.g.
        ``{"coulomb_friction": {"coefficient": [2.0, 1.0]}}``.
    settings : LogSettings

    Returns
    -------
    MeasurementLog
        ``t, q`` (quantised), ``tau`` (reported drive torque, with noise) and, with
        ``settings.velocities``, ``qd``; metadata records the robot, rate and ``torque_hold: zoh``.
    """
    from ..simulate import Reference, SensorModel, SimulationSettings, simulate

    hidden = dict(hidden or {})
    plant = plant_with(robot, hidden)
    dt = 1.0 / settings.rate
    exc = fourier_excitation(robot, settings.excitation or ExcitationSettings(seed=settings.seed))
    t = np.arange(int(round(settings.duration / dt)) + 1) * dt
    q, qd, qdd = exc.evaluate(t)
    noise = settings.torque_noise if settings.torque_noise is not None else 1e-3 * float(np.max(robot.limits.torque.magnitude))
    sensors = SensorModel(
        encoder_resolution=settings.encoder_resolution,
        velocity_noise=settings.velocity_noise,
        torque_noise=noise,
        seed=settings.seed + 1,
    )
    sim = simulate(plant, Reference.from_joint(t, q, qd, qdd), controller=robot, settings=SimulationSettings(dt=dt), sensors=sensors)
    if np.any(sim.saturated):
        logger.warning("the drives saturated on %d samples; the log still records what they reported", int(np.sum(np.any(sim.saturated, axis=1))))
    meta = {
        "robot": robot.name,
        "units": "SI",
        "source": "deformopt.validation.simulate_log",
        "rate": f"{settings.rate:g}",
        "torque_hold": TorqueHold.ZOH.value,
        "hidden": "; ".join(f"{k}({', '.join(f'{p}={v}' for p, v in ps.items())})" for k, ps in hidden.items()) or "none",
    }
    return MeasurementLog(t=sim.t, q=sim.q, tau=sim.tau, qd=sim.qd if settings.velocities else None, metadata=meta)
