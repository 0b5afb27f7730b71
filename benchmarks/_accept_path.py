"""Time retarget's accept path over the acceptance grid's direct accepts, for the code on PYTHONPATH.

Run as a subprocess by ``bench_retarget.py`` once with this worktree's code and once with another
checkout's (``PYTHONPATH=/path/to/other/src``), so both are measured side by side in one run.
Prints one JSON line: the per-goal p50 latencies (s) of the goals accepted directly.
"""

from __future__ import annotations

import json
import sys
import time

import numpy as np

from deformopt.errors import DeformoptError
from deformopt.retarget import Retargeter

from _retarget_grid import CASES, goal_grid


def main(name: str, quick: bool) -> None:
    rt = Retargeter(name)
    case = CASES[name]
    direct = []
    for goal, gv in goal_grid(name, quick):
        try:
            r = rt(case["start"], goal, goal_vel=gv)
        except DeformoptError:
            continue
        if r.accepted and r.reason == "accepted directly":  # (the same text in both versions)
            direct.append((goal, gv))
    per_goal = []
    for goal, gv in direct:
        samples = []
        for i in range(6):
            t0 = time.perf_counter()
            rt(case["start"], goal, goal_vel=gv)
            if i:  # the first call is the warm-up
                samples.append(time.perf_counter() - t0)
        per_goal.append(float(np.median(samples)))
    print(json.dumps({"robot": name, "module": rt.__module__, "p50s": per_goal}))


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2] == "quick")
