"""Soundness of the torque proof under the worst-case disturbance, and what the sampled proof costs.

For each robot and disturbance mode (``linf``, ``paper``) and each controller set-up — 1 kHz
and 100 Hz with the description's gains, 1 kHz with gains at ``kp_max`` (capped by the
``omega dt`` rule), 1 kHz started from an initial error at the checker's own forced bound,
and (linf) 100 Hz held by the largest gains the 100 Hz proof allows and run at the
description's gains, each motion certified (``certify=True``) and compared with the certificate's
bound from the holding loop's box (:func:`deformopt.feasibility.holding_box`; its label also
gives the online bound alone) — requests near the library's entries (each entry's start and goal moved by a few cm, at
1, 4 and 10 times the description's disturbance bound) are retargeted.  Every accepted motion
is run in closed loop (zero-order hold at the controller rate, RK4 plant) under
:meth:`deformopt.simulate.Disturbance.worst_case` for the interval and joint closest to its
limit, from the corner of the initial-error box (the stated one, or the holding loop's forced
bound when the result's gains differ from the holding gains) that drives that torque furthest.
A row reports the worst ``|tau| / limit`` and ``|tau| / bound`` and how many runs exceed 1.

The acceptance rows repeat the acceptance study of ``bench_retarget.py`` (its goal grid, 1 kHz,
the description's gains) with the continuous-time proof from zero error (the proof before the
sampled-data bounds) and with the default settings (sampled proof, held start).

The certificate rows (``certificate_rows``; alone: ``python benchmarks/bench_soundness.py
--certificate``) run :func:`deformopt.feasibility.certify_sampled` on every accepted motion of the
quick acceptance grid at 1 kHz and 100 Hz (default settings, no deadline) and on the requests of the
library's minimum-time entries (their own duration, slowing allowed: they end as slowed or retimed
motions): ``eta_bar`` against :func:`deformopt.simulate.intersample_disturbance` (measured), the
PROVEN share, and the cost per motion.
"""

from __future__ import annotations

import dataclasses
import logging
import time

import numpy as np

from deformopt.errors import DeformoptError
from deformopt.feasibility import DisturbanceBound, FeasibilityChecker, certify_sampled, error_bounds, holding_box, intersample_bound, max_kp_for_rate
from deformopt.retarget import GainSet, Retargeter, RetargetSettings
from deformopt.simulate import intersample_disturbance, worst_case_ratios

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
        # A gain switch at a slow rate, certified: held stiffly (the largest gains the 100 Hz
        # proof allows), run at the description's gains; compared with the certificate's bound.
        # (The other way round, soft to stiff, the switch transient rejects every motion.)
        stiff = np.minimum(np.asarray(robot.gains.kp_max, float), max_kp_for_rate(100.0))
        if np.all(kp <= max_kp_for_rate(100.0)):
            out.append(("100 Hz, held by kp_max, run at the description gains, certified", 100.0, kp,
                        RetargetSettings(rate_hz=100.0, retune=False, holding_kp=stiff, certify=True, **_FAST), None))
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
            online = [0.0, 0]  # the certified set-up: the online check's own bound, max and runs over it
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
                    if st.certify:
                        held = holding_box(res, st.holding_kp, constants=rt.constants)
                        plain = _run(res, None, st.holding_kp, dist, rate, rt.constants.minv)
                        online = [max(online[0], plain.bound), online[1] + int(plain.bound > 1.0)]
                        r = worst_case_ratios(dataclasses.replace(res, report=res.certificate.report), held)
                    else:
                        r = _run(res, box, kp, dist, rate, rt.constants.minv)
                    runs += 1
                    lim, bnd = max(lim, r.limit), max(bnd, r.bound)
                    over += int(r.limit > 1.0 or r.bound > 1.0)
            extra = f" (the online bound alone: max {online[0]:.4f}, {online[1]} over)" if st.certify else ""
            rows.append((f"{label}, {scale:g}x disturbance{extra}", runs, lim, bnd, over))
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


def _fails_at_measured(rt, r, measured) -> bool:
    """Whether the same motion also fails the check at delta + the *measured* intersample effect
    (then a REFUTED verdict does not come from the bound's looseness)."""
    st = rt.settings
    holding = rt.gains.kp if st.holding_kp is None else st.holding_kp
    checker = FeasibilityChecker(rt.robot, rt.constants, r.gains.kp, r.gains.kv, DisturbanceBound.linf(np.asarray(r.disturbance.bound, float) + measured),
                                 form=st.form, scope=st.scope, subdivide=st.pieces, max_subdivide=max(st.max_pieces, st.fallback_pieces),
                                 joint_tolerance=st.joint_tolerance, rate_hz=r.rate_hz, holding_kp=holding)
    return not checker.check(r.trajectory).accepted


