"""Figures of a retarget: the motion, its torque bounds against the limits, closed-loop torques."""

from __future__ import annotations

import matplotlib

matplotlib.use(matplotlib.get_backend())  # never force a GUI backend; Agg in headless runs
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

__all__ = ["plot_latency_histogram", "plot_retarget"]


def plot_retarget(result, sim_log=None, *, title: str | None = None):
    """Task-space path, joint torques against the per-segment bounds and the limits.

    Parameters
    ----------
    result : deformopt.retarget.RetargetResult
    sim_log : deformopt.simulate.SimulationLog, optional
        A closed-loop simulation of the motion; its commanded torques are drawn over the bounds.

    Returns
    -------
    matplotlib.figure.Figure
    """
    robot = result.robot
    n = robot.dof
    # 3 in per panel: four panels (a 3-joint arm) stay 12 in wide, readable on a laptop screen
    fig, axes = plt.subplots(1, n + 1, figsize=(3.0 * (n + 1), 3.2), constrained_layout=True)
    ax = axes[0]
    if result.accepted:
        ax.plot(result.x[:, 0], result.x[:, 1], "C0-", lw=2, label="deformed")
        for q in result.q[:: max(1, len(result.q) // 6)]:
            pts = robot.link_points(q)
            ax.plot(pts[:, 0], pts[:, 1], "-o", color="0.6", ms=3, lw=1)
    ax.plot(*result.start[:2], "ks", label="start")
    ax.plot(*result.goal[:2], "r*", ms=12, label="goal")
    ax.set_aspect("equal")
    ax.set_xlabel(f"{robot.task_names[0]} [m]")
    ax.set_ylabel(f"{robot.task_names[1]} [m]")
    ax.legend(fontsize=8)
    ax.set_title(title or f"{robot.name}: {'accepted' if result.accepted else 'rejected'}")
    rep = result.report
    if rep is not None and result.accepted:
        grid = result.trajectory.t_grid
        bound = np.asarray(rep.bound)
        limit = np.asarray(rep.limit)
        for j in range(n):
            a = axes[j + 1]
            a.stairs(bound[:, j], grid, color="C1", label="bound (per segment)")
            a.stairs(-bound[:, j], grid, color="C1")
            a.stairs(limit[:, j], grid, color="k", ls="--", label="limit")
            a.stairs(-limit[:, j], grid, color="k", ls="--")
            if sim_log is not None:
                a.plot(sim_log.t, sim_log.tau_cmd[:, j], "C0", lw=1, label="simulated torque")
            a.set_xlabel("t [s]")
            a.set_ylabel(f"tau{j + 1} [N m]")
            a.legend(fontsize=7, loc="lower right")
    else:
        for j in range(n):
            axes[j + 1].text(0.5, 0.5, "rejected:\nno trajectory", ha="center", va="center", transform=axes[j + 1].transAxes)
            axes[j + 1].set_axis_off()
    return fig


def plot_latency_histogram(latencies: dict, deadline: float, *, title: str | None = None):
    """Histogram of retarget call latencies per robot, with the deadline and the goals.

    Parameters
    ----------
    latencies : dict of str to (M,) array
        Call latencies (s) per robot name, rejects included.
    deadline : float, s
        The deadline the calls ran with (drawn with the goals: deadline + 1 ms for the p99 and
        deadline + 2 ms for the maximum).

    Returns
    -------
    matplotlib.figure.Figure
    """
    fig, ax = plt.subplots(figsize=(7.5, 3.8), constrained_layout=True)
    values = {k: np.asarray(v, dtype=float) * 1e3 for k, v in latencies.items()}
    top = max([float(v.max()) for v in values.values() if v.size] + [deadline * 1e3 + 3.0])
    bins = np.logspace(np.log10(0.03), np.log10(top * 1.1), 60)
    for i, (name, v) in enumerate(values.items()):
        p99 = np.percentile(v, 99) if v.size else float("nan")
        ax.hist(v, bins=bins, histtype="step", lw=1.6, color=f"C{i}", label=f"{name}: p50 {np.median(v):.2f}, p99 {p99:.2f}, max {v.max():.2f} ms")
    d = deadline * 1e3
    ax.axvline(d, color="k", lw=1.2, label=f"deadline {d:g} ms")
    ax.axvline(d + 1.0, color="k", ls="--", lw=1, label="p99 goal (deadline + 1 ms)")
    ax.axvline(d + 2.0, color="k", ls=":", lw=1, label="max goal (deadline + 2 ms)")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("call latency [ms] (acceptance grid, rejects included)")
    ax.set_ylabel("calls")
    ax.legend(fontsize=8, loc="upper left")
    ax.set_title(title or "retarget latency")
    return fig
