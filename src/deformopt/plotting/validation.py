"""Figures of the validation stage: residuals with noise bands, the views that reveal each effect, the ledger.

Residual against ``qd`` shows viscous friction (a slope), against ``sign(qd)`` Coulomb friction
(a step), against ``qdd`` inertia / armature (a slope), against the pose payload and joint
offsets (a pattern over ``q``); a time shift (actuator delay) shows as a residual proportional
to the torque's rate of change.
"""

from __future__ import annotations

import pathlib

import matplotlib

matplotlib.use(matplotlib.get_backend())  # never force a GUI backend; Agg in headless runs
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

__all__ = [
    "plot_before_after",
    "plot_ledger",
    "plot_log",
    "plot_residual_time",
    "plot_residual_views",
    "plot_torque_spectrum",
    "save_before_after_plot",
    "save_comparison_plots",
    "save_ledger_plot",
]

_MAX_POINTS = 4000  # scatter plots are subsampled to stay light


def plot_residual_time(report, *, band: float = 3.0):
    """Residual vs time per joint with the ``+-band`` noise-floor band and the flagged windows.

    Parameters
    ----------
    report : deformopt.validation.ComparisonReport
    band : float
        Band half-width in noise floors.

    Returns
    -------
    matplotlib.figure.Figure
    """
    dof = report.residual.shape[1]
    fig, axes = plt.subplots(dof, 1, figsize=(8, 1.8 * dof + 0.6), sharex=True, constrained_layout=True, squeeze=False)
    for j, ax in enumerate(axes[:, 0]):
        ax.plot(report.t, report.residual[:, j], lw=0.5, color="C0")
        f = band * report.noise_floor[j]
        ax.axhspan(-f, f, color="C2", alpha=0.2, label=f"+-{band:g} noise floor")
        for w in report.windows:
            if w.joint == j + 1:
                ax.axvspan(w.t_start, w.t_end, color="C3", alpha=0.15)
        ax.set_ylabel(f"r{j + 1} [N m]")
    axes[0, 0].set_title(f"residual of model {report.robot!r} (red: outside the band)")
    axes[0, 0].legend(loc="upper right", fontsize=8)
    axes[-1, 0].set_xlabel("t [s]")
    return fig


