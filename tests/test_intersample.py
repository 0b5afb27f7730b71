"""The intersample bound (deformopt.feasibility.intersample) against the physics, and its certificate.

The per-period envelope is checked against eta computed along finely integrated plant motion
inside every period (from the closed loop's state at the period's start, the held torque and the
held disturbance there) under adversarial disturbances, and the checker's error bounds at
delta + eta_bar against the closed loop's PD output.
"""

from __future__ import annotations

import dataclasses
import types

import numpy as np
import pytest

from deformopt.errors import DeformoptError, InputError
from deformopt.feasibility import (
    CertificateStatus,
    DisturbanceBound,
    FeasibilityChecker,
    certify_sampled,
    error_bounds,
    intersample_bound,
)
from deformopt.feasibility.torus import fourier_values, inverse_dynamics, torus_sums
from deformopt.models import load_robot
from deformopt.retarget import Retargeter, RetargetSettings

#: The chain that retimes and slows minimum-time entries (not the default: README, "Guarantees").
FAST = {k: getattr(RetargetSettings.fast(), k) for k in ("order", "time_entries")}
from deformopt.simulate import Disturbance, Reference, intersample_disturbance

START = {"planar3dof": np.array([0.0, 0.30, np.pi / 4]), "scara": np.array([0.8, 0.3])}


def _result(name, rate, goal, kp=None, **settings):
    n = load_robot(name).dof
    gains = None if kp is None else (np.full(n, kp), np.full(n, 2.0 * np.sqrt(kp)))
    rt = Retargeter(name, gains=gains, settings=RetargetSettings(rate_hz=rate, deadline=None, **settings))
    r = rt(START[name], np.asarray(goal, float))
    assert r.accepted, r.reason
    return rt, r


def _forward(sums, q, qd, tau):
    fv = fourier_values(sums, q, 0)
    return np.linalg.solve(fv["M"], (tau - inverse_dynamics(sums, fv, qd, np.zeros_like(qd)))[..., None])[..., 0]


def _eta_inside(result, sums, log, w, P, sub=24):
    """|eta| (P, sub, n) at s = j / sub, j = 1..sub, in every period: RK4 (sub steps) from the log's
    state; NaN after the motion's end (a last period that is shorter than dt)."""
    dt = 1.0 / result.rate_hz
    t0 = result.t[0] + dt * np.arange(P)
    ref = Reference.from_joint(result.t, result.q, result.qd, result.qdd)
    q, v = log.q_true[:P].copy(), log.qd_true[:P].copy()
    tau, wk = log.tau_cmd[:P], w[:P]
    d0 = _forward(sums, q, v, tau)
    _, _, a_k = ref.evaluate(t0)
    h = dt / sub
    out = np.empty((P, sub, q.shape[1]))
    f = lambda q_, v_: _forward(sums, q_, v_, tau) + wk  # noqa: E731
    for j in range(sub):
        a1 = f(q, v)
        a2 = f(q + h / 2 * v, v + h / 2 * a1)
        a3 = f(q + h / 2 * (v + h / 2 * a1), v + h / 2 * a2)
        a4 = f(q + h * (v + h / 2 * a2), v + h * a3)
        q, v = q + h / 6 * (v + 2 * (v + h / 2 * a1) + 2 * (v + h / 2 * a2) + (v + h * a3)), v + h / 6 * (a1 + 2 * a2 + 2 * a3 + a4)
        tj = t0 + (j + 1) / sub * dt
        _, _, qdd_d = ref.evaluate(tj)
        out[:, j] = np.where((tj <= result.t[-1] + 1e-12)[:, None], np.abs((qdd_d - a_k) - (_forward(sums, q, v, tau) - d0)), np.nan)
    return out


def _disturbances(result, rng):
    """Held per-period disturbances in the class: the worst case at the closest-to-limit instant, and random bang-bang."""
    t, joint, direction = result.closest_to_limit()
    delta = np.broadcast_to(np.asarray(result.disturbance.bound, float), (result.robot.dof,))
    bang = Disturbance.held(result.t[0], 1.0 / result.rate_hz, delta * rng.choice([-1.0, 1.0], size=(result.q.shape[0], delta.size)))
    return [Disturbance.worst_case(result, t, joint, direction), bang]


