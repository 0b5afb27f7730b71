"""retarget(): the deadline, the duration search (a slower feasible motion), its retiming along
the path, and odd requests."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from deformopt.errors import DeformoptError, InputError
from deformopt.lte import RetimedTrajectory, retime
from deformopt.retarget import _kinematic_violation, DEFAULT_ORDER, FAST_ORDER, FallbackKind, Retargeter, RetargetSettings, RetargetStatus

START = np.array([0.8, 0.3])
TOO_FAST = np.array([-0.55, 0.3])  # the nearest entries' 2 s is too fast for the drives on this long swing
#: The chain with the retiming and the minimum-time bases (not the default: see DEFAULT_ORDER).
FAST = {k: getattr(RetargetSettings.fast(), k) for k in ("order", "time_entries")}


@pytest.fixture(scope="module")
def scara():
    return Retargeter("scara", settings=RetargetSettings(deadline=None, **FAST))


def _closed_loop_inside_limits(res):
    delta = np.asarray(res.disturbance.bound, dtype=float)
    from deformopt.simulate import Disturbance

    for log in (res.simulate(seed=3), res.simulate(disturbance=Disturbance.bang_bang(delta))):
        assert np.all(np.abs(log.tau_cmd) <= res.torque_bound_at(log.t))
        lo, hi = res.robot.torque_limits(log.qd_true)
        assert np.all(log.tau_cmd <= hi + 1e-9) and np.all(log.tau_cmd >= lo - 1e-9)
        assert not log.saturated.any()


@pytest.fixture(scope="module")
def uniform(scara):
    """The chain without the retiming: the duration search's own result."""
    return Retargeter(scara.library, settings=RetargetSettings(deadline=None, order=("direct", "slower", "next_entry", "segments", "retune"), time_entries=4))


def test_a_too_fast_goal_passes_at_the_shortest_time_scale_and_is_sound(uniform):
    scara = uniform
    at_entry = Retargeter(scara.library, settings=RetargetSettings(order=("direct", "next_entry"), deadline=None))(START, TOO_FAST)
    assert not at_entry.accepted and at_entry.feasible_duration is None  # no entry passes at its own duration
    res = scara(START, TOO_FAST)
    assert res.accepted and res.status is RetargetStatus.ACCEPTED and res.fallbacks[-1].kind is FallbackKind.SLOWER
    entry_duration = scara.library[res.entry].duration
    assert res.time_scale > 1.0 and res.duration == pytest.approx(res.time_scale * entry_duration, rel=1e-12)
    assert res.feasible_duration == pytest.approx(res.duration, rel=1e-12)
    periods = res.duration * scara.settings.rate_hz  # the slowed motion ends on a control instant
    assert abs(periods - round(periods)) < 1e-6
    # Shortest within the tolerance: a probe of the same entry within (1 + tol) below it fails
    # the same (fully refined) check, and re-checking that scale fails again.
    tol = scara.settings.slower_tolerance
    states = np.array([START, TOO_FAST, np.zeros(2), np.zeros(2)])
    full = scara.checker.max_subdivide
    below = [f.time_scale for f in res.fallbacks if f.kind is FallbackKind.SLOWER and f.entry == res.entry and not f.accepted and f.pieces == full and f.time_scale < res.time_scale]
    assert below and res.time_scale / max(below) <= 1.0 + tol
    shorter = scara.deformer(res.entry).deform_states(states, max(below) * entry_duration)
    assert not scara.checker.check(shorter).accepted
    again = scara.checker.check(scara.deformer(res.entry).deform_states(states, res.duration))
    assert again.accepted and again.worst_ratio <= 1.0
    # every time scale tried is recorded, and the accepted one is the smallest that passed
    probes = [f for f in res.fallbacks if f.kind is FallbackKind.SLOWER]
    assert len(probes) >= 2 and min(f.time_scale for f in probes if f.accepted) == pytest.approx(res.time_scale)
    np.testing.assert_allclose(res.x[[0, -1]], [START, TOO_FAST], atol=1e-9)
    _closed_loop_inside_limits(res)


