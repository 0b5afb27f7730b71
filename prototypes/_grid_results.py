"""Build the accepted quick-grid results (both robots, one rate), pickle-free: keep in memory for the caller."""
import sys, time, numpy as np
sys.path.insert(0, "benchmarks")
from _retarget_grid import CASES, goal_grid
from deformopt.retarget import Retargeter, RetargetSettings
from deformopt.errors import DeformoptError


def accepted(name, rate_hz, disturbance=None, quick=True):
    rt = Retargeter(name, disturbance=disturbance, settings=RetargetSettings(rate_hz=rate_hz, deadline=None))
    case = CASES[name]
    out = {}
    for i, (goal, gv) in enumerate(goal_grid(name, quick)):
        try:
            r = rt(case["start"], goal, goal_vel=gv)
        except DeformoptError:
            continue
        out[i] = r
    return rt, out

if __name__ == "__main__":
    from deformopt.simulate import intersample_disturbance
    for name in ("planar3dof", "scara"):
        for rate in (1000.0, 100.0):
            t0 = time.time()
            rt, res = accepted(name, rate)
            acc = [r for r in res.values() if r.accepted]
            t1 = time.time()
            m = np.array([intersample_disturbance(r) for r in acc])
            print(name, rate, len(res), len(acc), f"{t1-t0:.1f}s", f"sim {time.time()-t1:.1f}s", m.max(axis=0) if len(m) else None, flush=True)
            print("  kp", sorted({tuple(np.round(r.gains.kp)) for r in acc})[:5])
