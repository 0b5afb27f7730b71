"""Benchmarks of the feasibility check and the gain re-tuning (issue 5), and its conservatism.

* Checker time for a deformed 100-sample trajectory (K ~ 100 superimposed intervals) in the
  three constant scopes (goal p50 <= 100 us), the accept path deform + check (issue 6 goal
  p50 <= 200 us, p99 <= 1 ms), a failing check (refinement included), and the one-off JIT
  compile time of the fused kernel at checker construction.
* Re-tuning time (goal p50 <= 20 ms), reusing the report of the check that failed, and from
  scratch.

Before/after the fused JIT kernel (same machine and load, 2 cores, p50; old = commit 4fa0951):
planar3dof check 5.7 ms -> 0.92 ms, scara 3.9 ms -> 0.61 ms; deform + check 5.8 -> 1.0 ms and
4.0 -> 0.68 ms; a failing planar3dof check (paper mode) 63 -> 6.4 ms; re-tune reusing the check
16.2 -> 10.7 ms (scara 5.7 -> 4.1 ms), from scratch 79 -> 11.7 ms (scara 9.4 -> 4.6 ms).
The 100 us / 200 us goals were not met then: the kernel cost ~3 us per piece (200 pieces).
With the AVX2 kernels (deformopt._native) and the one-piece screen the check is 86 us
(planar3dof) and 58 us (scara) at K = 100 (2026-12-13, same machine).
* Conservatism: ratio of the bound to the simulated worst-case commanded torque, per
  superimposed interval, over random accepted deformations of a rest-to-rest stand-in motion,
  each simulated under five disturbances inside the ``linf`` class (constant +-delta,
  bang-bang switching every 2/omega with alternating signs, two random).  Per interval the
  ratio is ``max_i(bound_i / limit_i) / max_i(|tau_i|_sim / limit_i)`` (utilisation, so the
  all-joint bound is compared like the per-joint one).  Goal: the tightest sound mode within
  2x at the median interval.
"""

from __future__ import annotations

import time
from types import SimpleNamespace

import numpy as np

import deformopt
from _timing import percentiles
from deformopt.feasibility import cache
from deformopt.feasibility import DisturbanceBound, FeasibilityChecker, compute_constants, interval_maxima
from deformopt.lte import SplineDeformer
from deformopt.simulate import Disturbance, Reference, _quintic_hermite, simulate
from deformopt.tuning import retune

#: Stand-in optimal motions and regions free of singular poses around them.
SETUPS = {
    "planar3dof": dict(
        start=[0.0, 0.40, 0.6], goal=[0.15, 0.45, 0.75], duration=2.0,
        region=[[-0.1, 0.25], [0.3, 0.55], [0.4, 1.0]], cells=(20, 20, 16), offset=[0.04, 0.04, 0.15],
    ),
    "scara": dict(
        start=[0.80, 0.20], goal=[0.60, 0.60], duration=2.5,
        region=[[0.4, 0.85], [0.0, 0.65]], cells=(32, 32), offset=[0.05, 0.05],
    ),
}


def _deformer(setup, n=100, segments=2):
    x0, x1 = np.asarray(setup["start"], float), np.asarray(setup["goal"], float)
    t = np.linspace(0.0, setup["duration"], n)
    z = np.zeros((2, x0.size))
    x, xd, _ = _quintic_hermite(np.array([0.0, setup["duration"]]), np.stack([x0, x1]), z, z, t)
    return SplineDeformer(t, x, xd, segments=segments), x


def _goals(setup, x, count, rng):
    return x[-1] + rng.uniform(-1, 1, (count, x.shape[1])) * np.asarray(setup["offset"])


def requests(name: str):
    """The checks this module and the backend benchmarks time for robot ``name``: its robot and
    constants over the setup's region, the 100-sample deformer, its samples ``x`` and 8 goals
    near its goal, and their deformed trajectories (K ~ 100)."""
    setup = SETUPS[name]
    robot = deformopt.load_robot(name)
    constants = compute_constants(robot, region=setup["region"], cells=setup["cells"])
    deformer, x = _deformer(setup)
    goals = _goals(setup, x, 8, np.random.default_rng(1))
    return SimpleNamespace(robot=robot, constants=constants, deformer=deformer, x=x, goals=goals,
                           trajs=[deformer.deform(x[0], g) for g in goals])