def test_allow_slower_false_never_returns_a_longer_motion(scara):
    rng = np.random.default_rng(5)
    reg = scara.library.region
    seen_feasible = 0
    for _ in range(25):
        goal = rng.uniform(reg.x_min, reg.x_max)
        try:
            res = scara(START, goal, duration=2.0)
        except InputError:
            continue
        if res.accepted:
            assert res.duration == pytest.approx(2.0, rel=1e-12) and res.time_scale == 1.0
        elif res.feasible_duration is not None:
            seen_feasible += 1
            assert res.feasible_duration > 2.0 and "allow_slower=True" in res.reason
    assert seen_feasible >= 1  # the grid has goals too fast at 2 s
    res = scara(START, TOO_FAST, duration=2.0)
    assert not res.accepted and res.trajectory is None and res.feasible_duration > 2.0
    slower = scara(START, TOO_FAST, duration=2.0, allow_slower=True, max_duration=10.0)
    assert slower.accepted and 2.0 < slower.duration <= 10.0
    assert slower.duration == pytest.approx(res.feasible_duration, rel=1e-9)
    capped = scara(START, TOO_FAST, duration=2.0, allow_slower=True, max_duration=2.05)
    assert not capped.accepted and "beyond max_duration" in capped.reason
    with pytest.raises(InputError, match="max_duration"):
        scara(START, TOO_FAST, duration=2.0, allow_slower=True)


def test_retime_at_a_constant_rate_is_the_uniform_time_scale(scara):
    """Rates 1 / sigma everywhere give the motion slowed uniformly by sigma (the deformation of a
    rest-to-rest request at sigma times the duration), to rounding."""
    states = np.array([START, TOO_FAST, np.zeros(2), np.zeros(2)])
    at2, at3 = (scara.deformer(0).deform_states(states, d) for d in (2.0, 3.0))
    slowed = retime(at2, np.full(at2.t_grid.size, 1.0 / 1.5))
    np.testing.assert_allclose(slowed.t_grid, at3.t_grid, rtol=0, atol=1e-12)
    np.testing.assert_allclose(slowed.ctrl, at3.ctrl, rtol=0, atol=1e-12)
    t = 0.5 * (at3.t_grid[1:] + at3.t_grid[:-1])
    for mine, theirs in zip(slowed.evaluate(t), at3.evaluate(t)):
        np.testing.assert_allclose(mine, theirs, rtol=0, atol=1e-9)
    assert slowed.time_scale == pytest.approx(at3.time_scale)
    np.testing.assert_allclose(slowed.x_range, at3.x_range, atol=1e-12)


