"""compare(): residuals, noise floor, windows, whiteness, delta; plots; the CLI contract."""

from __future__ import annotations

import json

import matplotlib

matplotlib.use("Agg")
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from deformopt import LogFormatError, load_robot  # noqa: E402
from deformopt.cli import main  # noqa: E402
from deformopt.cli.validation import parse_hidden  # noqa: E402
from deformopt.errors import InputError  # noqa: E402
from deformopt.models import EFFECTS  # noqa: E402
from deformopt.validation.compare import DELTA_SMOOTHING  # noqa: E402
from deformopt.validation.diagnose import CANDIDATES  # noqa: E402
from deformopt.validation import MeasurementLog, MotionState, ResidualStatus, compare, disturbance_bound, fourier_excitation, read_log  # noqa: E402


def _model_log(robot, plant, noise, seed, duration=4.0, rate=1000.0):
    """Noisy torques of ``plant`` on an excitation, sampled at the instants (``torque_hold: sample``)."""
    rng = np.random.default_rng(seed)
    t = np.arange(int(duration * rate) + 1) / rate
    q, qd, qdd = fourier_excitation(robot).evaluate(t)
    tau = plant.inverse_dynamics(q, qd, qdd) + noise * rng.standard_normal(q.shape)
    return MeasurementLog(t=t, q=q, tau=tau, qd=qd, qdd=qdd, metadata={"torque_hold": "sample"})


@pytest.mark.parametrize("robot_name", ["scara", "planar3dof"])
def test_perfect_model_leaves_white_noise_at_the_floor(robot_name):
    robot = load_robot(robot_name)
    noise = 0.01 * float(robot.limits.torque.magnitude.min())
    rep = compare(robot, _model_log(robot, robot, noise, seed=1))
    np.testing.assert_allclose(rep.noise_floor, noise, rtol=0.1)  # states are logged: no derivative part
    np.testing.assert_allclose(rep.rms, noise, rtol=0.05)
    assert rep.windows == ()
    assert rep.status is ResidualStatus.AT_NOISE_FLOOR
    assert np.all(rep.whiteness.white)
    assert np.all(np.abs(rep.whiteness.acf) < 5 * rep.whiteness.bound)
    # delta is the smoothed residual mapped through M^-1, at its documented quantile and margin;
    # white measurement noise is no disturbance of the arm: it is averaged away
    k = int(round(DELTA_SMOOTHING * 1000.0))
    smooth = np.stack([np.convolve(rep.residual[:, j], np.ones(k) / k, mode="same") for j in range(robot.dof)], axis=1)
    w = np.linalg.solve(robot.mass_matrix(rep.q), smooth[..., None])[..., 0]
    np.testing.assert_allclose(rep.delta, disturbance_bound(w))
    raw = np.linalg.solve(robot.mass_matrix(rep.q), rep.residual[..., None])[..., 0]
    assert np.all(rep.delta < 0.5 * disturbance_bound(raw))
    np.testing.assert_allclose(rep.nrmse, rep.rms / np.std(rep.measured, axis=0))


@pytest.mark.parametrize("robot_name", ["scara", "planar3dof"])
def test_missing_coulomb_shows_windows_and_coloured_residual(robot_name):
    robot = load_robot(robot_name)
    fc = 0.05 * robot.limits.torque.magnitude
    plant = robot.with_effect("coulomb_friction", coefficient=fc)
    noise = 0.002 * float(robot.limits.torque.magnitude.min())
    rep = compare(robot, _model_log(robot, plant, noise, seed=2))
    # the residual is the missing friction: its RMS is the coefficient, far above the floor
    np.testing.assert_allclose(rep.rms, fc, rtol=0.05)
    assert np.all(rep.rms > 10 * rep.noise_floor)
    assert not np.any(rep.whiteness.white)
    assert rep.status is ResidualStatus.ABOVE_NOISE_FLOOR
    assert {w.joint for w in rep.windows} == set(range(1, robot.dof + 1))
    # the sign of the residual in each window is the sign of the joint's motion there
    for w in rep.windows:
        inside = (rep.t >= w.t_start) & (rep.t <= w.t_end)
        assert np.sign(w.peak) == np.sign(np.median(rep.qd[inside, w.joint - 1]))
        assert all(isinstance(s, MotionState) for s in w.states)
    # and the delta of the wrong model is larger than that of the right one
    right = compare(plant, _model_log(robot, plant, noise, seed=2))
    assert np.all(right.delta < rep.delta)


