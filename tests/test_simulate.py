"""The plant simulator: energy conservation, closed-loop tracking and its analytic bounds."""

from __future__ import annotations

import numpy as np
import pytest

from deformopt.errors import InputError
from deformopt.simulate import Disturbance, Reference, SensorModel, SimulationSettings, simulate, simulate_open_loop

from conftest import random_configurations


def _rest_to_rest(robot, rng, T=1.5, n=151):
    """A quintic rest-to-rest joint motion between two random admissible configurations."""
    qa, qb = random_configurations(robot, rng, 2, margin=0.4)
    qb = qa + 0.15 * (qb - qa)  # slow enough for the SCARA's speed-dependent limits
    t = np.linspace(0, T, n)
    s = t / T
    b, bd, bdd = 10 * s**3 - 15 * s**4 + 6 * s**5, (30 * s**2 - 60 * s**3 + 30 * s**4) / T, (60 * s - 180 * s**2 + 120 * s**3) / T**2
    d = qb - qa
    return Reference.from_joint(t, qa + np.outer(b, d), np.outer(bd, d), np.outer(bdd, d))


def _frictionless(robot):
    for name in ("viscous_friction", "coulomb_friction", "stribeck_friction"):
        if robot.has_effect(name):
            robot = robot.without_effect(name)
    return robot


def test_energy_is_conserved_without_friction(robot, rng):
    plant = _frictionless(robot)
    q0 = random_configurations(robot, rng, 1)[0]
    qd0 = rng.normal(0, 0.8, robot.dof)
    t, q, qd = simulate_open_loop(plant, 2.0, q0, qd0, dt=1e-3)
    E = plant.energy(q, qd)
    # RK4 at 1 kHz: the energy drift stays below 1e-7 of the energy scale over 2 s.
    scale = max(abs(E[0]), plant.energy(q0, qd0) - plant.energy(q0, np.zeros(robot.dof)))
    assert np.max(np.abs(E - E[0])) < 1e-7 * scale


def test_viscous_friction_never_increases_energy(robot, rng):
    plant = _frictionless(robot).with_effect("viscous_friction", coefficient=0.5)
    q0 = random_configurations(robot, rng, 1)[0]
    t, q, qd = simulate_open_loop(plant, 2.0, q0, rng.normal(0, 0.8, robot.dof), dt=1e-3)
    dE = np.diff(plant.energy(q, qd))
    assert np.all(dE <= 1e-9)
    assert plant.energy(q[-1], qd[-1]) < plant.energy(q[0], qd[0]) - 1e-3


def test_perfect_model_tracking_error_is_sampling_level(robot, rng):
    ref = _rest_to_rest(robot, rng)
    e1 = np.abs(simulate(robot, ref, settings=SimulationSettings(dt=1e-3)).error).max()
    e2 = np.abs(simulate(robot, ref, settings=SimulationSettings(dt=5e-4)).error).max()
    assert e1 < 1e-4  # rad: far below any disturbance-induced error
    # The error comes from the zero-order-hold controller, O(dt): halving dt halves it.
    assert 1.6 < e1 / e2 < 2.4


@pytest.mark.parametrize("kind", ["constant", "random", "bang_bang"])
def test_bounded_disturbance_error_within_linf_bound(robot, rng, kind):
    """|e_i| <= delta_i / kp_i and |ed_i| <= 2 delta_i / (e omega_i) for critical damping (method.md §6)."""
    ref = _rest_to_rest(robot, rng)
    delta = 1.5 * robot.disturbance.linf
    kp = robot.gains.kp
    kv = 2 * np.sqrt(kp)
    omega = np.sqrt(kp)
    base = simulate(robot, ref, kp=kp, kv=kv)
    if kind == "constant":
        dist = Disturbance.bang_bang(delta)
    elif kind == "random":
        dist = Disturbance.bounded(delta, seed=3, hold=0.02)
    else:  # worst case for the velocity error at T = 0.9 s: one switch 1/omega before it
        dist = Disturbance.bang_bang(delta, switch_times=[0.9 - 1 / omega.mean()])
    log = simulate(robot, ref, kp=kp, kv=kv, disturbance=dist)
    assert np.all(np.abs(log.w) <= delta + 1e-15)
    assert not log.saturated.any()  # the linear error bound assumes unsaturated torque
    # Superposition: with a perfect model the error equation is linear, so the continuous-time
    # bound holds up to (a) the disturbance-free sampling error of the same run and (b) the
    # zero-order hold's effect on the disturbance response, first order in omega * dt.
    slack = np.abs(base.error).max(axis=0)
    slack_d = np.abs(base.error_rate).max(axis=0)
    zoh = 1 + omega * 1e-3
    e = np.abs(log.error).max(axis=0)
    ed = np.abs(log.error_rate).max(axis=0)
    assert np.all(e <= zoh * delta / kp + slack)
    assert np.all(ed <= zoh * 2 * delta / (np.e * omega) + slack_d)
    if kind == "constant":  # the bound is attained by a constant disturbance: it is tight
        assert np.all(e >= 0.9 * delta / kp)


