"""Figures of the offline stage: optimal trajectories, torques against their limits, library coverage."""

from __future__ import annotations

import matplotlib

matplotlib.use(matplotlib.get_backend())  # never force a GUI backend; Agg in headless runs
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

__all__ = ["plot_trajectories", "plot_torques", "plot_coverage", "plot_arm"]


def _dense(result, samples: int = 300):
    return result.sample(np.linspace(0.0, result.duration, samples))


def plot_trajectories(results: dict, *, axes=(0, 1), labels=("x [m]", "y [m]")):
    """Task-space paths (left) and speed profiles (right) of several results.

    Parameters
    ----------
    results : dict of str -> TrajectoryResult
        Results by label (e.g. one per cost).
    axes : (int, int)
        Task coordinates of the path plot.
    labels : (str, str)

    Returns
    -------
    matplotlib.figure.Figure
    """
    i, j = axes
    fig, (ax, av) = plt.subplots(1, 2, figsize=(10, 4), constrained_layout=True)
    for n, (label, r) in enumerate(results.items()):
        s = _dense(r)
        ax.plot(s.x[:, i], s.x[:, j], color=f"C{n}", lw=2, label=f"{label} (T = {r.duration:.3f} s)")
        ax.plot(r.x[:, i], r.x[:, j], ".", color=f"C{n}", ms=4)
        av.plot(s.t, np.linalg.norm(s.xd[:, [i, j]], axis=1), color=f"C{n}", lw=2, label=label)
    first = next(iter(results.values()))
    ax.plot(*first.start[[i, j]], "ks", label="start")
    ax.plot(*first.goal[[i, j]], "k*", ms=10, label="goal")
    ax.set_xlabel(labels[0])
    ax.set_ylabel(labels[1])
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(fontsize=8)
    ax.set_title("task-space paths (dots: collocation grid)")
    av.set_xlabel("t [s]")
    av.set_ylabel("tool speed [m/s]")
    av.legend(fontsize=8)
    av.set_title("speed along the interpolant")
    return fig


def plot_torques(robot, result, *, reserve: float | None = None):
    """Joint torques of one result against the robot's (speed-dependent) limits, one panel per joint.

    Parameters
    ----------
    robot : Robot
    result : TrajectoryResult
    reserve : float, optional
        Also draw the planning limits ``(1 - reserve)`` times the limits (default: the result's).

    Returns
    -------
    matplotlib.figure.Figure
    """
    reserve = result.torque_reserve if reserve is None else reserve
    s = _dense(result)
    lo, hi = robot.torque_limits(s.qd)
    fig, axs = plt.subplots(robot.dof, 1, figsize=(7, 2.2 * robot.dof), sharex=True, constrained_layout=True)
    axs = np.atleast_1d(axs)
    for k, ax in enumerate(axs):
        ax.plot(s.t, s.tau[:, k], "C0", lw=2, label="tau (collocation interpolant)")
        ax.plot(result.t, result.tau[:, k], "C0.", ms=4)
        ax.plot(s.t, hi[:, k], "k-", lw=1, label="limit")
        ax.plot(s.t, lo[:, k], "k-", lw=1)
        if reserve > 0:
            ax.plot(s.t, (1 - reserve) * hi[:, k], "k:", lw=1, label=f"planning limit ({100 * (1 - reserve):.0f} %)")
            ax.plot(s.t, (1 - reserve) * lo[:, k], "k:", lw=1)
        ax.set_ylabel(f"tau{k + 1} [N m]")
    axs[0].legend(fontsize=8, loc="upper right")
    axs[-1].set_xlabel("t [s]")
    axs[0].set_title(f"{result.cost_name}: torques against the limits")
    return fig


def plot_coverage(library, *, axes=(0, 1), labels=("x [m]", "y [m]")):
    """Where a library's entries start and end, and the speeds they arrive with.

    Parameters
    ----------
    library : deformopt.library.Library

    Returns
    -------
    matplotlib.figure.Figure
    """
    i, j = axes
    fig, ax = plt.subplots(figsize=(6, 5), constrained_layout=True)
    costs = sorted({r["cost_name"] for r in library.records})
    ok = library.converged
    for n, c in enumerate(costs):
        idx = [k for k, r in enumerate(library.records) if r["cost_name"] == c]
        goals = np.array([library[k].goal for k in idx])
        vel = np.array([library[k].goal_vel for k in idx])
        good = ok[idx]
        ax.scatter(goals[good, i], goals[good, j], s=18, color=f"C{n}", label=f"goal, {c} ({good.sum()})", zorder=3)
        moving = good & (np.linalg.norm(vel, axis=1) > 0)
        ax.quiver(goals[moving, i], goals[moving, j], vel[moving, i], vel[moving, j], color=f"C{n}", angles="xy",
                  scale_units="xy", scale=5.0, width=0.003, alpha=0.6)
        if (~good).any():
            ax.scatter(goals[~good, i], goals[~good, j], marker="x", color="r", s=30, label="not converged")
    starts = np.unique(np.array([e.start for e in library]), axis=0)
    ax.scatter(starts[:, i], starts[:, j], marker="s", color="k", s=40, label="starts", zorder=4)
    if library.region is not None:
        r = library.region
        ax.add_patch(plt.Rectangle((r.x_min[i], r.x_min[j]), r.x_max[i] - r.x_min[i], r.x_max[j] - r.x_min[j],
                                   fill=False, ls="--", color="gray", label="task box covered"))
    ax.set_xlabel(labels[0])
    ax.set_ylabel(labels[1])
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(fontsize=7, loc="best")
    ax.set_title(f"{library.robot_name}: {len(library)} entries (arrows: goal velocity / 5)")
    return fig


def plot_arm(robot, result, *, frames: int = 8):
    """Snapshots of the arm along a result (link points from the joint trajectory).

    Returns
    -------
    matplotlib.figure.Figure
    """
    s = result.sample(np.linspace(0.0, result.duration, frames))
    pts = robot.link_points(s.q)
    fig, ax = plt.subplots(figsize=(5, 5), constrained_layout=True)
    for k in range(frames):
        a = 0.25 + 0.75 * k / max(frames - 1, 1)
        ax.plot(pts[k, :, 0], pts[k, :, 1], "o-", color="C0", alpha=a, lw=2)
    d = _dense(result)
    ax.plot(d.x[:, 0], d.x[:, 1], "k--", lw=1)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(f"{robot.name}: {result.cost_name}, T = {result.duration:.3f} s")
    return fig