def _sim_worst(robot, deformed, kp, kv, seed):
    t, x, xd, xdd = deformed.sample(500.0)
    ref = Reference.from_task(robot, t, x, xd, xdd)
    delta = robot.disturbance.linf
    n = robot.dof
    omega = float(np.sqrt(np.min(kp)))
    alt = np.where(np.arange(n) % 2, -1.0, 1.0)
    dists = [
        Disturbance.bang_bang(delta),
        Disturbance.bang_bang(delta, signs=-np.ones(n)),
        Disturbance.bang_bang(delta, switch_times=np.arange(2.0 / omega, deformed.duration, 2.0 / omega), signs=alt),
        Disturbance.bounded(delta, seed=seed, hold=0.02),
        Disturbance.bounded(delta, seed=seed + 1, hold=0.005),
    ]
    worst = None
    for d in dists:
        log = simulate(robot, ref, kp=kp, kv=kv, disturbance=d)
        m = interval_maxima(deformed.t_grid, log.t, log.tau_cmd)
        worst = m if worst is None else np.fmax(worst, m)
    return worst


def conservatism(name: str, count: int, seed: int = 0) -> dict:
    """Per-interval ratios bound / simulated worst case for the three bound variants."""
    setup = SETUPS[name]
    robot = deformopt.load_robot(name)
    constants = compute_constants(robot, region=setup["region"], cells=setup["cells"])
    deformer, x = _deformer(setup)
    dist = DisturbanceBound.linf(robot.disturbance.linf)
    kp, kv = robot.gains.kp, robot.gains.kv
    variants = {
        "paper all-joint, region constants": FeasibilityChecker(robot, constants, kp, kv, dist, form="paper", scope="region"),
        "per-joint, region constants": FeasibilityChecker(robot, constants, kp, kv, dist, form="per_joint", scope="region"),
        "per-joint, per-segment constants (default, one-piece screen)": FeasibilityChecker(robot, constants, kp, kv, dist, form="per_joint", scope="segment"),
        "per-joint, per-segment constants, no screen (tightest)": FeasibilityChecker(robot, constants, kp, kv, dist, form="per_joint", scope="segment", screen=False),
    }
    rng = np.random.default_rng(seed)
    ratios = {k: [] for k in variants}
    accepted = {k: 0 for k in variants}
    false_accepts = 0
    limit = robot.limits.torque.magnitude
    for i, goal in enumerate(_goals(setup, x, count, rng)):
        deformed = deformer.deform(x[0], goal)
        worst = _sim_worst(robot, deformed, kp, kv, seed + 10 * i)
        util_sim = np.nanmax(worst / limit, axis=1)
        for key, checker in variants.items():
            rep = checker.check(deformed)
            if not np.all(np.isfinite(rep.bound)):
                continue
            if rep.accepted:
                accepted[key] += 1
                false_accepts += int(np.any(worst > rep.bound + 1e-9))
            util_bound = np.max(rep.bound / limit, axis=1)
            ratios[key].extend((util_bound / util_sim).tolist())
    return {"ratios": {k: np.asarray(v) for k, v in ratios.items()}, "accepted": accepted, "count": count, "false_accepts": false_accepts}


