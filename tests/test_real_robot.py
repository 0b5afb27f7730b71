"""The model-vs-measurement loop on a real robot: the DFKI double pendulum's shipped logs (issue 14).

What the data support, and so what is asserted:

* the measurement noise (torque content outside the motion band) is 0.005-0.02 N m, the
  frictionless published model leaves 0.15-0.33 N m: far above the floor, on every joint;
* the published friction removes a part of that (R^2 0.78-0.96 on the driven runs) but not all of
  it (7-17 noise floors remain): the published model is *closer* to the floor, not at it;
* the published full model is *not* at that floor, and no defensible floor puts it there: on the
  two runs whose excitation revisits its states (A0_trajectory_00, C1_20230629-143704) the torque
  measured at revisited states scatters by about the spectral floor (0.001-0.016 N m), while the
  published model's residual repeats at revisited states: it is a systematic model error, 3-31
  floors, not noise; refitting the rigid body's base parameters and the friction on top of the
  published model leaves 7-12 floors in-sample on C1_20230629-143601 and helps the other run by at
  most 25 %, so the published model is within 1.3x of the best refit there;
* friction is found; Coulomb and viscous friction trade off at the speeds reached (above
  10 rad/s), so fitted coefficients are checked only for being in a plausible range (the friction
  torque at 5 rad/s within a factor 3 of the published one), and the test that matters is
  cross-run: fitted on one run, the residual RMS falls on the other run of the same build.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial import cKDTree

from deformopt.cli import main
from deformopt.validation import ResidualStatus, compare, diagnose, fit
from deformopt.validation.datasets import REAL_RUNS, read_real_log, real_log_path, real_model, real_model_path

FRICTION = ["coulomb_friction", "viscous_friction"]
# build -> (run to fit on, the other run: both joints driven on both)
CROSS = {"A.0": ("A0_trajectory_02", "A0_trajectory_00"), "C.1": ("C1_20230629-143601", "C1_20230629-143704")}

_cache: dict = {}


def _cached(key, make):
    if key not in _cache:
        _cache[key] = make()
    return _cache[key]


def _log(run):
    return _cached(("log", run), lambda: read_real_log(run))


def _fit(build):
    run = CROSS[build][0]
    return _cached(("fit", build), lambda: fit(real_model(build, friction=False), _log(run), add=FRICTION))


def _published_tau(p, q, qd, qdd, friction):
    """The README's published model of the repository, written out (q = 0 hangs down)."""
    g, gr = 9.81, 6.0
    c2, s2 = np.cos(q[:, 1]), np.sin(q[:, 1])
    a = p["m2"] * p["l1"] * p["r2"]
    M11 = p["I1"] + p["I2"] + p["m2"] * p["l1"] ** 2 + 2 * a * c2 + (gr**2 + 1) * p["Ir"]
    M12 = p["I2"] + a * c2 - gr * p["Ir"]
    M22 = p["I2"] + gr**2 * p["Ir"]
    C1 = -2 * a * s2 * qd[:, 0] * qd[:, 1] - a * s2 * qd[:, 1] ** 2
    C2 = a * s2 * qd[:, 0] ** 2
    G1 = -g * p["m1"] * p["r1"] * np.sin(q[:, 0]) - g * p["m2"] * (p["l1"] * np.sin(q[:, 0]) + p["r2"] * np.sin(q[:, 0] + q[:, 1]))
    G2 = -g * p["m2"] * p["r2"] * np.sin(q[:, 0] + q[:, 1])
    tau = np.stack([M11 * qdd[:, 0] + M12 * qdd[:, 1] + C1 - G1, M12 * qdd[:, 0] + M22 * qdd[:, 1] + C2 - G2], axis=1)
    if friction:
        tau = tau + np.array(p["b"]) * qd + np.array(p["cf"]) * np.arctan(100 * qd)
    return tau


A0 = dict(m1=0.5593806151425046, m2=0.6043459469186889, r1=0.3, r2=0.18377686083653508, I1=0.053470810264216295, I2=0.02392374528789766,
          Ir=7.659297952841183e-05, l1=0.3, b=(0.001, 0.001), cf=(0.093, 0.078))


@pytest.mark.parametrize("friction", [False, True])
def test_shipped_a0_description_is_the_published_model(friction):
    rng = np.random.default_rng(3)
    q, qd, qdd = rng.uniform(-3, 3, size=(3, 200, 2))
    robot = real_model("A.0", friction=friction)
    np.testing.assert_allclose(robot.inverse_dynamics(q, qd, qdd), _published_tau(A0, q, qd, qdd, friction), atol=1e-12)