# default gains, and kp at the largest the sampled proof allows (omega dt = 0.05 on the SCARA at 1 kHz, 0.5 on the planar arm at 100 Hz)
# (999.7 Hz: the 2 s motion ends 0.4 of a period after its last controller instant)
@pytest.mark.parametrize("name, rate, goal, kp", [("planar3dof", 1000.0, [-0.3, 0.3, 0.64], None), ("planar3dof", 100.0, [0.1, 0.3, 0.64], 2500.0),
                                                  ("scara", 1000.0, [-0.1875, 0.5166666666666666], 2500.0), ("scara", 100.0, [0.175, 0.3], None),
                                                  ("scara", 999.7, [0.175, 0.95], None)])
def test_envelope_and_error_bounds_hold_in_closed_loop(name, rate, goal, kp):
    rt, r = _result(name, rate, goal, kp)
    b = intersample_bound(r, constants=rt.constants)
    b0 = intersample_bound(r, held=False, constants=rt.constants)  # zero error at the start: nothing before it is charged
    assert np.all(b0.eta_bar <= b.eta_bar * (1 + 1e-9))
    assert b.rate_hz == rate and b.eta_bar.shape == (r.robot.dof,) and np.all(np.isfinite(b.eta_bar)) and np.all(b.eta_bar > 0)
    assert np.all(b.eta_a <= b.eta_bar) and np.all(b.eta_bar <= b.sup_eta * (1 + 1e-9))  # B adds; the convolution is below the sup
    sums = torus_sums(rt.robot, rt.constants.minv)
    P = r.q.shape[0] - 1  # control periods starting inside the motion (the last one may be shorter)
    assert b.slope.shape == b.flat.shape == b.mean.shape == (P, r.robot.dof)
    assert (r.t[-1] - r.t[-2] < 0.5 / rate) == (rate == 999.7)
    sl = (np.arange(1, 25) / 24)[None, :, None]
    env = sl * b.slope[:, None, :] + b.flat[:, None, :]
    env0 = sl * b0.slope[:, None, :] + b0.flat[:, None, :]  # the closed loop below starts with zero error
    delta = np.broadcast_to(np.asarray(r.disturbance.bound, float), (r.robot.dof,))
    eb = error_bounds(r.gains.kp, r.gains.kv, DisturbanceBound.linf(delta + b.eta_bar), rate_hz=rate)
    worst = 0.0
    for dist in _disturbances(r, np.random.default_rng(0)):
        log = r.simulate(disturbance=dist)
        eta = _eta_inside(r, sums, log, log.w, P)
        inside = ~np.isnan(eta)
        assert np.all(eta[inside] <= env[inside] * (1 + 1e-9) + 1e-9), f"envelope exceeded: max ratio {np.nanmax(eta / env):.3f}"
        assert np.all(eta[inside] <= env0[inside] * (1 + 1e-9) + 1e-9)
        worst = max(worst, float(np.nanmax(eta / env)))
        full = eta[: P - 1] if rate == 999.7 else eta
        integral = (full.sum(axis=1) - 0.5 * full[:, -1]) / 24  # int_0^1 |eta| ds, trapezoid rule (eta(0) = 0)
        mean = b.mean[: full.shape[0]]
        assert np.all(integral <= mean * (1 + 1e-3) + 1e-9), f"mean bound exceeded: max ratio {np.max(integral / mean):.3f}"
        instants = log.t <= r.t[-1] + 1e-12  # the controller instants inside the motion
        u = r.gains.kp * log.error + r.gains.kv * log.error_rate
        assert np.all(np.abs(u[instants]) <= eb.u * (1 + 1e-9))
        assert np.all(np.abs(log.error[instants]) <= eb.e * (1 + 1e-9))
    assert worst > 0.5  # the envelope is nearly exact on some period, not vacuous
    # proven above measured, and not by much
    ratio = b.eta_bar / intersample_disturbance(r)
    assert np.all(ratio >= 1.0) and np.all(ratio < 4.0), ratio