def plot_residual_views(report):
    """Residual per joint against ``qd``, ``sign(qd)``, ``qdd`` and the pose (``q_j``).

    Returns
    -------
    matplotlib.figure.Figure
    """
    dof = report.residual.shape[1]
    step = max(1, report.t.size // _MAX_POINTS)
    r = report.residual[::step]
    views = (("qd", report.qd[::step], "rad/s"), ("sign(qd)", None, ""), ("qdd", report.qdd[::step], "rad/s^2"), ("q", report.q[::step], "rad"))
    fig, axes = plt.subplots(dof, 4, figsize=(12, 2.0 * dof + 0.6), constrained_layout=True, squeeze=False)
    rng = np.random.default_rng(0)
    for j in range(dof):
        for k, (name, x, unit) in enumerate(views):
            ax = axes[j, k]
            if x is None:
                xs = np.sign(report.qd[::step, j]) + 0.15 * rng.standard_normal(r.shape[0])  # jitter to show density
            else:
                xs = x[:, j]
            ax.plot(xs, r[:, j], ".", ms=1.5, alpha=0.4)
            ax.axhline(0.0, color="k", lw=0.5)
            ax.axhspan(-3 * report.noise_floor[j], 3 * report.noise_floor[j], color="C2", alpha=0.15)
            if j == dof - 1:
                ax.set_xlabel(f"{name} of the row's joint" + (f" [{unit}]" if unit else ""))
            if k == 0:
                ax.set_ylabel(f"r{j + 1} [N m]")
    axes[0, 0].set_title("vs qd (viscous)")
    axes[0, 1].set_title("vs sign(qd) (Coulomb)")
    axes[0, 2].set_title("vs qdd (inertia)")
    axes[0, 3].set_title("vs pose (payload, offset)")
    return fig


def plot_ledger(result):
    """Held-out residual RMS per joint after each step (nominal -> +effect ...), with the noise floor.

    Parameters
    ----------
    result : deformopt.validation.FitResult

    Returns
    -------
    matplotlib.figure.Figure
    """
    labels = [s.label for s in result.ledger]
    rms = np.array([s.rms for s in result.ledger])
    fig, ax = plt.subplots(figsize=(1.5 * len(labels) + 3, 3.5), constrained_layout=True)
    x = np.arange(len(labels))
    for j in range(rms.shape[1]):
        line = ax.plot(x, rms[:, j], "o-", label=f"joint {j + 1}")[0]
        ax.axhline(result.noise_floor[j], color=line.get_color(), ls=":", lw=1)
        ax.axhline(1.5 * result.noise_floor[j], color=line.get_color(), ls="--", lw=0.6)
    ax.set_yscale("log")
    ax.set_xticks(x, labels)
    ax.set_ylabel("held-out residual RMS [N m]")
    ax.set_title("the error falls to the noise floor (dotted; dashed 1.5x)")
    ax.legend(fontsize=8)
    return fig


def save_comparison_plots(report, folder) -> list[pathlib.Path]:
    """Write ``residual_time.png`` and ``residual_views.png`` into ``folder`` (created)."""
    folder = pathlib.Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    out = []
    for name, fig in (("residual_time.png", plot_residual_time(report)), ("residual_views.png", plot_residual_views(report))):
        fig.savefig(folder / name, dpi=110)
        plt.close(fig)
        out.append(folder / name)
    return out


def save_ledger_plot(result, folder) -> pathlib.Path:
    """Write ``ledger.png`` into ``folder`` (created)."""
    folder = pathlib.Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    fig = plot_ledger(result)
    fig.savefig(folder / "ledger.png", dpi=110)
    plt.close(fig)
    return folder / "ledger.png"


def plot_before_after(before, after, *, labels=("before", "after")):
    """Residual vs time per joint of two models on one log (e.g. nominal and fitted, on a run
    the fit did not use), with each one's RMS and the noise floor band.

    Parameters
    ----------
    before, after : deformopt.validation.ComparisonReport
        Of the same log.

    Returns
    -------
    matplotlib.figure.Figure
    """
    dof = before.residual.shape[1]
    fig, axes = plt.subplots(dof, 1, figsize=(8, 1.9 * dof + 0.6), sharex=True, constrained_layout=True, squeeze=False)
    for j, ax in enumerate(axes[:, 0]):
        for rep, label, color in ((before, labels[0], "C3"), (after, labels[1], "C0")):
            ax.plot(rep.t, rep.residual[:, j], lw=0.6, color=color, label=f"{label} ({rep.robot}): rms {rep.rms[j]:.3g} N m")
        f = 3.0 * after.noise_floor[j]
        ax.axhspan(-f, f, color="C2", alpha=0.2, label="+-3 noise floor")
        ax.set_ylabel(f"r{j + 1} [N m]")
        ax.legend(loc="upper right", fontsize=7)
    axes[0, 0].set_title("residual on the log, before and after")
    axes[-1, 0].set_xlabel("t [s]")
    return fig


def save_before_after_plot(before, after, folder) -> pathlib.Path:
    """Write ``before_after.png`` (:func:`plot_before_after`) into ``folder`` (created)."""
    folder = pathlib.Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    fig = plot_before_after(before, after)
    fig.savefig(folder / "before_after.png", dpi=110)
    plt.close(fig)
    return folder / "before_after.png"


def plot_log(mlog):
    """Positions and torques of a measurement log against time (one row per joint).

    Returns
    -------
    matplotlib.figure.Figure
    """
    dof = mlog.dof
    fig, axes = plt.subplots(dof, 2, figsize=(11, 1.9 * dof + 0.6), sharex=True, constrained_layout=True, squeeze=False)
    for j in range(dof):
        axes[j, 0].plot(mlog.t, mlog.q[:, j], lw=0.7)
        axes[j, 0].set_ylabel(f"q{j + 1} [rad]")
        axes[j, 1].plot(mlog.t, mlog.tau[:, j], lw=0.4, color="C1")
        axes[j, 1].set_ylabel(f"tau{j + 1} [N m]")
    axes[-1, 0].set_xlabel("t [s]")
    axes[-1, 1].set_xlabel("t [s]")
    axes[0, 0].set_title("joint positions")
    axes[0, 1].set_title("logged torques")
    return fig


def plot_torque_spectrum(mlog, report):
    """The logged torque's power spectral density per joint, with the low-pass cutoff (the motion
    band's edge) and the noise level outside the band that sets the noise floor.

    Parameters
    ----------
    mlog : deformopt.validation.MeasurementLog
    report : deformopt.validation.ComparisonReport
        Of ``mlog`` (its ``cutoff``; 0 for the raw-rate method, then no band is drawn).

    Returns
    -------
    matplotlib.figure.Figure
    """
    from ..validation.signal import periodogram, psd_level

    rate = 1.0 / mlog.sample_period
    f, S = periodogram(mlog.tau, rate)
    fig, axes = plt.subplots(1, mlog.dof, figsize=(5 * mlog.dof, 3.4), constrained_layout=True, squeeze=False)
    for j, ax in enumerate(axes[0]):
        ax.loglog(f[1:], S[1:, j], lw=0.5, color="C1")
        if report.cutoff:
            ax.axvspan(f[1], report.cutoff, color="C2", alpha=0.15, label=f"motion band (cutoff {report.cutoff:.3g} Hz)")
            level = psd_level(mlog.tau, rate, report.cutoff, 4 * report.cutoff)[j]
            ax.hlines(level, report.cutoff, 4 * report.cutoff, color="C3", lw=2, label=f"noise level {level:.2g} (N m)^2/Hz")
        ax.set_xlabel("f [Hz]")
        ax.set_ylabel(f"PSD tau{j + 1} [(N m)^2/Hz]")
        ax.legend(fontsize=7)
    axes[0, 0].set_title("logged torque spectrum")
    return fig