def test_retime_keeps_the_grid_states_and_is_c1(scara):
    """Positions at the grid points are the source's, velocities the source's times the rate;
    the velocity is continuous at every grid point (one per point), the acceleration is the
    derivative of the velocity; the bounds bound what evaluate returns."""
    states = np.array([START, TOO_FAST, np.zeros(2), np.array([0.0, 0.2])])
    src = scara.deformer(0).deform_states(states, 2.5)
    rates = 1.0 + 0.6 * np.sin(np.linspace(0.0, math.pi, src.t_grid.size))
    rates[0] = rates[-1] = 1.0
    out = retime(src, rates)
    assert isinstance(out, RetimedTrajectory) and out.n_intervals == src.n_intervals
    x_src, xd_src, _ = src.evaluate(src.t_grid)
    x, xd, xdd = out.evaluate(out.t_grid)
    np.testing.assert_allclose(x, x_src, atol=1e-12)
    np.testing.assert_allclose(xd, xd_src * rates[:, None], atol=1e-9)
    np.testing.assert_allclose(xd[[0, -1]], states[2:], atol=1e-12)  # the boundary velocities asked for
    assert out.duration < src.duration  # faster in the middle
    eps = 1e-9
    left = out.evaluate(out.t_grid[1:-1] - eps)[1]
    right = out.evaluate(out.t_grid[1:-1] + eps)[1]
    np.testing.assert_allclose(left, right, atol=1e-6)
    t = np.linspace(0.0, out.duration, 2001)
    x, xd, xdd = out.evaluate(t)
    k = np.clip(np.searchsorted(out.t_grid, t, side="right") - 1, 0, out.n_intervals - 1)
    assert np.all(np.linalg.norm(xd, axis=1) <= out.xd_bound[k] + 1e-9)
    assert np.all(np.linalg.norm(xdd, axis=1) <= out.xdd_bound[k] + 1e-9)
    assert np.all((x >= out.x_range[k, :, 0] - 1e-12) & (x <= out.x_range[k, :, 1] + 1e-12))
    num = np.gradient(xd, t, axis=0)  # the acceleration is the velocity's derivative
    inner = (np.abs(t[:, None] - out.t_grid[None, :]).min(axis=1) > 2 * (t[1] - t[0]))
    np.testing.assert_allclose(num[inner], xdd[inner], rtol=0, atol=1e-3 * np.abs(xdd).max())


@pytest.mark.parametrize("goal_vel", [np.zeros(2), np.array([0.0, 0.2])])
def test_a_too_fast_goal_retimed_is_shorter_exact_at_its_ends_and_sound(scara, uniform, goal_vel):
    """The default chain retimes the duration search's motion: shorter than the uniform time
    scale found, the requested boundary states exactly, a whole number of controller periods,
    the returned motion passes the same check again, and its closed loop stays inside the
    torque limits under the assumed disturbance."""
    res = scara(START, TOO_FAST, goal_vel=goal_vel)
    plain = uniform(START, TOO_FAST, goal_vel=goal_vel)
    assert res.accepted and plain.accepted and res.entry == plain.entry
    assert res.fallbacks[-1].kind is FallbackKind.RETIME and isinstance(res.trajectory, RetimedTrajectory)
    assert "retimed along its path" in res.reason
    assert res.duration < plain.duration and res.feasible_duration == pytest.approx(res.duration, rel=1e-12)
    entry_duration = scara.library[res.entry].duration
    assert res.time_scale == pytest.approx(res.duration / entry_duration, rel=1e-12)
    periods = res.duration * scara.settings.rate_hz
    assert abs(periods - round(periods)) < 1e-6
    x, xd, _ = res.trajectory.evaluate([0.0, res.duration])
    np.testing.assert_allclose(x, [START, TOO_FAST], atol=1e-12)
    np.testing.assert_allclose(xd, [np.zeros(2), goal_vel], atol=1e-12)
    np.testing.assert_allclose(res.x[[0, -1]], [START, TOO_FAST], atol=1e-12)
    again = scara.checker.check(res.trajectory)
    assert again.accepted and np.array_equal(again.bound, res.report.bound)
    retimes = [f for f in res.fallbacks if f.kind is FallbackKind.RETIME]
    assert 1 <= len(retimes) <= scara.settings.retime_checks
    assert min(f.time_scale for f in retimes if f.accepted) == pytest.approx(res.time_scale)
    _closed_loop_inside_limits(res)


PLANAR_START = np.array([0.0, 0.30, math.pi / 4])
JOINT_RANGE = np.array([-0.2143, 0.42, 0.5])  # the nearest entries' deformations push joint 3 past its limit
JOINT_RANGE_VEL = np.array([-0.2, 0.2, 0.0])


@pytest.fixture(scope="module")
def planar_uniform():
    """The planar arm's chain without the retiming: the duration search's own result."""
    return Retargeter("planar3dof", settings=RetargetSettings(deadline=None, order=("direct", "slower", "next_entry", "segments", "retune"), time_entries=4))


