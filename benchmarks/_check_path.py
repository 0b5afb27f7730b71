"""Time the K = 100 check and the accept path (deform + check) for the code on PYTHONPATH.

Run as a subprocess by ``bench_backends.py`` once with this worktree's code and once with another
checkout's (``PYTHONPATH=/path/to/other/src``), so both are measured side by side in one run, on
the trajectories of ``bench_feasibility`` (the default checker: the AVX2 kernels where the
machine has them).  Prints one JSON line: per robot, the check's and the accept path's p50 (s).
"""

from __future__ import annotations

import json
import sys

from _timing import percentiles
from bench_feasibility import SETUPS, requests
from deformopt.feasibility import DisturbanceBound, FeasibilityChecker


def main(reps: int) -> None:
    got = {}
    for name in SETUPS:
        req = requests(name)
        robot, constants, deformer, x, goals, trajs = req.robot, req.constants, req.deformer, req.x, req.goals, req.trajs
        checker = FeasibilityChecker(robot, constants, robot.gains.kp, robot.gains.kv, DisturbanceBound.linf(robot.disturbance.linf))
        state = {"i": 0}

        def check():
            state["i"] = (state["i"] + 1) % len(trajs)
            return checker.check(trajs[state["i"]])

        def accept():
            state["i"] = (state["i"] + 1) % len(goals)
            return checker.check(deformer.deform(x[0], goals[state["i"]]))

        got[name] = {
            "check": percentiles(check, repeat=reps, warmup=3)["p50"],
            "accept": percentiles(accept, repeat=reps, warmup=3)["p50"],
            "backend": checker._kernel.backend,
        }
    print(json.dumps(got))


if __name__ == "__main__":
    main(int(sys.argv[1]))
