"""Minimum time along a fixed path on a grid of the path coordinate (deformopt.path)."""

from __future__ import annotations

import numpy as np
import pytest

import deformopt
from deformopt import collocation as co
from deformopt import path as P
from deformopt.errors import InfeasibleGoal, InputError
from deformopt.models import robot_from_dict
from deformopt.simulate import Reference, SimulationSettings, simulate

THESIS_TF = 3.683  # thesis §2.5.1, PMP shooting


def thesis_circle(k: int) -> np.ndarray:
    s = np.linspace(0, 2 * np.pi, k)
    return np.column_stack([0.55 - np.sqrt(0.125) * np.cos(s), 0.55 + np.sqrt(0.125) * np.sin(s)])


@pytest.fixture(scope="module")
def scara():
    return deformopt.load_robot("scara")


def box_scara(qd_max=(1.3, 1.3)):
    """The SCARA with its peak torque as a box limit and the given speed limits."""
    d = deformopt.load_robot("scara").to_dict()
    d["limits"]["torque"] = {"type": "box", "max": [309.42, 309.42]}
    d["limits"]["qd_max"] = list(qd_max)
    return robot_from_dict(d, source="scara with box torque limits")


@pytest.fixture(scope="module")
def circles(scara):
    """The thesis circle through 61 and through 1,000 waypoints, default grid (1,000 intervals)."""
    return {k: P.time_optimal(scara, thesis_circle(k)) for k in (61, 1000)}


def test_thesis_circle_time_does_not_depend_on_the_waypoint_count(circles):
    a, b = circles[61], circles[1000]
    assert a.ok and b.ok
    assert b.duration == pytest.approx(a.duration, rel=2e-3)
    assert b.duration == pytest.approx(THESIS_TF, rel=5e-3)
    # the speed-dependent limit caps the joint speeds below the 1.3 rad/s speed limit
    assert np.abs(b.trajectory.qd).max() < 1.2


def test_limits_hold_at_every_grid_point_and_on_dense_resampling(scara, circles):
    res = circles[1000]
    tol = P.PathSettings().limit_tol
    assert res.grid_check.ok(tol) and res.sample_check.ok(tol) and res.inner_check.ok(tol)
    ts = np.linspace(0, res.duration, 40001)  # ~10 kHz, not the controller samples
    m = res.evaluate(ts)
    lo, hi = scara.torque_limits(m.qd)
    peak = scara.limits.torque.magnitude
    excess = np.maximum(m.tau - hi, lo - m.tau) / peak
    assert excess.max() < 10 * tol
    assert excess.max() > -1e-3  # time-optimal: a limit is active
    # the controller samples are the motion itself, and the returned torque its inverse dynamics
    tr = res.trajectory
    assert np.diff(tr.t)[:-1] == pytest.approx(1e-3)
    np.testing.assert_allclose(tr.tau, scara.inverse_dynamics(tr.q, tr.qd, tr.qdd), atol=1e-9)
    np.testing.assert_allclose(tr.x, scara.forward_kinematics(tr.q), atol=1e-12)
    # on the thesis circle (the spline through 1,000 of its points), start and end at rest
    radius = np.linalg.norm(m.x - [0.55, 0.55], axis=1)
    assert np.abs(radius - np.sqrt(0.125)).max() < 1e-6
    assert np.abs(tr.xd[[0, -1]]).max() < 1e-9


def test_inactive_limits_change_nothing(scara):
    wp = thesis_circle(200)
    sett = P.PathSettings(grid=300)
    free = P.time_optimal(scara, wp, velocity_limits=False, settings=sett)
    speed = P.time_optimal(scara, wp, velocity_limits=True, settings=sett)
    accel = P.time_optimal(scara, wp, velocity_limits=True, qdd_max=[1e3, 1e3], settings=sett)
    assert free.ok and speed.ok and accel.ok
    assert np.abs(free.trajectory.qd).max() < 0.95 * scara.limits.qd_max.min()
    assert np.abs(free.trajectory.qdd).max() < 0.1 * 1e3
    assert speed.duration == pytest.approx(free.duration, rel=1e-7)
    assert accel.duration == pytest.approx(free.duration, rel=1e-7)
    # an active acceleration limit does change it, and holds
    amax = 0.5 * np.abs(free.trajectory.qdd).max()
    slow = P.time_optimal(scara, wp, qdd_max=[amax, amax], settings=sett)
    assert slow.ok and slow.duration > free.duration * 1.01
    assert np.abs(slow.evaluate(np.linspace(0, slow.duration, 20001)).qdd).max() <= amax * (1 + 1e-5)


def _joint1_line(q1_from=-0.5, q1_to=0.5, q2=1.5):
    return np.array([[q1_from, q2], [q1_to, q2]])


