"""Validation stage: diagnose time on a 20 s log at 1 kHz (goal: under 5 s), compare and fit times;
on the real double-pendulum log (10 s at 500 Hz, issue 14): diagnose (goal <= 3 s), compare
(goal <= 1 s) and a Coulomb + viscous fit.

Every call starts from a fresh robot model (its casadi graphs are built inside the timed call),
as a user running ``deformopt diagnose`` would; the logs come from the plant simulator with one
hidden effect (Coulomb friction), encoder quantisation and torque noise, without logged velocities.
"""

from __future__ import annotations

import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

from _timing import percentiles  # noqa: E402

from deformopt import load_robot  # noqa: E402
from deformopt.validation import LogSettings, compare, diagnose, fit, simulate_log  # noqa: E402
from deformopt.validation.datasets import read_real_log, real_model_path  # noqa: E402

REAL_RUN = "C1_20230629-143601"

HIDDEN = {
    "scara": {"coulomb_friction": {"coefficient": [3.0, 1.5]}},
    "planar3dof": {"coulomb_friction": {"coefficient": [0.3, 0.2, 0.1]}},
}


def rows(quick: bool) -> list[dict]:
    out = []
    repeat = 1 if quick else 3
    for name, hidden in HIDDEN.items():
        mlog = simulate_log(load_robot(name), hidden, LogSettings(duration=20.0, rate=1000.0, velocities=False, seed=1))
        note = f"{mlog.n_samples} samples, hidden coulomb_friction"
        stats = percentiles(lambda: diagnose(load_robot(name), mlog), repeat=repeat, warmup=1)
        out.append({"name": f"diagnose 20 s @ 1 kHz ({name})", "value": stats["p50"], "unit": "s", "goal": "< 5 s", "note": note})
        stats = percentiles(lambda: compare(load_robot(name), mlog), repeat=repeat, warmup=1)
        out.append({"name": f"compare 20 s @ 1 kHz ({name})", "value": stats["p50"], "unit": "s", "goal": "", "note": note})
        stats = percentiles(lambda: fit(load_robot(name), mlog, add=["coulomb_friction"]), repeat=repeat, warmup=1)
        out.append({"name": f"fit +coulomb 20 s @ 1 kHz ({name})", "value": stats["p50"], "unit": "s", "goal": "", "note": note})
    # The real log: read once (as a user's CSV would be); the model (frictionless published C.1) is
    # loaded inside every timed call.
    mlog = read_real_log(REAL_RUN)
    path = real_model_path("C.1", friction=False)
    note = f"{mlog.n_samples} samples, DFKI double pendulum {REAL_RUN}, frictionless model"
    stats = percentiles(lambda: diagnose(load_robot(path), mlog), repeat=repeat, warmup=1)
    out.append({"name": "diagnose real 10 s @ 500 Hz (double pendulum)", "value": stats["p50"], "unit": "s", "goal": "<= 3 s", "note": note})
    stats = percentiles(lambda: compare(load_robot(path), mlog), repeat=repeat, warmup=1)
    out.append({"name": "compare real 10 s @ 500 Hz (double pendulum)", "value": stats["p50"], "unit": "s", "goal": "<= 1 s", "note": note})
    stats = percentiles(lambda: fit(load_robot(path), mlog, add=["coulomb_friction", "viscous_friction"]), repeat=repeat, warmup=1)
    out.append({"name": "fit +coulomb+viscous real 10 s @ 500 Hz", "value": stats["p50"], "unit": "s", "goal": "", "note": note})
    return out


if __name__ == "__main__":
    for r in rows(quick="--quick" in sys.argv):
        print(r)