def test_saturation_delay_gain_and_sensors(rng):
    import deformopt

    r = deformopt.load_robot("planar3dof")
    plant = r.with_effect("actuator_delay", delay=[0.003, 0.0, 0.0]).with_effect("torque_gain", gain=[0.9, 1.0, 1.1])
    ref = _rest_to_rest(r, rng)
    sens = SensorModel(encoder_resolution=1e-4, torque_noise=0.0)
    log = simulate(plant, ref, controller=r, sensors=sens)
    # delay: joint 1's applied torque is its commanded torque 3 steps earlier, times the gain
    np.testing.assert_allclose(log.tau_applied[3:, 0], 0.9 * log.tau[:-3, 0], atol=1e-12)
    np.testing.assert_allclose(log.tau_applied[:, 2], 1.1 * log.tau[:, 2], atol=1e-12)
    # encoder quantisation
    np.testing.assert_allclose(log.q / 1e-4, np.round(log.q / 1e-4), atol=1e-6)
    # saturation: a huge disturbance drives the command past the limits; the drive never exceeds them
    log = simulate(r, ref, disturbance=Disturbance.bang_bang(np.full(3, 400.0)))
    lo, hi = r.torque_limits(log.qd_true)
    assert log.saturated.any()
    assert np.all(log.tau <= hi + 1e-12) and np.all(log.tau >= lo - 1e-12)


def test_energy_disturbance_has_the_requested_l2_norm(rng):
    import deformopt

    r = deformopt.load_robot("scara")
    log = simulate(r, _rest_to_rest(r, rng), disturbance=Disturbance.energy(0.7, duration=0.8))
    assert np.sqrt(np.sum(log.w**2) * 1e-3) == pytest.approx(0.7, rel=1e-9)


def test_function_disturbance_matches_scheduled(robot, rng):
    ref = _rest_to_rest(robot, rng)
    delta = np.full(robot.dof, 1.5)
    a = simulate(robot, ref, disturbance=Disturbance.bang_bang(delta))
    b = simulate(robot, ref, disturbance=Disturbance.function(lambda t, q, qd: delta))
    np.testing.assert_allclose(a.q_true, b.q_true, atol=1e-12)


def test_bad_inputs(robot, rng):
    ref = _rest_to_rest(robot, rng)
    with pytest.raises(InputError, match="positive"):
        simulate(robot, ref, kp=-np.ones(robot.dof))
    with pytest.raises(InputError, match=">= 0"):
        Disturbance.bounded(-np.ones(robot.dof))
    with pytest.raises(InputError, match="NaN"):
        Disturbance.bounded([np.nan] * robot.dof)
    with pytest.raises(InputError, match="increasing"):
        Reference.from_joint([0, 1, 1], np.zeros((3, robot.dof)), np.zeros((3, robot.dof)), np.zeros((3, robot.dof)))
    with pytest.raises(InputError, match="dt"):
        SimulationSettings(dt=0)
    with pytest.raises(InputError, match="one value per joint|values"):
        simulate(robot, ref, disturbance=Disturbance.bounded(np.ones(robot.dof + 1)))


def test_held_disturbance_acts_per_period(robot, rng):
    """``Disturbance.held`` applies one value per period from t0, zero outside."""
    values = rng.uniform(-1, 1, (7, robot.dof))
    dist = Disturbance.held(0.2, 0.01, values)
    log = simulate(robot, _rest_to_rest(robot, rng, T=0.5), disturbance=dist)
    for j in range(7):
        inside = (log.t >= 0.2 + 0.01 * j + 1e-9) & (log.t < 0.2 + 0.01 * (j + 1) - 1e-9)
        assert np.all(log.w[inside] == values[j])
    outside = (log.t < 0.2 - 1e-9) | (log.t >= 0.27 + 1e-9)
    assert np.all(log.w[outside] == 0.0)
    with pytest.raises(InputError):
        Disturbance.held(0.0, 0.0, values)


@pytest.fixture(scope="module")
def scara_result():
    from deformopt.retarget import Retargeter, RetargetSettings

    rt = Retargeter("scara", disturbance=2.0, settings=RetargetSettings(warm=False))
    res = rt([0.8, 0.3], [0.2, 0.85])
    assert res.accepted
    return res


def test_worst_case_beats_random_bang_bang_and_matches_its_linearisation(scara_result):
    """The worst case maximises the (linearised) commanded torque at its instant: no random
    held bang-bang disturbance of the same amplitude gets the torque there higher, and the
    closed loop agrees with the linear prediction (the error is small, the model smooth)."""
    from deformopt.simulate import linearised_worst_torque

    res = scara_result
    t_peak, joint, direction = res.closest_to_limit()
    k = int(round((t_peak - res.t[0]) * res.rate_hz))
    worst = res.simulate(disturbance=Disturbance.worst_case(res, t_peak, joint, direction)).tau_cmd[k, joint] * direction
    predicted = linearised_worst_torque(res, t_peak, joint, direction) * direction
    assert worst == pytest.approx(predicted, rel=2e-3)
    delta = np.asarray(res.disturbance.bound, float) * np.ones(res.robot.dof)
    rng = np.random.default_rng(7)
    for _ in range(4):
        signs = rng.choice([-1.0, 1.0], size=(k + 1, res.robot.dof))
        log = res.simulate(disturbance=Disturbance.held(float(res.t[0]), 1.0 / res.rate_hz, signs * delta))
        assert log.tau_cmd[k, joint] * direction < worst
    # And the proof holds at that instant: the torque stays below the report's bound.
    assert abs(worst) <= res.torque_bound_at([t_peak])[0, joint]