def test_shipped_logs_read_with_their_columns():
    for run in REAL_RUNS:
        path = real_log_path(run)
        assert path.name.endswith(".csv.gz") and path.exists()
        mlog = _log(run)
        assert mlog.dof == 2 and 4900 <= mlog.n_samples <= 5000 and 9.9 < mlog.duration < 10.1
        assert mlog.cleaning.columns["q"] == ("pos_meas1", "pos_meas2") and not mlog.cleaning.gaps
        assert "tau_con1" in mlog.extra  # the commanded torque is kept, not lost
    con = read_real_log("C1_20230629-143601", torque="tau_con")
    np.testing.assert_array_equal(con.tau[:, 0], _log("C1_20230629-143601").extra["tau_con1"])


@pytest.mark.parametrize("build, run", [("A.0", "A0_trajectory_02"), ("C.1", "C1_20230629-143601")])
def test_frictionless_model_is_far_above_the_floor_and_friction_brings_it_closer(build, run):
    bare = compare(real_model(build, friction=False), _log(run))
    full = compare(real_model(build), _log(run))
    assert bare.status is ResidualStatus.ABOVE_NOISE_FLOOR
    assert "at the noise floor" not in bare.summary()
    # the torque's content outside the motion band: 1e-3 .. 3e-2 N m on these drives
    assert np.all((bare.noise_floor > 1e-3) & (bare.noise_floor < 3e-2))
    np.testing.assert_allclose(full.noise_floor, bare.noise_floor)  # the floor is the log's, not the model's
    assert np.all(bare.rms > 5 * bare.noise_floor)
    # the published friction: closer to the floor, the residual RMS down per joint by 19-58 % on these
    # runs (the published fit used a 5 Hz filter on the states too; it is not the best model here)
    assert np.all(full.rms < 0.85 * bare.rms)
    assert 2.0 < bare.cutoff < 12.0  # the motion band of a ~1 Hz excitation with harmonics, not the ripple


@pytest.mark.parametrize("build, run", [("A.0", "A0_trajectory_02"), ("C.1", "C1_20230629-143601")])
def test_diagnose_names_friction_on_the_frictionless_model(build, run):
    diag = diagnose(real_model(build, friction=False), _log(run))
    assert "friction" in diag.verdict and diag.verdict != "stribeck_friction", diag.summary()
    top = diag.candidate(diag.verdict)
    # significance per joint is at 3 standard errors of 8-16 block means: joint 2 of A.0 sits at z ~ 3,
    # so only "at least one joint" is asserted, and the held-out RMS falling on both
    assert top.joints and set(top.joints) <= {1, 2} and not top.at_bound
    assert np.all(top.rms_after < 0.8 * diag.rms_before)
    for c in diag.ranking:  # a value on a search bound is never the verdict
        if c.at_bound:
            assert c.effect != diag.verdict
    out = diag.to_json()
    assert out["status"] == "effect_missing" and out["lowpass_hz"] == pytest.approx(diag.comparison.cutoff)
    assert all("at_bound" in c for c in out["ranking"])


@pytest.mark.parametrize("build", sorted(CROSS))
def test_friction_fitted_on_one_run_lowers_the_error_on_the_other(build):
    result = _fit(build)
    other = _log(CROSS[build][1])
    before = compare(real_model(build, friction=False), other)
    after = compare(result.robot, other)
    assert np.all(after.rms < 0.9 * before.rms), (before.rms, after.rms)
    # Coulomb and viscous trade off: only the friction torque at a typical speed is checked, to a factor 3
    pub = real_model(build)
    level = lambda r, v: r.effect("coulomb_friction").coefficient + r.effect("viscous_friction").coefficient * v  # noqa: E731
    ratio = level(result.robot, 5.0) / level(pub, 5.0)
    assert np.all((ratio > 1 / 3) & (ratio < 3)), ratio
    assert np.all(result.ledger[-1].rms < result.ledger[0].rms)


