"""The low-pass method of deformopt.validation.signal: parallel filtering, the noise floor from the
torque outside the motion band, gaps, the inertial-parameter candidate and search bounds (issue 14)."""

from __future__ import annotations

import numpy as np
import pytest

from deformopt import LogFormatError, load_robot
from deformopt.validation import CompareSettings, DiagnoseSettings, MeasurementLog, ResidualStatus, SignalSettings, compare, diagnose, fit, fourier_excitation
from deformopt.validation.diagnose import DiagnosisStatus
from deformopt.validation.inertial import inertial_regressor
from deformopt.validation.signal import Lowpass, motion_band

RATE = 500.0


def _log(robot, plant, noise, seed, duration=8.0, quantum=1e-5, scale=1.0):
    """Torques of ``plant`` on an excitation (plus white noise), quantised positions, no velocities."""
    rng = np.random.default_rng(seed)
    t = np.arange(int(duration * RATE) + 1) / RATE
    q, qd, qdd = fourier_excitation(robot).evaluate(t)
    tau = scale * plant.inverse_dynamics(q, qd, qdd) + noise * rng.standard_normal(q.shape)
    return MeasurementLog(t=t, q=np.round(q / quantum) * quantum, tau=tau, metadata={"torque_hold": "sample"})


def _settings(cutoff):
    return SignalSettings(lowpass=cutoff)


def test_lowpass_floor_is_the_filtered_white_noise_and_a_perfect_model_sits_on_it():
    robot = load_robot("planar3dof")
    noise = 0.05
    rep = compare(robot, _log(robot, robot, noise, seed=1), CompareSettings(signal=_settings(8.0)))
    # white noise of variance s^2 has the one-sided PSD 2 s^2 / rate; filtfilt passes integral |B|^4
    expect = noise * np.sqrt(2.0 / RATE * Lowpass(8.0, RATE, ((0, 0),)).power_integral(0))
    np.testing.assert_allclose(rep.noise_white, expect, rtol=0.15)
    np.testing.assert_allclose(rep.rms, rep.noise_floor, rtol=0.25)
    assert rep.status is ResidualStatus.AT_NOISE_FLOOR and rep.cutoff == 8.0


def test_parallel_filtering_identifies_coulomb_friction_without_bias():
    """A sign(qd) torque has harmonics far above the cutoff: filtered on one side only it would be
    mis-fitted; filtered on both sides the coefficient comes back."""
    robot = load_robot("scara")
    fc = np.array([6.0, 3.0])
    plant = robot.with_effect("coulomb_friction", coefficient=fc)
    mlog = _log(robot, plant, 0.05, seed=2)
    diag = diagnose(robot, mlog, DiagnoseSettings(signal=_settings(6.0), effects=("coulomb_friction", "viscous_friction", "armature")))
    assert diag.verdict == "coulomb_friction", diag.summary()
    np.testing.assert_allclose(diag.candidate("coulomb_friction").parameters["coefficient"], fc, rtol=0.05)


def test_auto_cutoff_follows_the_motion_band():
    robot = load_robot("scara")
    mlog = _log(robot, robot, 0.0, seed=3)
    top = motion_band(mlog.q, RATE)
    assert np.all(top > 0) and np.all(top < 10.0)  # the excitation's harmonics, well below the rate
    rep = compare(robot, mlog, CompareSettings(signal=SignalSettings(lowpass="auto")))
    assert rep.cutoff in (0.0,) or rep.cutoff >= np.max(top)  # raw rate kept (a clean log) or above the band


def test_a_log_with_a_time_gap_is_segmented_not_a_traceback():
    robot = load_robot("scara")
    plant = robot.with_effect("coulomb_friction", coefficient=[3.0, 1.5])
    mlog = _log(robot, plant, 0.05, seed=4)
    t = mlog.t.copy()
    t[2000:] += 1.0  # a 1 s logger pause
    gapped = MeasurementLog(t=t, q=mlog.q, tau=mlog.tau, metadata=mlog.metadata)
    assert len(gapped.segments()) == 2
    rep = compare(robot, gapped)
    assert rep.cutoff > 0 and rep.status is ResidualStatus.ABOVE_NOISE_FLOOR
    # no sample of the pause is invented: every compared time lies inside a segment
    assert not np.any((rep.t > mlog.t[1999]) & (rep.t < t[2000]))
    assert diagnose(robot, gapped).verdict in ("coulomb_friction", "coulomb_friction+viscous_friction")
    with pytest.raises(LogFormatError, match="time gap"):
        compare(robot, gapped, CompareSettings(signal=SignalSettings(lowpass=None)))


