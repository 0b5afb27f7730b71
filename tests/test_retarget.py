"""retarget(): the online pipeline end to end, its fallback chain, rejects and bad input."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

import deformopt
from deformopt.errors import InputError, LibraryError, UnreachableError
from deformopt.retarget import FallbackKind, GainSet, Retargeter, RetargetSettings, retarget
from deformopt.feasibility import TERMS
from deformopt.simulate import Disturbance

PAPER_START = np.array([0.0, 0.30, math.pi / 4])
PAPER_GOAL = np.array([-0.23, 0.56, 0.64])


@pytest.fixture(scope="module")
def planar():
    # No deadline: these tests are about the steps' verdicts, on a machine shared with others.
    return Retargeter("planar3dof", settings=RetargetSettings(deadline=None))


@pytest.fixture(scope="module")
def scara():
    return Retargeter("scara", settings=RetargetSettings(deadline=None))


def _assert_sound_in_closed_loop(res, seeds=(0, 1)):
    """Simulated commanded torque stays under the per-interval bound and inside the limits.

    Disturbances inside the assumed class: random amplitude-bounded, and a constant one at
    the bound (the worst case for the position error).
    """
    delta = np.asarray(res.disturbance.bound, dtype=float)
    runs = [res.simulate(seed=s) for s in seeds] + [res.simulate(disturbance=Disturbance.bang_bang(delta))]
    for log in runs:
        bound = res.torque_bound_at(log.t)
        assert np.all(np.abs(log.tau_cmd) <= bound), "a simulated torque exceeded its proven bound"
        lo, hi = res.robot.torque_limits(log.qd_true)
        assert np.all(log.tau_cmd <= hi + 1e-9) and np.all(log.tau_cmd >= lo - 1e-9)
        assert not log.saturated.any()


def test_library_forms_and_attributes(planar):
    lib = planar.library
    assert isinstance(lib, deformopt.library.Library)
    assert Retargeter(lib).library is lib
    assert Retargeter(lib.path).library.robot_name == "planar3dof"
    assert planar.robot.name == "planar3dof" and len(lib) > 0


def test_paper_start_to_deformed_goal_at_rest_is_accepted_and_sound(planar):
    res = planar(PAPER_START, PAPER_GOAL)
    assert res.accepted and res.fallbacks[0].kind is FallbackKind.DIRECT
    assert res.trajectory is not None and res.report.accepted
    # the boundary states are met exactly by the deformed trajectory
    x, xd, _ = res.evaluate([res.t[0], res.t[-1]])
    np.testing.assert_allclose(x, [PAPER_START, PAPER_GOAL], atol=1e-9)
    np.testing.assert_allclose(xd, 0.0, atol=1e-9)
    # sampled at the controller rate, joint space consistent with task space
    assert np.allclose(np.diff(res.t)[:-1], 1e-3)
    np.testing.assert_allclose(res.robot.forward_kinematics(res.q), res.x, atol=1e-9)
    assert np.all(np.asarray(res.report.bound) <= np.asarray(res.report.limit))
    _assert_sound_in_closed_loop(res)


def test_scara_accepted_motion_is_sound(scara):
    res = scara([0.8, 0.3], [0.2, 0.85])
    assert res.accepted
    _assert_sound_in_closed_loop(res)


def test_module_level_retarget_uses_the_shipped_library():
    res = retarget("scara", [0.8, 0.3], [0.2, 0.85])
    assert deformopt.retarget("scara", [0.8, 0.3], [0.2, 0.85]).accepted  # the module is callable too
    assert res.accepted and res.robot.name == "scara"


def test_retune_fallback(planar):
    """Gains far too soft fail the check; the minimax re-tuning finds gains that pass."""
    kp = np.full(3, 5.0)
    # Zero error at the start: a robot *held* by these soft gains would start 0.4 rad off
    # (delta / kp), which no gains can switch from safely (the default "held" contract).
    rt = Retargeter(planar.library, gains=GainSet(kp, 2 * np.sqrt(kp)), settings=RetargetSettings(entries=1, initial_error="zero", order=("direct", "retune"), deadline=None))
    res = rt(PAPER_START, PAPER_GOAL)
    kinds = [f.kind for f in res.fallbacks]
    assert kinds == [FallbackKind.DIRECT, FallbackKind.RETUNE]
    assert res.fallbacks[0].pieces == rt.checker.max_subdivide  # the direct check is the fully refined one
    assert not res.fallbacks[0].accepted and res.accepted and res.fallbacks[-1].kind is FallbackKind.RETUNE
    assert np.all(res.gains.kp > kp) and np.allclose(res.gains.kv, 2 * np.sqrt(res.gains.kp))
    lo, hi = rt.robot.gains.kp_min, rt.robot.gains.kp_max
    assert np.all(res.gains.kp >= lo - 1e-9) and np.all(res.gains.kp <= hi + 1e-9)
    _assert_sound_in_closed_loop(res, seeds=(0,))


def test_more_segments_fallback(planar):
    """A disturbance bound at which 64 pieces per interval are not tight enough but 256 are."""
    # (15-19 rad/s^2 bounds that window for this entry: 15 passes at 64 pieces, 19 fails at 256.)
    rt = Retargeter(planar.library, disturbance=[17.0] * 3, settings=RetargetSettings(entries=1, order=("direct", "segments"), deadline=None))
    res = rt(PAPER_START, PAPER_GOAL)
    assert [f.kind for f in res.fallbacks] == [FallbackKind.DIRECT, FallbackKind.SEGMENTS]
    assert res.fallbacks[1].worst_ratio < res.fallbacks[0].worst_ratio  # finer pieces never loosen
    assert res.accepted
    _assert_sound_in_closed_loop(res, seeds=(0,))


def test_next_entry_fallback(planar):
    """The nearest entry rides its joint-3 limit after deformation; a farther entry does not."""
    res = planar(PAPER_START, PAPER_GOAL, goal_vel=[-0.2, 0.2, 0.0])
    kinds = [f.kind for f in res.fallbacks]
    assert res.accepted and kinds[-1] is FallbackKind.NEXT_ENTRY
    assert res.entry != res.fallbacks[0].entry
    assert "joint" in res.fallbacks[0].detail
    _assert_sound_in_closed_loop(res, seeds=(0,))


def test_opt_in_dircol_resolve_after_the_entries(planar):
    """With one entry allowed, its deformation crosses joint 3's limit; the opt-in re-solve
    (planned inside the limits by a margin) passes the same check, and is sound in closed loop."""
    request = (PAPER_START, PAPER_GOAL, None, [-0.2, 0.2, 0.0])
    plain = Retargeter(planar.library, settings=RetargetSettings(entries=1, deadline=None))(*request)
    assert not plain.accepted and "joint 3" in plain.reason
    assert all(f.kind is not FallbackKind.RESOLVE for f in plain.fallbacks)  # off by default
    res = Retargeter(planar.library, settings=RetargetSettings(entries=1, resolve=True, deadline=None))(*request)
    assert res.accepted and res.fallbacks[-1].kind is FallbackKind.RESOLVE and res.entry is None
    assert "re-solve" in res.reason and res.timings.resolve > 0
    lim = planar.robot.limits
    q = res.report.joint_range
    assert np.all(q[..., 0] >= lim.q_min - planar.settings.joint_tolerance) and np.all(q[..., 1] <= lim.q_max + planar.settings.joint_tolerance)
    np.testing.assert_allclose(res.x[[0, -1]], [PAPER_START, PAPER_GOAL], atol=1e-6)
    _assert_sound_in_closed_loop(res, seeds=(0,))


def test_goal_beyond_the_speed_limits_is_rejected_at_once(planar):
    # The paper's deformed goal velocity needs qd2 = -6.05 rad/s at that pose (limit 5 rad/s).
    res = planar(PAPER_START, PAPER_GOAL, goal_vel=[-0.53, 0.66, 0.03])
    assert not res.accepted and res.fallbacks == () and res.trajectory is None
    assert "qd2 = -6.05 rad/s" in res.reason and "speed limit" in res.reason


def test_too_violent_goal_is_rejected_with_the_dominant_term(planar):
    # Inside the speed limits (0.8x the paper's goal velocity is a library entry's) but in 0.3 s,
    # faster than the library's fastest entries (0.5 s): the torque bound is far over the limit.
    res = planar(PAPER_START, PAPER_GOAL, goal_vel=[-0.53 * 0.8, 0.66 * 0.8, 0.03 * 0.8], duration=0.3)
    assert not res.accepted
    assert res.reason.startswith("rejected") and "dominant term: inertial" in res.reason
    # a reject carries nothing that could be executed
    assert res.trajectory is None and res.t is None and res.q is None and res.x is None
    for call in (lambda: res.evaluate([0.0]), lambda: res.simulate(), lambda: res.to_csv("x.csv"), lambda: res.torque_bound_at([0.0])):
        with pytest.raises(InputError, match="rejected"):
            call()
    assert len(res.fallbacks) >= 2 and not any(f.accepted for f in res.fallbacks)
    json.dumps(res.to_dict())  # still reportable


def test_bad_input_raises_before_any_work(planar):
    with pytest.raises(InputError, match="NaN"):
        planar(PAPER_START, [np.nan, 0.5, 0.6])
    with pytest.raises(InputError, match="shape"):
        planar(PAPER_START, [0.1, 0.5])
    with pytest.raises(UnreachableError) as exc:
        planar(PAPER_START, [1.5, 0.5, 0.6])
    assert exc.value.distance > 0.5
    with pytest.raises(InputError, match="duration"):
        planar(PAPER_START, PAPER_GOAL, duration=-1.0)
    # non-finite velocities are input errors, not speed rejects, however the compiled front sees them
    for bad in ([np.inf, 0.0, 0.0], [0.0, -np.inf, 0.0], [np.nan, 0.0, 0.0]):
        with pytest.raises(InputError, match="goal_vel"):
            planar(PAPER_START, PAPER_GOAL, goal_vel=bad)
        with pytest.raises(InputError, match="start_vel"):
            planar(PAPER_START, PAPER_GOAL, start_vel=bad)
    with pytest.raises(InputError, match="goal"):
        planar(PAPER_START, [np.inf, 0.5, 0.6])
    with pytest.raises(InputError):
        Retargeter("planar3dof", disturbance=[-1.0, 1.0, 1.0])
    with pytest.raises(InputError):
        RetargetSettings(entries=0)


def test_library_for_another_robot_is_refused(planar):
    heavier = planar.robot.with_effect("payload", mass=1.0)
    with pytest.raises(LibraryError, match="fingerprint"):
        Retargeter(planar.library, robot=heavier)
    other_arm = deformopt.models.robot_from_dict({**planar.robot.to_dict(), "kinematics": {**planar.robot.to_dict()["kinematics"], "link_lengths": [0.36, 0.30, 0.12]}})
    with pytest.raises(LibraryError, match="kinematics"):
        Retargeter(planar.library, robot=other_arm, allow_model_update=True)


def test_a_reidentified_model_is_checked_with_its_own_dynamics(planar):
    """With a 1 kg payload the same deformed motion needs more torque: the check uses the new model."""
    heavier = planar.robot.with_effect("payload", mass=1.0)
    rt = Retargeter(planar.library, robot=heavier, allow_model_update=True)
    assert rt.model_updated and rt.robot is heavier
    a = planar(PAPER_START, PAPER_GOAL)
    from deformopt.feasibility import FeasibilityChecker

    def unrefined(r):  # the same pieces everywhere, so the two bounds are comparable interval by interval
        return FeasibilityChecker(r.robot, r.constants, r.gains.kp, r.gains.kv, r.disturbance, subdivide=2, max_subdivide=2)

    nominal = unrefined(planar).check(a.trajectory)
    loaded = unrefined(rt).check(a.trajectory)
    # joint 1 carries the payload's weight: its gravity term changes on every interval and grows
    # overall (not on every interval: at some poses the payload's moment opposes the links')
    g0, g1 = (r.terms[TERMS.index("gravity"), :, 0] for r in (nominal, loaded))
    assert np.all(np.abs(g1 - g0) > 1e-3 * g0) and g1.mean() > 1.2 * g0.mean()
    assert loaded.bound[:, 0].mean() > nominal.bound[:, 0].mean()
    b = rt(PAPER_START, PAPER_GOAL)
    if b.accepted:  # whatever the verdict, an accepted motion must be sound for the new plant
        _assert_sound_in_closed_loop(b, seeds=(0,))


def test_json_and_csv_outputs(planar, tmp_path):
    res = planar(PAPER_START, PAPER_GOAL)
    d = json.loads(json.dumps(res.to_dict(samples=True)))
    assert d["accepted"] and d["gains"]["kp"] == [1369.0, 1089.0, 841.0]
    assert d["disturbance"]["mode"] == "linf" and len(d["samples"]["q"]) == len(res.t)
    K = res.trajectory.n_intervals
    assert np.shape(d["report"]["bound"]) == (K, 3) and np.shape(d["report"]["limit"]) == (K, 3)
    assert d["report"]["status"] == "ACCEPTED" and set(np.ravel(d["report"]["dominant"])) <= {"inertial", "feedback", "coriolis", "gravity", "friction"}
    path = res.to_csv(tmp_path / "traj.csv")
    data = np.loadtxt(path, delimiter=",", comments="#", skiprows=5)
    np.testing.assert_allclose(data[:, 0], res.t)
    np.testing.assert_allclose(data[:, -9:-6], res.q, atol=1e-9)


def test_cli_retarget_json(capsys):
    from deformopt.cli import main

    rc = main(["retarget", "scara", "--goal", "0.2,0.85", "--json"])
    out = json.loads(capsys.readouterr().out)
    assert rc == 0 and out["accepted"] and out["robot"] == "scara"
    rc = main(["retarget", "planar3dof", "--goal", "2,0,0"])
    assert rc == 2 and "outside the workspace" in capsys.readouterr().err
    # negative numbers after an option are a vector, not another option
    rc = main(["retarget", "planar3dof", "--goal", "-0.23,0.56,0.64", "--goal-vel", "-0.53,0.66,0.03", "--json"])
    out = json.loads(capsys.readouterr().out)
    assert rc == 1 and not out["accepted"] and out["goal"] == [-0.23, 0.56, 0.64]


@pytest.mark.parametrize("which", ["planar", "scara"])
def test_the_compiled_front_agrees_with_the_numpy_ik(which, request):
    """The request's joint states from the one compiled call equal robot.inverse_kinematics /
    inverse_velocity; every pose it does not flag is one the numpy route accepts, and it
    flags (sending the request down the numpy route, which raises) every pose that route
    refuses: outside the workspace, outside the joint limits, singular; and its speed flag is
    the boundary speed test's verdict."""
    from deformopt.errors import DeformoptError

    rt = request.getfixturevalue(which)
    robot, reg = rt.robot, rt.library.region
    rng = np.random.default_rng(11)
    seen = {"passed": 0, "flagged": 0, "fast": 0}
    for _ in range(1500):
        poses = rng.uniform(reg.x_min - 0.3, reg.x_max + 0.3, (2, robot.task_dim))
        vel = rng.normal(0.0, rng.choice([0.3, 3.0]), (2, robot.task_dim)) * (rng.uniform() < 0.5)
        states = np.vstack([poses, vel])
        got = rt.front.joint_states(states)
        try:
            q = robot.inverse_kinematics(poses)
            qd = robot.inverse_velocity(q, vel) if vel.any() else np.zeros_like(q)
        except DeformoptError:
            assert got is None, states
            seen["flagged"] += 1
            continue
        if got is not None:
            seen["passed"] += 1
            n = robot.dof
            np.testing.assert_allclose(got[: 2 * n].reshape(2, n), q, rtol=0, atol=1e-12)
            np.testing.assert_allclose(got[2 * n : 4 * n].reshape(2, n), qd, rtol=1e-12, atol=1e-12)
            assert (got[4 * n + 1] != 0) == bool((np.abs(qd) > robot.limits.qd_max).any())
            seen["fast"] += got[4 * n + 1] != 0
    assert seen["passed"] > 300 and seen["flagged"] > 300 and seen["fast"] > 20
    # A stretched arm (sin q2 = 0) at rest is fine for the numpy route, so the flag only reroutes it.
    stretched = robot.forward_kinematics(np.zeros(robot.dof))
    assert rt.front.joint_states(np.vstack([stretched, stretched, np.zeros((2, robot.task_dim))])) is None