def _minimum_time(rt, entry) -> bool:
    return rt.library.records[entry]["cost_name"] == "time"


def test_minimum_time_entries_are_the_searchs_bases_not_the_nearest_entries(planar_uniform):
    """A goal whose nearest entries cannot be slowed down (the direct check fails on a joint
    range, which no duration changes) is slowed down from a minimum-time entry: the nearest
    and next entries never include one (each fails the check at its own duration), the bases
    are the nearest minimum-time entries, each first checked at its own duration."""
    rt = planar_uniform
    res = rt(PLANAR_START, JOINT_RANGE, goal_vel=JOINT_RANGE_VEL)
    assert res.accepted and res.fallbacks[-1].kind is FallbackKind.SLOWER and _minimum_time(rt, res.entry)
    assert res.fallbacks[0].kind is FallbackKind.DIRECT and "joint 3 may reach" in res.fallbacks[0].detail
    assert not _minimum_time(rt, res.fallbacks[0].entry)
    entries = Retargeter(rt.library, settings=RetargetSettings(deadline=None, order=("direct", "next_entry")))(PLANAR_START, JOINT_RANGE, goal_vel=JOINT_RANGE_VEL)
    tried = {f.entry for f in entries.fallbacks}
    assert entries.accepted and not any(_minimum_time(rt, i) for i in tried)
    for goal in rt.library.region.x_min + np.linspace(0.1, 0.9, 5)[:, None] * (rt.library.region.x_max - rt.library.region.x_min):
        try:
            seen = Retargeter(rt.library, settings=RetargetSettings(deadline=None, order=("direct", "next_entry"), entries=20))(PLANAR_START, goal)
        except DeformoptError:  # unreachable
            continue
        assert not any(_minimum_time(rt, f.entry) for f in seen.fallbacks)
    bases = [f for f in res.fallbacks if f.kind is FallbackKind.SLOWER and f.time_scale == 1.0]
    nearest = [i for i, _ in rt.library.nearest(PLANAR_START, JOINT_RANGE, goal_vel=JOINT_RANGE_VEL, k=rt.settings.time_entries, cost_name="time")]
    assert [f.entry for f in bases] == nearest and not any(f.accepted for f in bases)
    assert res.entry in nearest
    # Without the bases the chain falls back on the next entries at their own (1 s) duration.
    plain = Retargeter(rt.library, settings=dataclasses.replace(rt.settings, time_entries=0))(PLANAR_START, JOINT_RANGE, goal_vel=JOINT_RANGE_VEL)
    assert plain.accepted and plain.fallbacks[-1].kind is FallbackKind.NEXT_ENTRY and res.duration < 0.5 * plain.duration