def test_certificate_proves_a_motion_with_margin():
    rt, r = _result("scara", 1000.0, [0.175, 0.3])
    c = certify_sampled(r, rt)
    assert c.status is CertificateStatus.PROVEN and c.proven, c.reason
    assert c.report.accepted and np.array_equal(c.report.kp, r.gains.kp)
    delta = np.asarray(r.disturbance.bound, float)
    # the re-check ran at delta + eta_bar: its error bounds are the sampled loop's at that bound
    eb = error_bounds(r.gains.kp, r.gains.kv, DisturbanceBound.linf(delta + c.eta_bar), rate_hz=1000.0)
    assert np.allclose(c.report.errors.u, eb.u) and np.all(c.report.errors.u > error_bounds(r.gains.kp, r.gains.kv, r.disturbance, rate_hz=1000.0).u)
    assert np.array_equal(c.eta_bar, c.bound.eta_bar)


def test_certificate_refutes_a_retimed_motion_at_100_hz():
    """A RETIME result rides its limit: at 100 Hz the intersample effect breaks its proof, and the
    check fails even at delta plus the *measured* effect (so not because eta_bar is loose)."""
    rt, r = _result("scara", 100.0, [-0.2864, 0.4857], **FAST)
    assert r.fallbacks[-1].kind.value == "retime" and r.report.worst_ratio > 0.98
    c = certify_sampled(r, rt)
    assert c.status is CertificateStatus.REFUTED, c.reason
    assert not c.report.accepted and c.report.worst_ratio > 1.0
    assert "joint 1" in c.reason and "eta_bar" in c.reason and "raise the controller rate, slow the motion, or enlarge delta" in c.reason
    measured = intersample_disturbance(r)
    assert np.all(measured <= c.eta_bar) and np.any(measured > 0.5 * np.asarray(r.disturbance.bound))
    st = rt.settings
    checker = FeasibilityChecker(r.robot, rt.constants, r.gains.kp, r.gains.kv, DisturbanceBound.linf(np.asarray(r.disturbance.bound) + measured),
                                 form=st.form, scope=st.scope, subdivide=st.pieces, max_subdivide=st.fallback_pieces,
                                 joint_tolerance=st.joint_tolerance, rate_hz=100.0, holding_kp=r.gains.kp)
    assert not checker.check(r.trajectory).accepted


def test_no_bound_for_a_minimum_time_motion_at_100_hz():
    """A minimum-time entry's request on the planar arm, retimed to a pass at 100 Hz: its measured
    intersample effect is several times delta, and the bound has no fixed point (REFUTED)."""
    rt = Retargeter("planar3dof", settings=RetargetSettings(rate_hz=100.0, deadline=None, **FAST))
    for idx in (i for i, rec in enumerate(rt.library.records) if rec["cost_name"] == "time"):
        e = rt.library[idx]
        r = rt(e.start, e.goal, e.start_vel, e.goal_vel, duration=float(e.duration), allow_slower=True, max_duration=10 * float(e.duration))
        if r.accepted and rt.library[r.entry].cost_name == "time":  # slowed from a minimum-time entry
            break
    else:
        pytest.fail("no minimum-time entry's request was slowed from a minimum-time entry")
    assert np.all(intersample_disturbance(r) > 2.0 * np.asarray(r.disturbance.bound))
    with pytest.raises(DeformoptError, match="no intersample bound at 100 Hz"):
        intersample_bound(r, constants=rt.constants)
    c = certify_sampled(r, rt)
    assert c.status is CertificateStatus.REFUTED and "raise the controller rate or slow the motion" in c.reason and c.eta_bar is None


