"""Hidden effects in simulated plants: diagnosed, identified, and the error falls to the noise floor.

Each log comes from :func:`deformopt.validation.simulate_log`: a Fourier excitation tracked in
closed loop by a computed-torque controller with the nominal model, while the plant has the hidden
effect, with 17-bit encoder quantisation, velocity noise and torque noise (0.1 % of the largest
torque limit).  The joints an effect must be found on follow from physics, not from a list: a
joint whose torque the effect changes by more than one noise floor (RMS over the log) must be
flagged, one it changes by less than a tenth of a noise floor must not.

Parameter tolerances (on joints where the effect is at least twice the noise floor): friction
coefficients, inertias, payload mass and delays within 8 %; torque gains within 10 % of their
deviation from 1; joint offsets within 10 %; payload offset within 5 mm; Stribeck amplitude within
25 % and velocity within 35 % (the Stribeck curve is seen only near velocity reversals).
"""

from __future__ import annotations

import numpy as np
import pytest

from deformopt import load_robot
from deformopt.validation import LogSettings, diagnose, fit, plant_with, simulate_log
from deformopt.models import EFFECTS
from deformopt.validation.diagnose import CANDIDATES, COMPOSITES

DURATION = 4.0

# id -> (robot, hidden effects, log velocities)
CASES = {
    "scara-coulomb-large": ("scara", {"coulomb_friction": {"coefficient": [3.0, 1.5]}}, False),
    "scara-coulomb-small": ("scara", {"coulomb_friction": {"coefficient": [0.8, 0.5]}}, True),
    "scara-viscous": ("scara", {"viscous_friction": {"coefficient": [4.0, 2.0]}}, True),
    "scara-stribeck": ("scara", {"stribeck_friction": {"amplitude": [4.0, 2.0], "velocity": [0.1, 0.12]}}, False),
    "scara-armature": ("scara", {"armature": {"inertia": [1.0, 0.5]}}, False),
    "scara-payload": ("scara", {"payload": {"mass": 3.0, "offset": [0.05, 0.02]}}, True),
    "scara-offset": ("scara", {"joint_offset": {"offset": [0.0, 0.08]}}, False),
    "scara-gain-large": ("scara", {"torque_gain": {"gain": [0.92, 1.06]}}, True),
    "scara-gain-small": ("scara", {"torque_gain": {"gain": [0.98, 1.015]}}, False),
    "scara-delay": ("scara", {"actuator_delay": {"delay": [0.004, 0.003]}}, False),
    "planar-coulomb": ("planar3dof", {"coulomb_friction": {"coefficient": [0.3, 0.2, 0.1]}}, True),
    "planar-viscous": ("planar3dof", {"viscous_friction": {"coefficient": [0.4, 0.3, 0.1]}}, False),
    "planar-stribeck": ("planar3dof", {"stribeck_friction": {"amplitude": [0.5, 0.4, 0.15], "velocity": [0.25, 0.25, 0.3]}}, True),
    "planar-armature": ("planar3dof", {"armature": {"inertia": [0.36, 0.26, 0.08]}}, True),
    "planar-payload-light": ("planar3dof", {"payload": {"mass": 0.2, "offset": [0.03, 0.0]}}, False),
    "planar-payload-heavy": ("planar3dof", {"payload": {"mass": 1.0, "offset": [0.05, 0.01]}}, True),
    "planar-offset": ("planar3dof", {"joint_offset": {"offset": [0.02, -0.03, 0.02]}}, True),
    "planar-gain": ("planar3dof", {"torque_gain": {"gain": [0.95, 1.05, 0.96]}}, False),
    "planar-delay": ("planar3dof", {"actuator_delay": {"delay": [0.003, 0.003, 0.002]}}, True),
}

_cache: dict = {}


def _case(case_id):
    """(nominal, plant, log, diagnosis, fit result, per-joint effect RMS), computed once per case."""
    if case_id not in _cache:
        robot_name, hidden, velocities = CASES[case_id]
        robot = load_robot(robot_name)
        seed = sorted(CASES).index(case_id)
        mlog = simulate_log(robot, hidden, LogSettings(duration=DURATION, velocities=velocities, seed=seed))
        diag = diagnose(robot, mlog)
        (effect,) = hidden
        result = fit(robot, mlog, add=[effect])
        _cache[case_id] = (robot, plant_with(robot, hidden), mlog, diag, result, _effect_rms(robot, plant_with(robot, hidden), diag))
    return _cache[case_id]


