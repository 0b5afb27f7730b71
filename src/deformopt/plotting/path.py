"""Figures of minimum time along a path: the speed profile and torques, and the cost against the waypoint count."""

from __future__ import annotations

import matplotlib

matplotlib.use(matplotlib.get_backend())  # never force a GUI backend; Agg in headless runs
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

__all__ = ["plot_path_profile", "plot_scaling"]


def plot_path_profile(result, *, others: dict | None = None):
    """Path speed over the path coordinate (left) and the joint torques against their limits over time (right).

    Parameters
    ----------
    result : deformopt.path.PathResult
    others : dict of str -> (s, sd), optional
        Other speed profiles to draw on the left (e.g. TOPP-RA's), ``s`` and ``sd`` (M,) arrays.

    Returns
    -------
    matplotlib.figure.Figure
    """
    robot = result.robot
    tr = result.trajectory
    fig, (ax, at) = plt.subplots(1, 2, figsize=(11, 4), constrained_layout=True)
    ax.plot(result.s, result.sd, lw=2, label=f"deformopt (T = {result.duration:.4f} s)")
    for n, (label, (s, sd)) in enumerate((others or {}).items()):
        ax.plot(s, sd, "--", color=f"C{n + 1}", lw=1.5, label=label)
    ax.set_xlabel("path coordinate s")
    ax.set_ylabel("path speed ds/dt")
    ax.legend(fontsize=8)
    ax.set_title(f"speed profile ({result.s.size - 1} grid intervals)")
    lo, hi = robot.torque_limits(tr.qd)
    k = 1.0 - result.torque_reserve
    for j in range(robot.dof):
        at.plot(tr.t, tr.tau[:, j], color=f"C{j}", lw=1.5, label=f"tau{j + 1}")
        at.plot(tr.t, k * hi[:, j], ":", color=f"C{j}", lw=1)
        at.plot(tr.t, k * lo[:, j], ":", color=f"C{j}", lw=1)
    at.set_xlabel("t [s]")
    at.set_ylabel("torque [N m]")
    at.legend(fontsize=8)
    at.set_title("torques at the controller rate (dotted: limits)")
    return fig


def plot_scaling(counts, walls: dict, *, ylabel: str = "wall time [s]", title: str = "minimum time along a path"):
    """Time against the number of waypoints, one line per method (log-log).

    Parameters
    ----------
    counts : dict of str -> (M,) array
        Waypoint counts of each method.
    walls : dict of str -> (M,) array
        Times (s) of each method at those counts.
    ylabel, title : str

    Returns
    -------
    matplotlib.figure.Figure
    """
    fig, ax = plt.subplots(figsize=(6, 4), constrained_layout=True)
    for n, (label, w) in enumerate(walls.items()):
        ax.loglog(np.asarray(counts[label]), np.asarray(w), "o-", color=f"C{n}", lw=2, label=label)
    ax.set_xlabel("waypoints")
    ax.set_ylabel(ylabel)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(title)
    return fig
