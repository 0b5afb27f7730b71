"""Hermite–Simpson direct collocation: physics and numerics of deformopt.collocation."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

import deformopt
from deformopt import collocation as co
from deformopt.errors import InputError, SingularityError, UnreachableError

PAPER_START = np.array([0.0, 0.30, np.pi / 4])
PAPER_GOAL = np.array([0.18, 0.46, np.pi / 4])
PAPER_GOAL_VEL = np.array([-0.4, 0.4, 0.08])
SCARA_START = np.array([0.8, 0.3])
SCARA_GOAL = np.array([0.2, 0.9])

CASES = {
    "planar3dof": (PAPER_START, PAPER_GOAL, PAPER_GOAL_VEL),
    "scara": (SCARA_START, SCARA_GOAL, np.array([0.0, 0.2])),
}


@pytest.fixture(scope="module")
def robots():
    return {name: deformopt.load_robot(name) for name in CASES}


@pytest.fixture(scope="module")
def energy_results():
    """Minimum-energy paper example at N = 10, 20, 40 (self-convergence)."""
    r = deformopt.load_robot("planar3dof")
    return {N: co.solve(r, PAPER_START, PAPER_GOAL, goal_vel=PAPER_GOAL_VEL, duration=1.0, N=N) for N in (10, 20, 40)}


# ---- the double integrator: minimum time is bang-bang with t_f = 2 sqrt(D / a) ---------------
@pytest.mark.parametrize("distance,u_max", [(1.0, 1.0), (0.5, 2.0)])
def test_double_integrator_min_time_is_bang_bang(distance, u_max):
    sys = co.SecondOrderSystem.double_integrator(1, u_max=u_max)
    exact = 2.0 * np.sqrt(distance / u_max)
    errors = []
    for N in (20, 40):
        res = co.CollocationProblem(sys, N, cost="time").solve([0.0], [distance], duration=1.0)
        assert res.status is co.Status.CONVERGED
        errors.append(abs(res.duration - exact) / exact)
        u = res.tau[:, 0]
        # Full acceleration, then full braking: at most the two grid points around the switch
        # (piecewise-linear torques ramp over one interval) are off the limit.
        off = np.abs(np.abs(u) - u_max) > 1e-5 * u_max
        assert off.sum() <= 2
        assert np.all(u[: N // 2 - 1] > 0) and np.all(u[N // 2 + 2:] < 0)
        assert res.x[-1, 0] == pytest.approx(distance, abs=1e-9)
        assert abs(res.xd[-1, 0]) < 1e-9
    assert errors[1] < 0.01
    assert errors[1] <= errors[0] + 1e-12


def test_double_integrator_fixed_time_energy_is_the_cubic():
    """Minimum int u^2 from rest to rest in time T: u linear, u(0) = 6 D / T^2 (classical)."""
    sys = co.SecondOrderSystem.double_integrator(1, u_max=100.0)
    D, T = 1.0, 2.0
    res = co.CollocationProblem(sys, 16, cost="energy").solve([0.0], [D], duration=T)
    assert res.ok
    expected = 6 * D / T**2 * (1 - 2 * res.t / T)
    np.testing.assert_allclose(res.tau[:, 0], expected, atol=1e-6)
    assert res.cost == pytest.approx(12 * D**2 / T**3, rel=1e-6)


# ---- accuracy of the interpolant -------------------------------------------------------------
def test_offgrid_self_convergence(energy_results, robots):
    """Between grid points the interpolant satisfies the dynamics to the Hermite–Simpson order.

    Positions converge with order >= 3 (fourth order is typical) as N doubles; the dynamics
    defect of the cubic's second derivative off the grid (quarter points) falls like h^2.
    """
    r = robots["planar3dof"]
    ts = np.linspace(0, 1, 501)[1:-1]
    s = {N: res.sample(ts) for N, res in energy_results.items()}
    e1 = np.abs(s[10].x - s[20].x).max()
    e2 = np.abs(s[20].x - s[40].x).max()
    assert e1 / e2 > 8.0
    defect = {}
    for N, res in energy_results.items():
        tq = (np.arange(N) + 0.25) * res.duration / N
        smp = res.sample(tq)
        tau = r.smooth_functions.tau_task(smp.x.T, smp.xd.T, smp.xdd.T)
        defect[N] = np.abs(np.asarray(tau).T - smp.tau).max()
    assert defect[40] < defect[10] / 8.0


def test_costs_agree_across_N(energy_results):
    c = [energy_results[N].cost for N in (10, 20, 40)]
    assert abs(c[1] - c[2]) < abs(c[0] - c[2])
    assert abs(c[1] - c[2]) / c[2] < 1e-3


# ---- constraints -----------------------------------------------------------------------------
@pytest.mark.parametrize("name", list(CASES))
def test_min_time_torque_limits_hold_at_nodes_and_centres(robots, name):
    r = robots[name]
    start, goal, goal_vel = CASES[name]
    reserve = 0.2
    res = co.solve(r, start, goal, goal_vel=goal_vel, cost="time", duration=1.0, N=20,
                   constraints=co.Constraints(torque_reserve=reserve))
    assert res.ok
    tc = 0.5 * (res.t[:-1] + res.t[1:])
    centre = res.sample(tc)
    tol = 1e-6 * r.limits.torque.magnitude
    for tau, qd in ((res.tau, res.qd), (centre.tau, centre.qd)):
        lo, hi = r.torque_limits(qd)
        assert np.all(tau <= (1 - reserve) * hi + tol)
        assert np.all(tau >= (1 - reserve) * lo - tol)
    # Minimum time saturates some joint somewhere: the limits are active, not slack.
    lo, hi = r.torque_limits(res.qd)
    assert np.max(np.maximum(res.tau / hi, res.tau / lo)) > (1 - reserve) * (1 - 1e-4)
    assert np.all(np.abs(res.qd) <= r.limits.qd_max + 1e-6)
    assert np.all(np.abs(centre.qd) <= r.limits.qd_max + 1e-3)


@pytest.mark.parametrize("name", list(CASES))
def test_boundary_states_met_and_tau_is_inverse_dynamics(robots, name):
    r = robots[name]
    start, goal, goal_vel = CASES[name]
    start_vel = 0.5 * goal_vel[::-1]
    res = co.solve(r, start, goal, start_vel=start_vel, goal_vel=goal_vel, duration=2.0, N=16)
    assert res.ok
    np.testing.assert_allclose(res.x[0], start, atol=1e-8)
    np.testing.assert_allclose(res.x[-1], goal, atol=1e-8)
    np.testing.assert_allclose(res.xd[0], start_vel, atol=1e-8)
    np.testing.assert_allclose(res.xd[-1], goal_vel, atol=1e-8)
    assert res.t[0] == 0 and res.t[-1] == pytest.approx(2.0)
    tau = np.asarray(r.smooth_functions.tau(res.q.T, res.qd.T, res.qdd.T)).T
    np.testing.assert_allclose(res.tau, tau, atol=1e-7 * r.limits.torque.magnitude.max())
    x, xd, xdd = r.joint_to_task(res.q, res.qd, res.qdd)
    np.testing.assert_allclose(x, res.x, atol=1e-9)
    # The sample at the grid reproduces the grid values of the interpolant.
    s = res.sample(res.t)
    np.testing.assert_allclose(s.x, res.x, atol=1e-12)
    np.testing.assert_allclose(s.xd, res.xd, atol=1e-10)
    np.testing.assert_allclose(s.q, res.q, atol=1e-8)


def test_obstacle_and_workspace_box(robots):
    r = robots["planar3dof"]
    free = co.solve(r, PAPER_START, PAPER_GOAL, duration=1.0, N=16)
    mid = free.sample([0.5]).x[0, :2]
    disc = co.Disc(center=tuple(mid), radius=0.03)
    box_hi = (np.inf, 0.47, np.inf)
    cons = co.Constraints(obstacles=(disc,), workspace_upper=box_hi)
    res = co.solve(r, PAPER_START, PAPER_GOAL, duration=1.0, N=16, constraints=cons)
    assert res.ok
    ts = np.concatenate([res.t, 0.5 * (res.t[:-1] + res.t[1:])])
    pts = res.sample(ts).x
    assert np.all(np.linalg.norm(pts[:, :2] - mid, axis=1) >= 0.03 - 1e-6)
    assert np.all(pts[:, 1] <= 0.47 + 1e-6)
    assert res.cost > free.cost  # the detour costs energy


def test_energy_optimum_beats_other_costs_on_energy(robots):
    r = robots["planar3dof"]
    e = co.solve(r, PAPER_START, PAPER_GOAL, goal_vel=PAPER_GOAL_VEL, duration=1.0, N=16, cost="energy")
    tr = co.solve(r, PAPER_START, PAPER_GOAL, goal_vel=PAPER_GOAL_VEL, duration=1.0, N=16, cost="torque_rate")
    jk = co.solve(r, PAPER_START, PAPER_GOAL, goal_vel=PAPER_GOAL_VEL, duration=1.0, N=16, cost="jerk")

    def energy(res):  # exact integral of the piecewise-linear torque squared
        a, b = res.tau[:-1], res.tau[1:]
        return float((np.diff(res.t)[:, None] / 3 * (a * a + a * b + b * b)).sum())

    assert energy(e) == pytest.approx(e.cost, rel=1e-9)
    assert energy(e) < energy(tr) and energy(e) < energy(jk)
    y, yd, ydd, u = (ca.SX.sym(k, 3) for k in ("y", "yd", "ydd", "u"))
    L = ca.Function("tau_squared", [y, yd, ydd, u], [ca.sumsqr(u)])
    custom = co.solve(r, PAPER_START, PAPER_GOAL, goal_vel=PAPER_GOAL_VEL, duration=1.0, N=16, cost=co.Cost(custom=1.0, custom_fn=L))
    assert custom.cost == pytest.approx(e.cost, rel=1e-6)  # Simpson is exact for a quadratic tau^2


def test_mixed_cost_weights_are_parameters(robots):
    r = robots["planar3dof"]
    prob = co.CollocationProblem(r, 12, cost={"energy": 1.0, "time": 1.0})
    slow = prob.solve(PAPER_START, PAPER_GOAL, duration=1.0)
    fast = prob.solve(PAPER_START, PAPER_GOAL, duration=1.0, cost=co.Cost(energy=1.0, time=100.0))
    assert slow.ok and fast.ok
    assert fast.duration < slow.duration
    with pytest.raises(InputError):
        prob.solve(PAPER_START, PAPER_GOAL, duration=1.0, cost="jerk")


# ---- warm starts -----------------------------------------------------------------------------
@pytest.mark.parametrize("name", list(CASES))
def test_warm_start_from_neighbour_cuts_iterations(robots, name):
    r = robots[name]
    start, goal, goal_vel = CASES[name]
    prob = co.CollocationProblem(r, 20, cost="energy")
    base = prob.solve(start, goal, None, goal_vel, 1.5)
    rng = np.random.default_rng(3)
    other = goal + 0.02 * rng.standard_normal(goal.size)
    cold = prob.solve(start, other, None, goal_vel, 1.5)
    warm = prob.solve(start, other, None, goal_vel, 1.5, warm=base)
    assert cold.ok and warm.ok
    if name == "planar3dof":
        assert warm.iterations < cold.iterations
    else:
        # The horizontal SCARA's minimum-energy problem (no gravity, nearly linear-quadratic)
        # converges cold in ~5 iterations already; a warm start must not be worse.
        assert warm.iterations <= cold.iterations
    assert warm.cost == pytest.approx(cold.cost, rel=1e-6)


def test_warm_start_from_another_problem_is_ignored(robots):
    r = robots["planar3dof"]
    a = co.CollocationProblem(r, 12, cost="energy").solve(PAPER_START, PAPER_GOAL, duration=1.0)
    b = co.CollocationProblem(r, 14, cost="energy")
    res = b.solve(PAPER_START, PAPER_GOAL, duration=1.0, warm=a)
    assert res.ok and res.N == 14


# ---- failures and malformed requests ---------------------------------------------------------
def test_infeasible_request_is_a_result_not_a_crash(robots):
    r = robots["planar3dof"]
    res = co.solve(r, PAPER_START, [-0.2, 0.5, 1.5], duration=0.05, N=12, settings=co.SolverSettings(max_iter=200))
    assert not res.ok
    assert res.status in (co.Status.INFEASIBLE, co.Status.ITERATION_LIMIT, co.Status.SOLVER_ERROR)


def test_malformed_requests_raise_before_ipopt(robots):
    r = robots["planar3dof"]
    prob = co.get_problem(r, 12, cost="energy")
    with pytest.raises(InputError, match="NaN"):
        prob.solve([np.nan, 0.3, 0.7], PAPER_GOAL, duration=1.0)
    with pytest.raises(InputError, match="shape"):
        prob.solve([0.0, 0.3], PAPER_GOAL, duration=1.0)
    with pytest.raises(UnreachableError) as err:
        prob.solve(PAPER_START, [1.0, 1.0, 0.0], duration=1.0)
    assert err.value.distance > 0
    with pytest.raises(InputError, match="duration"):
        prob.solve(PAPER_START, PAPER_GOAL)
    with pytest.raises(InputError, match="speed limit"):
        prob.solve(PAPER_START, PAPER_GOAL, goal_vel=[5.0, 5.0, 0.0], duration=1.0)
    with pytest.raises(SingularityError):
        wrist = 0.6499 * np.array([np.cos(0.3), np.sin(0.3)])  # elbow angle ~0.035 rad < 0.05 rad margin
        prob.solve(PAPER_START, [*(wrist + 0.12 * np.array([np.cos(0.3), np.sin(0.3)])), 0.3], duration=1.0)
    with pytest.raises(InputError):
        co.Cost(energy=-1.0)
    with pytest.raises(InputError):
        co.Constraints(torque_reserve=1.0)


# ---- path-constrained minimum time -----------------------------------------------------------
@pytest.mark.parametrize("name", list(CASES))
def test_min_time_along_path_converges_and_stays_on_path(robots, name):
    from scipy.interpolate import CubicSpline

    r = robots[name]
    if name == "planar3dof":
        wp = np.array([PAPER_START, [0.1, 0.42, 0.7], PAPER_GOAL])
    else:
        wp = np.array([SCARA_START, [0.6, 0.6], SCARA_GOAL])
    res = {N: co.min_time_along_path(r, wp, N=N, method="collocation") for N in (12, 24, 48)}
    assert all(v.ok for v in res.values())
    d = [res[N].duration for N in (12, 24, 48)]
    assert abs(d[1] - d[2]) < abs(d[0] - d[2]) + 1e-9
    assert abs(d[1] - d[2]) / d[2] < 0.02
    best = res[48]
    np.testing.assert_allclose(best.x[0], wp[0], atol=1e-7)
    np.testing.assert_allclose(best.x[-1], wp[-1], atol=1e-7)
    assert np.abs(best.xd[[0, -1]]).max() < 1e-7
    seg = np.linalg.norm(np.diff(wp, axis=0), axis=1)
    spline = CubicSpline(np.concatenate([[0], np.cumsum(seg)]), wp, axis=0, bc_type="natural")
    dense = spline(np.linspace(0, seg.sum(), 4001))
    dist = np.min(np.linalg.norm(best.x[:, None, :] - dense[None], axis=2), axis=1)
    assert dist.max() < 1e-3
    lo, hi = r.torque_limits(best.qd)
    tol = 1e-6 * r.limits.torque.magnitude
    assert np.all(best.tau <= hi + tol) and np.all(best.tau >= lo - tol)
    assert np.max(np.maximum(best.tau / hi, best.tau / lo)) > 0.999  # time-optimal: a limit is active


# ---- the per-interval bounds -----------------------------------------------------------------
def test_hermite_interval_bounds_are_exact_sups():
    rng = np.random.default_rng(7)
    t = np.cumsum(rng.uniform(0.05, 0.3, 12))
    x = rng.standard_normal((12, 3))
    xd = 3 * rng.standard_normal((12, 3))
    b = co.hermite_interval_bounds(t, x, xd)
    for j in range(11):
        ts = np.linspace(t[j], t[j + 1], 20001)
        _, v, a = co._hermite_eval(t, x, xd, np.minimum(ts, np.nextafter(t[j + 1], -np.inf)))
        assert np.linalg.norm(v, axis=1).max() <= b.xd_norm[j] + 1e-12
        assert np.linalg.norm(v, axis=1).max() == pytest.approx(b.xd_norm[j], rel=1e-6)
        np.testing.assert_allclose(np.abs(v).max(axis=0), b.xd_axis[j], rtol=1e-6)
        assert np.linalg.norm(a, axis=1).max() == pytest.approx(b.xdd_norm[j], rel=1e-6)
        np.testing.assert_allclose(np.abs(a).max(axis=0), b.xdd_axis[j], rtol=1e-6)
        assert np.all(b.xd_axis[j] <= b.xd_norm[j] + 1e-12)


def test_result_is_frozen_and_sample_rejects_extrapolation(energy_results):
    res = energy_results[10]
    with pytest.raises(Exception):
        res.duration = 2.0
    with pytest.raises(InputError):
        res.sample([res.duration + 0.1])
    assert res.xd_bound.shape == (10,) and res.xd_bound_axis.shape == (10, 3)
    assert res.q_range.shape == (10, 3, 2)


def test_min_time_along_the_thesis_circle_matches_the_published_time(robots):
    """Thesis §2.5.1: the SCARA traces the circle y = (0.55 - sqrt(0.125) cos s, 0.55 + sqrt(0.125) sin s),
    s in [0, 2 pi], from rest to rest under its speed-dependent torque limits; the time-optimal
    t_f is 3.683 s (PMP shooting after Bobrow et al.; 3.727 s by the thesis's dynamic programming)."""
    s = np.linspace(0, 2 * np.pi, 25)
    wp = np.column_stack([0.55 - np.sqrt(0.125) * np.cos(s), 0.55 + np.sqrt(0.125) * np.sin(s)])
    res = co.min_time_along_path(robots["scara"], wp, N=50, velocity_limits=False, method="collocation")
    assert res.ok
    assert res.duration == pytest.approx(3.683, rel=0.01)
    lo, hi = robots["scara"].torque_limits(res.qd)
    assert np.all(res.tau <= hi + 1e-3) and np.all(res.tau >= lo - 1e-3)


def test_joint_margin_keeps_the_plan_inside_the_limits(robots):
    """The paper-like goal with a goal velocity rides joint 3's lower limit; a margin moves the
    whole plan (grid points and centres) inside by it, at some cost; bad margins raise."""
    r = robots["planar3dof"]
    lim = r.limits
    goal, goal_vel = np.array([-0.23, 0.56, 0.64]), np.array([-0.2, 0.2, 0.0])
    free = co.solve(r, PAPER_START, goal, goal_vel=goal_vel, duration=1.0, N=24)
    margin = 0.04
    res = co.solve(r, PAPER_START, goal, goal_vel=goal_vel, duration=1.0, N=24, constraints=co.Constraints(joint_margin=margin))
    assert free.ok and res.ok
    assert free.q.min(axis=0)[2] < lim.q_min[2] + margin  # the limit is active without the margin
    ts = np.concatenate([res.t, 0.5 * (res.t[:-1] + res.t[1:])])
    q = res.sample(ts).q
    assert np.all(q >= lim.q_min + margin - 1e-6) and np.all(q <= lim.q_max - margin + 1e-6)
    assert res.cost >= free.cost - 1e-9
    for bad in (-0.01, 0.6, float("nan")):
        with pytest.raises(InputError, match="joint_margin"):
            co.Constraints(joint_margin=bad)
