"""Soundness of the torque proof under the worst-case disturbance, and what the sampled proof costs.

For each robot and disturbance mode (``linf``, ``paper``) and each controller set-up — 1 kHz
and 100 Hz with the description's gains, 1 kHz with gains at ``kp_max`` (capped by the
``omega dt`` rule), and 1 kHz started from an initial error at the checker's own forced bound
— requests near the library's entries (each entry's start and goal moved by a few cm, at
1, 4 and 10 times the description's disturbance bound) are retargeted.  Every accepted motion
is run in closed loop (zero-order hold at the controller rate, RK4 plant) under
:meth:`deformopt.simulate.Disturbance.worst_case` for the interval and joint closest to its
limit, from the corner of the initial-error box (the stated one, or the holding loop's forced
bound when the result's gains differ from the holding gains) that drives that torque furthest.
A row reports the worst ``|tau| / limit`` and ``|tau| / bound`` and how many runs exceed 1.

The acceptance rows repeat the acceptance study of ``bench_retarget.py`` (its goal grid, 1 kHz,
the description's gains) with the continuous-time proof from zero error (the proof before the
sampled-data bounds) and with the default settings (sampled proof, held start).
"""

from __future__ import annotations

import logging
import time

import numpy as np

from deformopt.errors import DeformoptError
from deformopt.feasibility import DisturbanceBound, error_bounds, max_kp_for_rate
from deformopt.retarget import GainSet, Retargeter, RetargetSettings
from deformopt.simulate import worst_case_ratios

from _retarget_grid import CASES, goal_grid

logger = logging.getLogger("bench_soundness")

ROBOTS = ("planar3dof", "scara")
MODES = ("linf", "paper")
#: Multiples of the description's disturbance bound: linf up to where motions ride the limit;
#: paper mode's energy bound is so loose on the planar arm that only small ones accept anything.
SCALES = {"linf": (1.0, 4.0, 10.0), "paper": (0.02, 0.1, 0.5)}


#: Two entries per request (rejects are slow and tell nothing here); deformers built on use.
_FAST = dict(entries=2, warm=False, deadline=None)  # no deadline: the accepts must not depend on the load


def _setups(robot, mode: str, dist: DisturbanceBound):
    """(label, rate_hz, gains, settings, initial box or None) per controller set-up."""
    kp = np.asarray(robot.gains.kp, float)
    cap = np.minimum(np.asarray(robot.gains.kp_max, float), max_kp_for_rate(1000.0))
    out = []
    for rate in (1000.0, 100.0):
        if np.all(kp <= max_kp_for_rate(rate)):
            out.append((f"{rate:g} Hz, description gains", rate, kp, RetargetSettings(rate_hz=rate, **_FAST), None))
    out.append(("1 kHz, kp_max", 1000.0, cap, RetargetSettings(rate_hz=1000.0, retune=False, **_FAST), None))
    # The case: unchanged gains, an initial error at the checker's own error bound.
    if mode == "linf":
        eb = error_bounds(kp, 2.0 * np.sqrt(kp), dist, rate_hz=1000.0)
        box = (eb.e, eb.ed)
        out.append(("1 kHz, initial error at the forced bound", 1000.0, kp, RetargetSettings(rate_hz=1000.0, initial_error=box, **_FAST), box))
    return out


def _requests(rt, count: int, rng):
    lib = rt.library
    idx = rng.integers(0, len(lib), count)
    for i in idx:
        e = lib[int(i)]
        s = np.asarray(e.start, float).copy()
        g = np.asarray(e.goal, float).copy()
        s[:2] += rng.normal(0.0, 0.03, 2)
        g[:2] += rng.normal(0.0, 0.03, 2)
        yield s, g


def _run(res, box, holding_kp, dist, rate, minv: float):
    """One worst-case closed-loop run of an accepted result: TorqueRatios."""
    if box is None and not np.array_equal(np.asarray(res.gains.kp), holding_kp):
        # Re-tuned away from the holding gains: the proof starts from the holding loop's bound.
        kp_h = np.asarray(holding_kp, float)
        eb = error_bounds(kp_h, 2.0 * np.sqrt(kp_h), dist, minv=minv, rate_hz=rate)
        box = (eb.e, eb.ed)
    return worst_case_ratios(res, box)


