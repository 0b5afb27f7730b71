"""The main job on the shipped default (``deformopt demo``).

The paper's example for the planar 3-DOF arm, then a few SCARA retargets, then a few motions of
the double pendulum (a robot that exists: the DFKI design C.1 with its published model): each is deformed
from the shipped library, checked, and — when accepted — simulated in closed loop under a
disturbance at the assumed bound, to show that the commanded torque stays inside the bounds.
"""

from __future__ import annotations

import math
import pathlib
import sys

import numpy as np

PAPER = {
    "start": np.array([0.0, 0.30, math.pi / 4]),
    "goal": np.array([-0.23, 0.56, 0.64]),
    "goal_vel": np.array([-0.53, 0.66, 0.03]),
    "kp": np.array([1369.0, 1089.0, 841.0]),
    "kv": np.array([74.0, 66.0, 58.0]),
}

# (start, goal, goal velocity, duration): the second is too fast in the library's 2 s (the
# speed-dependent limit collapses near 1.16 rad/s) and is rejected; the third asks for 2.5 s.
SCARA_GOALS = [
    (np.array([0.8, 0.3]), np.array([0.2, 0.85]), None, None),
    (np.array([0.8, 0.3]), np.array([-0.45, 0.65]), None, None),
    (np.array([0.8, 0.3]), np.array([-0.45, 0.65]), None, 2.5),
    (np.array([0.3, 0.8]), np.array([0.75, 0.45]), np.array([0.0, 0.2]), None),
]

# The double pendulum hangs at q = 0 (task x points down); from its home pose (0.47, 0) m to
# goals on both sides and above the shoulder's horizontal, at rest.
DOUBLE_PENDULUM_GOALS = [
    (np.array([0.47, 0.0]), np.array([0.3, 0.3]), None, None),
    (np.array([0.47, 0.0]), np.array([0.1, 0.4]), None, None),
    (np.array([0.47, 0.0]), np.array([-0.2, 0.3]), None, None),
]


def _fmt(v) -> str:
    return "(" + ", ".join(f"{x:g}" for x in np.asarray(v, dtype=float)) + ")"


def _line(stream, text=""):
    stream.write(text + "\n")


def _report(stream, label, res, sim=None):
    _line(stream, f"{label}: {'ACCEPTED' if res.accepted else 'REJECTED'} — {res.reason}")
    tm = res.timings
    _line(stream, f"    time {tm.total * 1e6:8.0f} us  (deform {tm.deform * 1e6:.0f}, check {tm.check * 1e6:.0f}, re-tune {tm.retune * 1e6:.0f}); attempts: {len(res.fallbacks)}")
    if res.report is not None:
        bound = np.asarray(res.report.bound)
        limit = np.asarray(res.report.limit)
        worst = (bound / limit).max(axis=0)
        _line(stream, "    max bound / limit per joint: " + ", ".join(f"j{j + 1} {w:.2f}" for j, w in enumerate(worst)))
    if sim is not None:
        peak = np.abs(sim.tau_cmd).max(axis=0)
        ratio = (np.abs(sim.tau_cmd) / res.torque_bound_at(sim.t)).max(axis=0)
        _line(stream, "    closed loop: peak |tau| " + ", ".join(f"{p:.2f}" for p in peak) + " N m; peak |tau| / bound " + ", ".join(f"{r:.2f}" for r in ratio) + ("  (inside the bounds)" if np.all(ratio <= 1) else "  (BOUND VIOLATED)"))


def _show(stream, res, label, title, path, simulate: bool) -> bool:
    """Report one retarget, simulate it in closed loop when accepted, plot it; False when the
    simulated commanded torque left its proven bound."""
    from ..plotting.retarget import plot_retarget

    sim = res.simulate() if (simulate and res.accepted) else None
    _report(stream, label, res, sim)
    plot_retarget(res, sim, title=title).savefig(path, dpi=110)
    return sim is None or bool(np.all(np.abs(sim.tau_cmd) <= res.torque_bound_at(sim.t)))


def _section(stream, name: str, what: str, goals, out: pathlib.Path, simulate: bool) -> bool:
    """The requests ``(start, goal, goal velocity, duration)`` on one shipped robot."""
    from ..retarget import Retargeter

    _line(stream)
    _line(stream, f"deformopt demo — {name} ({what})")
    rt = Retargeter(name)
    _line(stream, f"  library: {len(rt.library)} entries, ready in {rt.setup_time:.2f} s; disturbance: {rt.disturbance.to_dict()}")
    ok = True
    for i, (start, goal, goal_vel, duration) in enumerate(goals):
        res = rt(start, goal, goal_vel=goal_vel, duration=duration)
        label = f"  {_fmt(start)} -> {_fmt(goal)}" + (f", goal velocity {_fmt(goal_vel)}" if goal_vel is not None else ", at rest")
        label += f", duration {duration:g} s" if duration is not None else ", library duration"
        ok &= _show(stream, res, label, f"{name} retarget {i + 1}", out / f"{name}_{i + 1}.png", simulate)
    return ok


def run_demo(out: pathlib.Path, *, simulate: bool = True, stream=None) -> int:
    """Run the demo; plots go to ``out``.  Returns 0 when every accepted motion stayed in its bounds."""
    from ..retarget import GainSet, Retargeter

    stream = stream or sys.stdout
    out = pathlib.Path(out)
    out.mkdir(parents=True, exist_ok=True)
    ok = True

    _line(stream, "deformopt demo — planar3dof, the paper's example (section V)")
    rt = Retargeter("planar3dof", gains=GainSet(PAPER["kp"], PAPER["kv"]))
    _line(stream, f"  library: {len(rt.library)} entries, ready in {rt.setup_time:.2f} s; disturbance: {rt.disturbance.to_dict()}")
    # The paper's goal velocity first; with this project's link data it is beyond the joint
    # speed limits at the goal pose. Then the same goal at rest, and at 40 % of that velocity.
    requests = [
        ("goal velocity (-0.53, 0.66, 0.03) [paper]", PAPER["goal_vel"]),
        ("at rest", None),
        ("goal velocity 0.4 x (-0.53, 0.66, 0.03)", 0.4 * PAPER["goal_vel"]),
    ]
    for i, (label, goal_vel) in enumerate(requests):
        rt(PAPER["start"], PAPER["goal"], goal_vel=goal_vel)  # the first call builds the entries' deformers
        res = rt(PAPER["start"], PAPER["goal"], goal_vel=goal_vel)
        ok &= _show(stream, res, f"  start (0, 0.30, pi/4) -> goal (-0.23, 0.56, 0.64), {label}", f"planar3dof: paper example, {label}",
                    out / f"planar3dof_paper_example_{i + 1}.png", simulate)
    ok &= _section(stream, "scara", "speed-dependent torque limits", SCARA_GOALS, out, simulate)
    ok &= _section(stream, "double_pendulum", "the DFKI double pendulum C.1, published model", DOUBLE_PENDULUM_GOALS, out, simulate)
    _line(stream)
    _line(stream, f"plots written to {out}/")
    return 0 if ok else 1
