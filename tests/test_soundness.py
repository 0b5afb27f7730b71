"""The torque proof for the loop users run: a sampled controller, an initial error, a gain switch.

Issue 20's two counter-examples, the sampled-data norms against an independent computation,
and an adversarial harness (the worst-case disturbance of :meth:`Disturbance.worst_case` on
every accepted motion tested).  The full count (>= 1000 motions) is in
``benchmarks/bench_soundness.py``.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from deformopt import feasibility as fz
from deformopt.errors import InputError
from deformopt.feasibility import DisturbanceBound, FeasibilityChecker, error_bounds
from deformopt.models import load_robot
from deformopt.retarget import GainSet, Retargeter, RetargetSettings
from deformopt.simulate import Disturbance, torque_ratios, worst_case_ratios, worst_initial_error
from deformopt.tuning import TuningStatus, retune

# Slow SCARA requests (3 s) that the continuous-time proof accepted after re-tuning to
# kp = 2500 at disturbance 5.8 rad/s^2 (issue 20, item 1).
SLOW = [
    ([0.8503729545579042, 0.1528659973792598], [0.7889220957286682, 0.15335200701368112]),
    ([0.2871882940846985, 0.3306646056060621], [0.610286145368913, 0.5432724017386142]),
]
# The set-up as it was: the continuous-time proof from zero error; the entries, then
# re-tuning of each (the old chain re-tuned every entry it tried); no deadline, so that the
# outcome does not depend on the machine's load.
CONTINUOUS = RetargetSettings(warm=False, sampled_proof=False, initial_error="zero", order=("direct", "next_entry", "retune"), deadline=None)


# ----------------------------------------------------------------------------- the norms


def _brute_norms(x: float, periods: int):
    """Induced norms of the held loop (dt = 1, omega = x) by stepping the recursion itself:
    the response of each output to a unit impulse of w at a time s inside one period, summed
    over periods with a fine quadrature in s (an implementation independent of the closed forms)."""
    kp, kv = x * x, 2.0 * x
    phi = np.array([[1 - kp / 2, 1 - kv / 2], [-kp, 1 - kv]])
    s = (np.arange(200) + 0.5) / 200  # midpoints in the period
    z = np.stack([-(1 - s), -np.ones_like(s)])  # (e, ed) one period later from a unit impulse at s
    l1 = np.zeros(3)
    l2 = np.zeros(3)
    for _ in range(periods):
        outs = (z[0], z[1], kp * z[0] + kv * z[1])
        for j, y in enumerate(outs):
            l1[j] += np.mean(np.abs(y))
            l2[j] += np.mean(y * y)
        z = phi @ z
    return l1, np.sqrt(l2)


@pytest.mark.parametrize("x", [0.02, 0.05, 0.21, 0.37, 0.49])
def test_sampled_norms_bound_the_held_loop_and_exceed_continuous_time(x):
    l1, l2 = _brute_norms(x, int(60 / x))
    cont1 = np.array([1 / x**2, 2 / (math.e * x), 1 + 2 / math.e**2])
    cont2 = np.array([(4 * x**3) ** -0.5, (4 * x) ** -0.5, (1.25 * x) ** 0.5])
    r1, r2 = fz.sampled_ratio(x, 0), fz.sampled_ratio(x, 1)
    # Upper bounds (the table takes the next grid point up), and tight: within 1 %.
    assert np.all(l1 <= cont1 * r1 * (1 + 1e-3)) and np.all(l1 >= cont1 * r1 * 0.99)
    assert np.all(l2 <= cont2 * r2 * (1 + 1e-3)) and np.all(l2 >= cont2 * r2 * 0.99)
    # The held loop is worse than the continuous one: the commanded acceleration's worst case
    # grows with omega dt (what the continuous-time proof missed).
    assert l1[2] > cont1[2] * (1 + 0.1 * x)


def test_held_bang_bang_attains_the_sampled_bound_beyond_the_continuous_one():
    """A disturbance held per period (what a simulation applies) reaches the sampled bound of
    |u| and exceeds the continuous-time bound 1.2707 delta, at omega dt = 0.05 (kp = 2500, 1 kHz)."""
    x, delta = 0.05, 1.0
    n = int(60 / x)
    a, b = fz.held_loop_rows((x * x, 2 * x), x, np.arange(n, dtype=float))
    kernel = -(0.5 * a + b)  # u after m periods per unit held w
    w = np.sign(kernel)[::-1] * delta  # bang-bang, held per period
    kp, kv = x * x, 2 * x
    phi = np.array([[1 - kp / 2, 1 - kv / 2], [-kp, 1 - kv]])
    z = np.zeros(2)
    for wk in w:
        z = phi @ z - 0.5 * np.array([1.0, 2.0]) * wk  # (1/2, 1) dt^2 with dt = 1
    u = kp * z[0] + kv * z[1]
    bound = fz.error_bounds([2500.0], [100.0], DisturbanceBound.linf(delta), rate_hz=1000.0).u[0]
    assert abs(u) <= bound
    assert abs(u) > 0.995 * bound
    assert abs(u) > (1 + 2 / math.e**2) * delta * 1.004


def test_omega_dt_rule_refuses_unproven_gains_and_caps_the_tuner():
    robot = load_robot("scara")
    constants = Retargeter("scara", settings=RetargetSettings(warm=False)).constants
    kp = np.full(2, 2500.0)
    with pytest.raises(InputError, match="omega dt"):
        FeasibilityChecker(robot, constants, kp, 2 * np.sqrt(kp), DisturbanceBound.linf(1.0), rate_hz=50.0)
    assert fz.max_kp_for_rate(100.0) == pytest.approx(2500.0)
    assert fz.max_kp_for_rate(None) == math.inf
    # At 100 Hz the tuner may not go past kp = 2500 (omega dt = 0.5) and at 20 Hz not past 100:
    # with kp_min above that it refuses and says why.
    rt = Retargeter("scara", settings=RetargetSettings(warm=False, rate_hz=20.0, initial_error="zero"))
    res = rt([0.8, 0.3], [0.2, 0.85])
    deformed = res.trajectory if res.accepted else None
    if deformed is None:
        pytest.skip("the reference request is not accepted at 20 Hz")
    tuned = retune(rt.checker, deformed, kp_min=[200.0, 200.0], kp_max=[400.0, 400.0])
    assert tuned.status is TuningStatus.NOT_APPLICABLE and "omega dt" in tuned.note
    tuned = retune(rt.checker, deformed, kp_min=[10.0, 10.0], kp_max=[2500.0, 2500.0])
    assert np.all(tuned.kp <= fz.max_kp_for_rate(20.0) * (1 + 1e-12)) and "capped" in tuned.note


# ----------------------------------------------------------------------------- issue 20's cases


@pytest.fixture(scope="module")
def scara_continuous():
    return Retargeter("scara", disturbance=5.8, settings=CONTINUOUS)


@pytest.fixture(scope="module")
def scara_default():
    # The default proof and chain; no deadline, so that every step is reached whatever the load.
    return Retargeter("scara", disturbance=5.8, settings=RetargetSettings(warm=False, deadline=None))


def test_continuous_proof_is_exceeded_by_the_sampled_loop(scara_continuous):
    """Item 1 of issue 20, as it was: the continuous-time proof accepts kp = 2500 and the
    worst-case held disturbance drives the 1 kHz loop over the limit."""
    res = scara_continuous(*SLOW[0], duration=3.0)
    assert res.accepted and np.allclose(res.gains.kp, 2500.0)
    r = worst_case_ratios(res)
    assert r.limit > 1.0 and r.bound > 1.0


@pytest.mark.parametrize("request_", SLOW)
def test_false_accept_is_gone(scara_default, request_):
    """The same requests with the sampled proof (1 kHz, held start): rejected, or safe under
    the worst-case disturbance from the worst corner of the holding loop's error."""
    res = scara_default(*request_, duration=3.0)
    if res.accepted:
        kp_h = scara_default.gains.kp
        box = None
        if not np.array_equal(res.gains.kp, kp_h):
            eb = error_bounds(kp_h, 2 * np.sqrt(kp_h), res.disturbance, rate_hz=1000.0)
            box = (eb.e, eb.ed)
        r = worst_case_ratios(res, box)
        assert r.limit <= 1.0 and r.bound <= 1.0