def _certified(rt, requests):
    """certify_sampled on every accepted request: per motion (step, status, eta_bar / measured per
    joint, measured / delta max, intersample_bound ms, certify_sampled ms)."""
    out = []
    for args, kw in requests:
        try:
            r = rt(*args, **kw)
        except DeformoptError:
            continue
        if not r.accepted:
            continue
        if not out:  # untimed first call: the per-robot Fourier tables, numpy's first calls
            certify_sampled(r, rt)
        t0 = time.perf_counter()
        try:
            b = intersample_bound(r, constants=rt.constants).eta_bar
        except DeformoptError:
            b = None
        t1 = time.perf_counter()
        c = certify_sampled(r, rt)
        t2 = time.perf_counter()
        meas = intersample_disturbance(r)
        out.append(dict(kind=r.fallbacks[-1].kind.value, status=c.status.name, ratio=None if b is None else (b / meas).tolist(),
                        meas_delta=float(np.max(meas / np.asarray(r.disturbance.bound, float))), bound_ms=(t1 - t0) * 1e3, cert_ms=(t2 - t1) * 1e3,
                        duration=float(r.duration), reason=c.reason,
                        real=c.status.name == "REFUTED" and _fails_at_measured(rt, r, meas)))
    return out


def _status_note(runs) -> str:
    by = {}
    for r in runs:
        by.setdefault(r["kind"], []).append(r["status"])
    parts = [f"{k}: {v.count('PROVEN')}/{v.count('REFUTED')}/{v.count('NOT_COVERED')}" for k, v in sorted(by.items())]
    real = sum(r["real"] for r in runs)
    return ("proven / refuted / not covered by step: " + ", ".join(parts)
            + f"; {real} of the refuted also fail at delta + the measured effect (not the bound's looseness)")


def certificate_rows() -> list[dict]:
    """certify_sampled on the quick acceptance grid (1 kHz and 100 Hz, default settings, no deadline)
    and on the requests of the minimum-time library entries (their own duration, slowing allowed)."""
    out = []
    load0 = open("/proc/loadavg").read().split()[:3]
    for name in ROBOTS:
        for rate in (1000.0, 100.0):
            rt = Retargeter(name, settings=RetargetSettings(rate_hz=rate, deadline=None))
            case = CASES[name]
            grid = _certified(rt, [((case["start"], g), dict(goal_vel=gv)) for g, gv in goal_grid(name, True)])
            lib = rt.library
            mt = [i for i in range(len(lib)) if lib[i].cost_name == "time" and lib[i].ok]
            mins = _certified(rt, [((lib[i].start, lib[i].goal, lib[i].start_vel, lib[i].goal_vel),
                                    dict(duration=float(lib[i].duration), allow_slower=True, max_duration=10.0 * float(lib[i].duration))) for i in mt])
            label = f"{name} @ {rate / 1000:g} kHz" if rate >= 1000 else f"{name} @ {rate:g} Hz"
            ratio = np.concatenate([r["ratio"] for r in grid if r["ratio"] is not None])
            worst = [max(r["ratio"]) for r in grid if r["ratio"] is not None]
            out.append({"name": f"{label}: eta_bar / measured intersample effect per joint (quick grid), median", "value": float(np.median(ratio)), "unit": "x",
                        "note": f"p90 {np.percentile(ratio, 90):.2f}, max {ratio.max():.2f} over {ratio.size} joint values of {len(worst)} motions; worst joint per motion: median {np.median(worst):.2f}, max {max(worst):.2f}"})
            proven = sum(r["status"] == "PROVEN" for r in grid)
            out.append({"name": f"{label}: certified share of accepted motions (PROVEN, quick grid)", "value": 100.0 * proven / max(len(grid), 1), "unit": "%",
                        "note": f"{proven} of {len(grid)} accepted; {_status_note(grid)}"})
            bms, cms = (np.array([r[k] for r in grid]) for k in ("bound_ms", "cert_ms"))
            out.append({"name": f"{label}: cost per motion, intersample_bound / certify_sampled (median)", "value": float(np.median(cms)), "unit": "ms",
                        "note": f"bound {np.median(bms):.0f} / p90 {np.percentile(bms, 90):.0f} / max {bms.max():.0f} ms; certify (bound + re-check) {np.median(cms):.0f} / {np.percentile(cms, 90):.0f} / {cms.max():.0f} ms; numpy, offline"})
            refuted = sum(r["status"] == "REFUTED" for r in mins)
            md = np.array([r["meas_delta"] for r in mins]) if mins else np.zeros(1)
            out.append({"name": f"{label}: minimum-time entries' requests (own duration, slowing allowed), REFUTED", "value": refuted, "unit": "motions",
                        "note": f"of {len(mins)} accepted ({len(mt)} requests); {_status_note(mins)}; measured effect / delta: median {np.median(md):.2f}, max {md.max():.2f}"})
            for row in out[-4:]:
                logger.info("%s", row)
    load1 = open("/proc/loadavg").read().split()[:3]
    for row in out:
        row["note"] += f" (load {'/'.join(load0)} -> {'/'.join(load1)})"
    return out


def rows(quick: bool) -> list[dict]:
    out = certificate_rows()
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
    import sys

    logging.basicConfig(level=logging.INFO)
    for row in (certificate_rows() if "--certificate" in sys.argv else rows(quick=False)):
        print(row)