def test_straight_line_with_box_limits_is_bang_bang():
    """Joint 1 alone along a joint-space line (q2 fixed): tau1 = M11(q2) qdd1, so the
    minimum time under |tau1| <= 309.42 is full acceleration then full braking."""
    r = box_scara(qd_max=(50.0, 50.0))
    wp = _joint1_line()
    L = 1.0
    M11 = r.mass_matrix(wp[0])[0, 0]
    alpha = 309.42 / M11
    path = P.GeometricPath.through(wp, "joint")
    res = P.time_optimal(r, path, velocity_limits=False, settings=P.PathSettings(grid=200))
    assert res.ok
    assert res.duration == pytest.approx(2 * np.sqrt(L / alpha), rel=1e-6)
    np.testing.assert_allclose(res.sdd, np.where(np.arange(200) < 100, alpha, -alpha), rtol=1e-5)
    # with a speed limit at sqrt(alpha L / 2) (reached a quarter along): the trapezoid
    vmax = np.sqrt(alpha * L / 2)
    res = P.time_optimal(box_scara(qd_max=(vmax, 50.0)), path, settings=P.PathSettings(grid=200))
    assert res.ok and res.duration == pytest.approx(L / vmax + vmax / alpha, rel=1e-6)
    # from a path speed v0 into a stop: the switch at s* = (L - v0^2 / (2 alpha)) / 2 (a grid point)
    v0 = np.sqrt(alpha * L / 2)
    res = P.time_optimal(r, path, start_speed=v0, velocity_limits=False, settings=P.PathSettings(grid=200))
    v_peak = np.sqrt(v0**2 + 2 * alpha * (L - v0**2 / (2 * alpha)) / 2)
    assert res.ok and res.duration == pytest.approx((v_peak - v0) / alpha + v_peak / alpha, rel=1e-6)
    assert res.trajectory.qd[0, 0] == pytest.approx(v0)
    # and the same reversed in time: from rest into the end speed v0
    rev = P.time_optimal(r, path, end_speed=v0, velocity_limits=False, settings=P.PathSettings(grid=200))
    assert rev.ok and rev.duration == pytest.approx(res.duration, rel=1e-6)
    assert rev.trajectory.qd[-1, 0] == pytest.approx(v0)


def test_end_speeds_and_bad_input(scara):
    wp = np.array([[0.8, 0.3], [0.6, 0.6], [0.2, 0.9]])
    with pytest.raises(InputError, match="speed limits"):
        P.time_optimal(scara, wp, start_speed=50.0)
    with pytest.raises(InputError, match="coincide"):
        P.GeometricPath.through([[0.8, 0.3], [0.8, 0.3], [0.2, 0.9]])
    with pytest.raises(InputError, match="start_speed"):
        P.time_optimal(scara, wp, start_speed=-1.0)
    with pytest.raises(InputError, match="grid"):
        P.PathSettings(grid=1)
    # a path far too short to stop from the fastest allowed speed
    short = np.array([[0.8, 0.3], [0.8, 0.305]])
    bmax = P._rows(scara, *P.GeometricPath.through(short).joint(scara, np.array([0.0])), P._Limits(0.0, True, None)).bmax[0]
    with pytest.raises(InfeasibleGoal):
        co.min_time_along_path(scara, short, start_speed=0.999 * np.sqrt(bmax), N=50)


def test_result_runs_in_the_simulator_within_the_limits():
    """The planar arm (gravity, viscous friction, box limits) along a task path with a 10 %
    reserve: the closed loop tracks the plan, its command stays inside the limits."""
    r = deformopt.load_robot("planar3dof")
    wp = np.array([[0.0, 0.30, np.pi / 4], [0.1, 0.42, 0.7], [-0.23, 0.56, 0.64]])
    res = P.time_optimal(r, wp, torque_reserve=0.1, settings=P.PathSettings(grid=300))
    assert res.ok
    tr = res.trajectory
    lo, hi = r.torque_limits(tr.qd)
    assert np.max(np.maximum(tr.tau / (0.9 * hi), tr.tau / (0.9 * lo))) == pytest.approx(1.0, abs=1e-4)  # a limit is active
    log = simulate(r, Reference.from_joint(tr.t, tr.q, tr.qd, tr.qdd), settings=SimulationSettings(dt=1e-3))
    n = len(log.t) - 1  # the samples common to both (the plan also has its exact end time)
    np.testing.assert_allclose(log.t[:n], tr.t[:n], atol=1e-12)
    # Perfect model, no disturbance: the command is the plan's torque up to the feedback on a
    # small tracking error (largest at the torque switches), which the reserve absorbs.
    assert np.all(np.abs(log.tau_cmd[:n] - tr.tau[:n]).max(axis=0) < 0.1 * r.limits.torque.magnitude)
    assert np.all(np.abs(log.tau_cmd) <= r.limits.torque.magnitude) and not log.saturated.any()
    assert np.abs(log.error).max() < 1e-3