def test_what_the_bound_refuses():
    rt, r = _result("scara", 1000.0, [0.175, 0.3])
    # samples not spaced by the control period (other than a shorter last one)
    t = r.t.copy()
    t[5] += 0.3e-3
    odd = types.SimpleNamespace(**{k: getattr(r, k) for k in ("accepted", "robot", "disturbance", "rate_hz", "duration", "gains")}, t=t)
    with pytest.raises(InputError, match="not spaced by the control period"):
        intersample_bound(odd, constants=rt.constants)
    # a rejected result
    bad = dataclasses.replace(r, accepted=False, reason="rejected for the test")
    with pytest.raises(InputError, match="rejected"):
        intersample_bound(bad)
    with pytest.raises(InputError, match="rejected"):
        certify_sampled(bad)
    # the paper (energy) disturbance mode
    paper = dataclasses.replace(r, disturbance=DisturbanceBound("paper", 0.05))
    with pytest.raises(InputError, match="'linf' disturbance mode only"):
        intersample_bound(paper, constants=rt.constants)
    assert certify_sampled(paper, rt).status is CertificateStatus.NOT_COVERED
    # a held start in motion (what the robot tracked before is unknown); with a zero start error it is covered
    for ie, status in (("held", CertificateStatus.NOT_COVERED), ("zero", CertificateStatus.PROVEN)):
        rt3 = Retargeter("scara", settings=RetargetSettings(rate_hz=1000.0, deadline=None, initial_error=ie))
        r3 = rt3(START["scara"], np.array([0.175, 0.3]), start_vel=np.array([0.0, 0.1]))
        assert r3.accepted and np.all(np.abs(r3.qd[0]) > 0.05)
        c3 = certify_sampled(r3, rt3)
        assert c3.status is status, c3.reason
    assert "starts in motion" in certify_sampled(r3, rt).reason  # rt: the default held start
    # gains beyond the sampled proof's omega dt range at this rate
    fast = dataclasses.replace(r, gains=dataclasses.replace(r.gains, kp=np.full(2, 1e6), kv=np.full(2, 2e3)))
    with pytest.raises(InputError, match="lower kp or raise rate_hz"):
        intersample_bound(fast, constants=rt.constants)
    # Coulomb friction (the double pendulum's description has it)
    with pytest.raises(InputError, match="Coulomb"):
        torus_sums(load_robot("double_pendulum"), 1.0)
    assert issubclass(InputError, DeformoptError)


def test_fourier_series_reproduce_the_dynamics():
    for name in ("planar3dof", "scara"):
        robot = load_robot(name)
        sums = torus_sums(robot, 1.0)
        rng = np.random.default_rng(1)
        q, qd, qdd = (rng.uniform(-3, 3, (6, robot.dof)) for _ in range(3))
        fv = fourier_values(sums, q)
        assert np.allclose(fv["M"], robot.mass_matrix(q))
        assert np.allclose(inverse_dynamics(sums, fv, qd, qdd), robot.inverse_dynamics(q, qd, qdd))
        qq = rng.uniform(-np.pi, np.pi, (300, robot.dof))
        g = fourier_values(sums, qq)
        for k, S in (("dM", sums.M1), ("d2M", sums.M2), ("Gam", sums.G0), ("dGam", sums.G1), ("d2Gam", sums.G2), ("dg", sums.g1), ("d2g", sums.g2)):
            assert np.all(np.abs(g[k]) <= S[None] + 1e-12), k
            assert np.max(np.abs(g[k]) / np.maximum(S[None], 1e-300)) > 0.3 or np.all(S < 1e-12), k  # the sums are not vacuous


@pytest.mark.parametrize("P, kps, dt", [(1000, (1369.0, 1089.0, 841.0), 1e-3), (3000, (2500.0, 100.0), 1e-2), (40, (2500.0, 100.0), 1e-2), (1, (100.0,), 1e-3)])
def test_the_batched_convolution_is_the_direct_sum(P, kps, dt):
    """eta_bar from the kept kernel spectra equals the direct convolution sum (section 2), also
    when the joints' series have different lengths and are shorter than the motion."""
    from deformopt.feasibility.intersample_terms import Equivalent, kernel_weights

    rng = np.random.default_rng(3)
    kern = [kernel_weights(float(np.sqrt(k) * dt)) for k in kps]
    n = len(kps)
    kind = rng.integers(0, 3, (P, n))
    rho = [np.where(kind == j, rng.exponential(1.0, (P, n)), 0.0) for j in range(3)]
    hold = rng.exponential(0.1, n)
    got = Equivalent(kern, P)(*rho, hold)
    for i, (Ws, W1, Wi, L1, tail) in enumerate(kern):
        top = max(max(r[:, i].max() for r in rho), hold[i])
        best = 0.0
        for j in range(3):
            conv = sum(np.convolve(r[:, i], w[j])[:P] for r, w in zip(rho, (Ws, W1, Wi)))
            cum = np.concatenate([[0.0], np.cumsum(W1[j])])
            held = hold[i] * (cum[-1] - cum[np.minimum(np.arange(P + 1), W1[j].size)])
            total = np.concatenate([[0.0], conv]) + held + tail[j] * top
            best = max(best, total.max() / L1[j])
        assert got[i] == pytest.approx(best, rel=1e-8)


