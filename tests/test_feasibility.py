"""Feasibility check: proven constants, error bounds, and closed-loop soundness (issue 5).

The central property: for every deformation the checker *accepts*, the simulated closed loop
(plant = model + a disturbance inside the assumed class) never commands a torque above the
per-interval bound.  Any violation is a false accept, i.e. a bug.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import deformopt
from deformopt.errors import InputError
from deformopt.feasibility import (
    TERMS,
    DisturbanceBound,
    DisturbanceMode,
    FeasibilityChecker,
    FeasibilityStatus,
    RobotConstants,
    compute_constants,
    error_bounds,
    interval_ik,
    interval_maxima,
)
from deformopt.feasibility.bound import _entries_for
from deformopt.feasibility.constants import _box_rows
from deformopt.lte import spline_deformation
from deformopt.simulate import Disturbance, Reference, SimulationSettings, _quintic_hermite, simulate

ROBOTS = ("planar3dof", "scara")
# Rest-to-rest optimal stand-ins (task space), well inside the workspace.
MOTIONS = {
    "planar3dof": dict(start=[0.0, 0.40, 0.6], goal=[0.15, 0.45, 0.75], duration=2.0),
    "scara": dict(start=[0.80, 0.20], goal=[0.60, 0.60], duration=2.5),
}
_CACHE: dict = {}


def robot_and_constants(name):
    if name not in _CACHE:
        robot = deformopt.load_robot(name)
        _CACHE[name] = (robot, compute_constants(robot))
    return _CACHE[name]


def optimal(name, n=21):
    """Quintic rest-to-rest stand-in for a library trajectory: (t, x, xd, xdd)."""
    m = MOTIONS[name]
    x0, x1 = np.asarray(m["start"], float), np.asarray(m["goal"], float)
    t = np.linspace(0.0, m["duration"], n)
    z = np.zeros((2, x0.size))
    x, xd, xdd = _quintic_hermite(np.array([0.0, m["duration"]]), np.stack([x0, x1]), z, z, t)
    return t, x, xd, xdd


def deform(name, offset, goal_vel=None, segments=1):
    t, x, xd, xdd = optimal(name)
    goal = x[-1] + np.asarray(offset, float)
    return spline_deformation(t, x, xd, xdd, start=x[0], goal=goal, goal_vel=goal_vel, segments=segments)


def reference(robot, deformed, rate=500.0):
    t, x, xd, xdd = deformed.sample(rate)
    return Reference.from_task(robot, t, x, xd, xdd)


def disturbance_for(robot, constants, mode):
    if mode == "linf":
        return DisturbanceBound.linf(robot.disturbance.linf)
    return DisturbanceBound.paper(0.05)


# ----------------------------------------------------------------------------- constants


@pytest.mark.parametrize("name", ROBOTS)
def test_interval_ik_contains_every_ik_solution(name):
    robot, constants = robot_and_constants(name)
    rng = np.random.default_rng(1)
    n = robot.dof
    box_lo = constants.task_box[:, 0]
    span = constants.task_box[:, 1] - box_lo
    checked = 0
    for width in (0.01, 0.1, 0.4):
        lo = box_lo + rng.uniform(0, 1, (40, n)) * span * (1 - width)
        boxes = np.stack([lo, lo + width * span], axis=-1)
        q_box, reach = interval_ik(robot, boxes)
        for b, qb, ok in zip(boxes, q_box, reach):
            x = b[:, 0] + rng.uniform(0, 1, (200, n)) * (b[:, 1] - b[:, 0])
            wrist = x[:, :2] - (robot.kinematics.link_lengths[2] * np.stack([np.cos(x[:, 2]), np.sin(x[:, 2])], 1) if n == 3 else 0)
            r = np.hypot(wrist[:, 0], wrist[:, 1])
            r_in, r_out = robot.kinematics.reach()
            x = x[(r > r_in + 1e-9) & (r < r_out - 1e-9)]
            if not len(x):
                continue
            assert ok, "a box with reachable poses was declared unreachable"
            q = robot.inverse_kinematics(x, check_limits=False)
            # q1 (and q3) are defined modulo 2 pi; the box is unwrapped.
            for j in range(n):
                period = 2 * np.pi if j != 1 else None
                qj = q[:, j]
                if period:
                    qj = qb[j, 0] + np.mod(qj - qb[j, 0], period)
                assert np.all(qj >= qb[j, 0] - 1e-9) and np.all(qj <= qb[j, 1] + 1e-9), (j, qb[j], qj.min(), qj.max())
            checked += 1
    assert checked > 30


@pytest.mark.parametrize("name", ROBOTS)
def test_cell_constants_are_upper_bounds_of_dense_samples(name):
    robot, constants = robot_and_constants(name)
    rng = np.random.default_rng(2)
    n = robot.dof
    cols_table = constants.table.reshape(-1, constants.table.shape[-1])
    reachable = np.flatnonzero(np.isfinite(cols_table[:, 0]))
    cells = np.asarray(constants.cells)
    w = (constants.task_box[:, 1] - constants.task_box[:, 0]) / cells
    worst = 0.0
    for flat in rng.choice(reachable, 25, replace=False):
        idx = np.array(np.unravel_index(flat, constants.cells))
        lo = constants.task_box[:, 0] + idx * w
        x = lo + rng.uniform(0, 1, (300, n)) * w
        try:
            q = robot.inverse_kinematics(x, check_limits=False)
        except deformopt.UnreachableError:
            # keep only reachable poses
            keep = []
            for xi in x:
                try:
                    robot.inverse_kinematics(xi, check_limits=False)
                    keep.append(xi)
                except deformopt.UnreachableError:
                    pass
            if not keep:
                continue
            q = robot.inverse_kinematics(np.array(keep), check_limits=False)
        row = cols_table[flat]
        M = robot.mass_matrix(q)
        G = robot.gravity_torque(q)
        J = robot.jacobian(q)
        qd = rng.normal(size=q.shape)
        cqd = robot.coriolis(q, qd)
        jd = robot.jdot_qd(q, qd)
        qn2 = np.sum(qd * qd, axis=1)
        sig = np.linalg.svd(J, compute_uv=False)[:, -1]
        assert np.all(sig >= -row[0] - 1e-12)
        assert np.all(np.linalg.norm(jd, axis=1) <= row[1] * qn2 + 1e-12)
        m_row = np.linalg.norm(M, axis=2)
        assert np.all(m_row <= row[2 : 2 + n] + 1e-12)
        assert np.all(np.abs(cqd) <= row[2 + n : 2 + 2 * n] * qn2[:, None] + 1e-12)
        assert np.all(np.abs(G) <= row[2 + 2 * n : 2 + 3 * n] + 1e-12)
        assert np.all(np.linalg.norm(M, ord=2, axis=(1, 2)) <= row[2 + 3 * n] + 1e-12)
        assert np.all(np.linalg.norm(np.linalg.inv(M), ord=2, axis=(1, 2)) <= constants.minv)
        worst = max(worst, float(np.max(m_row / row[2 : 2 + n])))
    # The bound is not vacuous: sampled row norms come within a few per cent.
    assert worst > 0.8


@pytest.mark.parametrize("name", ROBOTS)
def test_lipschitz_constants_hold_between_random_configurations(name):
    robot, constants = robot_and_constants(name)

    rng = np.random.default_rng(3)
    n = robot.dof
    p = rng.uniform(-np.pi, np.pi, (400, n))
    dq = rng.normal(scale=0.05, size=p.shape)
    f = _entries_for(robot)
    zero = np.zeros_like(p)
    a = _box_rows(f, constants.lipschitz, p, zero)
    b = _box_rows(f, constants.lipschitz, p + dq, zero)
    allowed = np.abs(dq) @ constants.lipschitz.T
    assert np.all(np.abs(a - b) <= allowed + 1e-12)


@pytest.mark.parametrize("name", ROBOTS)
def test_constants_round_trip_through_json(name):
    robot, constants = robot_and_constants(name)
    back = RobotConstants.from_dict(json.loads(json.dumps(constants.to_dict())))
    assert back.fingerprint == robot.fingerprint()
    finite = np.isfinite(constants.table)
    # float32 storage is rounded toward +inf: never below the computed bounds.
    assert np.all(back.table[finite] >= constants.table[finite])
    assert np.allclose(back.table[finite], constants.table[finite], rtol=1e-6, atol=1e-9)
    assert np.isnan(back.table[~finite]).all()
    with pytest.raises(InputError):
        RobotConstants.from_dict({"format": "something else"})


# ----------------------------------------------------------------------------- error bounds


def _hold_reference(robot, name, duration):
    x0 = np.asarray(MOTIONS[name]["start"], float)
    q0 = robot.inverse_kinematics(x0)
    z = np.zeros((2, robot.dof))
    return Reference.from_joint(np.array([0.0, duration]), np.stack([q0, q0]), z, z)


@pytest.mark.parametrize("name", ROBOTS)
def test_linf_error_bounds_hold_and_are_reached_by_the_worst_case(name):
    """Continuous-time bounds, so the controller is sampled fast (0.1 ms) here."""
    robot, constants = robot_and_constants(name)
    delta = robot.disturbance.linf
    kp, kv = robot.gains.kp, robot.gains.kv
    eb = error_bounds(kp, kv, DisturbanceBound.linf(delta))
    omega = np.sqrt(kp)
    T = 10.0 / omega.min()
    fast = SimulationSettings(dt=1e-4)
    ref = _hold_reference(robot, name, T)
    # Constant disturbance: the worst case for e (g >= 0); e tends to delta / kp.
    log = simulate(robot, ref, disturbance=Disturbance.bang_bang(delta), settings=fast)
    e = np.abs(log.error).max(axis=0)
    assert np.all(e <= eb.e * 1.002)
    assert np.all(e >= 0.99 * eb.e)
    # One sign switch tau* before T: worst case for ed (tau* = 1/omega) and for u (tau* = 2/omega).
    # The error dynamics are decoupled per joint, so joint i's switch time is tested on joint i.
    for i in range(robot.dof):
        for lag, name_, bound in ((1.0, "ed", eb.ed), (2.0, "u", eb.u)):
            log = simulate(robot, ref, disturbance=Disturbance.bang_bang(delta, switch_times=[T - lag / omega[i]]), settings=fast)
            ed = log.qd_ref - log.qd_true
            value = np.abs(ed) if name_ == "ed" else np.abs(kp * log.error + kv * ed)
            peak = value.max(axis=0)
            assert np.all(peak <= bound * 1.002), (name_, peak, bound)
            assert peak[i] >= 0.98 * bound[i], (name_, peak[i], bound[i])


@pytest.mark.parametrize("name", ROBOTS)
def test_paper_error_bounds_hold_under_energy_bounded_disturbances(name):
    robot, constants = robot_and_constants(name)
    d = 0.05
    eb = error_bounds(robot.gains.kp, robot.gains.kv, DisturbanceBound.paper(d), minv=constants.minv)
    ref = _hold_reference(robot, name, 1.0)
    for seed in range(3):
        log = simulate(robot, ref, disturbance=Disturbance.energy(constants.minv * d, 0.5, seed=seed, hold=0.01))
        assert np.all(np.abs(log.error).max(axis=0) <= eb.e * 1.01)
        assert np.all(np.abs(log.qd_ref - log.qd_true).max(axis=0) <= eb.ed * 1.01)


@pytest.mark.parametrize("name", ROBOTS)
def test_initial_error_envelope_bounds_the_simulated_decay(name):
    robot, constants = robot_and_constants(name)
    rng = np.random.default_rng(4)
    e0 = rng.uniform(-0.02, 0.02, robot.dof)
    ed0 = rng.uniform(-0.2, 0.2, robot.dof)
    checker = FeasibilityChecker(
        robot, constants, robot.gains.kp, robot.gains.kv, DisturbanceBound.linf(0.0), initial_error=(e0, ed0)
    )
    grid = np.linspace(0.0, 0.6, 31)
    e_env, ed_env, _ = checker.error_envelope(grid)
    ref = _hold_reference(robot, name, 0.6)
    q_ref0, _, _ = ref.evaluate(np.array([0.0]))
    log = simulate(robot, ref, q0=q_ref0[0] - e0, qd0=-ed0)
    e_int = interval_maxima(grid, log.t, log.error)
    ed_int = interval_maxima(grid, log.t, log.qd_ref - log.qd_true)
    assert np.all(e_int <= e_env * 1.01 + 1e-7)
    assert np.all(ed_int <= ed_env * 1.01 + 1e-6)
    # It decays: the last interval's envelope is far below the first one.
    assert np.all(e_env[-1] < 0.1 * e_env[0])


# ----------------------------------------------------------------------------- closed loop


def _assert_sound(robot, checker, deformed, disturbances):
    report = checker.check(deformed)
    if not report.accepted:
        return False
    ref = reference(robot, deformed)
    for dist in disturbances:
        log = simulate(robot, ref, kp=checker.kp, kv=checker.kv, disturbance=dist)
        sim = interval_maxima(report.t_grid, log.t, log.tau_cmd)
        excess = sim - report.bound
        assert np.all(excess <= 1e-9), (
            f"false accept: simulated |tau| exceeds the bound by {np.nanmax(excess):.3g} N m "
            f"(interval, joint {np.unravel_index(np.nanargmax(excess), excess.shape)})"
        )
        assert not log.saturated.any()
    return True


@pytest.mark.parametrize("name", ROBOTS)
@pytest.mark.parametrize("mode", ["linf", "paper"])
@settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    frac=st.lists(st.floats(-1.0, 1.0), min_size=3, max_size=3),
    vel=st.floats(-1.0, 1.0),
    segments=st.integers(1, 3),
    seed=st.integers(0, 2**16),
)
def test_accepted_deformations_are_torque_sound_in_closed_loop(name, mode, frac, vel, segments, seed):
    robot, constants = robot_and_constants(name)
    n = robot.dof
    scale = np.array([0.08, 0.08, 0.3])[:n]
    offset = np.asarray(frac[:n]) * scale
    goal_vel = vel * 0.1 * np.ones(n)
    deformed = deform(name, offset, goal_vel, segments)
    dist = disturbance_for(robot, constants, mode)
    checker = FeasibilityChecker(robot, constants, robot.gains.kp, robot.gains.kv, dist)
    duration = deformed.duration
    if mode == "linf":
        delta = robot.disturbance.linf
        omega = np.sqrt(robot.gains.kp).min()
        switches = np.arange(2.0 / omega, duration, 4.0 / omega)
        sims = [
            Disturbance.bounded(delta, seed=seed, hold=0.02),
            Disturbance.bang_bang(delta, switch_times=switches, signs=np.where(np.arange(n) % 2, -1.0, 1.0)),
            Disturbance.bang_bang(delta, signs=-np.ones(n)),
        ]
    else:
        sims = [Disturbance.energy(constants.minv * dist.bound, duration, seed=seed, hold=0.02)]
    _assert_sound(robot, checker, deformed, sims)


@pytest.mark.parametrize("name", ROBOTS)
@pytest.mark.parametrize("mode", ["linf", "paper"])
def test_the_random_harness_sees_accepted_motions(name, mode):
    """Most deformations drawn like the hypothesis test's are accepted, so its soundness
    assertions are exercised (checked here on its own: xdist may run tests in any worker)."""
    robot, constants = robot_and_constants(name)
    n = robot.dof
    rng = np.random.default_rng(11)
    scale = np.array([0.08, 0.08, 0.3])[:n]
    checker = FeasibilityChecker(robot, constants, robot.gains.kp, robot.gains.kv, disturbance_for(robot, constants, mode))
    accepted = 0
    for _ in range(20):
        deformed = deform(name, rng.uniform(-1, 1, n) * scale, rng.uniform(-1, 1) * 0.1 * np.ones(n), int(rng.integers(1, 4)))
        accepted += checker.check(deformed).accepted
    assert accepted >= 10


@pytest.mark.parametrize("name", ROBOTS)
def test_nominal_motion_is_accepted_and_sound_in_every_form(name):
    """The unmodified stand-in motions are accepted in the per-joint form (so the harness above tests something)."""
    robot, constants = robot_and_constants(name)
    deformed = deform(name, np.zeros(robot.dof))
    dist = DisturbanceBound.linf(robot.disturbance.linf)
    delta = robot.disturbance.linf
    sims = [Disturbance.bang_bang(delta), Disturbance.bounded(delta, seed=5)]
    checker = FeasibilityChecker(robot, constants, robot.gains.kp, robot.gains.kv, dist, form="per_joint")
    assert _assert_sound(robot, checker, deformed, sims)
    # The all-joint form compares one scalar with every joint's limit; sound whenever it accepts
    # (on the planar arm it rejects: the 8 N m wrist limit, as the paper notes for unequal motors).
    checker = FeasibilityChecker(robot, constants, robot.gains.kp, robot.gains.kv, dist, form="paper")
    _assert_sound(robot, checker, deformed, sims)


@pytest.mark.parametrize("name", ROBOTS)
def test_the_screen_changes_no_verdict_and_only_loosens_where_it_passed(name):
    """The one-piece first pass: same verdicts as 2 pieces everywhere, bounds at least the
    2-piece ones, and the joint ranges of the intervals it passed inside the joint limits."""
    robot, constants = robot_and_constants(name)
    dist = DisturbanceBound.from_robot(robot)
    screened = FeasibilityChecker(robot, constants, robot.gains.kp, robot.gains.kv, dist)
    plain = FeasibilityChecker(robot, constants, robot.gains.kp, robot.gains.kv, dist, screen=False)
    rng = np.random.default_rng(5)
    n = robot.dof
    verdicts = set()
    for vel in np.linspace(0.0, 1.5, 12):
        deformed = deform(name, rng.uniform(-0.08, 0.08, n), rng.uniform(-vel, vel, n), 2)
        a, b = screened.check(deformed), plain.check(deformed)
        assert a.accepted == b.accepted
        verdicts.add(a.accepted)
        if a.accepted:
            assert np.all(a.bound >= b.bound * (1 - 1e-9) - 1e-12)
            assert np.all(a.joint_range[..., 0] >= robot.limits.q_min - 1e-12)
            assert np.all(a.joint_range[..., 1] <= robot.limits.q_max + 1e-12)
    assert verdicts == {True, False}


def portable_checker(monkeypatch, robot, constants, **kw):
    """A checker whose kernels are the portable build of the translated C (as on a machine
    without AVX2), compiled into evaluators of its own (not the process's cached AVX2 ones)."""
    from deformopt import _native
    from deformopt.feasibility import cache

    with monkeypatch.context() as m:
        m.setattr(_native, "_MODE", "portable")
        m.setattr(cache, "_ENTRY_CACHE", {})
        checker = FeasibilityChecker(robot, constants, robot.gains.kp, robot.gains.kv, DisturbanceBound.from_robot(robot), **kw)
    assert checker._kernel.backend == "portable" and {ev.backend for ev in checker._fused} == {"portable"}
    return checker


@pytest.mark.parametrize("name", ROBOTS)
@pytest.mark.parametrize("max_subdivide, screen", [(64, True), (256, True), (64, False)])
def test_portable_first_pass_equals_the_avx2_build(name, max_subdivide, screen, monkeypatch):
    """The compiled first pass (RowEvaluator.bind_check: screen, flagged intervals, refinement,
    verdict; the one refinement loop, check.c) in its portable build (libm lane by lane, no
    target flags) gives the AVX2 build's reports: the same first-pass outcome, verdicts,
    reasons and worst pieces, the numbers equal to libmvec's rounding.  Refinements that
    finish, ones that give up, and (SCARA) a reduction that fails while every piece passes
    must all occur; that interval is refined again from four times as many pieces, and at
    ``max_subdivide = 256`` those pieces' speed bounds let its reduction pass."""
    from deformopt import _native

    if _native.mode() != "avx2":
        pytest.skip("no AVX2 build on this machine (the portable build is the only one)")
    robot, constants = robot_and_constants(name)
    kw = dict(max_subdivide=max_subdivide, screen=screen)
    avx2 = FeasibilityChecker(robot, constants, robot.gains.kp, robot.gains.kv, DisturbanceBound.from_robot(robot), **kw)
    assert avx2._kernel.backend == "simd" and {ev.backend for ev in avx2._fused} == {"simd"}
    portable = portable_checker(monkeypatch, robot, constants, **kw)
    rng = np.random.default_rng(7)
    n = robot.dof
    screen = avx2._fused[1]
    outcomes = set()
    inside_seen = set()
    requests = [(rng.uniform(-0.1, 0.1, n), rng.uniform(-vel, vel, n)) for vel in np.linspace(0.0, 3.0, 30)]
    if name == "scara":
        # Every piece passes, but the interval's largest bound exceeds the speed-dependent limit
        # at the interval's largest speed: only the reduction's verdict rejects it.
        requests.append((np.array([0.0071, -0.11]), np.array([-0.1346, -0.6089])))
    codes = []
    for offset, goal_vel in requests:
        deformed = deform(name, offset, goal_vel, 2)
        ctrl, t = np.ascontiguousarray(deformed.ctrl), np.ascontiguousarray(deformed.t_grid)
        first = [c._first_pass()(ctrl, t) for c in (avx2, portable)]
        assert first[0][0] == first[1][0]  # the same outcome of the first pass
        code = first[0][0]
        codes.append(code)
        if code in (0, 5):
            x, y = first[0][1], first[1][1]
            assert np.array_equal(np.isnan(x), np.isnan(y))
            np.testing.assert_allclose(x[~np.isnan(x)], y[~np.isnan(y)], rtol=1e-8, atol=1e-12)
        if code == 0:
            z = np.concatenate([ctrl.reshape(-1, 4 * n), np.diff(t)[:, None]], axis=1)
            refined = bool((screen(z)[:, 0] > 0).any())  # flagged by the screen: refined
            outcomes.add("finished" if refined else "unrefined")
            assert first[0][2][1] == first[1][2][1] and math.isclose(first[0][2][0], first[1][2][0], rel_tol=1e-8)
        else:
            outcomes.add({5: "gave up", 6: "reduction fails"}.get(code, code))
        a, b = avx2.check(deformed), portable.check(deformed)
        assert (a.accepted, a.reason) == (b.accepted, b.reason)
        assert (a.prepared is None) == (b.prepared is None)
        for field in ("bound", "limit", "terms", "joint_speed", "joint_range"):
            x, y = np.asarray(getattr(a, field)), np.asarray(getattr(b, field))
            assert np.array_equal(np.isnan(x), np.isnan(y))
            np.testing.assert_allclose(x[~np.isnan(x)], y[~np.isnan(y)], rtol=1e-8, atol=1e-12)
        np.testing.assert_array_equal(a.dominant, b.dominant)
        if a.accepted and a.extremes is not None:
            assert a.extremes[1] == b.extremes[1] and math.isclose(a.worst_ratio, b.worst_ratio, rel_tol=1e-8)
            lim = robot.limits
            inside = (a.joint_speed <= lim.qd_max * (1 + 1e-9)).all() and (a.joint_range[..., 0] >= lim.q_min).all() and (a.joint_range[..., 1] <= lim.q_max).all()
            assert a.extremes[1] == inside
            inside_seen.add(bool(inside))
    assert {"finished", "gave up"} <= outcomes  # refinements that finished and ones that gave up
    # A box limit cannot flip when every piece passed it; the SCARA's speed-dependent one can.
    assert ("reduction fails" in outcomes) == (name == "scara" and max_subdivide < 256)
    if name == "scara":
        assert codes[-1] == (0 if max_subdivide == 256 else 6)
    assert inside_seen == ({True, False} if name == "planar3dof" else {True})  # (planar: joint 3 near its limit)


@pytest.mark.parametrize("name", ROBOTS)
def test_per_joint_form_is_never_looser_than_the_paper_form(name):
    robot, constants = robot_and_constants(name)
    deformed = deform(name, np.r_[0.05, -0.03, 0.2][: robot.dof], 0.05 * np.ones(robot.dof), 2)
    for dist in (DisturbanceBound.linf(robot.disturbance.linf), DisturbanceBound.paper(0.05)):
        # (screen=False: both forms at 2 pieces per interval; the screen would report one-piece bounds)
        pj = FeasibilityChecker(robot, constants, robot.gains.kp, robot.gains.kv, dist, form="per_joint", screen=False).check(deformed)
        pa = FeasibilityChecker(robot, constants, robot.gains.kp, robot.gains.kv, dist, form="paper").check(deformed)
        assert np.all(pj.bound <= pa.bound + 1e-9)


@pytest.mark.parametrize("name", ROBOTS)
def test_report_structure(name):
    robot, constants = robot_and_constants(name)
    deformed = deform(name, np.zeros(robot.dof))
    checker = FeasibilityChecker(robot, constants, robot.gains.kp, robot.gains.kv, DisturbanceBound.from_robot(robot))
    rep = checker.check(deformed)
    k = deformed.t_grid.size - 1
    assert rep.bound.shape == rep.limit.shape == rep.margin.shape == (k, robot.dof)
    assert rep.terms.shape == (5, k, robot.dof)
    assert np.allclose(rep.terms.sum(axis=0) / constants.gain, rep.bound)
    assert np.allclose(rep.margin, rep.limit - rep.bound)
    assert set(np.unique(rep.dominant)) <= set(TERMS)
    assert rep.mode is DisturbanceMode.LINF and rep.form == "per_joint"
    assert rep.check_time > 0 and rep.timings["check_s"] == rep.check_time
    # The same arrays through the plain-array API (no control points: the coarser sigma bound).
    plain = checker.check_arrays(deformed.t_grid, deformed.x_range, deformed.xd_bound, deformed.xdd_bound)
    assert plain.bound.shape == rep.bound.shape
    if plain.accepted:
        assert np.all(rep.bound <= plain.bound * (1 + 1e-9))


def test_speed_dependent_limit_falls_with_the_joint_speed_bound():
    robot, constants = robot_and_constants("scara")
    deformed = deform("scara", np.zeros(2), goal_vel=[-0.6, 0.6])
    rep = FeasibilityChecker(robot, constants, robot.gains.kp, robot.gains.kv, DisturbanceBound.from_robot(robot)).check(deformed)
    t = robot.limits.torque
    expected = np.minimum(t.peak, t.stall - t.slope * rep.joint_speed)
    assert np.allclose(rep.limit, expected)
    fast = rep.joint_speed > (t.stall - t.peak) / t.slope
    assert fast.any() and np.all(rep.limit[fast] < t.peak.min())


# ----------------------------------------------------------------------------- bad input


@pytest.mark.parametrize(
    "kp, kv",
    [([-1.0, 100.0], [20.0, 20.0]), ([0.0, 100.0], [0.0, 20.0]), ([100.0, 100.0], [15.0, 20.0]), ([np.nan, 100.0], [20.0, 20.0])],
)
def test_bad_gains_raise(kp, kv):
    robot, constants = robot_and_constants("scara")
    with pytest.raises(InputError):
        FeasibilityChecker(robot, constants, kp, kv, DisturbanceBound.from_robot(robot))


@pytest.mark.parametrize("bound", [-0.1, np.nan, np.inf, [0.5, -0.5]])
def test_bad_disturbance_raises(bound):
    with pytest.raises(InputError):
        DisturbanceBound.linf(bound)
    if np.ndim(bound) == 0:
        with pytest.raises(InputError):
            DisturbanceBound.paper(bound)
    with pytest.raises(InputError):
        DisturbanceBound("energy", 1.0)


def test_constants_of_another_model_are_refused():
    robot, constants = robot_and_constants("scara")
    other = robot.with_effect("payload", mass=2.0)
    with pytest.raises(InputError):
        FeasibilityChecker(other, constants, robot.gains.kp, robot.gains.kv, DisturbanceBound.from_robot(robot))


def test_singular_pose_is_rejected_not_accepted():
    robot, constants = robot_and_constants("scara")
    r_out = float(np.sum(robot.kinematics.link_lengths))
    # Straight out to the fully stretched arm (q2 = 0) and back: a singular pose on the path.
    t = np.linspace(0.0, 2.0, 21)
    s = np.sin(np.pi * t / 2.0)
    x = np.stack([0.9 + (r_out - 0.9) * s, np.zeros_like(t)], axis=1)
    xd = np.gradient(x, t, axis=0)
    deformed = spline_deformation(t, x, xd, start=x[0], goal=x[-1])
    rep = FeasibilityChecker(robot, constants, robot.gains.kp, robot.gains.kv, DisturbanceBound.from_robot(robot)).check(deformed)
    assert not rep.accepted
    assert rep.status is FeasibilityStatus.SINGULAR
    assert "singular" in rep.reason


def test_motion_leaving_the_region_is_rejected():
    robot = deformopt.load_robot("scara")
    constants = compute_constants(robot, region=[[0.4, 1.0], [-0.2, 0.7]], cells=(8, 8))
    deformed = deform("scara", [0.0, 0.3])
    rep = FeasibilityChecker(robot, constants, robot.gains.kp, robot.gains.kv, DisturbanceBound.from_robot(robot)).check(deformed)
    assert rep.status is FeasibilityStatus.OUTSIDE_REGION and not rep.accepted


def test_bad_arrays_raise():
    robot, constants = robot_and_constants("scara")
    checker = FeasibilityChecker(robot, constants, robot.gains.kp, robot.gains.kv, DisturbanceBound.from_robot(robot))
    deformed = deform("scara", np.zeros(2))
    with pytest.raises(InputError):
        checker.check_arrays(deformed.t_grid, deformed.x_range, deformed.xd_bound[:-1], deformed.xdd_bound)
    bad = deformed.xd_bound.copy()
    bad[0] = np.nan
    with pytest.raises(InputError):
        checker.check_arrays(deformed.t_grid, deformed.x_range, bad, deformed.xdd_bound)
    with pytest.raises(InputError):
        FeasibilityChecker(robot, constants, robot.gains.kp, robot.gains.kv, DisturbanceBound.from_robot(robot), form="loose")


def test_cli_constants_writes_a_record_the_checker_reads(tmp_path, capsys):
    from deformopt.cli import main

    out = tmp_path / "scara_constants.json"
    assert main(["constants", "scara", "--cells", "8,8", "--region", "0.4,0.85,0.0,0.65", "-o", str(out)]) == 0
    assert "sigma_min" in capsys.readouterr().out
    constants = RobotConstants.from_dict(json.loads(out.read_text()))
    robot = deformopt.load_robot("scara")
    assert constants.cells == (8, 8) and constants.fingerprint == robot.fingerprint()
    assert main(["constants", "scara", "--region", "1,2"]) == 2


def test_region_forms_and_margin():
    from types import SimpleNamespace

    robot = deformopt.load_robot("scara")
    lib_like = SimpleNamespace(x_min=np.array([0.5, 0.1]), x_max=np.array([0.8, 0.5]))
    c = compute_constants(robot, region=lib_like, cells=(4, 4))
    assert np.allclose(c.task_box, [[0.4, 0.9], [0.0, 0.6]])  # library boxes get the default margin
    c = compute_constants(robot, region={"task": [[0.5, 0.8], [0.1, 0.5]]}, margin=0.0, cells=(4, 4))
    assert np.allclose(c.task_box, [[0.5, 0.8], [0.1, 0.5]])
    with pytest.raises(InputError):
        compute_constants(robot, region=[[0.5, 0.5], [0.1, 0.5]], cells=(4, 4))
    with pytest.raises(InputError):
        compute_constants(robot, region=[[0.5, 0.8, 0.1, 0.5]], cells=(4, 4))


def test_initial_error_is_covered_in_closed_loop():
    robot, constants = robot_and_constants("planar3dof")
    deformed = deform("planar3dof", [0.03, -0.02, 0.1])
    e0 = np.array([0.01, -0.01, 0.02])
    ed0 = np.array([-0.05, 0.05, 0.1])
    dist = DisturbanceBound.linf(robot.disturbance.linf)
    checker = FeasibilityChecker(robot, constants, robot.gains.kp, robot.gains.kv, dist, initial_error=(e0, ed0))
    report = checker.check(deformed)
    plain = FeasibilityChecker(robot, constants, robot.gains.kp, robot.gains.kv, dist, screen=False).check(deformed)
    assert report.accepted
    # The initial error raises the first intervals' bounds and has decayed by the end.
    assert report.bound[0].sum() > plain.bound[0].sum()
    assert np.allclose(report.bound[-1], plain.bound[-1], rtol=1e-3)
    ref = reference(robot, deformed)
    q_ref, qd_ref, _ = ref.evaluate(np.array([deformed.t_grid[0]]))
    for d in (Disturbance.bang_bang(robot.disturbance.linf), Disturbance.bang_bang(robot.disturbance.linf, signs=-np.ones(3))):
        log = simulate(robot, ref, disturbance=d, q0=q_ref[0] - e0, qd0=qd_ref[0] - ed0)
        assert np.all(interval_maxima(report.t_grid, log.t, log.tau_cmd) <= report.bound + 1e-9)


def test_friction_payload_and_torque_gain_effects_are_covered():
    base = deformopt.load_robot("scara")
    robot = (
        base.with_effect("coulomb_friction", coefficient=[8.0, 4.0])
        .with_effect("viscous_friction", coefficient=[3.0, 1.5])
        .with_effect("payload", mass=5.0)
        .with_effect("torque_gain", gain=[0.9, 1.1])
    )
    constants = compute_constants(robot, region=[[0.4, 0.95], [0.0, 0.7]], cells=(16, 16))
    assert np.allclose(constants.coulomb, [8.0, 4.0]) and np.allclose(constants.gain, [0.9, 1.1])
    dist = DisturbanceBound.linf(robot.disturbance.linf)
    checker = FeasibilityChecker(robot, constants, robot.gains.kp, robot.gains.kv, dist)
    deformed = deform("scara", [0.05, -0.05], [0.05, 0.05])
    delta = robot.disturbance.linf
    sims = [Disturbance.bang_bang(delta), Disturbance.bang_bang(delta, signs=-np.ones(2)), Disturbance.bounded(delta, seed=3, hold=0.02)]
    assert _assert_sound(robot, checker, deformed, sims)


def test_stand_in_without_control_points_gets_the_coarse_sound_check():
    from types import SimpleNamespace

    robot, constants = robot_and_constants("scara")
    deformed = deform("scara", np.zeros(2))
    stand_in = SimpleNamespace(t_grid=deformed.t_grid, x_range=deformed.x_range, xd_bound=deformed.xd_bound, xdd_bound=deformed.xdd_bound)
    checker = FeasibilityChecker(robot, constants, robot.gains.kp, robot.gains.kv, DisturbanceBound.from_robot(robot))
    coarse, fine = checker.check(stand_in), checker.check(deformed)
    assert coarse.bound.shape == fine.bound.shape
    assert np.all(fine.bound <= coarse.bound * (1 + 1e-9))


@pytest.mark.parametrize("name", ROBOTS)
def test_fused_kernel_rows_and_kinematic_bounds(name):
    """The compiled per-piece kernel: its constants row is the numpy box row of the piece's
    interval-IK box, and its kinematic bounds hold along the piece (sampled through the IK),
    the signed inertial bound ``|(M(q) qdd)_i|`` included."""
    from math import comb

    def basis(d):  # Bernstein weights of degree d at s, (41, d + 1)
        return np.stack([comb(d, i) * s**i * (1 - s) ** (d - i) for i in range(d + 1)], axis=1)

    robot, constants = robot_and_constants(name)
    checker = FeasibilityChecker(robot, constants, robot.gains.kp, robot.gains.kv, DisturbanceBound.linf(robot.disturbance.linf))
    rng = np.random.default_rng(7)
    n = robot.dof
    deformed = deform(name, rng.uniform(-0.05, 0.05, n), 0.05 * np.ones(n), segments=2)
    _, sub = checker._pieces(deformed)
    # Plus random pieces all over the region: unreachable, near-singular and wide ones included.
    lo, hi = constants.task_box[:, 0], constants.task_box[:, 1]
    extra = lo + rng.uniform(0, 1, (60, 1, 1, n)) * (hi - lo) + rng.normal(scale=0.05, size=(60, 1, 4, n))
    h = np.concatenate([np.diff(deformed.t_grid), rng.uniform(0.01, 0.5, 60)])
    s = np.linspace(0.0, 1.0, 41)
    tested = signed_wins = 0
    for ctrl, hh in ((sub, h[: sub.shape[0]]), (extra, h[sub.shape[0] :])):
        rows, outside, kin = checker._kernel_rows(ctrl, hh)
        kk, ns = ctrl.shape[:2]
        boxes = np.stack([ctrl.min(axis=2), ctrl.max(axis=2)], axis=-1).reshape(kk * ns, n, 2)
        q_box, ok = interval_ik(robot, boxes)
        reach = ok.reshape(kk, ns).all(axis=1)
        assert np.all(outside[~reach])  # an unreachable piece is marked outside
        assert np.all(np.isnan(rows[~reach]))
        # The constants row: numpy's box row of the interval-IK box (max over the interval's pieces).
        ref = _box_rows(_entries_for(robot), constants.lipschitz, q_box.mean(axis=-1), 0.5 * (q_box[..., 1] - q_box[..., 0]))
        ref = ref.reshape(kk, ns, -1).max(axis=1)
        inside = reach & ~outside
        np.testing.assert_allclose(rows[inside], ref[inside], rtol=1e-9, atol=1e-12)
        # Kinematic bounds hold along every provably regular piece.
        qd_n, qd_i, qdd_n, qdd_i = (np.asarray(a) for a in kin[:4])
        m_abs, inert = np.asarray(kin[4]), np.asarray(kin[5])
        regular = reach & (-rows[:, 0] > checker.sigma_tol) & np.isfinite(qd_n)
        # the signed inertial bound is the binding one somewhere (it is not vacuous)
        signed_wins += int(np.sum(inert[regular] < 0.9 * np.einsum("kij,kj->ki", m_abs[regular], qdd_i[regular])))
        assert np.all(np.isnan(qd_n[reach & ~(-rows[:, 0] > checker.sigma_tol)]))  # maybe singular: no bound
        for k in np.flatnonzero(regular):
            hp = hh[k] / ns
            for c in ctrl[k]:
                x = basis(3) @ c
                xd = basis(2) @ (3 * np.diff(c, axis=0)) / hp
                xdd = basis(1) @ (6 * np.diff(c, 2, axis=0)) / hp**2
                try:
                    _, qd, qdd = robot.task_to_joint(x, xd, xdd, check_limits=False)
                except Exception:
                    continue  # a sample the IK branch does not reach: nothing to compare
                tol = 1 + 1e-9
                assert np.linalg.norm(qd, axis=1).max() <= qd_n[k] * tol
                assert np.all(np.abs(qd).max(axis=0) <= qd_i[k] * tol)
                assert np.linalg.norm(qdd, axis=1).max() <= qdd_n[k] * tol
                assert np.all(np.abs(qdd).max(axis=0) <= qdd_i[k] * tol)
                m_q = np.stack([np.asarray(robot.mass_matrix(qq)) for qq in robot.task_to_joint(x, xd, xdd, check_limits=False)[0]])
                assert np.all(np.abs(np.einsum("tij,tj->ti", m_q, qdd)).max(axis=0) <= inert[k] * tol)  # |(M(q) qdd)_i|
                tested += 1
    assert tested > 20 and signed_wins > 0


def test_nan_control_points_raise_instead_of_rejecting():
    robot, constants = robot_and_constants("planar3dof")
    deformed = deform("planar3dof", [0.02, 0.0, 0.1])
    checker = FeasibilityChecker(robot, constants, robot.gains.kp, robot.gains.kv, DisturbanceBound.linf(robot.disturbance.linf))
    ctrl = np.array(deformed.ctrl)
    ctrl[3, 1, 0] = np.nan
    from types import SimpleNamespace

    bad = SimpleNamespace(t_grid=deformed.t_grid, x_range=deformed.x_range, xd_bound=deformed.xd_bound, xdd_bound=deformed.xdd_bound, ctrl=ctrl)
    with pytest.raises(InputError, match="NaN"):
        checker.check(bad)
    with pytest.raises(InputError, match="ctrl"):
        checker.check(SimpleNamespace(**{**vars(bad), "ctrl": ctrl[:-1]}))
    good = {**vars(bad), "ctrl": np.array(deformed.ctrl)}
    with pytest.raises(InputError, match="strictly increasing"):  # the compiled route must not take it
        checker.check(SimpleNamespace(**{**good, "t_grid": deformed.t_grid[::-1].copy()}))
    with pytest.raises(InputError, match="at least 2 times"):
        checker.check(SimpleNamespace(t_grid=np.zeros(1), x_range=np.zeros((0, 3, 2)), xd_bound=np.zeros(0), xdd_bound=np.zeros(0), ctrl=np.zeros((0, 4, 3))))


def _reduce_pieces(checker, rows: np.ndarray, pieces: int) -> np.ndarray:
    """The reduction of every ``pieces`` consecutive piece rows to their interval's row, as
    check.c's fold and interval verdict define it, written here in numpy as an independent
    reference: the max of every column (NaN wins), each joint's terms from the
    last piece with its largest bound (a NaN bound is the largest), the speed-dependent limit at
    the interval's speed bound, and ``fail`` also where the bound exceeds it."""
    n = checker.robot.dof
    o = 1 + 5 * n
    kk = rows.shape[0] // pieces
    groups = rows.reshape(kk, pieces, -1)
    out = np.max(groups, axis=1)  # NaN propagates
    bound = groups[:, :, o : o + n]
    key = np.where(np.isnan(bound), np.inf, bound)
    worst = pieces - 1 - np.argmax(key[:, ::-1, :], axis=1)  # the last of the largest
    terms = 1 + np.arange(5)[:, None] * n + np.arange(n)[None, :]
    for j in range(n):
        out[:, terms[:, j]] = groups[np.arange(kk), worst[:, j]][:, terms[:, j]]
    lim = checker.robot.limits.torque
    if lim.type != "box":
        out[:, o + n : o + 2 * n] = lim.upper(lim.peak, lim.stall, lim.slope, out[:, o + 2 * n : o + 3 * n])
    over = ~(out[:, o : o + n] <= out[:, o + n : o + 2 * n]).all(axis=1)
    out[:, 0] = np.maximum(out[:, 0], over)
    return out


@pytest.mark.parametrize("name", ROBOTS)
def test_one_call_check_is_the_step_by_step_arithmetic(name):
    """With one piece per interval the compiled check (kernel and torque bounds fused) gives
    the numpy route's numbers; with more pieces its per-piece bounds are never looser.  The
    compiled first pass without screen or refinement reduces the pieces to their intervals
    exactly as the numpy reference does."""
    robot, constants = robot_and_constants(name)
    rng = np.random.default_rng(11)
    n = robot.dof
    for subdivide in (1, 2):
        checker = FeasibilityChecker(
            robot, constants, robot.gains.kp, robot.gains.kv, DisturbanceBound.from_robot(robot), subdivide=subdivide, max_subdivide=subdivide,
            screen=False,
        )
        per_piece = checker._fused_evaluator()
        for _ in range(4):
            deformed = deform(name, rng.uniform(-0.04, 0.04, n), rng.uniform(-0.1, 0.1, n))
            t_grid, ctrl, _, _ = checker._validated_ctrl(deformed.t_grid, deformed.ctrl, deformed.xd_bound, deformed.xdd_bound)
            sub = checker._cut(ctrl, subdivide).reshape(-1, 4, n)
            leaves = checker._eval_pieces(per_piece, sub.reshape(sub.shape[0], -1), np.repeat(np.diff(t_grid) / subdivide, subdivide)).copy()
            out = _reduce_pieces(checker, leaves, subdivide)
            # the compiled first pass (pieces cut and reduced in check.c) is the same numbers
            code, res, _ = checker._first_pass()(np.ascontiguousarray(ctrl), np.ascontiguousarray(t_grid))
            o = 1 + 5 * n
            if code == 0:  # its report's columns: q_lo, not -q_lo
                res[:, o + 3 * n : o + 4 * n] *= -1
            assert code in (0, 5, 6)
            np.testing.assert_allclose(res, out, rtol=1e-9, atol=1e-12)
            step = checker.report(checker.prepare_deformed(deformed, refine=False))
            o = 1 + 5 * n
            bound, limit, speed = out[:, o : o + n], out[:, o + n : o + 2 * n], out[:, o + 2 * n : o + 3 * n]
            terms = out[:, 1:o].reshape(-1, 5, n).transpose(1, 0, 2)
            ok = np.isfinite(step.bound).all(axis=1)
            assert ok.any()
            if subdivide == 1:
                for a, b in ((bound, step.bound), (limit, step.limit), (speed, step.joint_speed), (terms, step.terms)):
                    np.testing.assert_allclose(a[..., ok, :] if a.ndim == 3 else a[ok], b[..., ok, :] if b.ndim == 3 else b[ok], rtol=1e-9, atol=1e-9)
            else:  # per-piece bounds: at most the bound of the pieces' worst case
                assert np.all(bound[ok] <= step.bound[ok] * (1 + 1e-9))
                np.testing.assert_allclose(speed[ok], step.joint_speed[ok], rtol=1e-9, atol=1e-12)
            np.testing.assert_allclose(terms.sum(axis=0)[ok] / constants.gain, bound[ok], rtol=1e-9)
            # the verdict column: an interval passes exactly when it is regular and within its limits
            assert np.array_equal(out[:, 0] > 0, ~((bound <= limit).all(axis=1) & ok & ~step.prepared.singular))
            report = checker.check(deformed)
            if step.accepted:
                assert report.accepted and report.prepared is None  # took the one-call route
                assert report.joint_range.shape == (deformed.n_intervals, n, 2)
            elif report.accepted:
                assert np.all(bound <= limit)


@pytest.mark.parametrize("name", ROBOTS)
def test_with_gains_is_a_new_checker_at_those_gains(name):
    """with_gains gives a checker whose check (the compiled first pass included) equals a new
    checker's at those gains, and leaves the original's gains and results unchanged."""
    robot, constants = robot_and_constants(name)
    dist = DisturbanceBound.from_robot(robot)
    kp, kv = robot.gains.kp, robot.gains.kv
    checker = FeasibilityChecker(robot, constants, kp, kv, dist)
    deformed = deform(name, np.full(robot.dof, 0.02), np.full(robot.dof, 0.1), 2)
    before = checker.check(deformed)
    soft = (0.5 * np.asarray(kp), 2 * np.sqrt(0.5 * np.asarray(kp)))  # critically damped
    other = checker.with_gains(*soft)
    fresh = FeasibilityChecker(robot, constants, *soft, dist).check(deformed)
    after = other.check(deformed)
    assert before.accepted and fresh.accepted  # the compiled route's reports (a reject takes the numpy route)
    assert not np.allclose(fresh.bound, before.bound)  # the gains matter to this motion
    np.testing.assert_array_equal(after.bound, fresh.bound)
    np.testing.assert_array_equal(other.kp, soft[0])
    np.testing.assert_array_equal(checker.kp, kp)
    np.testing.assert_array_equal(checker.check(deformed).bound, before.bound)
    # the batched ratio is the report's worst ratio, candidate by candidate
    prep = checker.prepare_deformed(deformed)
    ratios = checker.bound_ratios(prep, np.stack([kp, soft[0]]))
    assert ratios[0] == pytest.approx(checker.report(prep).worst_ratio, rel=1e-12)
    assert ratios[1] == pytest.approx(other.report(prep).worst_ratio, rel=1e-12)
    with pytest.raises(InputError, match="critically damped"):
        checker.with_gains(kp, 2 * kv)


@pytest.mark.parametrize("name", ROBOTS)
def test_a_check_stopped_at_a_piece_that_cannot_pass_rejects_what_the_full_refinement_rejects(name):
    """The compiled check stops at the first piece that cannot pass (the finest width, or a cut
    that improved it by less than its excess): its reject is one that the step-by-step route,
    refining every failing interval as far as it goes, gives too; the reject's bounds are
    finite, some exceed their limits, and its reason says where the check stopped."""
    robot, constants = robot_and_constants(name)
    checker = FeasibilityChecker(robot, constants, robot.gains.kp, robot.gains.kv, DisturbanceBound.from_robot(robot))
    rng = np.random.default_rng(3)
    n = robot.dof
    stopped = 0
    for vel in np.linspace(0.5, 3.0, 20):
        deformed = deform(name, rng.uniform(-0.1, 0.1, n), rng.uniform(-vel, vel, n), 2)
        rep = checker.check(deformed)
        if rep.accepted or "the check stopped" not in rep.reason:
            continue
        stopped += 1
        assert rep.status is FeasibilityStatus.TORQUE_LIMIT and rep.prepared is None
        assert np.isfinite(rep.bound).all() and (rep.bound > rep.limit).any() and rep.worst_ratio > 1
        full = checker.report(checker.prepare_deformed(deformed))
        assert not full.accepted
    assert stopped >= 3
