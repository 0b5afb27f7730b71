"""retarget(): the accept path against DirCol re-solves, fallback costs, and the acceptance study.

The acceptance study retargets a grid of goals per robot from a library start and reports
the fraction accepted directly, after each fallback, and rejected; for (a sample of) the
rejected goals it solves DirCol for the same boundary states and checks the optimum with the
same checker (a "missed opportunity" when that passes); every accepted motion (a sample of
them) is simulated in closed loop under disturbances inside the assumed class, and any
commanded torque above its proven bound counts as a false accept.
"""

from __future__ import annotations

import itertools
import math
import time

import numpy as np

from deformopt import collocation
from deformopt.errors import DeformoptError, InputError
from deformopt.retarget import FallbackKind, Retargeter, RetargetSettings
from deformopt.simulate import Disturbance

from _timing import percentiles

CASES = {
    "planar3dof": dict(start=np.array([0.0, 0.30, math.pi / 4]), goal=np.array([-0.23, 0.56, 0.64]), goal_vel=np.zeros(3)),
    "scara": dict(start=np.array([0.8, 0.3]), goal=np.array([0.2, 0.85]), goal_vel=np.zeros(2)),
}


def _goal_grid(name: str, quick: bool):
    if name == "planar3dof":
        xs, ys = np.linspace(-0.30, 0.30, 4 if quick else 8), np.linspace(0.30, 0.60, 3 if quick else 6)
        phis = [0.64, math.pi / 4] if quick else [0.5, 0.64, math.pi / 4]
        vels = [np.zeros(3), np.array([-0.2, 0.2, 0.0])]
        return [(np.array([x, y, p]), v) for x, y, p, v in itertools.product(xs, ys, phis, vels)]
    xs, ys = np.linspace(-0.55, 0.9, 5 if quick else 12), np.linspace(0.3, 0.95, 4 if quick else 8)
    vels = [np.zeros(2), np.array([0.0, 0.2])]
    return [(np.array([x, y]), v) for x, y, v in itertools.product(xs, ys, vels)]


def _constraints(rt):
    spec = rt.library.manifest.get("spec", {}) if hasattr(rt.library, "manifest") else {}
    reserve = float(spec.get("constraints", {}).get("torque_reserve", 0.1)) if isinstance(spec, dict) else 0.1
    return collocation.Constraints(torque_reserve=reserve)


def _dircol_check(rt, start, goal, goal_vel, duration, cons, warm=None):
    """Solve DirCol for the boundary states and run the same check on the optimum."""
    try:
        res = collocation.solve(rt.robot, start, goal, goal_vel=goal_vel, cost="energy", duration=duration, N=40, constraints=cons, warm=warm)
    except InputError:  # e.g. a boundary velocity beyond the speed limits: no motion exists
        return None, False
    if res.status.name != "CONVERGED":
        return res, False
    _, report, kin = rt.check_optimum(res)  # the same check as retarget's, on the finest pieces
    return res, bool(report.accepted) and not kin


