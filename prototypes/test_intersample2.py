"""Soundness checks of prototypes/intersample2.py against the physics (run: python -m pytest -q prototypes/test_intersample2.py).

The per-period envelope is checked against eta computed along finely integrated plant motion
inside every period (from the closed loop's state at the period's start, the held torque and the
held disturbance there), under adversarial disturbances; and the checker's error bounds at
delta + eta_bar against the closed loop's PD output.
"""
import sys

import numpy as np
import pytest

sys.path.insert(0, "prototypes")
sys.path.insert(0, "benchmarks")
from _retarget_grid import CASES, goal_grid  # noqa: E402
from intersample2 import _inverse_dynamics, fourier_values, intersample_bound, torus_sums  # noqa: E402

from deformopt.feasibility import DisturbanceBound, error_bounds  # noqa: E402
from deformopt.models import load_robot  # noqa: E402
from deformopt.retarget import Retargeter, RetargetSettings  # noqa: E402
from deformopt.simulate import Disturbance, Reference, intersample_disturbance  # noqa: E402


def _results(name, rate, count, kp=None):
    gains = None if kp is None else (np.full(load_robot(name).dof, kp), np.full(load_robot(name).dof, 2.0 * np.sqrt(kp)))
    rt = Retargeter(name, gains=gains, settings=RetargetSettings(rate_hz=rate, deadline=None))
    out = []
    for goal, gv in goal_grid(name, True)[::7]:
        r = rt(CASES[name]["start"], goal, goal_vel=gv)
        if r.accepted:
            out.append(r)
        if len(out) == count:
            break
    return rt, out


def _forward(sums, q, qd, tau):
    fv = fourier_values(sums, q, 0)
    return np.linalg.solve(fv["M"], (tau - _inverse_dynamics(sums, fv, qd, np.zeros_like(qd)))[..., None])[..., 0]


def _eta_inside(result, sums, log, w, sub=24):
    """|eta| (P, sub, n) at s = j / sub, j = 1..sub, in every period, by RK4 (sub steps) from the log's state."""
    dt = 1.0 / result.rate_hz
    P = result.q.shape[0] - 1
    ref = Reference.from_joint(result.t, result.q, result.qd, result.qdd)
    q, v = log.q_true[:P].copy(), log.qd_true[:P].copy()
    tau, wk = log.tau_cmd[:P], w[:P]
    d0 = _forward(sums, q, v, tau)
    a_k = result.qdd[:P]
    h = dt / sub
    out = np.empty((P, sub, q.shape[1]))
    for j in range(sub):
        f = lambda q_, v_: _forward(sums, q_, v_, tau) + wk  # noqa: E731
        a1 = f(q, v)
        a2 = f(q + h / 2 * v, v + h / 2 * a1)
        a3 = f(q + h / 2 * (v + h / 2 * a1), v + h / 2 * a2)
        a4 = f(q + h * (v + h / 2 * a2), v + h * a3)
        q, v = q + h / 6 * (v + 2 * (v + h / 2 * a1) + 2 * (v + h / 2 * a2) + (v + h * a3)), v + h / 6 * (a1 + 2 * a2 + 2 * a3 + a4)
        s = (j + 1) / sub
        _, _, qdd_d = ref.evaluate(result.t[:P] + s * dt)
        out[:, j] = np.abs((qdd_d - a_k) - (_forward(sums, q, v, tau) - d0))
    return out


def _disturbances(result, rng):
    """Held per-period disturbances in the class: the worst case at the closest-to-limit instant, and random bang-bang."""
    t, joint, direction = result.closest_to_limit()
    worst = Disturbance.worst_case(result, t, joint, direction)
    delta = np.broadcast_to(np.asarray(result.disturbance.bound, float), (result.robot.dof,))
    P = result.q.shape[0]
    bang = Disturbance.held(result.t[0], 1.0 / result.rate_hz, delta * rng.choice([-1.0, 1.0], size=(P, delta.size)))
    return [worst, bang]


