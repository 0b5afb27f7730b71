"""Where the planar arm's torque bound is loose (issue 20): term by term at the binding interval.

For every motion of the acceptance grid that ``retarget`` accepts on the planar arm, take the
interval and joint whose bound / limit is largest (the one that decides acceptance), sample the
reference motion there through the IK, and compare each term of the bound with its true value
along the reference:

* the inertial term with ``max |(M(q) qdd)_i|``;
* the gravity term with ``max |G_i(q)|``;
* inertial + gravity with ``max |(M qdd + G)_i|`` (would a joint form of the two gain?);
* the per-joint acceleration bounds with ``max |qdd_j|``;
* and, on the motion with the loosest acceleration bound, how that bound falls as the interval
  is cut into more pieces (the kernel refined down to ``1 / S``).
"""

from __future__ import annotations

import math

import numpy as np

from deformopt.errors import DeformoptError
from deformopt.feasibility import FeasibilityChecker
from deformopt.retarget import Retargeter

from _retarget_grid import CASES, goal_grid


def _reference(robot, trajectory, t0, t1):
    ts = np.linspace(t0, t1, 120)
    x, xd, xdd = trajectory.evaluate(ts)
    q, _, qdd = robot.task_to_joint(x, xd, xdd, check_limits=False)
    m = np.stack([np.asarray(robot.functions.M(qq)) for qq in q])
    g = np.stack([np.asarray(robot.functions.G(qq)).ravel() for qq in q])
    return q, qdd, np.einsum("tij,tj->ti", m, qdd), g


def rows(quick: bool) -> list[dict]:
    rt = Retargeter("planar3dof")
    robot, checker, case = rt.robot, rt.checker, CASES["planar3dof"]
    found = []
    for goal, gv in goal_grid("planar3dof", quick):
        try:
            res = rt(case["start"], goal, goal_vel=gv, deadline=math.inf)
        except DeformoptError:
            continue
        if not res.accepted:
            continue
        rep = res.report
        k, i = np.unravel_index(int(np.nanargmax(rep.bound / rep.limit)), rep.bound.shape)
        q, qdd, mq, g = _reference(robot, res.trajectory, rep.t_grid[k], rep.t_grid[k + 1])
        prep = checker.prepare_deformed(res.trajectory)
        found.append(dict(
            inertial=rep.terms[0, k, i] / np.abs(mq[:, i]).max(),
            gravity=rep.terms[3, k, i] / np.abs(g[:, i]).max(),
            joint=(rep.terms[0, k, i] + rep.terms[3, k, i]) / np.abs(mq[:, i] + g[:, i]).max(),
            cancel=(np.abs(mq[:, i]).max() + np.abs(g[:, i]).max()) / np.abs(mq[:, i] + g[:, i]).max(),
            qdd=float(np.median(prep.qdd_joint[k] / np.abs(qdd).max(axis=0))),
            q2=float(np.abs(q[:, 1]).max()), res=res, k=k,
        ))
    med = {key: float(np.median([f[key] for f in found])) for key in ("inertial", "gravity", "joint", "cancel", "qdd", "q2")}
    out = [
        dict(name=f"planar3dof binding interval, {len(found)} accepted motions: inertial term / max |(M qdd)_i| (median)", value=med["inertial"], unit="x"),
        dict(name="  gravity term / max |G_i| (median)", value=med["gravity"], unit="x"),
        dict(name="  (inertial + gravity) / max |(M qdd + G)_i| (median)", value=med["joint"], unit="x"),
        dict(name="  (max |M qdd| + max |G|) / max |M qdd + G|: what a joint form of the two could gain (median)", value=med["cancel"], unit="x"),
        dict(name="  joint-acceleration bound / max |qdd_j| (median over joints and motions)", value=med["qdd"], unit="x"),
        dict(name="  |q2| at the binding interval (median; the elbow folds at pi)", value=med["q2"], unit="rad"),
    ]
    worst = max(found, key=lambda f: f["qdd"])
    _, qdd, _, _ = _reference(robot, worst["res"].trajectory, *worst["res"].report.t_grid[worst["k"] : worst["k"] + 2])
    for s in (2, 8, 32, 64):
        fine = FeasibilityChecker(robot, checker.constants, checker.kp, checker.kv, checker.disturbance, subdivide=s, max_subdivide=64)
        prep = fine.prepare_deformed(worst["res"].trajectory, refine=False)
        out.append(dict(
            name=f"  loosest motion, interval cut into {s} pieces: ||qdd|| bound / max ||qdd|| (sigma_lo {-prep.rows[worst['k'], 0]:.3f})",
            value=float(prep.qdd[worst["k"]] / np.linalg.norm(qdd, axis=1).max()), unit="x",
        ))
    return out