def _effect_rms(robot, plant, diag):
    """RMS per joint of the torque the hidden effect adds, on the log's states (physics, not the fit)."""
    rep = diag.comparison
    nominal = robot.inverse_dynamics(rep.q, rep.qd, rep.qdd)
    if plant.has_effect("actuator_delay"):
        d = plant.effect("actuator_delay").delay
        shifted = np.stack([np.interp(rep.t + d[j], rep.t, nominal[:, j]) for j in range(robot.dof)], axis=1)
        change = (shifted - nominal)[20:-20]
    else:
        change = plant.inverse_dynamics(rep.q, rep.qd, rep.qdd) - nominal
    return np.sqrt(np.mean(change**2, axis=0))


@pytest.mark.parametrize("case_id", sorted(CASES))
def test_hidden_effect_ranked_first_on_the_right_joints(case_id):
    robot, plant, mlog, diag, _, effect_rms = _case(case_id)
    (effect,) = CASES[case_id][1]
    top = diag.ranking[0]
    assert diag.verdict == effect == top.effect, diag.summary()
    assert top.significant
    scores = [c.score for c in diag.ranking]
    assert scores == sorted(scores, reverse=True)
    floor = diag.noise_floor
    must = {j + 1 for j in np.flatnonzero(effect_rms > floor)}
    never = {j + 1 for j in np.flatnonzero(effect_rms < 0.1 * floor)}
    assert must, f"the case is too weak to test: effect rms {effect_rms} vs floor {floor}"
    assert must <= set(top.joints), (top.joints, effect_rms, floor)
    assert not (never & set(top.joints)), (top.joints, effect_rms, floor)
    assert np.all(top.rms_after < diag.rms_before + 1e-12)


@pytest.mark.parametrize("case_id", sorted(CASES))
def test_fit_recovers_parameters_and_reaches_the_noise_floor(case_id):
    robot, plant, mlog, diag, result, effect_rms = _case(case_id)
    (effect,) = CASES[case_id][1]
    strong = effect_rms > 2 * result.noise_floor
    truth = plant.effect(effect)
    got = result.robot.effect(effect)
    if effect in ("coulomb_friction", "viscous_friction"):
        np.testing.assert_allclose(got.coefficient[strong], truth.coefficient[strong], rtol=0.08)
    elif effect == "armature":
        np.testing.assert_allclose(got.inertia[strong], truth.inertia[strong], rtol=0.08)
    elif effect == "stribeck_friction":
        np.testing.assert_allclose(got.amplitude[strong], truth.amplitude[strong], rtol=0.25)
        np.testing.assert_allclose(got.velocity[strong], truth.velocity[strong], rtol=0.35)
    elif effect == "payload":
        assert got.mass_kg == pytest.approx(truth.mass_kg, rel=0.08)
        np.testing.assert_allclose(got.offset, truth.offset, atol=0.005)
    elif effect == "torque_gain":
        np.testing.assert_allclose(got.gain[strong], truth.gain[strong], atol=0.1 * np.max(np.abs(truth.gain - 1)))
    elif effect == "joint_offset":
        np.testing.assert_allclose(got.offset[strong], truth.offset[strong], rtol=0.1)
    elif effect == "actuator_delay":
        np.testing.assert_allclose(got.delay[strong], truth.delay[strong], rtol=0.08)
    # the error falls: nominal -> +effect, to within 1.5x the noise floor on held-out data
    nominal, final = result.ledger[0].rms, result.ledger[-1].rms
    assert np.all(final <= 1.5 * result.noise_floor), result.table()
    assert np.all(final[strong] < nominal[strong])
    # A better model has a smaller joint-acceleration disturbance bound where the effect acted.
    # Stribeck friction acts at low speed, where the peak residual sits in the stick regime that no
    # sign(qd) model captures: there delta must not grow, but need not fall.
    assert np.all(result.delta_after <= 1.05 * result.delta_before)
    if effect != "stribeck_friction":
        assert np.all(result.delta_after[strong] < result.delta_before[strong])
    np.testing.assert_allclose(result.robot.disturbance.linf, result.delta_after)


@pytest.mark.parametrize("robot_name, velocities", [("scara", False), ("planar3dof", True)])
def test_a_model_that_fits_gets_verdict_none(robot_name, velocities):
    robot = load_robot(robot_name)
    mlog = simulate_log(robot, {}, LogSettings(duration=DURATION, velocities=velocities, seed=11))
    diag = diagnose(robot, mlog)
    assert diag.verdict == "none", diag.summary()
    assert not any(c.significant for c in diag.ranking)
    assert np.all(diag.rms_before <= 1.2 * diag.noise_floor)
    out = diag.to_json()
    assert out["verdict"] == "none" and out["dof"] == robot.dof and set(EFFECTS) | {"inertial_parameters"} <= {c["effect"] for c in out["ranking"]} <= set(CANDIDATES)