@pytest.mark.parametrize("rate", [1000.0, 100.0])
def test_a_gain_switch_at_the_start_is_certified_from_the_holding_loops_bound(rate):
    """Held by softer gains, then switched to the motion's: the certificate re-checks from the
    holding loop's error bound at delta plus its own intersample effect (section 6), and that
    bound holds the worst-case closed loop started from the box's worst corner."""
    from deformopt.feasibility import holding_box
    from deformopt.simulate import worst_case_ratios

    kh = np.full(2, 400.0)
    rt, r = _result("scara", rate, [0.175, 0.3], holding_kp=kh)
    c = certify_sampled(r, rt)
    assert c.status is CertificateStatus.PROVEN, c.reason
    e0, ed0 = holding_box(r, kh, constants=rt.constants)
    forced = error_bounds(kh, 2.0 * np.sqrt(kh), r.disturbance, rate_hz=rate)
    assert np.all(e0 > forced.e) and np.all(e0 < 1.2 * forced.e) and np.all(ed0 > forced.ed)  # the hold's own effect, small at rest
    # the re-check ran from that box at delta + eta_bar: its bound is above the plain report's
    assert np.all(c.report.bound >= r.report.bound - 1e-9) and c.report.accepted
    certified = dataclasses.replace(r, report=c.report)
    ratios = worst_case_ratios(certified, (e0, ed0))
    assert ratios.bound <= 1.0 and ratios.limit <= 1.0
    if rate == 100.0:  # the online check's own bound does not hold here (1.001x): the certificate's does
        assert worst_case_ratios(r, (e0, ed0)).bound > 1.0


def test_a_stated_initial_error_box_is_certified_with_it():
    box = (np.full(2, 2e-3), np.full(2, 2e-2))
    rt = Retargeter("scara", settings=RetargetSettings(rate_hz=1000.0, deadline=None, initial_error=box))
    r = rt(START["scara"], np.array([0.175, 0.3]))
    assert r.accepted
    c = certify_sampled(r, rt)
    assert c.status is CertificateStatus.PROVEN, c.reason
    # the box enters eta_bar (through B's error magnitudes) and the re-check
    plain = intersample_bound(r, held=False, constants=rt.constants)
    with_box = intersample_bound(r, held=False, initial=box, constants=rt.constants)
    assert np.all(with_box.eta_bar >= plain.eta_bar) and np.any(with_box.eta_bar > plain.eta_bar)
    np.testing.assert_allclose(c.eta_bar, with_box.eta_bar)
    assert np.all(c.report.bound >= r.report.bound - 1e-9)
    with pytest.raises(InputError, match="held=False"):
        intersample_bound(r, initial=box, constants=rt.constants)
    for bad, match in (((np.full(2, -1e-3), box[1]), ">= 0"), ((np.array([np.nan, 0.0]), box[1]), "NaN"), ((np.zeros(3), box[1]), "shape")):
        with pytest.raises(InputError, match=match):
            intersample_bound(r, held=False, initial=bad, constants=rt.constants)
    from deformopt.feasibility import holding_box

    for bad, match in (([np.nan, 100.0], "NaN"), ([100.0], "shape"), ([-1.0, 100.0], "positive"), ([1e8, 1e8], "sqrt")):
        with pytest.raises(InputError, match=match):
            holding_box(r, bad, constants=rt.constants)
