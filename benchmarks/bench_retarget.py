"""retarget(): the accept path, the fallback chain under its deadline, and the acceptance study
against a minimum-time oracle.

* The accept path over the grid's direct accepts, timed side by side with another checkout
  (``DEFORMOPT_BASELINE_SRC``, default ``/work/main/src``) in two subprocesses each.
* The order study: for the grid goals the nearest entry fails, each fallback step alone after
  the direct check (no deadline): how many it accepts and what it costs.  The default order
  (:data:`deformopt.retarget.DEFAULT_ORDER`) puts the steps with the most accepts per
  millisecond first.
* The acceptance study at the default deadline, durations free (slowing down allowed): the
  share accepted directly / after each fallback / after slowing down, the misses, the latency
  of every call (rejects included; a histogram in ``docs/retarget_latency.png``), and the
  accepted duration over the oracle's minimum; without a deadline, for the default chain and
  for the fast chain (the ``RETIME`` step and the minimum-time bases of the duration search:
  ``FAST_ORDER``, ``time_entries = 4``), with the measured intersample effect of both chains'
  slowed motions (why the fast chain is not the default), in the same run; the default
  deadline with the next entries before the duration search.
* The floor of the duration search: every minimum-time entry undeformed, the shortest uniform
  time scale of its own duration that the fully refined check passes.
* The oracle: per grid goal a free-time DirCol (minimum time, N = 40, the same joint, speed and
  torque limits, the torque limits reduced by the check's feedback reserve: the smallest
  joint's median share of its limit on the demo request; cached on disk).  It is a relaxation
  of what the check accepts (nominal torques, the least reserve), so its minimum duration is
  a lower bound and its "feasible" an upper bound of what any checked motion can do.
* False accepts: closed-loop simulations of accepted motions (slowed ones included) under
  disturbances inside the assumed class; a commanded torque above its proven bound counts.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import pathlib
import subprocess
import sys
import time

import numpy as np

from deformopt import collocation
from deformopt.errors import DeformoptError
from deformopt.lte import RetimedTrajectory
from deformopt.retarget import DEFAULT_ORDER, FallbackKind, Retargeter, RetargetSettings, RetargetStatus
from deformopt.simulate import Disturbance, intersample_disturbance

from _retarget_grid import CASES, goal_grid
from _timing import percentiles

HERE = pathlib.Path(__file__).resolve().parent
FIGURE = HERE.parent / "docs" / "retarget_latency.png"


def _constraints(rt):
    spec = rt.library.manifest.get("spec", {}) if hasattr(rt.library, "manifest") else {}
    reserve = float(spec.get("constraints", {}).get("torque_reserve", 0.1)) if isinstance(spec, dict) else 0.1
    return collocation.Constraints(torque_reserve=reserve)


def _cache_dir() -> pathlib.Path:
    root = pathlib.Path(os.environ.get("DEFORMOPT_CACHE_DIR", pathlib.Path.home() / ".cache" / "deformopt"))
    path = root / "oracle"
    path.mkdir(parents=True, exist_ok=True)
    return path


def _reserve(rt) -> float:
    """The check's feedback reserve as a fraction of the torque limit: the smallest joint's
    median over the demo request's intervals (the oracle's ``torque_reserve``)."""
    case = CASES[rt.robot.name]
    rep = rt(case["start"], case["goal"], goal_vel=case["goal_vel"], deadline=math.inf).report
    share = np.asarray(rep.terms)[1] / np.asarray(rep.limit)
    return float(np.min(np.median(share, axis=0)))


def _oracle(rt, goals, reserve: float) -> dict:
    """Minimum duration (s) per goal index, or None where the free-time DirCol finds no motion;
    cached on disk by robot fingerprint, reserve and goals."""
    start = CASES[rt.robot.name]["start"]
    ident = json.dumps([rt.robot.fingerprint(), round(reserve, 4), start.tolist(), [[g.tolist(), v.tolist()] for g, v in goals]])
    path = _cache_dir() / f"{rt.robot.name}-{hashlib.sha256(ident.encode()).hexdigest()[:16]}.json"
    if path.exists():
        return {int(k): v for k, v in json.loads(path.read_text()).items()}
    cons = collocation.Constraints(torque_reserve=reserve)
    out = {}
    for i, (goal, gv) in enumerate(goals):
        best = None
        for guess in (1.0, 3.0):  # a second initial duration where the first does not converge
            try:
                res = collocation.solve(rt.robot, start, goal, goal_vel=gv, cost="time", duration=guess, N=40, constraints=cons)
            except DeformoptError:  # a boundary state no motion can have
                break
            if res.status.name == "CONVERGED":
                best = float(res.duration)
                break
        out[i] = best
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(out))
    tmp.replace(path)
    return out


def _baseline_accept_path(quick: bool) -> dict:
    """Per robot: (this code's, the baseline's) grid-accept-path p50 (s), each the better of two
    subprocess runs, interleaved so both see the same machine."""
    base = os.environ.get("DEFORMOPT_BASELINE_SRC", "/work/main/src")
    here = str(HERE.parent / "src")
    if not pathlib.Path(base).is_dir():
        return {}
    got = {}
    for name in CASES:
        runs = {here: [], base: []}
        for _ in range(2):
            for src in (base, here):
                env = {**os.environ, "PYTHONPATH": f"{src}{os.pathsep}{HERE}"}
                cmd = [sys.executable, str(HERE / "_accept_path.py"), name, "quick" if quick else "full"]
                done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=1800, check=False)
                if done.returncode != 0:  # e.g. the other checkout mid-merge: no comparison, say so
                    print(f"# baseline {src} failed: {done.stderr.strip().splitlines()[-1:]}", file=sys.stderr)
                    return got
                runs[src].append(float(np.median(json.loads(done.stdout.strip().splitlines()[-1])["p50s"])))
        got[name] = (min(runs[here]), min(runs[base]))
    return got


def _order_study(rt, failed: list) -> list:
    """Each fallback step alone after the direct check, on the goals the direct check fails:
    (step, accepted, tried, mean ms per goal)."""
    out = []
    start = CASES[rt.robot.name]["start"]
    for kind in (k for k in DEFAULT_ORDER if k not in (FallbackKind.DIRECT, FallbackKind.RESOLVE)):
        alone = Retargeter(rt.library, settings=RetargetSettings(order=(FallbackKind.DIRECT, kind), deadline=None))
        got, cost = 0, []
        for goal, gv in failed:
            r = alone(start, goal, goal_vel=gv)
            got += int(r.accepted)
            cost.append(sum(f.seconds for f in r.fallbacks if f.kind is kind))
        out.append((kind, got, len(failed), float(np.mean(cost)) * 1e3 if cost else float("nan")))
    return out


def _slowed(r) -> bool:
    """An accepted motion the chain slowed down: by the duration search, retimed or not (a
    retimed motion may end up shorter than its entry's duration)."""
    return bool(r.accepted and r.fallbacks and r.fallbacks[-1].kind in (FallbackKind.SLOWER, FallbackKind.RETIME))


def _shortest_uniform(rt, idx: int, states, base: float, passes=None) -> float | None:
    """The shortest time scale of ``base`` (s) at which entry ``idx`` deformed to ``states``
    passes the fully refined check and the joint-limit test, bisected to 0.1 % (faster scales
    than 1 too); None when none up to 4.5 passes."""
    from deformopt.retarget import _kinematic_violation  # the chain's own joint-limit test

    def ok(duration):
        d = rt.deformer(idx).deform_states(states, duration)
        rep = rt.checker.check(d)
        return rep.accepted and not _kinematic_violation(rt.robot, d, rep, rt.settings.joint_tolerance)[0]

    hi = next((s for s in (1.0, 1.25, 1.6, 2.0, 2.6, 3.4, 4.5) if ok(s * base)), None)
    if hi is None:
        return None
    lo = 0.3
    while hi / lo > 1.001:
        mid = math.sqrt(lo * hi)
        lo, hi = (lo, mid) if ok(mid * base) else (mid, hi)
    return hi


def _best_time_scaled(rt, goals, oracle, slowed: list, entries: int) -> list:
    """For the goals the chain slowed down: the shortest duration over the oracle's minimum that
    any of the ``entries`` nearest entries (minimum-time ones included) reaches by a uniform time
    scale (faster ones too), each bisected to 0.1 % on the fully refined check (no deadline):
    what a uniform duration search could reach at best with this library and check."""
    start = CASES[rt.robot.name]["start"]
    out = []
    for i in slowed:
        goal, gv = goals[i]
        states = np.array([start, goal, np.zeros_like(goal), gv])
        best = math.inf
        for idx, _ in rt.library.nearest_states(states, entries):
            base = rt._entry_duration(idx)
            sigma = _shortest_uniform(rt, idx, states, base)
            if sigma is not None:
                best = min(best, sigma * base / oracle[i])
        if math.isfinite(best):
            out.append(best)
    return out


def _minimum_time_floor(rt, quick: bool) -> list:
    """Each minimum-time entry undeformed (its own boundary states): the shortest uniform time
    scale of its own duration that the fully refined check passes.  The entry is the minimum
    time under the planned limits (90 % of the torque limits), so no deformation or path is to
    blame: what is above 1 is the check's bound on that fastest motion."""
    out = []
    idx = [i for i, rec in enumerate(rt.library.records) if rec["cost_name"] == "time" and rt.library.converged[i]]
    for i in idx[:: 8 if quick else 1]:
        e = rt.library[i]
        states = np.array([e.start, e.goal, e.start_vel, e.goal_vel])
        sigma = _shortest_uniform(rt, i, states, rt._entry_duration(i))
        if sigma is not None:
            out.append(sigma)
    return out


def rows(quick: bool) -> list[dict]:
    out = []
    latencies = {}
    deadline = RetargetSettings().deadline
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
        out.append({"name": f"{name}: DirCol re-solve, cold / warm (N = 40, same states)", "value": c * 1e3, "unit": "ms", "note": f"warm {w * 1e3:.1f} ms"})

        # The oracle (cached), then the study: a warm-up pass over the grid (first uses of new
        # batch sizes), then the timed pass at the default deadline, durations free.
        goals = goal_grid(name, quick)
        reserve = _reserve(rt)
        t0 = time.perf_counter()
        oracle = _oracle(rt, goals, reserve)
        out.append({"name": f"{name}: oracle (free-time DirCol per goal, cached)", "value": sum(v is not None for v in oracle.values()), "unit": "goals",
                    "note": f"feasible of {len(goals)} grid goals; torque reserve {100 * reserve:.1f} % of the limits; {time.perf_counter() - t0:.1f} s"})
        for _ in range(2):
            results, lat = {}, []
            for i, (goal, gv) in enumerate(goals):
                t0 = time.perf_counter()
                try:
                    r = rt(case["start"], goal, goal_vel=gv)
                except DeformoptError:  # unreachable grid points are not retarget requests
                    continue
                lat.append(time.perf_counter() - t0)
                results[i] = r
        lat = np.array(lat)
        latencies[name] = lat
        p50, p99, mx = np.percentile(lat, [50, 99, 100])
        out.append({"name": f"{name}: call latency over the grid, rejects included ({len(lat)} calls, deadline {deadline * 1e3:g} ms)", "value": p99 * 1e3, "unit": "ms",
                    "goal": f"p99 <= {deadline * 1e3 + 1:g} ms", "note": f"p50 {p50 * 1e3:.2f} ms, max {mx * 1e3:.2f} ms (goal <= {deadline * 1e3 + 2:g} ms)"})
        kinds = {}
        for r in results.values():
            k = r.fallbacks[-1].kind.value if r.accepted else r.status.value
            kinds[k] = kinds.get(k, 0) + 1
        n = len(results)
        for k in [k.value for k in DEFAULT_ORDER] + [s.value for s in RetargetStatus if s is not RetargetStatus.ACCEPTED]:
            if k in kinds:
                out.append({"name": f"{name}: acceptance study ({n} goals, default settings): {k.replace('_', ' ')}", "value": 100.0 * kinds[k] / n, "unit": "%", "note": f"{kinds[k]} goals"})
        feasible = [i for i in results if oracle.get(i) is not None]
        missed = [i for i in feasible if not results[i].accepted]
        out.append({"name": f"{name}: misses: oracle-feasible goals not accepted", "value": 100.0 * len(missed) / max(len(feasible), 1), "unit": "%", "goal": "<= 2 %",
                    "note": f"{len(missed)} of {len(feasible)}; {sum(r.accepted and oracle.get(i) is None for i, r in results.items())} accepted where the oracle found none"})
        slowed = [results[i].duration / oracle[i] for i in feasible if _slowed(results[i])]
        direct = [results[i].duration / oracle[i] for i in feasible if results[i].accepted and not _slowed(results[i])]
        if slowed:
            retimed = sum(isinstance(results[i].trajectory, RetimedTrajectory) for i in feasible if _slowed(results[i]))
            out.append({"name": f"{name}: accepted duration / oracle minimum, slowed goals (median)", "value": float(np.median(slowed)), "unit": "x", "goal": "<= 1.3x",
                        "note": (f"{len(slowed)} goals ({retimed} retimed), p90 {np.percentile(slowed, 90):.2f}x" + (f"; unslowed accepts {np.median(direct):.2f}x" if direct else ""))})
        # Without a deadline (what the chain finds given time), for comparison.
        free = Retargeter(rt.library, settings=RetargetSettings(deadline=None))
        unbounded = {i: free(case["start"], goals[i][0], goal_vel=goals[i][1]) for i in results}
        miss_free = [i for i in feasible if not unbounded[i].accepted]
        lat_free = np.array([r.timings.total for r in unbounded.values()])
        out.append({"name": f"{name}: the same without a deadline: misses", "value": 100.0 * len(miss_free) / max(len(feasible), 1), "unit": "%",
                    "note": f"{len(miss_free)} of {len(feasible)}; latency p99 {np.percentile(lat_free, 99) * 1e3:.1f} ms, max {lat_free.max() * 1e3:.1f} ms"})
        slowed_free = [unbounded[i].duration / oracle[i] for i in feasible if _slowed(unbounded[i])]
        if slowed_free:
            out.append({"name": f"{name}: the same without a deadline: accepted duration / oracle minimum, slowed goals (median)", "value": float(np.median(slowed_free)),
                        "unit": "x", "goal": "<= 1.3x", "note": f"{len(slowed_free)} goals slowed, p90 {np.percentile(slowed_free, 90):.2f}x"})
            n_best = free.settings.entries
            best = _best_time_scaled(free, goals, oracle, [i for i in feasible if _slowed(unbounded[i])][: 6 if quick else None], n_best)
            if best:
                out.append({"name": f"{name}: the same goals, best uniform time scale of any of the {n_best} nearest entries / oracle minimum (median)", "value": float(np.median(best)),
                            "unit": "x", "note": f"{len(best)} goals, p90 {np.percentile(best, 90):.2f}x; each entry bisected to 0.1 % on the fully refined check, faster scales too"})
        # The fast chain (the retiming and the minimum-time bases, not the default), for comparison.
        fast_free = Retargeter(rt.library, settings=RetargetSettings.fast(deadline=None))
        quick_ = {i: fast_free(case["start"], goals[i][0], goal_vel=goals[i][1]) for i in results}
        slowed_fast = [quick_[i].duration / oracle[i] for i in feasible if _slowed(quick_[i])]
        if slowed_fast:
            out.append({"name": f"{name}: the fast chain (FAST_ORDER, time_entries=4) without a deadline: accepted duration / oracle minimum, slowed goals (median)",
                        "value": float(np.median(slowed_fast)), "unit": "x", "goal": "<= 1.3x",
                        "note": f"{len(slowed_fast)} goals slowed, p90 {np.percentile(slowed_fast, 90):.2f}x; misses {sum(not quick_[i].accepted for i in feasible)} of {len(feasible)}"})
        # Why the fast chain is not the default: its motions' intersample effect at the controller rate.
        for label, got in (("default chain", unbounded), ("fast chain", quick_)):
            shares = [float(np.max(intersample_disturbance(r) / np.asarray(r.disturbance.bound, float))) for r in [got[i] for i in feasible if _slowed(got[i])][: 8 if quick else 30]]
            if shares:
                out.append({"name": f"{name}: {label}, slowed motions: measured intersample effect / disturbance bound at {rt.settings.rate_hz:g} Hz (max over joints; median)",
                            "value": float(np.median(shares)), "unit": "x", "note": f"max {max(shares):.2f}x over {len(shares)} motions (deformopt.simulate.intersample_disturbance)"})
        floor = _minimum_time_floor(rt, quick)
        if floor:
            out.append({"name": f"{name}: minimum-time entries undeformed: shortest uniform time scale of their own duration the check passes (median)", "value": float(np.median(floor)), "unit": "x",
                        "note": f"{len(floor)} entries, p10 {np.percentile(floor, 10):.2f}x, p90 {np.percentile(floor, 90):.2f}x; bisected to 0.1 % on the fully refined check: the check's bound on the fastest motions"})
        # The order with the next entries before the duration search, at the default deadline.
        swapped = (FallbackKind.DIRECT, FallbackKind.NEXT_ENTRY) + tuple(k for k in DEFAULT_ORDER if k not in (FallbackKind.DIRECT, FallbackKind.NEXT_ENTRY))
        other = Retargeter(rt.library, settings=RetargetSettings(order=swapped))
        for _ in range(2):  # a warm-up pass, then the counted one (as the study above)
            alt = {i: other(case["start"], goals[i][0], goal_vel=goals[i][1]) for i in results}
        slowed_alt = [alt[i].duration / oracle[i] for i in feasible if _slowed(alt[i])]
        out.append({"name": f"{name}: order study: next entries before the duration search, default deadline: misses", "value": 100.0 * sum(not alt[i].accepted for i in feasible) / max(len(feasible), 1),
                    "unit": "%", "note": (f"{sum(not alt[i].accepted for i in feasible)} of {len(feasible)}; slowed goals {len(slowed_alt)}, median {np.median(slowed_alt) if slowed_alt else float('nan'):.2f}x; "
                                          f"over every accepted goal median {np.median([alt[i].duration / oracle[i] for i in feasible if alt[i].accepted]):.2f}x")})
        # The order study, on the goals the direct check fails.
        failed = [goals[i] for i, r in unbounded.items() if r.status is not RetargetStatus.BOUNDARY and not (r.accepted and r.fallbacks[-1].kind is FallbackKind.DIRECT)]
        for kind, got, tried, ms in _order_study(rt, failed[: 12 if quick else None]):
            out.append({"name": f"{name}: order study: {kind.value.replace('_', ' ')} alone after a failed direct check", "value": 100.0 * got / max(tried, 1), "unit": "%",
                        "note": f"{got} of {tried} accepted; mean {ms:.2f} ms per goal ({got / max(tried * ms, 1e-9):.3f} accepts per goal-ms)"})
        # False accepts: closed loop under the assumed disturbance class, slowed motions included.
        accepted = [r for r in list(results.values()) + list(unbounded.values()) if r.accepted]
        sample = sorted(accepted, key=lambda r: (not _slowed(r), -r.time_scale))[: 6 if quick else 40]  # slowed motions first
        false, sims = 0, 0
        for r in sample:
            delta = np.asarray(r.disturbance.bound, dtype=float)
            for dist in (Disturbance.bounded(delta, seed=sims), Disturbance.bang_bang(delta)):
                log = r.simulate(disturbance=dist)
                sims += 1
                false += int(np.any(np.abs(log.tau_cmd) > r.torque_bound_at(log.t)))
        out.append({"name": f"{name}: false accepts in closed loop", "value": false, "unit": "count", "goal": "0",
                    "note": f"{sims} simulations of {len(sample)} accepted motions ({sum(_slowed(r) for r in sample)} slowed, "
                            f"{sum(isinstance(r.trajectory, RetimedTrajectory) for r in sample)} of them retimed)"})
    for name, (mine, base) in _baseline_accept_path(quick).items():
        out.append({"name": f"{name}: accept path over the grid's direct accepts, this code / baseline (side by side)", "value": mine / base, "unit": "x", "goal": "<= 1.1x",
                    "note": f"p50 {mine * 1e6:.0f} / {base * 1e6:.0f} us"})
    from deformopt.plotting.retarget import plot_latency_histogram

    FIGURE.parent.mkdir(exist_ok=True)
    plot_latency_histogram(latencies, deadline, title="retarget latency over the acceptance grid (default settings)").savefig(FIGURE, dpi=110)
    return out