@pytest.mark.parametrize("name, rate, kp", [("planar3dof", 1000.0, None), ("planar3dof", 100.0, None), ("scara", 1000.0, None), ("scara", 100.0, None),
                                            ("scara", 1000.0, 2500.0), ("planar3dof", 100.0, 2500.0)])
def test_envelope_and_error_bounds_hold_in_closed_loop(name, rate, kp):
    """Default gains, and kp at the largest the sampled proof allows (omega dt = 0.05 on the SCARA at 1 kHz, 0.5 on the planar arm at 100 Hz)."""
    rt, results = _results(name, rate, 2, kp)
    assert results
    sums = torus_sums(rt.robot, rt.constants.minv)
    rng = np.random.default_rng(0)
    worst_fill = worst_mean = 0.0
    for r in results:
        b = intersample_bound(r, sums)
        assert b.post_fixed and np.all(np.isfinite(b.eta_bar))
        P = r.q.shape[0] - 1
        s = (np.arange(1, 25) / 24)[None, :, None]
        env = s * b.slope[:, None, :] + b.flat[:, None, :]
        delta = np.broadcast_to(np.asarray(r.disturbance.bound, float), (r.robot.dof,))
        eb = error_bounds(r.gains.kp, r.gains.kv, DisturbanceBound.linf(delta + b.eta_bar), rate_hz=rate)
        for dist in _disturbances(r, rng):
            log = r.simulate(disturbance=dist)
            eta = _eta_inside(r, sums, log, log.w)
            assert np.all(eta <= env * (1 + 1e-9) + 1e-9), f"envelope exceeded: max ratio {np.max(eta / env):.3f}"
            worst_fill = max(worst_fill, float(np.max(eta / env)))
            # the mean bound: int_0^1 |eta| ds by the trapezoid rule on the 24 points (eta(0) = 0)
            integral = (eta.sum(axis=1) - 0.5 * eta[:, -1]) / 24
            assert np.all(integral <= b.mean * (1 + 1e-3) + 1e-9), f"mean bound exceeded: max ratio {np.max(integral / b.mean):.3f}"
            worst_mean = max(worst_mean, float(np.max(integral / b.mean)))
            u = r.gains.kp * log.error + r.gains.kv * log.error_rate
            assert np.all(np.abs(u[: P + 1]) <= eb.u * (1 + 1e-9))
            assert np.all(np.abs(log.error[: P + 1]) <= eb.e * (1 + 1e-9))
    meas = [float(np.max(intersample_bound(r, sums).eta_bar / np.maximum(intersample_disturbance(r), 1e-12))) for r in results]
    print(f"{name} @ {rate:g} Hz, kp {kp}: largest |eta| / envelope {worst_fill:.3f}, int |eta| / mean bound {worst_mean:.3f}, eta_bar / measured {np.round(meas, 2)}")


def test_fourier_series_reproduce_the_dynamics():
    for name in ("planar3dof", "scara"):
        robot = load_robot(name)
        sums = torus_sums(robot, 1.0)
        rng = np.random.default_rng(1)
        q, qd, qdd = (rng.uniform(-3, 3, (6, robot.dof)) for _ in range(3))
        fv = fourier_values(sums, q)
        assert np.allclose(fv["M"], robot.mass_matrix(q))
        assert np.allclose(_inverse_dynamics(sums, fv, qd, qdd), robot.inverse_dynamics(q, qd, qdd))
        qq = rng.uniform(-np.pi, np.pi, (300, robot.dof))
        g = fourier_values(sums, qq)
        for k, S in (("dM", sums.M1), ("d2M", sums.M2), ("Gam", sums.G0), ("dGam", sums.G1), ("d2Gam", sums.G2), ("dg", sums.g1), ("d2g", sums.g2)):
            assert np.all(np.abs(g[k]) <= S[None] + 1e-12), k