def rows(quick: bool) -> list[dict]:
    out: list[dict] = []
    reps = 30 if quick else 300
    for name in SETUPS:
        req = requests(name)
        robot, constants, deformer, x, goals, trajs = req.robot, req.constants, req.deformer, req.x, req.goals, req.trajs
        k = trajs[0].t_grid.size - 1
        dist = DisturbanceBound.linf(robot.disturbance.linf)
        # One-off compile of the check's graphs (at the first checker construction; the SIMD
        # kernels are then cached on disk, so this is mostly loading them).
        cache._ENTRY_CACHE.clear()
        t0 = time.perf_counter()
        first = FeasibilityChecker(robot, constants, robot.gains.kp, robot.gains.kv, dist)
        out.append(dict(name=f"{name}: checker construction incl. kernel build/load", value=time.perf_counter() - t0, unit="s",
                        goal="bounded (CI: < 15 min total)", note=f"backend={first._kernel.backend}; once per robot and process (kernels cached on disk)"))
        for scope, subdivide, screen in (("segment", 2, True), ("segment", 2, False), ("segment", 4, True), ("segment", 1, True), ("cells", 1, True), ("region", 1, True)):
            checker = FeasibilityChecker(
                robot, constants, robot.gains.kp, robot.gains.kv, dist, scope=scope, subdivide=subdivide, max_subdivide=subdivide, screen=screen
            )
            state = {"i": 0}

            def call(checker=checker, state=state):
                state["i"] = (state["i"] + 1) % len(trajs)
                return checker.check(trajs[state["i"]])

            p = percentiles(call, repeat=reps, warmup=3)
            out.append(
                dict(
                    name=f"{name}: check, scope={scope}, subdivide={subdivide}{'' if screen else ', no screen'}{' (default)' if (scope, subdivide, screen) == ('segment', 2, True) else ''} (K={k})",
                    value=p["p50"] * 1e6, unit="us p50", goal="<= 100 us",
                    note=f"p99 {p['p99'] * 1e6:.0f} us; accepted {sum(checker.check(t).accepted for t in trajs)}/{len(trajs)}",
                )
            )
        # The online accept path of issue 6: deform to a new goal, then check (default checker).
        state = {"i": 0}

        def accept_path(state=state):
            state["i"] = (state["i"] + 1) % len(goals)
            return first.check(deformer.deform(x[0], goals[state["i"]]))

        p = percentiles(accept_path, repeat=reps, warmup=3)
        out.append(dict(name=f"{name}: accept path deform + check (default checker)", value=p["p50"] * 1e6, unit="us p50",
                        goal="<= 200 us (p99 <= 1 ms)", note=f"p99 {p['p99'] * 1e6:.0f} us"))
        # Re-tuning in paper mode (a genuine trade-off), from the failing check's report and from scratch.
        dist_p = DisturbanceBound.paper(0.2 if name == "planar3dof" else 2.0)
        hi = robot.gains.kp_max
        checker = FeasibilityChecker(robot, constants, hi, 2 * np.sqrt(hi), dist_p)
        reports = [checker.check(t) for t in trajs]
        state = {"i": 0}

        def failing(checker=checker, state=state):
            state["i"] = (state["i"] + 1) % len(trajs)
            return checker.check(trajs[state["i"]])

        p = percentiles(failing, repeat=max(5, reps // 10), warmup=1)
        out.append(dict(name=f"{name}: failing check (paper mode at kp_max, refinement included)", value=p["p50"] * 1e3,
                        unit="ms p50", goal="", note=f"rejected {sum(not r.accepted for r in reports)}/{len(trajs)}; p99 {p['p99'] * 1e3:.1f} ms"))

        def tune_reuse(checker=checker, state=state, reports=reports):
            state["i"] = (state["i"] + 1) % len(trajs)
            return retune(checker, trajs[state["i"]], report=reports[state["i"]])

        def tune_full(checker=checker, state=state):
            state["i"] = (state["i"] + 1) % len(trajs)
            return retune(checker, trajs[state["i"]])

        res = [retune(checker, t, report=r) for t, r in zip(trajs, reports)]
        feasible = sum(r.feasible for r in res)
        p = percentiles(tune_reuse, repeat=max(5, reps // 10), warmup=1)
        out.append(dict(name=f"{name}: retune (reusing the check)", value=p["p50"] * 1e3, unit="ms p50", goal="<= 20 ms",
                        note=f"{feasible}/{len(trajs)} feasible after tuning; {np.mean([r.evaluations for r in res]):.0f} gain vectors"))
        p = percentiles(tune_full, repeat=max(5, reps // 10), warmup=1)
        out.append(dict(name=f"{name}: retune (from scratch)", value=p["p50"] * 1e3, unit="ms p50", goal="<= 20 ms", note=""))
        # Conservatism.
        cons = conservatism(name, count=4 if quick else 12)
        for key, r in cons["ratios"].items():
            if r.size:
                out.append(dict(name=f"{name}: bound/simulated worst, {key}", value=float(np.median(r)), unit="x median",
                                goal="<= 2x (tightest sound mode)", note=f"max {r.max():.2f}x over {r.size} intervals; "
                                f"accepted {cons['accepted'][key]}/{cons['count']}"))
            else:
                out.append(dict(name=f"{name}: bound/simulated worst, {key}", value=float("nan"), unit="x median",
                                goal="<= 2x (tightest sound mode)", note="no finite bound (rejected as singular/outside)"))
        out.append(dict(name=f"{name}: false accepts in the conservatism runs", value=float(cons["false_accepts"]), unit="count",
                        goal="0", note="simulated |tau_cmd| above an accepted bound"))
    return out


if __name__ == "__main__":
    for row in rows(quick=True):
        print(row)