def test_a_too_fast_goal_slowed_from_a_minimum_time_base_is_the_shortest_within_the_tolerance_and_sound(planar_uniform):
    """The base's duration search stops at a passing time scale within ``1 + slower_tolerance``
    of one that fails the fully refined check; the slowed motion has the requested boundary
    states, ends on a control instant, passes the check again, and its closed loop stays inside
    the torque limits under the assumed disturbance.  A second base (``slower_bases=2``) never
    gives a longer motion."""
    rt = planar_uniform
    res = rt(PLANAR_START, JOINT_RANGE, goal_vel=JOINT_RANGE_VEL)
    entry_duration = rt.library[res.entry].duration
    assert res.time_scale > 1.0 and res.duration == pytest.approx(res.time_scale * entry_duration, rel=1e-12)
    assert res.feasible_duration == pytest.approx(res.duration, rel=1e-12)
    assert abs(res.duration * rt.settings.rate_hz - round(res.duration * rt.settings.rate_hz)) < 1e-6
    tol, full = rt.settings.slower_tolerance, rt.checker.max_subdivide
    probes = [f for f in res.fallbacks if f.kind is FallbackKind.SLOWER and f.entry == res.entry and f.pieces == full]
    below = [f.time_scale for f in probes if not f.accepted and f.time_scale < res.time_scale]
    assert below and res.time_scale / max(below) <= 1.0 + tol
    assert min(f.time_scale for f in probes if f.accepted) == pytest.approx(res.time_scale)
    states = np.array([PLANAR_START, JOINT_RANGE, np.zeros(3), JOINT_RANGE_VEL])
    # the failing probe fails the retargeter's verdict again: the torque check, or (a passing
    # torque check) the joint-speed bound against the limit
    failing_motion = rt.deformer(res.entry).deform_states(states, max(below) * entry_duration)
    failing = rt.checker.check(failing_motion)
    assert not failing.accepted or _kinematic_violation(rt.robot, failing_motion, failing, rt.settings.joint_tolerance)[0]
    again = rt.checker.check(rt.deformer(res.entry).deform_states(states, res.duration))
    assert again.accepted and again.worst_ratio <= 1.0
    np.testing.assert_allclose(res.x[[0, -1]], [PLANAR_START, JOINT_RANGE], atol=1e-9)
    np.testing.assert_allclose(res.xd[[0, -1]], [np.zeros(3), JOINT_RANGE_VEL], atol=1e-9)
    _closed_loop_inside_limits(res)
    two = Retargeter(rt.library, settings=dataclasses.replace(rt.settings, slower_bases=2))(PLANAR_START, JOINT_RANGE, goal_vel=JOINT_RANGE_VEL)
    assert two.accepted and two.duration <= res.duration + 1e-12


def test_a_minimum_time_base_that_passes_at_the_requested_duration_is_the_result(planar_uniform):
    """With a requested duration that a minimum-time base passes at, the result is that base at
    exactly the requested duration, uniformly timed (no retiming can be shorter), also without
    allow_slower, and it passes the check again."""
    rt = Retargeter(planar_uniform.library, settings=RetargetSettings(deadline=None, **FAST))  # the fast chain, retiming included
    res = rt(PLANAR_START, JOINT_RANGE, goal_vel=JOINT_RANGE_VEL, duration=0.5)
    assert res.accepted and res.duration == pytest.approx(0.5, abs=1e-12) and res.time_scale == 1.0
    assert _minimum_time(rt, res.entry) and not isinstance(res.trajectory, RetimedTrajectory)
    assert res.fallbacks[-1].kind is FallbackKind.SLOWER and res.fallbacks[-1].accepted and res.fallbacks[-1].time_scale == 1.0
    assert not any(f.kind is FallbackKind.RETIME for f in res.fallbacks)
    assert "minimum-time entry" in res.reason and "requested duration" in res.reason
    assert rt.checker.check(res.trajectory).accepted


def test_a_retimed_motion_is_never_shorter_than_a_requested_duration(scara):
    """With a requested duration and allow_slower, the retiming may not return a motion faster
    than the request (it asked for no faster one): its duration is at least the requested one."""
    for duration in (2.0, 2.4):
        res = scara(START, TOO_FAST, duration=duration, allow_slower=True, max_duration=10.0)
        assert res.accepted and res.duration >= duration - 1e-12
        assert res.time_scale == pytest.approx(res.duration / duration, rel=1e-12)


def test_a_deadline_that_is_hit_gives_a_reject_naming_it(scara):
    res = scara(START, TOO_FAST, deadline=1e-6)
    assert not res.accepted and res.status is RetargetStatus.DEADLINE and res.trajectory is None
    assert "deadline (0.001 ms) ended the search after 1 attempts" in res.reason
    assert [f.kind for f in res.fallbacks] == [FallbackKind.DIRECT]  # the direct check always runs
    assert "slower" in res.reason.split("not run or not finished:")[1]
    tight = Retargeter(scara.library, settings=RetargetSettings(deadline=1e-6))
    assert tight(START, TOO_FAST).status is RetargetStatus.DEADLINE  # the settings' deadline
    assert tight(START, TOO_FAST, deadline=math.inf).accepted  # overridden per call