def test_gain_switch_from_holding_gains(scara_continuous, scara_default):
    """Item 2 of issue 20: held at the start by kp = 100 under a constant disturbance, the
    robot sits delta / kp off; switching to the re-tuned kp = 2500 overshoots the limit.  The
    default (held) contract covers that switch: such a motion is rejected (or is safe)."""
    res = scara_continuous(*SLOW[0], duration=3.0)
    delta = np.asarray(res.disturbance.bound, float) * np.ones(2)
    kp_h = scara_continuous.gains.kp
    assert np.all(kp_h == 100.0) and np.allclose(res.gains.kp, 2500.0)
    # Steady state of the holding loop under w = +delta: kp e = -w (edd = -u - w = 0).
    log = res.simulate(disturbance=Disturbance.bang_bang(delta), initial_error=(-delta / kp_h, np.zeros(2)))
    assert torque_ratios(res, log).limit > 1.5
    held = scara_default(*SLOW[0], duration=3.0)
    if held.accepted:
        eb = error_bounds(kp_h, 2 * np.sqrt(kp_h), held.disturbance, rate_hz=1000.0)
        log = held.simulate(disturbance=Disturbance.bang_bang(delta), initial_error=(-delta / kp_h, np.zeros(2)))
        assert torque_ratios(held, log).limit <= 1.0
        assert worst_case_ratios(held, (eb.e, eb.ed)).limit <= 1.0


