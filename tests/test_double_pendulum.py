"""The shipped double pendulum (DFKI design C.1, model_2.0): the published model, its physics and
its library.

The published model is written out here in numpy from the repository's README formulas (the
repository's conventions: I1, I2 about the joint axes, rotor inertia Ir with gear ratio gr,
Coulomb friction cf atan(100 qd), ``tau = M qdd + C qd - G + F``), with the yml's numbers.
"""

from __future__ import annotations

import numpy as np
import pytest

import deformopt

# design_C.1_model_2.0.yml of the DFKI repository (../shared/realdata/double_pendulum/params/)
PUB = dict(
    m1=0.7586436245588385, m2=0.33693688400430855, l1=0.2, l2=0.3, r1=0.2, r2=0.4684380078598044,
    I1=0.042111626356002546, I2=0.0510352807011669, Ir=6.287203962819607e-05, gr=6.0, g=9.81,
    b1=0.003690870343196907, b2=0.0006450852127932183, cf1=0.17467189894350432, cf2=0.10999997753612206,
    tl=10.0,
)  # fmt: skip


def published(q, qd, qdd):
    """M (N, 2, 2), C qd, G (the published sign: tau = ... - G) and F (N, 2), and tau."""
    p = PUB
    m2, l1, r2, I2, Ir, gr, g = p["m2"], p["l1"], p["r2"], p["I2"], p["Ir"], p["gr"], p["g"]
    c2, s2 = np.cos(q[:, 1]), np.sin(q[:, 1])
    M11 = p["I1"] + I2 + m2 * l1**2 + 2 * m2 * l1 * r2 * c2 + (gr**2 + 1) * Ir
    M12 = I2 + m2 * l1 * r2 * c2 - gr * Ir
    M22 = np.full_like(c2, I2 + gr**2 * Ir)
    M = np.stack([np.stack([M11, M12], -1), np.stack([M12, M22], -1)], -2)
    h = m2 * l1 * r2 * s2
    Cqd = np.stack([-2 * h * qd[:, 0] * qd[:, 1] - h * qd[:, 1] ** 2, h * qd[:, 0] ** 2], 1)
    s1, s12 = np.sin(q[:, 0]), np.sin(q[:, 0] + q[:, 1])
    G = np.stack([-g * p["m1"] * p["r1"] * s1 - g * m2 * (l1 * s1 + r2 * s12), -g * m2 * r2 * s12], 1)
    F = np.stack([p["b1"] * qd[:, 0] + p["cf1"] * np.arctan(100 * qd[:, 0]), p["b2"] * qd[:, 1] + p["cf2"] * np.arctan(100 * qd[:, 1])], 1)
    tau = np.einsum("nij,nj->ni", M, qdd) + Cqd - G + F
    return M, Cqd, G, F, tau


@pytest.fixture(scope="module")
def dp():
    return deformopt.load_robot("double_pendulum")


def _states(rng, n, speed=20.0):
    q = rng.uniform(-np.pi, np.pi, (n, 2))
    # speeds on both sides of the 0.01 rad/s friction smoothing, and up to the 20 rad/s limit
    qd = rng.choice([-1, 1], (n, 2)) * 10.0 ** rng.uniform(-4, np.log10(speed), (n, 2))
    qdd = rng.uniform(-100, 100, (n, 2))
    return q, qd, qdd