def test_inertial_regressor_is_the_rigid_body_torque():
    robot = load_robot("planar3dof").without_effect("armature").without_effect("viscous_friction")
    rb = robot.rigid_body
    rng = np.random.default_rng(5)
    q, qd, qdd = rng.normal(size=(3, 50, 3))
    theta = np.concatenate([rb.mass, rb.mass * rb.com, rb.inertia + rb.mass * rb.com**2])
    np.testing.assert_allclose(inertial_regressor(robot, q, qd, qdd) @ theta, robot.inverse_dynamics(q, qd, qdd), atol=1e-12)


def test_wrong_link_masses_are_diagnosed_as_inertial_parameters():
    nominal = load_robot("planar3dof")
    raw = nominal.to_dict()
    raw["rigid_body"]["mass"] = [m * f for m, f in zip(raw["rigid_body"]["mass"], (1.0, 1.25, 1.3))]
    from deformopt.models.description import robot_from_dict

    truth = robot_from_dict(raw)
    mlog = _log(nominal, truth, 0.05, seed=6)
    diag = diagnose(nominal, mlog)
    assert diag.verdict == "inertial_parameters", diag.summary()
    c = diag.candidate("inertial_parameters")
    assert np.all(c.rms_after < 1.3 * diag.noise_floor)  # the refitted base parameters explain it all
    # fitted into the description: the base parameters are identified, so the torques (not the
    # individual masses) of the truth come back
    result = fit(nominal, mlog, add=["inertial_parameters"])
    assert np.all(result.ledger[-1].rms < 1.3 * result.noise_floor), result.table()
    rep = result.after
    np.testing.assert_allclose(result.robot.inverse_dynamics(rep.q, rep.qd, rep.qdd), truth.inverse_dynamics(rep.q, rep.qd, rep.qdd), atol=0.02 * np.max(np.abs(rep.measured)))
    assert result.robot.rigid_body.inertia_about == "joint"


def test_a_gain_on_its_search_bound_is_no_verdict():
    """Torques logged in the wrong unit (x 20): a torque gain of 0.05 lies beyond the search range."""
    robot = load_robot("scara")
    mlog = _log(robot, robot, 0.05, seed=7, scale=20.0)
    diag = diagnose(robot, mlog, DiagnoseSettings(effects=("torque_gain", "coulomb_friction")))
    gain = diag.candidate("torque_gain")
    assert gain.significant and gain.at_bound and "search bound" in gain.at_bound[0]
    assert diag.verdict != "torque_gain"
    if diag.verdict == "none":
        assert diag.status is DiagnosisStatus.NOT_EXPLAINED
        assert "does not explain" in diag.summary() and "gain[1]" in diag.summary()


@pytest.mark.parametrize("lowpass", [None, "auto"])
def test_a_50_ms_delay_is_found(lowpass):
    """Real sensor timing offsets reach tens of ms (the DFKI drives: 12-34 ms between command and report)."""
    robot = load_robot("scara")
    rng = np.random.default_rng(8)
    t = np.arange(int(8.0 * RATE) + 1) / RATE
    exc = fourier_excitation(robot)
    q, _, _ = exc.evaluate(t)
    ahead = exc.evaluate(t + 0.05)  # the log leads the model by the delay
    tau = robot.inverse_dynamics(*ahead) + 0.05 * rng.standard_normal(q.shape)
    mlog = MeasurementLog(t=t, q=np.round(q / 1e-5) * 1e-5, tau=tau, metadata={"torque_hold": "sample"})
    diag = diagnose(robot, mlog, DiagnoseSettings(signal=SignalSettings(lowpass=lowpass)))
    assert diag.verdict == "actuator_delay", diag.summary()
    np.testing.assert_allclose(diag.candidate("actuator_delay").parameters["delay"], 0.05, rtol=0.05)
