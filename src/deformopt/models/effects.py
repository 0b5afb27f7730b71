"""Physical effects: the terms whose sum is a robot's dynamic model.

A model is ``tau = M(q) qdd + C(q, qd) qd + G(q) + F(qd)`` (method.md §1).  Each term that a
robot description lists under ``[effects]`` is one frozen :class:`Effect` with its parameters per
joint.  An effect contributes in one (or more) of these ways:

* to the mass matrix ``M(q)`` and potential energy ``V(q)`` (armature, payload); Coriolis and
  gravity terms then follow from ``M`` and ``V`` (Christoffel symbols, ``dV/dq``);
* a joint-space friction torque ``F(qd)`` (viscous, Coulomb, Stribeck);
* a change of the joint angle the dynamics see (``joint_offset``: true angle = measured + offset);
* a change of the relation between commanded and applied torque (``torque_gain``:
  applied = gain * commanded);
* a time shift that exists only in time-domain simulation (``actuator_delay``).

Each effect class also declares its part in the torque-feasibility proof
(:mod:`deformopt.feasibility`) as :attr:`Effect.bound`, a :class:`BoundPart` with a
:class:`BoundRole`: a friction bound ``|F_i| <= v_i |qd_i| + k_i`` (naming the parameters that
bound ``v`` and ``k``), a change to the rigid body (it enters ``M``, ``V`` or the angle the
dynamics see, so the robot constants, computed from the model's own functions, cover it), a
torque gain (the bound is divided by it), or not covered.  The checker refuses a model with an
effect that declares no part or one the proof does not cover (:func:`bound_part`).  A new effect
is one class here, with its ``bound``.

Effects that are linear in (some of) their parameters list them in ``linear_params``; the robot
then exposes their regressor ``Y(q, qd, qdd)`` with ``tau_effect = Y @ theta`` (identification).

Coulomb friction uses ``sign(qd)`` wherever deformopt evaluates the model numerically
(simulation, inverse dynamics, regression).  Optimisers need derivatives; for them the model is
built with ``smooth=True`` and ``sign(qd)`` becomes ``tanh(qd / COULOMB_SMOOTHING)`` with
``COULOMB_SMOOTHING = 0.01 rad/s`` (below 1 % error for ``|qd| > 0.03 rad/s``).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass
from typing import ClassVar

import casadi as ca
import numpy as np

__all__ = [
    "COULOMB_SMOOTHING",
    "EFFECTS",
    "ActuatorDelay",
    "Armature",
    "BoundPart",
    "BoundRole",
    "CoulombFriction",
    "Effect",
    "JointOffset",
    "Payload",
    "StribeckFriction",
    "TorqueGain",
    "ViscousFriction",
    "bound_part",
    "make_effect",
]

COULOMB_SMOOTHING = 0.01  # rad/s, width of the tanh that replaces sign(qd) for optimisers


def _sign(qd, smooth: bool):
    return ca.tanh(qd / COULOMB_SMOOTHING) if smooth else ca.sign(qd)


class BoundRole(enum.Enum):
    """How an effect enters the torque bound of the feasibility check."""

    #: ``|F_i(qd)| <= v_i |qd_i| + k_i`` with ``v``, ``k`` from the parameters the part names.
    FRICTION = "a friction bound"
    #: Enters ``M(q)``, ``V(q)`` or the joint angle the dynamics see: the robot constants are
    #: computed from the model's functions, which include it.
    RIGID_BODY = "a change to the rigid body"
    #: Applied torque = ``gain`` * commanded: the bound is divided by it.
    GAIN = "a torque gain"
    #: No term of the proof accounts for it: a checked model must not have it.
    NOT_COVERED = "not covered by the proof"


@dataclass(frozen=True)
class BoundPart:
    """An effect class's declared part in the torque bound.

    Attributes
    ----------
    role : BoundRole
    viscous, coulomb : str or None
        ``FRICTION`` only: the per-joint parameter that bounds the viscous slope ``v_i``
        (N m s/rad) and the one that bounds the speed-independent part ``k_i`` (N m); the
        effect's friction must satisfy ``|F_i| <= v_i |qd_i| + k_i`` for every ``qd``.
    gain : str or None
        ``GAIN`` only: the per-joint parameter that multiplies the commanded torque.
    why : str
        ``NOT_COVERED`` only: what the proof would need (for the refusal's message).
    """

    role: BoundRole
    viscous: str | None = None
    coulomb: str | None = None
    gain: str | None = None
    why: str = ""


def bound_part(effect: "Effect") -> BoundPart:
    """The declared part of ``effect`` in the torque bound, checked.

    Raises
    ------
    deformopt.errors.InputError
        The effect's class declares no :class:`BoundPart`, or one whose role the proof does
        not cover, or a friction / gain part without its parameters.
    """
    from ..errors import InputError

    part = getattr(type(effect), "bound", None)
    name = effect.name or type(effect).__name__
    if not isinstance(part, BoundPart):
        raise InputError(
            f"effect {name!r} declares no part in the torque bound (class attribute `bound`, a BoundPart); "
            "the feasibility check cannot tell whether its proof covers it: declare its role in deformopt.models.effects"
        )
    if part.role is BoundRole.NOT_COVERED:
        raise InputError(
            f"effect {name!r} is not covered by the torque-feasibility proof ({part.why}); check with a model without it "
            f"(robot.without_effect({name!r})) only if the real loop does not have it, or bound it as a disturbance"
        )
    if (part.role is BoundRole.FRICTION and not (part.viscous or part.coulomb)) or (part.role is BoundRole.GAIN and not part.gain):
        raise InputError(f"effect {name!r} declares role {part.role.name} without the parameters that bound it")
    return part


@dataclass(frozen=True, eq=False)
class Effect:
    """Base class: an effect with named parameters.

    Subclasses declare ``name`` (the vocabulary word used in robot descriptions), ``params``
    (parameter name -> ``"joint"`` for one value per joint, ``"scalar"``, or ``"plane"`` for a
    2-vector in the tool frame), ``units``, ``defaults``, ``nonnegative`` / ``positive`` (which
    parameters must be >= 0 / > 0), ``linear_params``, and ``bound``: their part in the
    torque-feasibility proof (:class:`BoundPart`; none declared: a checked model is refused).
    """

    bound: ClassVar["BoundPart | None"] = None

    name: ClassVar[str] = ""
    params: ClassVar[dict] = {}
    units: ClassVar[dict] = {}
    defaults: ClassVar[dict] = {}
    nonnegative: ClassVar[tuple] = ()
    positive: ClassVar[tuple] = ()
    linear_params: ClassVar[tuple] = ()
    doc: ClassVar[str] = ""

    # ---- contributions; ``p`` maps parameter names to numbers or casadi symbols -----------------
    def mass(self, p, q, kin):
        """Contribution to ``M(q)`` (dof x dof casadi expression) or ``None``."""
        return None

    def potential(self, p, q, kin, gravity):
        """Contribution to the potential energy ``V(q)`` (scalar) or ``None``."""
        return None

    def friction(self, p, qd, smooth: bool):
        """Joint friction torque ``F(qd)`` (dof,) or ``None``."""
        return None

    # ---- parameter handling --------------------------------------------------------------------
    def values(self) -> dict:
        """Parameter name -> numpy array (or float)."""
        return {k: getattr(self, k) for k in self.params}

    def to_dict(self) -> dict:
        out = {}
        for k, v in self.values().items():
            out[k] = float(v) if np.ndim(v) == 0 else [float(x) for x in np.ravel(v)]
        return out

    def symbolic(self, dof: int) -> tuple[dict, ca.SX]:
        """Parameters as casadi symbols; returns the mapping and the stacked linear ones."""
        p, lin = {}, []
        for k, kind in self.params.items():
            size = {"joint": dof, "scalar": 1, "plane": 2}[kind]
            sym = ca.SX.sym(f"{self.name}_{k}", size)
            p[k] = sym if kind != "scalar" else sym[0]
            if k in self.linear_params:
                lin.append(sym)
        return p, (ca.vertcat(*lin) if lin else ca.SX(0, 1))

    def linear_values(self) -> np.ndarray:
        """The stacked linear parameters ``theta`` with ``tau_effect = Y @ theta``."""
        return np.concatenate([np.ravel(getattr(self, k)) for k in self.linear_params]) if self.linear_params else np.zeros(0)

    def theta_names(self) -> list[str]:
        names = []
        for k in self.linear_params:
            n = np.size(getattr(self, k))
            names += [f"{k}[{i + 1}]" for i in range(n)] if n > 1 else [k]
        return names


@dataclass(frozen=True, eq=False)
class Armature(Effect):
    """Rotor (armature) inertia reflected to each joint, added to the diagonal of ``M``."""

    inertia: np.ndarray
    bound: ClassVar[BoundPart] = BoundPart(BoundRole.RIGID_BODY)
    name: ClassVar[str] = "armature"
    params: ClassVar[dict] = {"inertia": "joint"}
    units: ClassVar[dict] = {"inertia": "kg m^2"}
    nonnegative: ClassVar[tuple] = ("inertia",)
    linear_params: ClassVar[tuple] = ("inertia",)

    def mass(self, p, q, kin):
        return ca.diag(p["inertia"])


@dataclass(frozen=True, eq=False)
class ViscousFriction(Effect):
    """Viscous friction ``F_i = coefficient_i * qd_i``."""

    coefficient: np.ndarray
    bound: ClassVar[BoundPart] = BoundPart(BoundRole.FRICTION, viscous="coefficient")
    name: ClassVar[str] = "viscous_friction"
    params: ClassVar[dict] = {"coefficient": "joint"}
    units: ClassVar[dict] = {"coefficient": "N m s/rad"}
    nonnegative: ClassVar[tuple] = ("coefficient",)
    linear_params: ClassVar[tuple] = ("coefficient",)

    def friction(self, p, qd, smooth):
        return p["coefficient"] * qd


@dataclass(frozen=True, eq=False)
class CoulombFriction(Effect):
    """Coulomb friction ``F_i = coefficient_i * sign(qd_i)`` (tanh-smoothed for optimisers)."""

    coefficient: np.ndarray
    bound: ClassVar[BoundPart] = BoundPart(BoundRole.FRICTION, coulomb="coefficient")
    name: ClassVar[str] = "coulomb_friction"
    params: ClassVar[dict] = {"coefficient": "joint"}
    units: ClassVar[dict] = {"coefficient": "N m"}
    nonnegative: ClassVar[tuple] = ("coefficient",)
    linear_params: ClassVar[tuple] = ("coefficient",)

    def friction(self, p, qd, smooth):
        return p["coefficient"] * _sign(qd, smooth)


@dataclass(frozen=True, eq=False)
class StribeckFriction(Effect):
    """Stribeck friction: the extra breakaway torque at low speed,

    ``F_i = amplitude_i * exp(-(qd_i / velocity_i)^2) * sign(qd_i)``

    (static friction = Coulomb coefficient + amplitude).  Linear in ``amplitude`` for a fixed
    ``velocity``; ``velocity`` (the Stribeck speed) enters nonlinearly.
    """

    amplitude: np.ndarray
    velocity: np.ndarray
    bound: ClassVar[BoundPart] = BoundPart(BoundRole.FRICTION, coulomb="amplitude")  # |a exp(-(qd/vs)^2) sign| <= a
    name: ClassVar[str] = "stribeck_friction"
    params: ClassVar[dict] = {"amplitude": "joint", "velocity": "joint"}
    units: ClassVar[dict] = {"amplitude": "N m", "velocity": "rad/s"}
    nonnegative: ClassVar[tuple] = ("amplitude",)
    positive: ClassVar[tuple] = ("velocity",)
    linear_params: ClassVar[tuple] = ("amplitude",)

    def friction(self, p, qd, smooth):
        return p["amplitude"] * ca.exp(-((qd / p["velocity"]) ** 2)) * _sign(qd, smooth)


@dataclass(frozen=True, eq=False)
class Payload(Effect):
    """A point mass at the tool, at ``offset`` (m) in the last link's frame (x along the link).

    Adds ``m Jp^T Jp`` to ``M`` and ``-m g . p`` to the potential.  Linear in ``mass`` for a
    fixed offset.
    """

    mass_kg: np.ndarray
    offset: np.ndarray
    bound: ClassVar[BoundPart] = BoundPart(BoundRole.RIGID_BODY)
    name: ClassVar[str] = "payload"
    params: ClassVar[dict] = {"mass_kg": "scalar", "offset": "plane"}
    units: ClassVar[dict] = {"mass_kg": "kg", "offset": "m"}
    defaults: ClassVar[dict] = {"offset": [0.0, 0.0]}
    nonnegative: ClassVar[tuple] = ("mass_kg",)
    linear_params: ClassVar[tuple] = ("mass_kg",)

    def mass(self, p, q, kin):
        pos = kin.point(q, p["offset"])
        jp = ca.jacobian(pos, q)
        return p["mass_kg"] * (jp.T @ jp)

    def potential(self, p, q, kin, gravity):
        pos = kin.point(q, p["offset"])
        return -p["mass_kg"] * (gravity[0] * pos[0] + gravity[1] * pos[1])


@dataclass(frozen=True, eq=False)
class JointOffset(Effect):
    """Encoder offsets: the dynamics see ``q_true = q_measured + offset`` (rad)."""

    offset: np.ndarray
    bound: ClassVar[BoundPart] = BoundPart(BoundRole.RIGID_BODY)  # the model functions see q + offset
    name: ClassVar[str] = "joint_offset"
    params: ClassVar[dict] = {"offset": "joint"}
    units: ClassVar[dict] = {"offset": "rad"}


@dataclass(frozen=True, eq=False)
class TorqueGain(Effect):
    """Torque-constant error: applied torque = ``gain`` * commanded (or reported) torque."""

    gain: np.ndarray
    bound: ClassVar[BoundPart] = BoundPart(BoundRole.GAIN, gain="gain")
    name: ClassVar[str] = "torque_gain"
    params: ClassVar[dict] = {"gain": "joint"}
    units: ClassVar[dict] = {"gain": "1"}
    defaults: ClassVar[dict] = {}
    positive: ClassVar[tuple] = ("gain",)


@dataclass(frozen=True, eq=False)
class ActuatorDelay(Effect):
    """A transport delay between command and applied torque (s).

    It acts only in time-domain simulation (:mod:`deformopt.simulate`); the algebraic model
    ``tau(q, qd, qdd)`` does not change.
    """

    delay: np.ndarray
    bound: ClassVar[BoundPart] = BoundPart(
        BoundRole.NOT_COVERED, why="a delayed torque breaks the closed-loop error equation the tracking-error bounds solve"
    )
    name: ClassVar[str] = "actuator_delay"
    params: ClassVar[dict] = {"delay": "joint"}
    units: ClassVar[dict] = {"delay": "s"}
    nonnegative: ClassVar[tuple] = ("delay",)


EFFECTS: dict[str, type[Effect]] = {
    cls.name: cls
    for cls in (Armature, ViscousFriction, CoulombFriction, StribeckFriction, Payload, JointOffset, TorqueGain, ActuatorDelay)
}
"""The vocabulary of effects, by the name used in robot descriptions."""

# The TOML key of each parameter (``mass_kg`` is stored as ``mass`` to read naturally).
_TOML_KEY = {("payload", "mass_kg"): "mass"}


def toml_key(effect: str, param: str) -> str:
    return _TOML_KEY.get((effect, param), param)


def make_effect(name: str, dof: int, params: dict, *, where: str = "") -> Effect:
    """Build an effect from its name and parameters, validating every value.

    Parameters
    ----------
    name : str
        One of :data:`EFFECTS`.
    dof : int
        Number of joints; per-joint parameters need this length (a scalar is broadcast).
    params : dict
        Parameter name (the TOML key) -> value.
    where : str
        Prefix for error messages (the file and table).

    Raises
    ------
    RobotDescriptionError
        Unknown effect or parameter, wrong length, NaN, negative friction, ...
    """
    from ..errors import RobotDescriptionError

    where = where or f"effect {name!r}"
    if name not in EFFECTS:
        raise RobotDescriptionError(f"{where}: unknown effect {name!r}; known effects: {', '.join(sorted(EFFECTS))}")
    cls = EFFECTS[name]
    by_key = {toml_key(name, k): k for k in cls.params}
    unknown = set(params) - set(by_key)
    if unknown:
        raise RobotDescriptionError(
            f"{where}: unknown parameter(s) {sorted(unknown)} for effect {name!r}; expected {sorted(by_key)}"
        )
    values = {}
    for key, attr in by_key.items():
        kind = cls.params[attr]
        if key in params:
            raw = params[key]
        elif attr in cls.defaults:
            raw = cls.defaults[attr]
        else:
            raise RobotDescriptionError(f"{where}: missing parameter {key!r} ({cls.units.get(attr, '')})")
        try:
            arr = np.asarray(raw, dtype=float)
        except (TypeError, ValueError):
            raise RobotDescriptionError(f"{where}.{key}: must be numeric, got {raw!r}") from None
        if kind == "joint":
            if arr.ndim == 0:
                arr = np.full(dof, float(arr))
            if arr.shape != (dof,):
                raise RobotDescriptionError(f"{where}.{key}: needs {dof} values (one per joint), got {arr.size}")
        elif kind == "plane":
            if arr.shape != (2,):
                raise RobotDescriptionError(f"{where}.{key}: needs 2 values (x, y in the tool frame), got {arr.size}")
        elif arr.ndim != 0:
            raise RobotDescriptionError(f"{where}.{key}: must be a single number, got {arr.size} values")
        if not np.all(np.isfinite(arr)):
            raise RobotDescriptionError(f"{where}.{key}: must be finite, got {raw!r}")
        if attr in cls.nonnegative and np.any(arr < 0):
            raise RobotDescriptionError(f"{where}.{key}: must be >= 0 ({cls.units.get(attr, '')}), got {raw!r}")
        if attr in cls.positive and np.any(arr <= 0):
            raise RobotDescriptionError(f"{where}.{key}: must be > 0 ({cls.units.get(attr, '')}), got {raw!r}")
        arr.setflags(write=False)
        values[attr] = arr if arr.ndim else float(arr)
    return cls(**values)


def effect_dict(effect: Effect) -> dict:
    """Parameters of ``effect`` keyed as in a robot description."""
    return {toml_key(effect.name, k): v for k, v in effect.to_dict().items()}


def replace_params(effect: Effect, dof: int, **params) -> Effect:
    """A copy of ``effect`` with some parameters changed (validated)."""
    merged = effect_dict(effect)
    merged.update(params)
    return make_effect(effect.name, dof, merged)