def test_model_is_the_published_model(dp, rng):
    q, qd, qdd = _states(rng, 300)
    M, Cqd, G, F, tau = published(q, qd, qdd)
    np.testing.assert_allclose(dp.mass_matrix(q), M, rtol=0, atol=1e-14)
    np.testing.assert_allclose(dp.coriolis(q, qd), Cqd, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(dp.gravity_torque(q), -G, rtol=0, atol=1e-13)
    np.testing.assert_allclose(dp.friction(qd), F, rtol=0, atol=1e-14)
    np.testing.assert_allclose(dp.inverse_dynamics(q, qd, qdd), tau, rtol=1e-12, atol=1e-12)
    # the optimisers' (smooth) model is the same law: the published friction is already smooth
    f_smooth = np.asarray(dp.smooth_functions.F(qd.T), dtype=float).T
    np.testing.assert_allclose(f_smooth, F, rtol=0, atol=1e-14)


def test_published_conventions_hang_down_and_limits(dp):
    # q = 0 hangs straight down: no gravity torque, and the tool is l1 + l2 along gravity (+x)
    np.testing.assert_allclose(dp.gravity_torque(np.zeros(2)), 0.0, atol=1e-15)
    np.testing.assert_allclose(dp.forward_kinematics(np.zeros(2)), [0.5, 0.0], atol=1e-15)
    # raising link 1 by +q1 needs a positive torque against gravity (the published sign)
    assert dp.gravity_torque(np.array([0.5, 0.0]))[0] > 0
    np.testing.assert_array_equal(dp.limits.torque.max, [PUB["tl"], PUB["tl"]])
    # the Coulomb level at speed is the published cf pi / 2
    np.testing.assert_allclose(dp.friction(np.array([1e6, -1e6])), [PUB["cf1"] * np.pi / 2 + PUB["b1"] * 1e6, -(PUB["cf2"] * np.pi / 2 + PUB["b2"] * 1e6)], rtol=1e-9)


def test_inverse_and_forward_dynamics_round_trip(dp, rng):
    q, qd, qdd = _states(rng, 200)
    tau = dp.inverse_dynamics(q, qd, qdd)
    np.testing.assert_allclose(dp.forward_dynamics(q, qd, tau), qdd, rtol=1e-9, atol=1e-9)


def _rk4(robot, q, qd, dt, steps):
    """Free motion (zero commanded torque); returns the states (steps + 1, 4)."""
    f = lambda s: np.concatenate([s[2:], robot.forward_dynamics(s[:2], s[2:], np.zeros(2))])  # noqa: E731
    s = np.concatenate([q, qd])
    out = [s]
    for _ in range(steps):
        k1 = f(s)
        k2 = f(s + 0.5 * dt * k1)
        k3 = f(s + 0.5 * dt * k2)
        k4 = f(s + dt * k3)
        s = s + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        out.append(s)
    return np.array(out)


def test_energy_is_conserved_without_friction_and_dissipated_with_it(dp):
    frictionless = dp.without_effect("viscous_friction").without_effect("coulomb_friction")
    q0, qd0, dt, steps = np.array([1.2, -0.7]), np.array([0.5, 2.0]), 1e-3, 400
    s = _rk4(frictionless, q0, qd0, dt, steps)
    e = frictionless.energy(s[:, :2], s[:, 2:])
    assert np.ptp(e) < 1e-8 * (1 + abs(e[0]))  # RK4 at 1 ms: conserved to integration error
    # with friction: the energy lost equals the work of the friction torque, int qd . F dt
    s = _rk4(dp, q0, qd0, dt, steps)
    e = dp.energy(s[:, :2], s[:, 2:])
    power = np.einsum("ni,ni->n", s[:, 2:], dp.friction(s[:, 2:]))
    work = np.sum(0.5 * (power[1:] + power[:-1])) * dt
    assert work > 1e-3  # friction did dissipate measurably
    np.testing.assert_allclose(e[0] - e[-1], work, rtol=1e-5)


def test_joint_axis_inertias_make_m_positive_definite_despite_negative_com_inertia(dp, rng):
    rb = dp.rigid_body
    assert rb.inertia_about == "joint" and rb.com_inertia[1] < 0  # identified, not a physical link
    q = np.column_stack([rng.uniform(-3, 3, 500), rng.uniform(-np.pi, np.pi, 500)])
    assert np.linalg.eigvalsh(dp.mass_matrix(q)).min() > 0


def test_retarget_accepts_a_slow_goal_and_the_closed_loop_stays_inside_the_bounds():
    rt = deformopt.Retargeter("double_pendulum")
    assert rt.robot.fingerprint() == rt.library.robot_fingerprint
    # from the home pose hanging below the base to a pose raised to the side, at rest
    res = rt(start=rt.robot.home, goal=[0.30, 0.20])
    assert res.accepted, res.reason
    np.testing.assert_allclose(res.x[0], rt.robot.home, atol=1e-9)
    np.testing.assert_allclose(res.x[-1], [0.30, 0.20], atol=1e-9)
    np.testing.assert_allclose(res.qd[[0, -1]], 0.0, atol=1e-9)
    assert np.all(res.q >= rt.robot.limits.q_min - 0.02) and np.all(res.q <= rt.robot.limits.q_max + 0.02)
    # the commanded torque under a disturbance at the assumed bound stays below the proven bound
    log = res.simulate()
    bound = res.torque_bound_at(log.t)
    assert np.all(np.abs(log.tau_cmd) <= bound), "a simulated torque exceeded its proven bound"
    assert np.all(bound <= rt.robot.limits.torque.max + 1e-9)
