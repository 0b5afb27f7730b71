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
    (np.array([0.47, 0.0]), np.array([0.3, 0.3])),
    (np.array([0.47, 0.0]), np.array([0.1, 0.4])),
    (np.array([0.47, 0.0]), np.array([-0.2, 0.3])),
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


def run_demo(out: pathlib.Path, *, simulate: bool = True, stream=None) -> int:
    """Run the demo; plots go to ``out``.  Returns 0 when every accepted motion stayed in its bounds."""
    from ..plotting.retarget import plot_retarget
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
        sim = res.simulate() if (simulate and res.accepted) else None
        _report(stream, f"  start (0, 0.30, pi/4) -> goal (-0.23, 0.56, 0.64), {label}", res, sim)
        if sim is not None:
            ok &= bool(np.all(np.abs(sim.tau_cmd) <= res.torque_bound_at(sim.t)))
        plot_retarget(res, sim, title=f"planar3dof: paper example, {label}").savefig(out / f"planar3dof_paper_example_{i + 1}.png", dpi=110)

    _line(stream)
    _line(stream, "deformopt demo — scara (speed-dependent torque limits)")
    rt = Retargeter("scara")
    _line(stream, f"  library: {len(rt.library)} entries, ready in {rt.setup_time:.2f} s; disturbance: {rt.disturbance.to_dict()}")
    for i, (start, goal, goal_vel, duration) in enumerate(SCARA_GOALS):
        res = rt(start, goal, goal_vel=goal_vel, duration=duration)
        sim = res.simulate() if (simulate and res.accepted) else None
        label = f"  {_fmt(start)} -> {_fmt(goal)}" + (f", goal velocity {_fmt(goal_vel)}" if goal_vel is not None else "")
        label += f", duration {duration:g} s" if duration is not None else ", library duration"
        _report(stream, label, res, sim)
        if sim is not None:
            ok &= bool(np.all(np.abs(sim.tau_cmd) <= res.torque_bound_at(sim.t)))
        plot_retarget(res, sim, title=f"scara retarget {i + 1}").savefig(out / f"scara_{i + 1}.png", dpi=110)
    _line(stream)
    _line(stream, "deformopt demo — double_pendulum (the DFKI double pendulum C.1, published model)")
    rt = Retargeter("double_pendulum")
    _line(stream, f"  library: {len(rt.library)} entries, ready in {rt.setup_time:.2f} s; disturbance: {rt.disturbance.to_dict()}")
    for i, (start, goal) in enumerate(DOUBLE_PENDULUM_GOALS):
        res = rt(start, goal)
        sim = res.simulate() if (simulate and res.accepted) else None
        _report(stream, f"  {_fmt(start)} -> {_fmt(goal)}, at rest, library duration", res, sim)
        if sim is not None:
            ok &= bool(np.all(np.abs(sim.tau_cmd) <= res.torque_bound_at(sim.t)))
        plot_retarget(res, sim, title=f"double_pendulum retarget {i + 1}").savefig(out / f"double_pendulum_{i + 1}.png", dpi=110)
    _line(stream)
    _line(stream, f"plots written to {out}/")
    return 0 if ok else 1