def test_cli_cross_run_workflow_with_json(tmp_path, capsys):
    cols = "t=time,q=pos_meas1:2,tau=tau_meas1:2"
    nominal = str(real_model_path("C.1", friction=False))
    a, b = (str(real_log_path(r)) for r in ("C1_20230629-143601", "C1_20230629-143704"))
    fitted = tmp_path / "fitted.toml"
    capsys.readouterr()
    assert main(["fit", nominal, "--data", a, "--data", b, "--columns", cols, "--add", "coulomb_friction,viscous_friction", "--out", str(fitted), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out) >= {"effects", "uncertainty", "rms_before", "rms_after", "noise_floor", "status"}
    assert np.all(np.array(out["rms_after"]) < np.array(out["rms_before"]))
    assert len(out["effects"]["coulomb_friction"]["coefficient"]) == 2 and len(out["uncertainty"]["viscous_friction"]["coefficient"]) == 2
    assert main(["compare", str(fitted), "--data", b, "--columns", cols, "--json", "--plots", str(tmp_path / "p"), "--before", nominal]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert set(rep) >= {"robot", "dof", "n_samples", "rms", "noise_floor", "nrmse", "status", "windows"}
    assert rep["status"] in ("at_noise_floor", "above_noise_floor") and rep["dof"] == 2 and len(rep["rms"]) == 2
    assert rep["status"] == ("at_noise_floor" if all(r <= 1.5 * f for r, f in zip(rep["rms"], rep["noise_floor"])) else "above_noise_floor")
    assert (tmp_path / "p" / "before_after.png").exists()
    # another robot's log is refused unless forced
    assert main(["compare", "scara", "--data", b, "--columns", cols]) == 2
    assert "--force" in capsys.readouterr().err


# the runs whose excitation revisits its states (nearest revisit at 3-7 % of the state's spread)
REPEATING = {"A0_trajectory_00": "A.0", "C1_20230629-143704": "C.1"}
REVISIT_GAP = 0.25  # s: a revisit is at least this far in time (longer than the filter's memory)


def _revisit_scatter(rep, series, fraction=0.2):
    """RMS / sqrt(2) of ``series`` (N, dof) between samples at nearly the same filtered state.

    For every sample its nearest neighbour in (q, qd, qdd) (each scaled by its spread) at least
    REVISIT_GAP s away; over the closest ``fraction`` of those pairs, half the mean squared
    difference.  Anything that is a function of the motion (every rigid-body, friction or cogging
    effect) cancels in the difference; what remains is what does not repeat: the measurement
    noise as the drive sees it, an estimate independent of the spectral floor.
    """
    S = np.hstack([(x - x.mean(0)) / x.std(0) for x in (rep.q, rep.qd, rep.qdd)])
    dist, idx = cKDTree(S).query(S, k=60)
    dist = np.where(np.abs(rep.t[idx] - rep.t[:, None]) > REVISIT_GAP, dist, np.inf)
    pick = np.argmin(dist, axis=1)
    rows = np.arange(rep.t.size)
    d, nb = dist[rows, pick], idx[rows, pick]
    close = np.isfinite(d) & (d <= np.quantile(d[np.isfinite(d)], fraction))
    return np.sqrt(0.5 * np.mean((series[close] - series[nb[close]]) ** 2, axis=0)), float(np.median(d[close]))


@pytest.mark.parametrize("run", sorted(REPEATING))
def test_published_model_is_far_above_an_honest_floor_and_its_residual_repeats(run):
    rep = compare(real_model(REPEATING[run]), _log(run))
    bare = compare(real_model(REPEATING[run], friction=False), _log(run))
    scatter, dist = _revisit_scatter(rep, rep.measured)
    assert dist < 0.1  # the motion does revisit its states (else the scatter measures the model, not noise)
    # the non-repeatable torque is of the spectral floor's order (0.15-2.4 floors measured): the
    # floor is neither a tuned number nor far too low
    assert np.all(scatter < 3.5 * rep.noise_floor), (scatter, rep.noise_floor)
    honest = np.maximum(rep.noise_floor, scatter)
    # the published model: 3-31 honest floors on these runs, never reported at the floor
    assert rep.status is ResidualStatus.ABOVE_NOISE_FLOOR and "at the noise floor" not in rep.summary()
    assert np.all(rep.rms > 2.5 * honest), (rep.rms, honest)
    # ... and what it leaves repeats where the motion does (4-17 % of its RMS): a model error
    assert np.all(_revisit_scatter(rep, rep.residual)[0] < 0.35 * rep.rms)
    assert np.all(rep.rms < 0.85 * bare.rms)  # while well below the frictionless model


def test_no_refit_brings_the_published_model_to_the_floor():
    add = ["inertial_parameters", "coulomb_friction", "viscous_friction"]
    run, other = CROSS["C.1"]
    result = _cached(("refit published", run), lambda: fit(real_model("C.1"), _log(run), add=add))
    held_out = result.ledger[-1].rms
    assert np.all(held_out < 0.9 * result.ledger[0].rms)  # the refit does explain a part in-sample
    # measured: held out 11.5 and 6.8 floors, whole log 12 and 8.9
    assert np.all(held_out > 5 * result.noise_floor) and np.all(result.after.rms > 5 * result.noise_floor), (held_out, result.noise_floor)
    assert result.status is ResidualStatus.ABOVE_NOISE_FLOOR
    # on the other run the published model is within 1.3x of the refit (measured 1.12, 1.27)
    published, refit = compare(real_model("C.1"), _log(other)), compare(result.robot, _log(other))
    assert np.all(published.rms < 1.4 * refit.rms) and np.all(refit.rms > 10 * refit.noise_floor)
