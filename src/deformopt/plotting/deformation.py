"""Figures of the deformation stage: deformed paths, spline control polygons, bounds, subdivision."""

from __future__ import annotations

import matplotlib

matplotlib.use(matplotlib.get_backend())  # never force a GUI backend; Agg in headless runs
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ..bernstein import bezier_evaluate, control_point_bound, derivative_control_points, restrict  # noqa: E402

__all__ = ["plot_paths", "plot_spline", "plot_bounds", "plot_subdivision", "subdivision_gaps"]


def plot_paths(optimal_x, deformed: dict, *, axes=(0, 1), labels=("x [m]", "y [m]")):
    """Task-space paths of the optimal and deformed trajectories in one plane.

    Parameters
    ----------
    optimal_x : array_like, shape (M, dim)
        Samples of the optimal trajectory.
    deformed : dict of str -> deformopt.lte.DeformedTrajectory
        Deformed trajectories by label.
    axes : (int, int)
        Task coordinates on the horizontal and vertical axes.

    Returns
    -------
    matplotlib.figure.Figure
    """
    i, j = axes
    xo = np.asarray(optimal_x)
    fig, ax = plt.subplots(figsize=(5, 4), constrained_layout=True)
    ax.plot(xo[:, i], xo[:, j], "k--", lw=1.5, label="optimal")
    for n, (label, d) in enumerate(deformed.items()):
        t = np.linspace(d.t_grid[0], d.t_grid[-1], 400)
        x = d.evaluate(t)[0]
        ax.plot(x[:, i], x[:, j], color=f"C{n}", lw=2, label=label)
        ax.plot(x[[0, -1], i], x[[0, -1], j], "o", color=f"C{n}")
    ax.set_xlabel(labels[0])
    ax.set_ylabel(labels[1])
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(fontsize=8)
    return fig


def plot_spline(deformed, *, names=None):
    """The deformation ``D(t)`` per coordinate with the control polygon of each segment.

    A Bezier function of time has the control points ``(t_k + i h / 3, a_i)`` as the
    control polygon of its graph.

    Parameters
    ----------
    deformed : deformopt.lte.DeformedTrajectory or deformopt.lte.RetimedTrajectory
        A retimed trajectory shows the deformation of the motion it retimed (its ``source``),
        in that motion's time.
    names : sequence of str, optional
        Coordinate labels.

    Returns
    -------
    matplotlib.figure.Figure
    """
    while hasattr(deformed, "source"):  # a retiming moves along the deformed path, it is no deformation
        deformed = deformed.source
    dim = deformed.dim
    names = names or [f"x{i}" for i in range(dim)]
    fig, axs = plt.subplots(1, dim, figsize=(4 * dim, 3), constrained_layout=True, squeeze=False)
    t = np.linspace(deformed.knots[0], deformed.knots[-1], 400)
    d = deformed.evaluate_deformation(t)[0]
    knots = deformed.knots
    for i, ax in enumerate(axs[0]):
        ax.plot(t, d[:, i], "C0", lw=2, label="D(t)")
        for k, c in enumerate(deformed.spline_ctrl):
            tc = knots[k] + (knots[k + 1] - knots[k]) * np.arange(4) / 3
            ax.plot(tc, c[:, i], "o--", color="C3", ms=4, lw=1, label="control polygon" if k == 0 else None)
        for tk in knots:
            ax.axvline(tk, color="0.8", lw=0.8, zorder=0)
        ax.set_xlabel("t [s]")
        ax.set_title(f"deformation of {names[i]}")
    axs[0][0].legend(fontsize=8)
    return fig


def plot_bounds(deformed, samples_per_interval: int = 20):
    """True ``||xd||``, ``||xdd||`` against the per-interval bounds (offline, online, total).

    Parameters
    ----------
    deformed : deformopt.lte.DeformedTrajectory or deformopt.lte.RetimedTrajectory
        A retimed trajectory has exact per-interval bounds and no offline part: only its total
        bound is drawn.
    samples_per_interval : int
        Dense samples per superimposed interval for the true curves.

    Returns
    -------
    matplotlib.figure.Figure
    """
    g = deformed.t_grid
    u = np.linspace(1e-9, 1 - 1e-9, samples_per_interval)
    t = (g[:-1, None] + np.diff(g)[:, None] * u).ravel()
    _, xd, xdd = deformed.evaluate(t)
    fig, axs = plt.subplots(1, 2, figsize=(10, 3.4), constrained_layout=True)
    for ax, true, total, off, unit, name in (
        (axs[0], np.linalg.norm(xd, axis=1), deformed.xd_bound, getattr(deformed, "xd_bound_offline", None), "/s", "velocity"),
        (axs[1], np.linalg.norm(xdd, axis=1), deformed.xdd_bound, getattr(deformed, "xdd_bound_offline", None), "/s^2", "acceleration"),
    ):
        ax.plot(t, true, "k", lw=1.2, label="true norm")
        ax.stairs(total, g, color="C1", lw=1.5, label="bound: offline + online" if off is not None else "bound")
        if off is not None:
            ax.stairs(off, g, color="C2", lw=1, ls="--", label="offline part")
        ax.set_xlabel("t [s]")
        ax.set_ylabel(f"|| {name} || [units{unit}]")
    axs[0].legend(fontsize=8)
    return fig


def subdivision_gaps(ctrl, order: int = 1, levels: int = 7, duration: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Gap of the control-point bound to the true sup when a curve is cut into 2**j equal pieces.

    Parameters
    ----------
    ctrl : array_like, shape (l + 1, dim)
        Bezier control points of one segment.
    order : int
        Derivative order bounded (0 position, 1 velocity, 2 acceleration).
    levels : int
        Subdivision levels ``j = 0..levels-1``.
    duration : float
        Segment duration in s.

    Returns
    -------
    pieces : numpy.ndarray of int, shape (levels,)
    gaps : numpy.ndarray, shape (levels,)
        ``max_pieces bound - sup`` (units/s**order).
    """
    ctrl = np.asarray(ctrl, dtype=float)
    fine = np.linspace(0.0, 1.0, 20001)
    true = np.linalg.norm(bezier_evaluate(derivative_control_points(ctrl, order, duration), fine), axis=1).max()
    pieces = 2 ** np.arange(levels)
    gaps = []
    for p in pieces:
        edges = np.arange(p + 1) / p
        sub = restrict(np.broadcast_to(ctrl, (p,) + ctrl.shape), edges[:-1], edges[1:])
        gaps.append(control_point_bound(sub, order, duration / p).max() - true)
    return pieces, np.maximum(np.array(gaps), 0.0)


def plot_subdivision(ctrl, order: int = 1, levels: int = 7, duration: float = 1.0):
    """Log-log plot of :func:`subdivision_gaps` with an ``h^2`` reference line.

    Returns
    -------
    matplotlib.figure.Figure
    """
    pieces, gaps = subdivision_gaps(ctrl, order, levels, duration)
    fig, ax = plt.subplots(figsize=(4.5, 3.4), constrained_layout=True)
    keep = gaps > 0
    ax.loglog(pieces[keep], gaps[keep], "o-", label="bound - true sup")
    ref = gaps[keep][0] * (pieces[keep][0] / pieces[keep]) ** 2
    ax.loglog(pieces[keep], ref, "k:", label="h^2 reference")
    ax.set_xlabel("pieces per segment (de Casteljau)")
    ax.set_ylabel("bound - true sup [" + ("units", "units/s", f"units/s^{order}")[min(order, 2)] + "]")
    ax.legend(fontsize=8)
    return fig