def test_compare_rejects_a_log_of_another_robot():
    robot = load_robot("scara")
    mlog = _model_log(load_robot("planar3dof"), load_robot("planar3dof"), 0.01, seed=0)
    with pytest.raises(LogFormatError, match="3 joints but robot 'scara' has 2"):
        compare(robot, mlog)


def test_plots_are_drawn():
    from deformopt.plotting.validation import plot_residual_time, plot_residual_views

    robot = load_robot("scara")
    plant = robot.with_effect("viscous_friction", coefficient=[3.0, 1.0])
    rep = compare(robot, _model_log(robot, plant, 0.3, seed=3, duration=2.0))
    for fig in (plot_residual_time(rep), plot_residual_views(rep)):
        assert len(fig.axes) >= robot.dof
        matplotlib.pyplot.close(fig)


def test_parse_hidden():
    assert parse_hidden("coulomb_friction:coefficient=[2.0,1.0]") == ("coulomb_friction", {"coefficient": [2.0, 1.0]})
    assert parse_hidden("stribeck_friction:amplitude=1,velocity=0.1;0.2") == ("stribeck_friction", {"amplitude": 1.0, "velocity": [0.1, 0.2]})
    assert parse_hidden("payload:mass=2,offset=[0.05, 0.0]") == ("payload", {"mass": 2.0, "offset": [0.05, 0.0]})
    for bad, msg in (("coulomb", "EFFECT:PARAM"), ("magic:x=1", "unknown effect"), ("payload:mass", "PARAM=VALUE"), ("payload:mass=heavy", "not a number")):
        with pytest.raises(InputError, match=msg):
            parse_hidden(bad)