def soundness(name: str, mode: str, per_setup: int, seed: int = 0):
    """Worst ratios per set-up: list of (label, accepted runs, max limit ratio, max bound ratio, over-1 count)."""
    from deformopt.models import load_robot

    robot = load_robot(name)
    rng = np.random.default_rng(seed)
    rows = []
    base = DisturbanceBound.from_robot(robot, mode)
    scales = SCALES[mode]
    for scale in scales:
        bound = np.asarray(base.bound, float) * scale
        dist = DisturbanceBound(mode, bound)
        for label, rate, kp, st, box in _setups(robot, mode, dist):
            rt = Retargeter(name, gains=GainSet(kp, 2.0 * np.sqrt(kp)), disturbance=bound, mode=mode, settings=st)
            runs, lim, bnd, over = 0, 0.0, 0.0, 0
            tries = 0
            target = per_setup // len(scales)
            while runs < target and tries < 3 * target:
                for s, g in _requests(rt, 1, rng):
                    tries += 1
                    try:
                        res = rt(s, g)
                    except DeformoptError:
                        continue
                    if not res.accepted:
                        continue
                    r = _run(res, box, kp, dist, rate, rt.constants.minv)
                    runs += 1
                    lim, bnd = max(lim, r.limit), max(bnd, r.bound)
                    over += int(r.limit > 1.0 or r.bound > 1.0)
            rows.append((f"{label}, {scale:g}x disturbance", runs, lim, bnd, over))
            logger.info("%s %s: %s", name, mode, rows[-1])
    return rows


def acceptance(name: str, settings: RetargetSettings, quick: bool) -> dict:
    """Fractions (%) of the acceptance grid accepted directly / after a fallback / rejected."""
    rt = Retargeter(name, settings=settings)
    case = CASES[name]
    counts = {"accepted": 0, "direct": 0, "rejected": 0}
    for goal, gv in goal_grid(name, quick):
        try:
            r = rt(case["start"], goal, goal_vel=gv)
        except DeformoptError:
            continue
        counts["accepted" if r.accepted else "rejected"] += 1
        counts["direct"] += int(r.accepted and len(r.fallbacks) == 1)
    n = counts["accepted"] + counts["rejected"]
    return {k: 100.0 * v / max(n, 1) for k, v in counts.items()} | {"n": n}


def rows(quick: bool) -> list[dict]:
    out = []
    per_setup = 6 if quick else 60
    for name in ROBOTS:
        for mode in MODES:
            t0 = time.perf_counter()
            table = soundness(name, mode, per_setup)
            total = sum(r[1] for r in table)
            worst_lim = max(r[2] for r in table)
            worst_bnd = max(r[3] for r in table)
            over = sum(r[4] for r in table)
            out.append({"name": f"{name} {mode}: worst-case closed loop, max |tau|/limit", "value": worst_lim, "unit": "x", "goal": "<= 1",
                        "note": f"{total} accepted motions, {over} over 1; {time.perf_counter() - t0:.0f} s"})
            out.append({"name": f"{name} {mode}: worst-case closed loop, max |tau|/bound", "value": worst_bnd, "unit": "x", "goal": "<= 1",
                        "note": "; ".join(f"{lab}: {n} runs, {lb:.3f}/{bb:.3f}" for lab, n, lb, bb, _ in table)})
    for name in ROBOTS:
        # No deadline: the comparison is of the two proofs, not of how far a loaded machine gets.
        before = acceptance(name, RetargetSettings(sampled_proof=False, initial_error="zero", deadline=None), quick)
        after = acceptance(name, RetargetSettings(deadline=None), quick)
        out.append({"name": f"{name}: acceptance grid ({after['n']} goals), accepted: continuous proof / sampled 1 kHz held", "value": after["accepted"], "unit": "%",
                    "note": f"before {before['accepted']:.1f} % (direct {before['direct']:.1f} %), after {after['accepted']:.1f} % (direct {after['direct']:.1f} %)"})
    return out


if __name__ == "__main__":
    for row in rows(quick=False):
        print(row)
