"""Every effect declares its part in the torque bound; the checker refuses what the proof does
not cover, and the friction bound it uses is what the effects declare."""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import numpy as np
import pytest

import deformopt
from deformopt import feasibility as F
from deformopt.feasibility import constants
from deformopt.errors import InputError
from deformopt.models import effects as E


@pytest.mark.parametrize("name", sorted(E.EFFECTS))
def test_every_registered_effect_declares_a_sound_part(name, rng):
    """Each registered effect has a role; a friction part's declared (v, k) bounds the effect's
    own friction torque at random speeds; the others add no friction."""
    cls = E.EFFECTS[name]
    assert isinstance(cls.bound, E.BoundPart), f"{name} declares no part in the torque bound"
    robot = deformopt.load_robot("planar3dof")
    n = robot.dof
    # Parameters in range (positive where they must be): the declared defaults, else random.
    size = {"joint": n, "plane": 2}
    draw = {k: float(rng.uniform(0.2, 2.0)) if kind == "scalar" else rng.uniform(0.2, 2.0, size[kind]).tolist() for k, kind in cls.params.items()}
    params = {E.toml_key(name, k): cls.defaults.get(k, draw[k]) for k in cls.params}
    effect = E.make_effect(name, n, params)
    if cls.bound.role is E.BoundRole.NOT_COVERED:
        with pytest.raises(InputError, match="not covered"):
            E.bound_part(effect)
        return
    part = E.bound_part(effect)
    import casadi as ca

    qd = ca.SX.sym("qd", n)
    p = effect.values()
    f = effect.friction(p, qd, False)
    fric = ca.Function("f", [qd], [ca.DM.zeros(n) if f is None else f])
    speeds = rng.uniform(-20, 20, (200, n))
    speeds[:20] = rng.uniform(-1e-3, 1e-3, (20, n))
    torque = np.abs(np.asarray(fric(speeds.T)).T)
    if part.role is E.BoundRole.FRICTION:
        v = np.asarray(p[part.viscous], float) if part.viscous else 0.0
        k = np.asarray(p[part.coulomb], float) if part.coulomb else 0.0
        assert np.all(torque <= v * np.abs(speeds) + k + 1e-12)
        assert np.any(torque > 0)
    else:
        assert np.all(torque == 0), f"{name} has friction but declares {part.role}"


def test_a_model_with_an_uncovered_effect_is_refused():
    robot = deformopt.load_robot("scara")
    constants = deformopt.Retargeter("scara").constants
    delayed = robot.with_effect("actuator_delay", delay=[0.002, 0.002])
    with pytest.raises(InputError, match="actuator_delay.*not covered"):
        F.compute_constants(delayed)
    with pytest.raises(InputError, match="actuator_delay.*not covered"):
        F.FeasibilityChecker(delayed, constants, robot.gains.kp, robot.gains.kv, F.DisturbanceBound.from_robot(robot))


def test_an_effect_without_a_declared_part_is_refused(monkeypatch):
    """A new effect class that forgets its ``bound`` (here: a friction-like one) is refused,
    not silently left out of the bound."""

    @dataclasses.dataclass(frozen=True, eq=False)
    class Hysteresis(E.Effect):
        width: np.ndarray
        name: ClassVar[str] = "hysteresis_friction"
        params: ClassVar[dict] = {"width": "joint"}

        def friction(self, p, qd, smooth):
            return p["width"] * E._sign(qd, smooth)

    monkeypatch.setitem(E.EFFECTS, Hysteresis.name, Hysteresis)
    robot = deformopt.load_robot("scara").with_effect("hysteresis_friction", width=[0.5, 0.5])
    with pytest.raises(InputError, match="hysteresis_friction.*declares no part"):
        F.compute_constants(robot)


def test_the_friction_bound_adds_the_declared_parts():
    robot = deformopt.load_robot("scara")
    base = constants._friction_params(robot)
    more = robot.with_effect("viscous_friction", coefficient=[0.3, 0.1]) if not robot.has_effect("viscous_friction") else robot
    more = more.with_effect("stribeck_friction", amplitude=[0.2, 0.4], velocity=[0.1, 0.1]).with_effect("torque_gain", gain=[0.9, 1.1])
    v, k, gain = constants._friction_params(more)
    vv = np.asarray(more.effect("viscous_friction").coefficient)
    kk = np.asarray(more.effect("coulomb_friction").coefficient) if more.has_effect("coulomb_friction") else 0.0
    np.testing.assert_allclose(v, vv)
    np.testing.assert_allclose(k, kk + np.array([0.2, 0.4]))
    np.testing.assert_allclose(gain, [0.9, 1.1])
    assert base[0].shape == (2,)
