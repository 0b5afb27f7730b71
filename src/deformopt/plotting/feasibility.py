"""Figures of the feasibility stage: torque bounds per interval against limits and simulated torques."""

from __future__ import annotations

import matplotlib

matplotlib.use(matplotlib.get_backend())  # never force a GUI backend; Agg in headless runs
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ..feasibility import TERMS  # noqa: E402

__all__ = ["plot_bounds", "plot_terms", "plot_normalised"]


def _steps(t_grid: np.ndarray, values: np.ndarray):
    """Piecewise-constant staircase (2K,) of per-interval values on the grid."""
    t = np.repeat(t_grid, 2)[1:-1]
    return t, np.repeat(values, 2)


def plot_bounds(report, *, simulated=None, sim_t=None, reports: dict | None = None, joint_names=None):
    """Per-joint torque bound per superimposed interval, the limit and simulated torques.

    Parameters
    ----------
    report : FeasibilityReport
        The main report (drawn solid).
    simulated : array_like, shape (N, dof), optional
        Simulated commanded torques (N m) at times ``sim_t`` (N,), drawn as |tau|.
    reports : dict of str -> FeasibilityReport, optional
        Further reports (other forms / scopes) drawn dashed, by label.
    joint_names : sequence of str, optional

    Returns
    -------
    matplotlib.figure.Figure
    """
    dof = report.bound.shape[1]
    names = joint_names or [f"joint {i + 1}" for i in range(dof)]
    fig, axes = plt.subplots(dof, 1, figsize=(7, 2.2 * dof), sharex=True, constrained_layout=True)
    axes = np.atleast_1d(axes)
    for i, ax in enumerate(axes):
        ax.plot(*_steps(report.t_grid, report.bound[:, i]), color="C0", lw=2, label=f"bound ({report.form}, {report.scope})")
        for n, (label, rep) in enumerate((reports or {}).items()):
            ax.plot(*_steps(rep.t_grid, rep.bound[:, i]), "--", color=f"C{n + 2}", lw=1.5, label=label)
        ax.plot(*_steps(report.t_grid, report.limit[:, i]), color="k", lw=1.5, label="limit")
        if simulated is not None:
            ax.plot(sim_t, np.abs(np.asarray(simulated)[:, i]), color="C1", lw=1, label="|tau| simulated")
        ax.set_ylabel(f"{names[i]} [N m]")
        ax.set_yscale("log")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7, loc="upper left", ncol=2)
    axes[-1].set_xlabel("t [s]")
    axes[0].set_title(f"{report.status.name}: torque bounds per superimposed interval")
    return fig


def plot_terms(report, joint: int = 0):
    """Stacked contributions of :data:`deformopt.feasibility.TERMS` to one joint's bound.

    Parameters
    ----------
    report : FeasibilityReport
    joint : int
        0-based joint index.

    Returns
    -------
    matplotlib.figure.Figure
    """
    terms = np.nan_to_num(report.terms[:, :, joint])
    centres = 0.5 * (report.t_grid[:-1] + report.t_grid[1:])
    widths = np.diff(report.t_grid)
    fig, ax = plt.subplots(figsize=(7, 3), constrained_layout=True)
    bottom = np.zeros(centres.size)
    for n, name in enumerate(TERMS):
        ax.bar(centres, terms[n], width=widths, bottom=bottom, color=f"C{n}", label=name, align="center")
        bottom += terms[n]
    ax.step(np.r_[report.t_grid[:-1], report.t_grid[-1]], np.r_[report.limit[:, joint], report.limit[-1, joint]], where="post", color="k", label="limit")
    ax.set_xlabel("t [s]")
    ax.set_ylabel(f"joint {joint + 1} bound [N m]")
    ax.legend(fontsize=7, ncol=3)
    ax.set_title("what the bound is made of")
    return fig


def plot_normalised(curves: dict, *, xlabel: str, title: str = ""):
    """Largest bound/limit ratio against a swept parameter, one curve per label.

    Parameters
    ----------
    curves : dict of str -> (x (M,), ratio (M,))
    xlabel : str

    Returns
    -------
    matplotlib.figure.Figure
    """
    fig, ax = plt.subplots(figsize=(6, 3), constrained_layout=True)
    for n, (label, (x, y)) in enumerate(curves.items()):
        ax.plot(x, y, "o-", color=f"C{n}", label=label)
    ax.axhline(1.0, color="k", lw=1, ls=":")
    ax.set_xscale("log")
    ax.set_xlabel(xlabel)
    ax.set_ylabel("max bound / limit")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    if title:
        ax.set_title(title)
    return fig
