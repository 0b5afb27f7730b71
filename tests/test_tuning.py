"""Minimax PD-gain re-tuning (P37): optimality against sampling, soundness of the new gains."""

from __future__ import annotations

import sys
import pathlib

import numpy as np
import pytest

sys.path.insert(0, str(pathlib.Path(__file__).parent))

from test_feasibility import ROBOTS, _assert_sound, deform, robot_and_constants  # noqa: E402

from deformopt.errors import InputError, TuningError  # noqa: E402
from deformopt.feasibility import DisturbanceBound, FeasibilityChecker, FeasibilityStatus  # noqa: E402
from deformopt.simulate import Disturbance  # noqa: E402
from deformopt.tuning import TuningSettings, TuningStatus, retune  # noqa: E402


def _checker(robot, constants, kp, dist, **kw):
    kp = np.asarray(kp, float)
    return FeasibilityChecker(robot, constants, kp, 2.0 * np.sqrt(kp), dist, **kw)


@pytest.mark.parametrize("name", ROBOTS)
def test_linf_without_initial_error_goes_to_the_largest_gains(name):
    """All linf bounds fall with kp (u is gain independent), so the minimax is kp_max."""
    robot, constants = robot_and_constants(name)
    deformed = deform(name, np.zeros(robot.dof))
    checker = _checker(robot, constants, robot.gains.kp, DisturbanceBound.linf(robot.disturbance.linf))
    res = retune(checker, deformed)
    assert res.status is TuningStatus.FEASIBLE
    assert np.allclose(res.kp, robot.gains.kp_max)
    assert np.allclose(res.kv, 2.0 * np.sqrt(res.kp))
    assert res.objective <= res.initial_objective
    # The caller's checker is untouched.
    assert np.allclose(checker.kp, robot.gains.kp)


def test_paper_mode_retuning_turns_a_reject_into_a_sound_accept():
    robot, constants = robot_and_constants("planar3dof")
    deformed = deform("planar3dof", np.zeros(3))
    dist = DisturbanceBound.paper(0.2)
    checker = _checker(robot, constants, robot.gains.kp_max, dist)
    before = checker.check(deformed)
    assert before.status is FeasibilityStatus.TORQUE_LIMIT
    res = retune(checker, deformed, report=before)
    assert res.status is TuningStatus.FEASIBLE and res.report.accepted
    assert res.objective < 1.0 < res.initial_objective
    assert np.all(res.kp >= robot.gains.kp_min) and np.all(res.kp <= robot.gains.kp_max)
    # The report is a real check at the new gains (reusing intervals refined at the old gains,
    # so never looser than a fresh check), and the closed loop at them is sound.
    again = _checker(robot, constants, res.kp, dist).check(deformed)
    assert again.accepted and np.all(res.report.bound <= again.bound * (1 + 1e-9))
    tuned = _checker(robot, constants, res.kp, dist)
    sims = [Disturbance.energy(constants.minv * dist.bound, deformed.duration, seed=s, hold=0.02) for s in range(2)]
    assert _assert_sound(robot, tuned, deformed, sims)


@pytest.mark.parametrize("name", ROBOTS)
def test_minimax_is_not_beaten_by_random_gains(name):
    robot, constants = robot_and_constants(name)
    deformed = deform(name, np.r_[0.04, -0.04, 0.1][: robot.dof], 0.05 * np.ones(robot.dof), 2)
    dist = DisturbanceBound.paper(0.1)
    checker = _checker(robot, constants, robot.gains.kp, dist)
    res = retune(checker, deformed)
    rng = np.random.default_rng(7)
    lo, hi = np.log(robot.gains.kp_min), np.log(robot.gains.kp_max)
    samples = np.exp(lo + rng.uniform(0, 1, (200, robot.dof)) * (hi - lo))
    prep = checker.prepare_deformed(deformed)
    assert res.objective <= checker.bound_ratios(prep, samples).min() * (1 + 1e-3)