def test_initial_error_at_the_forced_bound_enters_the_check():
    """Unchanged gains, an initial error at the checker's own forced bound (issue 20: 1.47x the
    bound): the zero-error bound does not cover it; with ``initial_error`` the bound includes
    its decaying response, and the worst run stays inside (or the motion is rejected)."""
    robot = load_robot("scara")
    kp = robot.gains.kp
    dist = DisturbanceBound.linf(np.asarray(robot.disturbance.linf))
    eb = error_bounds(kp, 2 * np.sqrt(kp), dist, rate_hz=1000.0)
    plain = Retargeter("scara", settings=RetargetSettings(warm=False, initial_error="zero"))
    start = Retargeter("scara", settings=RetargetSettings(warm=False, initial_error=(eb.e, eb.ed)))
    a = plain([0.8, 0.3], [0.2, 0.85])
    assert a.accepted
    assert _early_worst(a, (eb.e, eb.ed)) > 1.0
    b = start([0.8, 0.3], [0.2, 0.85])
    if b.accepted:
        assert np.all(np.asarray(b.report.bound)[0] > np.asarray(a.report.bound)[0])
        assert _early_worst(b, (eb.e, eb.ed)) <= 1.0
        r = worst_case_ratios(b, (eb.e, eb.ed))
        assert r.bound <= 1.0 and r.limit <= 1.0


def _early_worst(res, box) -> float:
    """Largest |tau| / bound of worst-case runs aimed at the first control instants (where an
    initial error acts), over both joints and directions."""
    worst = 0.0
    for k in (1, 10):
        for joint in range(res.robot.dof):
            for d in (1.0, -1.0):
                t = float(res.t[k])
                start = worst_initial_error(res, t, joint, d, *box)
                log = res.simulate(disturbance=Disturbance.worst_case(res, t, joint, d), initial_error=start)
                worst = max(worst, torque_ratios(res, log).bound)
    return worst


# ----------------------------------------------------------------------------- the harness

HARNESS = [
    # (robot, mode, disturbance scale, rate, gains: "default" | "kp_max", initial: "held" | "box")
    ("planar3dof", "linf", 6.0, 1000.0, "default", "held"),
    ("planar3dof", "linf", 6.0, 100.0, "default", "held"),
    ("planar3dof", "linf", 6.0, 1000.0, "kp_max", "held"),
    ("planar3dof", "linf", 4.0, 1000.0, "default", "box"),
    ("planar3dof", "paper", 0.05, 1000.0, "default", "held"),
    ("scara", "linf", 8.0, 1000.0, "default", "held"),
    ("scara", "linf", 8.0, 100.0, "default", "held"),
    ("scara", "linf", 8.0, 1000.0, "kp_max", "held"),
    ("scara", "linf", 2.0, 1000.0, "default", "box"),
    ("scara", "paper", 0.5, 100.0, "default", "held"),
]