def test_the_default_chain_neither_retimes_nor_starts_from_minimum_time_entries():
    """The default chain keeps to the motions whose intersample effect is a small share of the
    disturbance bound (tests/test_intersample_contract.py): no retiming, no minimum-time bases,
    and a goal that the fast chain slows down from a minimum-time base is served from an energy
    entry."""
    st = RetargetSettings()
    assert FallbackKind.RETIME not in st.order and st.order == DEFAULT_ORDER and st.time_entries == 0
    assert FAST_ORDER[2] is FallbackKind.RETIME and FAST_ORDER[:2] + FAST_ORDER[3:] == DEFAULT_ORDER
    rt = Retargeter("planar3dof", settings=RetargetSettings(deadline=None))
    res = rt(PLANAR_START, JOINT_RANGE, goal_vel=JOINT_RANGE_VEL)
    assert res.accepted and rt.library.records[res.entry]["cost_name"] != "time"
    assert not any(rt.library.records[f.entry]["cost_name"] == "time" for f in res.fallbacks)


def test_the_order_is_one_setting():
    with pytest.raises(InputError, match="start with 'direct'"):
        RetargetSettings(order=("next_entry", "direct"))
    with pytest.raises(InputError, match="order"):
        RetargetSettings(order=("direct", "faster"))
    st = RetargetSettings(order=("direct", "next_entry"))
    assert st.order == (FallbackKind.DIRECT, FallbackKind.NEXT_ENTRY)


def test_a_boundary_velocity_beyond_the_limits_is_rejected_at_once_at_any_duration(scara):
    res = scara(START, [0.2, 0.85], goal_vel=[0.0, 3.0])
    assert res.status is RetargetStatus.BOUNDARY and res.fallbacks == () and res.feasible_duration is None
    assert "at any duration" in res.reason


@pytest.mark.parametrize("bad", ["1", [1.0], 1 + 0j, np.array([1.0, 2.0]), True, np.bool_(True), float("nan"), 0.0])
def test_odd_durations_are_input_errors(scara, bad):
    with pytest.raises(InputError, match="duration"):
        scara(START, [0.2, 0.85], duration=bad)


def test_durations_beyond_the_time_scaling_are_refused_with_the_limit(scara):
    lo, hi = scara.duration_range
    spans = [scara.library[i].duration for i in np.flatnonzero(scara.library.converged)]
    assert lo == pytest.approx(min(spans) / scara.settings.max_time_scale) and hi == pytest.approx(max(spans) * scara.settings.max_time_scale)
    with pytest.raises(InputError, match=f"{hi:.4g}"):
        scara(START, [0.2, 0.85], duration=1e9)
    with pytest.raises(InputError, match="outside"):
        scara(START, [0.2, 0.85], duration=lo / 2)
    assert scara(START, [0.2, 0.85], duration=np.float32(2.0)).duration == pytest.approx(2.0)
    assert scara(START, [0.2, 0.85], duration=np.array(2.0)).duration == pytest.approx(2.0)


def test_complex_and_masked_goals_are_refused(scara):
    with pytest.raises(InputError, match="complex"):
        scara(START, np.array([0.2 + 0.1j, 0.85]))
    with pytest.raises(InputError, match="complex"):
        scara(START, [0.2, 0.85], goal_vel=np.array([0j, 0j]))
    with pytest.raises(InputError, match="masked"):
        scara(START, np.ma.array([0.2, 0.85], mask=[False, True]))
    with pytest.raises(InputError, match="masked"):
        scara(np.ma.array(START), [0.2, 0.85])
    with pytest.raises(InputError, match="real numbers"):
        scara(START, ["0.2", "0.85"])
    res = scara(START, [0, 1])  # integers are real numbers
    assert res.goal.dtype == float and np.array_equal(res.goal, [0.0, 1.0])