@pytest.mark.parametrize(
    "robot_name, hidden",
    [
        ("scara", {"coulomb_friction": {"coefficient": [3.0, 1.5]}, "viscous_friction": {"coefficient": [4.0, 2.0]}}),
        ("planar3dof", {"payload": {"mass": 0.5, "offset": [0.03, 0.0]}, "coulomb_friction": {"coefficient": [0.3, 0.2, 0.1]}}),
    ],
)
def test_two_hidden_effects_are_found_one_after_the_other(robot_name, hidden):
    robot = load_robot(robot_name)
    mlog = simulate_log(robot, hidden, LogSettings(duration=DURATION, seed=5))
    first = diagnose(robot, mlog)
    if set(COMPOSITES.get(first.verdict, ())) == set(hidden):
        # Coulomb and viscous friction together, as the data say (issue 14): both at once
        both = fit(robot, mlog, add=list(hidden))
        assert np.all(both.ledger[-1].rms <= 1.5 * both.noise_floor), both.table()
        assert diagnose(both.robot, mlog).verdict == "none"
        return
    assert first.verdict in hidden
    step1 = fit(robot, mlog, add=[first.verdict])
    second = diagnose(step1.robot, mlog)
    (other,) = set(hidden) - {first.verdict}
    assert second.verdict == other, second.summary()
    both = fit(robot, mlog, add=[first.verdict, other])
    rms = [s.rms for s in both.ledger]
    assert len(rms) == 3 and np.all(rms[2] <= 1.5 * both.noise_floor), both.table()
    assert np.max(rms[0] / both.noise_floor) > np.max(rms[1] / both.noise_floor) > np.max(rms[2] / both.noise_floor)
    assert diagnose(both.robot, mlog).verdict == "none"


def test_score_covariance_matches_the_analytic_answers():
    """White noise: the OLS covariance s^2 (A^T A)^-1.  AR(1) noise (rho = 0.8): the long-run
    variance sigma^2 / (1 - rho)^2 / T of a mean, which the white-noise formula understates
    nine-fold.  Interleaved joints (two rows per sample) are grouped per sample."""
    from deformopt.validation.diagnose import _score_covariance

    rng = np.random.default_rng(3)
    T = 40_000
    ones = np.ones((T, 1))
    white = rng.normal(size=T)
    cov = _score_covariance(ones, white - white.mean(), 1)
    assert cov[0, 0] == pytest.approx(np.var(white) / T, rel=0.1)
    rho, e = 0.8, np.zeros(T)
    shocks = rng.normal(size=T)
    for t in range(1, T):
        e[t] = rho * e[t - 1] + shocks[t]
    cov = _score_covariance(ones, e - e.mean(), 1)
    assert cov[0, 0] == pytest.approx(1.0 / (1.0 - rho) ** 2 / T, rel=0.25)
    # Two joints sharing one AR(1) series, interleaved: the estimate of a common offset has
    # the variance of the series' mean (not half of it, as independent rows would give).
    rows = np.repeat(e, 2)
    cov2 = _score_covariance(np.ones((2 * T, 1)), rows - rows.mean(), 2)
    assert cov2[0, 0] == pytest.approx(cov[0, 0], rel=1e-9)


def test_reported_uncertainties_cover_the_true_parameters():
    """Over ten simulated logs, the error of the fitted friction coefficients has an RMS of
    about one reported standard deviation: not far above (the Coulomb coefficient was at 2.3
    before the sandwich covariance), not far below (an inflated uncertainty)."""
    robot = load_robot("scara")
    for effect, coefficient in (("coulomb_friction", [3.0, 1.5]), ("viscous_friction", [4.0, 2.0])):
        z = []
        for seed in range(10):
            mlog = simulate_log(robot, {effect: {"coefficient": coefficient}}, LogSettings(duration=DURATION, velocities=True, seed=100 + seed))
            res = fit(robot, mlog, add=[effect])
            z.append((res.parameters[effect]["coefficient"] - coefficient) / res.uncertainty[effect]["coefficient"])
        rms = np.sqrt(np.mean(np.square(z), axis=0))
        assert np.all((rms > 0.5) & (rms < 1.6)), (effect, rms)
