"""Measure prototypes/intersample2.py on the quick acceptance grid (both robots, 1 kHz and 100 Hz).

Per accepted goal (default gains, default delta, deadline=None so that load does not change the
verdicts): eta_bar (proven) against deformopt.simulate.intersample_disturbance (measured), the
cost of eta_bar, and whether the goal stays accepted with delta + eta_bar:
  same: the accepted motion itself re-checked with delta + eta_bar (the checker, then the
        refined checker, of a retargeter built with that disturbance);
  rerun: the retargeter with disturbance = delta + eta_bar re-run on the goal (conservative
        proxy: it may accept another motion, whose own eta_bar is not re-checked).
Run: python prototypes/measure_intersample2.py [--json out.json]
"""
import json
import sys
import time

import numpy as np

sys.path.insert(0, "prototypes")
sys.path.insert(0, "benchmarks")
from _retarget_grid import CASES, goal_grid  # noqa: E402
from intersample2 import intersample_bound, torus_sums  # noqa: E402

from deformopt.errors import DeformoptError  # noqa: E402
from deformopt.feasibility import FeasibilityStatus  # noqa: E402
from deformopt.retarget import Retargeter, RetargetSettings  # noqa: E402
from deformopt.simulate import intersample_disturbance  # noqa: E402


def run(name, rate):
    st = RetargetSettings(rate_hz=rate, deadline=None)
    rt = Retargeter(name, settings=st)
    sums = torus_sums(rt.robot, rt.constants.minv)
    delta = np.broadcast_to(np.asarray(rt.disturbance.bound, float), (rt.robot.dof,))
    case = CASES[name]
    rows = []
    for i, (goal, gv) in enumerate(goal_grid(name, True)):
        try:
            r = rt(case["start"], goal, goal_vel=gv)
        except DeformoptError:
            continue
        if not r.accepted:
            continue
        intersample_bound(r, sums)  # warm (first-call numpy / fft plans)
        t0 = time.perf_counter()
        b = intersample_bound(r, sums)
        cost = time.perf_counter() - t0
        meas = intersample_disturbance(r)
        row = dict(goal=i, kind=r.fallbacks[-1].kind.value, kp=r.gains.kp.tolist(), eta=b.eta_bar.tolist(), eta_a=b.eta_a.tolist(), meas=meas.tolist(),
                   post_fixed=b.post_fixed, iterations=b.iterations, contraction=b.contraction, ms=cost * 1e3, share_a=b.share_a.tolist())
        if b.post_fixed:
            rt2 = Retargeter(name, disturbance=delta + b.eta_bar, settings=st)
            rep = rt2.checker.check(r.trajectory)
            same = rep.status is FeasibilityStatus.ACCEPTED
            if not same and rt2.refined_checker is not None:
                same = rt2.refined_checker.check(r.trajectory).status is FeasibilityStatus.ACCEPTED
            r2 = rt2(case["start"], goal, goal_vel=gv)
            row.update(same=same, rerun=bool(r2.accepted), rerun_kind=r2.fallbacks[-1].kind.value if r2.accepted else r2.status.value,
                       duration=float(r.duration), rerun_duration=float(r2.duration) if r2.accepted else None)
        rows.append(row)
        print(name, rate, i, np.round(b.eta_bar, 4), np.round(meas, 4), f"{cost * 1e3:.0f} ms", row.get("same"), row.get("rerun"), flush=True)
    return rows


def summary(rows):
    eta = np.array([r["eta"] for r in rows if r["post_fixed"]])
    meas = np.array([r["meas"] for r in rows if r["post_fixed"]])
    ratio = eta / meas
    return dict(n=len(rows), proven=int(sum(r["post_fixed"] for r in rows)), ratio_median=float(np.median(ratio)), ratio_p90=float(np.percentile(ratio, 90)),
                ratio_max=float(ratio.max()), eta_max=eta.max(axis=0).tolist(), meas_max=meas.max(axis=0).tolist(),
                same_rejected=int(sum(not r.get("same", False) for r in rows)), rerun_rejected=int(sum(not r.get("rerun", False) for r in rows)),
                ms_median=float(np.median([r["ms"] for r in rows])), ms_max=float(np.max([r["ms"] for r in rows])),
                slower_median=float(np.median([r["rerun_duration"] / r["duration"] for r in rows if r.get("rerun_duration")])),
                slower_max=float(np.max([r["rerun_duration"] / r["duration"] for r in rows if r.get("rerun_duration")])),
                ratio_motion_median=float(np.median((eta / meas).max(axis=1))), ratio_motion_max=float((eta / meas).max(axis=1).max()),
                ratio_of_maxima_max=float((eta.max(axis=1) / meas.max(axis=1)).max()))


if __name__ == "__main__":
    out = {}
    with open("/proc/loadavg") as f:
        load0 = f.read().split()[:3]
    for name in ("planar3dof", "scara"):
        for rate in (1000.0, 100.0):
            rows = run(name, rate)
            out[f"{name}@{rate:g}"] = dict(rows=rows, summary=summary(rows))
            print(name, rate, json.dumps(out[f"{name}@{rate:g}"]["summary"]), flush=True)
    with open("/proc/loadavg") as f:
        out["load"] = dict(start=load0, end=f.read().split()[:3])
    if "--json" in sys.argv:
        json.dump(out, open(sys.argv[sys.argv.index("--json") + 1], "w"), indent=1)
    print("load", out["load"])