def test_no_gains_in_range_is_reported_and_can_raise():
    robot, constants = robot_and_constants("planar3dof")
    deformed = deform("planar3dof", np.zeros(3))
    checker = _checker(robot, constants, robot.gains.kp, DisturbanceBound.paper(0.5))
    res = retune(checker, deformed, settings=TuningSettings(grid=8, refine=0, sweeps=2))
    assert res.status is TuningStatus.INFEASIBLE
    assert res.status.value == "no gains in range make this feasible"
    assert not res.report.accepted
    with pytest.raises(TuningError):
        res.raise_for_status()


def test_singular_motion_is_not_applicable():
    robot, constants = robot_and_constants("scara")
    r_out = float(np.sum(robot.kinematics.link_lengths))
    t = np.linspace(0.0, 2.0, 21)
    s = np.sin(np.pi * t / 2.0)
    x = np.stack([0.9 + (r_out - 0.9) * s, np.zeros_like(t)], axis=1)
    from deformopt.lte import spline_deformation

    deformed = spline_deformation(t, x, np.gradient(x, t, axis=0), start=x[0], goal=x[-1])
    res = retune((robot, constants), deformed)
    assert res.status is TuningStatus.NOT_APPLICABLE
    with pytest.raises(TuningError):
        res.raise_for_status()


def test_bad_ranges_raise():
    robot, constants = robot_and_constants("scara")
    deformed = deform("scara", np.zeros(2))
    checker = _checker(robot, constants, robot.gains.kp, DisturbanceBound.linf(robot.disturbance.linf))
    with pytest.raises(InputError):
        retune(checker, deformed, kp_min=[0.0, 10.0])
    with pytest.raises(InputError):
        retune(checker, deformed, kp_min=[100.0, 100.0], kp_max=[50.0, 200.0])
    with pytest.raises(InputError):
        retune("not a checker", deformed)
    with pytest.raises(InputError):
        TuningSettings(grid=2)


@pytest.mark.parametrize("name", ["planar3dof", "scara"])
def test_retuning_leaves_the_callers_checker_alone(name):
    """The tuner never changes the checker it was given (it checks with with_gains' new
    checkers): that checker checks at its own gains afterwards."""
    robot, constants = robot_and_constants(name)
    checker = FeasibilityChecker(robot, constants, robot.gains.kp, robot.gains.kv, DisturbanceBound.from_robot(robot))
    deformed = deform(name, np.zeros(robot.dof))
    before = checker.check(deformed)
    assert before.accepted and before.prepared is None  # the compiled route, whose compiled code the tuner's checkers share
    tuned = retune(checker, deformed)
    assert tuned.feasible and not np.allclose(tuned.kp, robot.gains.kp)
    after = checker.check(deformed)
    assert np.array_equal(after.kp, robot.gains.kp)
    np.testing.assert_array_equal(after.bound, before.bound)
    assert after.status is before.status


def test_a_deadline_stops_the_search_with_the_best_gains_so_far_and_says_so():
    """retune(deadline=...) evaluates no batch after the deadline: a deadline already past leaves
    the search at its first evaluations, the verdict is still the real check at the gains
    returned, and the note names the deadline; without one the search runs to its end."""
    import time

    robot, constants = robot_and_constants("scara")
    checker = FeasibilityChecker(robot, constants, robot.gains.kp, robot.gains.kv, DisturbanceBound.linf(robot.disturbance.linf))
    deformed = deform("scara", [0.05, -0.08], [-0.03, -0.6], segments=2)
    full = retune(checker, deformed)
    cut = retune(checker, deformed, deadline=time.perf_counter() - 1.0)
    assert "deadline" in cut.note and "deadline" not in full.note
    assert cut.evaluations < full.evaluations and cut.objective >= full.objective
    again = checker.with_gains(cut.kp, cut.kv).check(deformed)
    assert again.accepted == (cut.status is TuningStatus.FEASIBLE)
    for bad in ("soon", float("nan")):
        with pytest.raises(InputError, match="deadline"):
            retune(checker, deformed, deadline=bad)