def test_cli_reports_the_feasible_duration_and_refuses_huge_durations(capsys):
    from deformopt.cli import main

    rc = main(["retarget", "scara", "--goal", "-0.55,0.3", "--duration", "2", "--deadline", "60000"])
    out = capsys.readouterr().out
    assert rc == 1 and "feasible duration" in out
    rc = main(["retarget", "scara", "--goal", "-0.55,0.3", "--duration", "2", "--allow-slower", "--max-duration", "10", "--deadline", "60000"])
    assert rc == 0 and "ACCEPTED" in capsys.readouterr().out
    rc = main(["retarget", "scara", "--goal", "0.2,0.85", "--duration", "1e9", "--csv", "never.csv"])
    err = capsys.readouterr().err
    assert rc == 2 and "time scaling honours" in err


def test_a_coarse_pass_is_the_full_checks_verdict_and_bounds(scara):
    """The entry checks run refined to search_pieces first; where that passes, the fully refined
    check gives the same bounds (its refinement stops where every interval passes)."""
    rng = np.random.default_rng(2)
    reg = scara.library.region
    compared = 0
    for _ in range(30):
        states = np.array([START, rng.uniform(reg.x_min, reg.x_max), np.zeros(2), np.zeros(2)])
        try:
            entry = scara.library.nearest_states(states, 1)[0][0]
            deformed = scara.deformer(entry).deform_states(states, None)
        except InputError:
            continue
        coarse = scara.search_checker.check(deformed)
        if coarse.accepted:
            full = scara.checker.check(deformed)
            assert full.accepted and np.array_equal(coarse.bound, full.bound, equal_nan=True)
            compared += 1
    assert compared >= 5


def test_a_slowed_motion_with_a_goal_velocity_is_sound_to_its_last_control_instant(scara, uniform):
    """A slowed duration is a whole number of periods, but the simulator's clock (dt * k) and the
    sampler's (k / rate) may differ by an ulp at the end: the last instant is still the motion's
    (the reference must not drop to zero velocity there).  The same for its retiming (here
    shorter than the entry's duration: faster where the uniformly slowed motion had room)."""
    goal = [np.linspace(-0.55, 0.9, 12)[2], np.linspace(0.3, 0.95, 8)[1]]  # a grid goal of the benchmark
    res = uniform(START, goal, goal_vel=[0.0, 0.2])
    assert res.accepted and res.time_scale > 1.0
    _closed_loop_inside_limits(res)
    retimed = scara(START, goal, goal_vel=[0.0, 0.2])
    assert retimed.accepted and retimed.fallbacks[-1].kind is FallbackKind.RETIME and retimed.duration < res.duration
    np.testing.assert_allclose(retimed.xd[-1], [0.0, 0.2], atol=1e-12)
    _closed_loop_inside_limits(retimed)


def _soft_planar():
    """A planar retargeter whose direct check fails on the paper request (gains far too soft)
    with only the re-tuning after it, and the request."""
    kp = np.full(3, 5.0)
    rt = Retargeter("planar3dof", gains=(kp, 2 * np.sqrt(kp)), settings=RetargetSettings(entries=1, initial_error="zero", order=("direct", "retune")))
    return rt, (np.array([0.0, 0.30, math.pi / 4]), np.array([-0.23, 0.56, 0.64]))


