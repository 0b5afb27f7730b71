"""The retarget benchmark's requests: one demo request per robot and the acceptance grid of goals
(numpy only, so that another checkout's code can be timed on the same requests)."""

from __future__ import annotations

import itertools
import math

import numpy as np

CASES = {
    "planar3dof": dict(start=np.array([0.0, 0.30, math.pi / 4]), goal=np.array([-0.23, 0.56, 0.64]), goal_vel=np.zeros(3)),
    "scara": dict(start=np.array([0.8, 0.3]), goal=np.array([0.2, 0.85]), goal_vel=np.zeros(2)),
}


def goal_grid(name: str, quick: bool) -> list:
    """(goal, goal velocity) pairs of the acceptance study, from the robot's CASES start."""
    if name == "planar3dof":
        xs, ys = np.linspace(-0.30, 0.30, 4 if quick else 8), np.linspace(0.30, 0.60, 3 if quick else 6)
        phis = [0.64, math.pi / 4] if quick else [0.5, 0.64, math.pi / 4]
        vels = [np.zeros(3), np.array([-0.2, 0.2, 0.0])]
        return [(np.array([x, y, p]), v) for x, y, p, v in itertools.product(xs, ys, phis, vels)]
    xs, ys = np.linspace(-0.55, 0.9, 5 if quick else 12), np.linspace(0.3, 0.95, 4 if quick else 8)
    vels = [np.zeros(2), np.array([0.0, 0.2])]
    return [(np.array([x, y]), v) for x, y, v in itertools.product(xs, ys, vels)]