def rows(quick: bool) -> list[dict]:
    out = []
    for name, case in CASES.items():
        rt = Retargeter(name, settings=RetargetSettings(warm=False))
        t0 = time.perf_counter()
        rt.warm()  # every entry's deformer (what the default settings do at construction)
        out.append({"name": f"{name}: Retargeter.warm() (deformers of all entries)", "value": (time.perf_counter() - t0) * 1e3, "unit": "ms",
                    "note": f"{len(rt.library)} entries; without it the first call to an entry builds its deformer"})
        call = lambda: rt(case["start"], case["goal"], goal_vel=case["goal_vel"])  # noqa: E731
        res = call()
        assert res.accepted, res.reason
        st = percentiles(call, repeat=30 if quick else 200, warmup=3)
        out.append({"name": f"{name}: accept path (validate, query, deform, check)", "value": st["p50"] * 1e6, "unit": "us", "goal": "p50 <= 200 us", "note": f"p99 {st['p99'] * 1e6:.0f} us (goal <= 1 ms); K = {res.trajectory.n_intervals} intervals"})
        dd = percentiles(lambda: rt.deformer(res.entry).deform(case["start"], case["goal"], None, case["goal_vel"]), repeat=200, warmup=5)
        ck = percentiles(lambda: rt.checker.check(res.trajectory), repeat=30 if quick else 100, warmup=3)
        out.append({"name": f"{name}:   of which deform + bounds", "value": dd["p50"] * 1e6, "unit": "us"})
        out.append({"name": f"{name}:   of which torque check", "value": ck["p50"] * 1e6, "unit": "us", "goal": "p50 <= 100 us"})

        # DirCol re-solves for the same boundary states: cold, and warm from the entry's neighbour.
        cons = _constraints(rt)
        entry = rt.library[res.entry]
        dur = float(entry.duration)
        cold = []
        for _ in range(2 if quick else 3):
            t0 = time.perf_counter()
            collocation.solve(rt.robot, case["start"], case["goal"], goal_vel=case["goal_vel"], cost="energy", duration=dur, N=40, constraints=cons)
            cold.append(time.perf_counter() - t0)
        neighbour = collocation.solve(rt.robot, entry.start, entry.goal, start_vel=entry.start_vel, goal_vel=entry.goal_vel, cost="energy", duration=dur, N=40, constraints=cons)
        warm = []
        for _ in range(2 if quick else 3):
            t0 = time.perf_counter()
            collocation.solve(rt.robot, case["start"], case["goal"], goal_vel=case["goal_vel"], cost="energy", duration=dur, N=40, constraints=cons, warm=neighbour)
            warm.append(time.perf_counter() - t0)
        c, w = float(np.median(cold)), float(np.median(warm))
        out.append({"name": f"{name}: DirCol re-solve, cold (N = 40, same states)", "value": c * 1e3, "unit": "ms"})
        out.append({"name": f"{name}: DirCol re-solve, warm from the entry's states", "value": w * 1e3, "unit": "ms"})
        out.append({"name": f"{name}: speed-up of retarget over cold DirCol", "value": c / st["p50"], "unit": "x", "goal": ">= 1000x"})
        out.append({"name": f"{name}: speed-up of retarget over warm DirCol", "value": w / st["p50"], "unit": "x", "goal": ">= 100x"})

        # The acceptance study.
        goals = _goal_grid(name, quick)
        counts = {k: 0 for k in ("direct", "retune", "segments", "next_entry", "rejected")}
        times = {k: [] for k in counts}
        accepted, rejected = [], []
        for goal, gv in goals:
            try:
                r = rt(case["start"], goal, goal_vel=gv)
            except DeformoptError:  # unreachable grid points are not retarget requests
                continue
            kind = r.fallbacks[-1].kind.value if r.accepted else "rejected"
            counts[kind] += 1
            times[kind].append(r.timings.total)
            (accepted if r.accepted else rejected).append((goal, gv, r))
        n = sum(counts.values())
        # The accept path over the grid (warm caches): every directly accepted goal, timed again.
        direct = [(g, gv) for g, gv, r in accepted if len(r.fallbacks) == 1][: 30 if quick else None]
        per_goal = [percentiles(lambda g=g, gv=gv: rt(case["start"], g, goal_vel=gv), repeat=5, warmup=1)["p50"] for g, gv in direct]
        if per_goal:
            g50, g99 = np.percentile(per_goal, [50, 99])
            out.append({"name": f"{name}: accept path over the grid's direct accepts", "value": g50 * 1e6, "unit": "us", "goal": "p50 <= 200 us",
                        "note": f"p99 {g99 * 1e6:.0f} us (goal <= 1 ms) over {len(per_goal)} goals"})
            out.append({"name": f"{name}: speed-up over cold / warm DirCol at the grid p50", "value": c / g50, "unit": "x", "goal": ">= 1000x",
                        "note": f"{w / g50:.0f}x over warm (goal >= 100x)"})
        for k, v in counts.items():
            note = f"median {np.median(times[k]) * 1e3:.1f} ms per call" if times[k] else ""
            out.append({"name": f"{name}: acceptance study ({n} goals): {k.replace('_', ' ')}", "value": 100.0 * v / max(n, 1), "unit": "%", "note": note})
        # Missed opportunities: does a full DirCol re-solve pass the same check?
        # (boundary states beyond the speed limits admit no motion at all: not an opportunity)
        sample = [item for item in rejected if item[2].entry is not None][: 6 if quick else 30]
        missed = sum(_dircol_check(rt, case["start"], g, gv, float(rt.library[r.entry].duration), cons)[1] for g, gv, r in sample)
        out.append({"name": f"{name}: missed opportunities (rejected, DirCol passes)", "value": 100.0 * missed / max(len(sample), 1), "unit": "%", "note": f"{missed} of {len(sample)} rejected goals re-solved"})
        # The opt-in re-solve fallback on the same rejected goals.
        t0 = time.perf_counter()
        rs = Retargeter(rt.library, settings=RetargetSettings(resolve=True))
        build = time.perf_counter() - t0
        got, took = 0, []
        for g, gv, _ in sample:
            t0 = time.perf_counter()
            got += int(rs(case["start"], g, goal_vel=gv).accepted)
            took.append(time.perf_counter() - t0)
        if took:
            out.append({"name": f"{name}: opt-in DirCol re-solve on those rejected goals: accepted", "value": 100.0 * got / len(took), "unit": "%",
                        "note": f"{got} of {len(took)}; median {np.median(took) * 1e3:.0f} ms per call; NLP built in {build:.1f} s"})
        # False accepts: closed loop under the assumed disturbance class.
        false, sims = 0, 0
        for g, gv, r in accepted[: 6 if quick else 40]:
            delta = np.asarray(r.disturbance.bound, dtype=float)
            for dist in (Disturbance.bounded(delta, seed=sims), Disturbance.bang_bang(delta)):
                log = r.simulate(disturbance=dist)
                sims += 1
                false += int(np.any(np.abs(log.tau_cmd) > r.torque_bound_at(log.t)))
        out.append({"name": f"{name}: false accepts in closed loop", "value": false, "unit": "count", "goal": "0", "note": f"{sims} simulations of accepted motions"})
    return out