def test_cli_simulate_diagnose_fit_contract(tmp_path, capsys):
    log_path = tmp_path / "log.csv"
    assert main(["simulate", "scara", "--hidden", "coulomb_friction:coefficient=[3.0,1.5]", "--out", str(log_path), "--duration", "3", "--no-velocities", "--seed", "4"]) == 0
    mlog = read_log(log_path, load_robot("scara"))
    assert mlog.qd is None and mlog.metadata["robot"] == "scara" and mlog.n_samples == 3001
    capsys.readouterr()
    assert main(["diagnose", "scara", "--data", str(log_path), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out) >= {"robot", "dof", "rms_before", "noise_floor", "ranking", "verdict"}
    assert out["robot"] == "scara" and out["dof"] == 2 and out["verdict"] == "coulomb_friction"
    assert len(out["rms_before"]) == len(out["noise_floor"]) == 2
    scores = [c["score"] for c in out["ranking"]]
    # every candidate is ranked: the effect vocabulary plus the two added by issue 14
    assert scores == sorted(scores, reverse=True) and [c["effect"] for c in out["ranking"]] and set(EFFECTS) | {"inertial_parameters"} <= {c["effect"] for c in out["ranking"]} <= set(CANDIDATES)
    assert set(EFFECTS) < set(CANDIDATES)
    for c in out["ranking"]:
        assert set(c) >= {"effect", "joints", "parameters", "rms_after", "score", "significant"}
        assert all(1 <= j <= 2 for j in c["joints"]) and isinstance(c["significant"], bool) and len(c["rms_after"]) == 2
    assert out["ranking"][0]["effect"] == "coulomb_friction" and out["ranking"][0]["joints"] == [1, 2]
    fitted = tmp_path / "fitted.toml"
    assert main(["fit", "scara", "--data", str(log_path), "--add", "coulomb_friction", "--out", str(fitted), "--plots", str(tmp_path / "plots")]) == 0
    assert (tmp_path / "plots" / "ledger.png").exists()
    robot = load_robot(fitted)
    np.testing.assert_allclose(robot.effect("coulomb_friction").coefficient, [3.0, 1.5], rtol=0.08)
    capsys.readouterr()
    assert main(["diagnose", str(fitted), "--data", str(log_path), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["verdict"] == "none"
    assert main(["compare", str(fitted), "--data", str(log_path), "--plots", str(tmp_path / "plots")]) == 0
    assert (tmp_path / "plots" / "residual_time.png").exists() and (tmp_path / "plots" / "residual_views.png").exists()
    bad = tmp_path / "bad.csv"
    bad.write_text("t,q1,tau1\n" + "\n".join(f"{k},0,0" for k in range(20)))
    assert main(["diagnose", "scara", "--data", str(bad)]) == 2
    assert "robot 'scara' has 2 joints" in capsys.readouterr().err


def test_json_is_strict_even_for_unidentifiable_parameters(capsys, tmp_path):
    """The SCARA's dynamics do not depend on q1: a joint-1 offset is not identifiable (null in JSON)."""
    log_path = tmp_path / "log.csv"
    assert main(["simulate", "scara", "--out", str(log_path), "--duration", "2", "--seed", "9"]) == 0
    capsys.readouterr()
    assert main(["diagnose", "scara", "--data", str(log_path), "--json"]) == 0
    text = capsys.readouterr().out
    out = json.loads(text, parse_constant=lambda c: pytest.fail(f"non-standard JSON constant {c}"))
    offset = next(c for c in out["ranking"] if c["effect"] == "joint_offset")
    assert offset["uncertainty"]["offset"][0] is None and offset["parameters"]["offset"][0] == 0.0
    assert out["verdict"] == "none"


@pytest.mark.parametrize("robot_name", ["scara", "planar3dof"])
def test_excitation_respects_the_limits(robot_name):
    from deformopt.validation import ExcitationSettings

    robot = load_robot(robot_name)
    settings = ExcitationSettings(seed=3)
    exc = fourier_excitation(robot, settings)
    t = np.linspace(0.0, settings.period, 3001)
    q, qd, qdd = exc.evaluate(t)
    mid, half = 0.5 * (robot.limits.q_max + robot.limits.q_min), 0.5 * (robot.limits.q_max - robot.limits.q_min)
    assert np.all(np.abs(q - mid) <= settings.position_fraction * half + 1e-9)
    assert np.all(np.abs(qd) <= settings.speed_fraction * robot.limits.qd_max + 1e-9)
    lo, hi = robot.torque_limits(qd)
    tau = robot.inverse_dynamics(q, qd, qdd)
    assert np.all(tau <= settings.torque_fraction * hi + 1e-9) and np.all(tau >= settings.torque_fraction * lo - 1e-9)
    # derivatives are consistent (the excitation is what the controller is asked to track)
    np.testing.assert_allclose(np.gradient(q, t, axis=0)[5:-5], qd[5:-5], rtol=0, atol=1e-4 * np.abs(qd).max())
    np.testing.assert_allclose(np.gradient(qd, t, axis=0)[5:-5], qdd[5:-5], rtol=0, atol=1e-3 * np.abs(qdd).max())
    # and it moves every joint through both directions many times (velocity reversals for friction)
    assert np.all(np.sum(np.diff(np.sign(qd), axis=0) != 0, axis=0) >= 4)


def test_jittered_time_stamps_with_estimated_derivatives():
    """A zero-order-hold log with jittered sample times: the perfect model sits at the noise floor."""
    robot = load_robot("scara")
    rng = np.random.default_rng(8)
    t = np.cumsum(rng.uniform(0.8e-3, 1.2e-3, 4000))
    q, qd, qdd = fourier_excitation(robot).evaluate(t)
    mid = 0.5 * (t[:-1] + t[1:])
    qm, qdm, qddm = fourier_excitation(robot).evaluate(mid)  # the hold interval's midpoint
    tau = np.vstack([robot.inverse_dynamics(qm, qdm, qddm), np.zeros((1, 2))]) + 0.3 * rng.standard_normal(q.shape)
    res = 2 * np.pi / 2**17
    mlog = MeasurementLog(t=t, q=np.round(q / res) * res, tau=tau)
    rep = compare(robot, mlog)
    assert rep.status is ResidualStatus.AT_NOISE_FLOOR, rep.summary()
    np.testing.assert_allclose(rep.noise_white, 0.3, rtol=0.15)


def test_a_joint_that_never_moves_gets_nothing_attributed():
    from deformopt.validation import diagnose

    robot = load_robot("scara")
    t = np.arange(4000) * 1e-3
    q, qd, qdd = fourier_excitation(robot).evaluate(t)
    q[:, 1], qd[:, 1], qdd[:, 1] = 1.0, 0.0, 0.0
    plant = robot.with_effect("coulomb_friction", coefficient=[2.0, 0.0])
    tau = plant.inverse_dynamics(q, qd, qdd) + 0.3 * np.random.default_rng(0).standard_normal(q.shape)
    diag = diagnose(robot, MeasurementLog(t=t, q=q, tau=tau, metadata={"torque_hold": "sample"}))
    assert diag.verdict == "coulomb_friction" and diag.ranking[0].joints == (1,)
    for c in diag.ranking:
        assert np.all(np.isfinite(c.rms_after)) and 2 not in c.joints
    json.dumps(diag.to_json(), allow_nan=False)