def test_a_step_whose_units_never_fit_is_skipped_and_retried_only_after_many_calls():
    """The deadline rule reads the step's recent unit costs: a step none of whose recent units
    fits is skipped (a reject naming the deadline and the step), and retried only after
    RETRY_SKIPS skips in a row; a spike among units that fit costs one skip."""
    from deformopt.retarget import RETRY_SKIPS

    rt, (start, goal) = _soft_planar()
    record = rt._unit_costs[(FallbackKind.RETUNE, False)]
    record.append(1e3)  # a unit that took far longer than any deadline
    for _ in range(RETRY_SKIPS):
        res = rt(start, goal, deadline=30.0)
        assert [f.kind for f in res.fallbacks] == [FallbackKind.DIRECT] and res.status is RetargetStatus.DEADLINE
        assert "retune" in res.reason.split("not run or not finished:")[1]
    assert (FallbackKind.RETUNE, False) in rt._retrying  # its record emptied: the retry needs half the deadline left
    res = rt(start, goal, deadline=30.0)  # the retry (30 s left, plenty)
    assert FallbackKind.RETUNE in [f.kind for f in res.fallbacks] and (FallbackKind.RETUNE, False) not in rt._retrying
    record.extend([1e-6] * 3 + [1e3])  # a spike among units that fit
    assert FallbackKind.RETUNE not in [f.kind for f in rt(start, goal, deadline=30.0).fallbacks]
    assert 1e3 not in record  # forgotten at once
    assert FallbackKind.RETUNE in [f.kind for f in rt(start, goal, deadline=30.0).fallbacks]


def test_a_retiming_skipped_by_the_deadline_returns_the_slower_motion_found():
    """When the retiming's units do not fit the time left, the duration search's motion is the
    result (the chain does not go on to the next entries)."""
    rt = Retargeter("scara", settings=RetargetSettings(deadline=30.0, **FAST))
    rt._unit_costs[(FallbackKind.RETIME, False)].append(1e3)  # a unit far longer than the deadline
    res = rt(START, TOO_FAST)
    kinds = [f.kind for f in res.fallbacks]
    assert res.accepted and kinds[-1] is FallbackKind.SLOWER and FallbackKind.RETIME not in kinds and FallbackKind.NEXT_ENTRY not in kinds
    assert "accepted slower" in res.reason and "the deadline ended the search" in res.reason


def test_a_retimed_motion_plots_and_prints(scara, capsys):
    """The deformation plots take a retimed motion (its bounds; the deformation of its source),
    and the CLI names a retiming as such, with the scale of every retiming attempt."""
    from deformopt.cli import main
    from deformopt.plotting.deformation import plot_bounds, plot_spline

    res = scara(START, TOO_FAST)
    assert isinstance(res.trajectory, RetimedTrajectory)
    fig = plot_bounds(res.trajectory)
    labels = [t.get_text() for t in fig.axes[0].get_legend().get_texts()]
    assert labels == ["true norm", "bound"]
    assert len(plot_spline(res.trajectory).axes) == 2
    code = main(["retarget", "scara", "--goal", ",".join(map(str, TOO_FAST)), "--start", ",".join(map(str, START)),
                 "--deadline", "1000", "--fast"])
    out = capsys.readouterr().out
    assert code == 0 and "retimed along its path" in out
    assert all(" x" in line for line in out.splitlines() if line.strip().startswith("retime "))


def test_a_retried_unit_starts_only_while_half_the_deadline_is_left():
    """The deadline rule: a recorded cost must fit; a retry that forgot the last one needs half
    the call's deadline left, so it overruns only by what it costs beyond that half; a first use
    always starts (a step reached only late must get a cost)."""
    from deformopt.retarget import UNKNOWN_COST_SHARE, _unit_late

    assert UNKNOWN_COST_SHARE == 0.5
    assert not _unit_late([], 0.004, 0.010, 0.0, True) and _unit_late([], 0.0061, 0.010, 0.0, True)  # 6 / 3.9 ms of 10 left
    assert not _unit_late([], 0.0099, 0.010, 0.0, False)  # a first use
    assert not _unit_late([0.001, 0.002], 0.008, 0.010, 0.0, True) and _unit_late([0.001, 0.0021], 0.008, 0.010, 0.0, False)
    assert not _unit_late([], 1e6, math.inf, 0.0, True) and not _unit_late([1e3], 1e6, math.inf, 0.0, False)  # no deadline