@pytest.mark.parametrize("case", HARNESS, ids=lambda c: "-".join(str(v) for v in c))
def test_worst_case_harness(case):
    name, mode, scale, rate, gains, initial = case
    robot = load_robot(name)
    base = DisturbanceBound.from_robot(robot, mode)
    bound = np.asarray(base.bound, float) * scale
    kp = np.asarray(robot.gains.kp, float)
    if gains == "kp_max":
        kp = np.minimum(np.asarray(robot.gains.kp_max, float), fz.max_kp_for_rate(rate))
    box = None
    if initial == "box":
        eb = error_bounds(kp, 2 * np.sqrt(kp), DisturbanceBound(mode, bound), rate_hz=rate)
        box = (eb.e, eb.ed)
    st = RetargetSettings(warm=False, entries=2, rate_hz=rate, retune=False, initial_error="held" if box is None else box)
    rt = Retargeter(name, gains=GainSet(kp, 2 * np.sqrt(kp)), disturbance=bound, mode=mode, settings=st)
    rng = np.random.default_rng(20)
    runs = 0
    for i in rng.permutation(len(rt.library))[:12]:
        e = rt.library[int(i)]
        res = rt(e.start, e.goal)
        if not res.accepted:
            continue
        r = worst_case_ratios(res, box)
        assert r.bound <= 1.0, (i, r)
        assert r.limit <= 1.0, (i, r)
        runs += 1
        if runs == 2:
            break
    assert runs >= 1, "no accepted motion to test"


def test_rate_enters_the_checker_bounds():
    """``rate_hz=None`` / ``inf`` is the continuous-time loop; a finite rate scales every
    forced bound by the sampled-data factor of omega dt, in both disturbance modes."""
    robot = load_robot("planar3dof")
    constants = Retargeter("planar3dof", settings=RetargetSettings(warm=False)).constants
    kp = np.asarray(robot.gains.kp, float)
    for dist, norm in ((DisturbanceBound.linf(2.0), 0), (DisturbanceBound.paper(1.0), 1)):
        cont = FeasibilityChecker(robot, constants, kp, 2 * np.sqrt(kp), dist, rate_hz=None).errors
        inf = FeasibilityChecker(robot, constants, kp, 2 * np.sqrt(kp), dist, rate_hz=math.inf).errors
        slow = FeasibilityChecker(robot, constants, kp, 2 * np.sqrt(kp), dist, rate_hz=100.0).errors
        r = fz.sampled_ratio(np.sqrt(kp) / 100.0, norm)
        for a, b, c, j in ((cont.e, inf.e, slow.e, 0), (cont.ed, inf.ed, slow.ed, 1), (cont.u, inf.u, slow.u, 2)):
            assert np.array_equal(a, b)
            assert np.allclose(c, a * r[:, j])
        assert np.all(slow.u > cont.u)


@pytest.mark.parametrize("name", ["planar3dof", "scara"])
def test_intersample_estimate_is_an_order_dt_effect_small_against_delta(name):
    """The measured intersample disturbance (what the proof leaves to the disturbance class) is
    due to the sampling: it grows about tenfold from 1 kHz to 100 Hz, and at 1 kHz it is a small
    share of the robot's documented delta (README, Guarantees)."""
    from deformopt.simulate import intersample_disturbance

    goals = {"planar3dof": ([0.0, 0.30, math.pi / 4], [-0.2, 0.45, 0.64]), "scara": ([0.8, 0.3], [0.4, 0.7])}
    start, goal = goals[name]
    est = {}
    for rate in (1000.0, 100.0):
        rt = Retargeter(name, settings=RetargetSettings(rate_hz=rate))
        res = rt(start, goal, deadline=math.inf)
        assert res.accepted, res.reason
        est[rate] = intersample_disturbance(res)
        assert est[rate].shape == (rt.robot.dof,) and np.all(np.isfinite(est[rate])) and np.all(est[rate] >= 0)
    ratio = est[100.0].max() / est[1000.0].max()
    assert 5.0 < ratio < 20.0, ratio
    assert est[1000.0].max() < 0.1 * np.min(load_robot(name).disturbance.linf)
