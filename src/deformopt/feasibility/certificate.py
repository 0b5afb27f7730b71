"""The sampled-data certificate of an accepted motion: :func:`certify_sampled` re-checks it at
``delta + eta_bar`` (:mod:`deformopt.feasibility.intersample`, section 7 of its docstring) with the
result's gains and rate and the retargeter's settings, from the start its settings state (held,
a box, or a gain switch's holding-loop bound).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np

from ..errors import DeformoptError, InputError
from .checker import FeasibilityChecker
from .disturbance import DisturbanceBound
from .intersample import IntersampleBound, _default_constants, holding_box, intersample_bound
from .report import FeasibilityReport

__all__ = ["CertificateStatus", "SampledCertificate", "certify_sampled"]


class CertificateStatus(enum.Enum):
    """Verdict of :func:`certify_sampled`."""

    #: The motion's torque bound holds for the zero-order-hold loop, intersample effect included.
    PROVEN = "proven"
    #: The re-check at ``delta + eta_bar`` fails (or no bound exists at this rate): not certified.
    REFUTED = "refuted"
    #: The bound does not cover this result (paper mode, friction, a gain switch, ...).
    NOT_COVERED = "not covered"


@dataclass(frozen=True, eq=False)
class SampledCertificate:
    """What :func:`certify_sampled` returns.

    Attributes
    ----------
    status : CertificateStatus
    reason : str
        Why (for ``REFUTED``: the joint, the amounts, and what to change).
    eta_bar : numpy.ndarray, shape (dof,), or None
        rad/s^2: the proven intersample bound (None when not computed).
    bound : IntersampleBound or None
    report : deformopt.feasibility.FeasibilityReport or None
        The re-check's report at ``delta + eta_bar`` (None when it did not run).
    """

    status: CertificateStatus
    reason: str
    eta_bar: np.ndarray | None = None
    bound: IntersampleBound | None = None
    report: FeasibilityReport | None = None

    @property
    def proven(self) -> bool:
        return self.status is CertificateStatus.PROVEN


def _recheck_setup(result, retargeter):
    """``(settings, holding_kp or None, constants or None, switched)`` of the retargeter that
    produced ``result`` (the defaults of ``Retargeter(robot name)`` when it is None; ``switched``:
    the holding gains differ from the result's), or a NOT_COVERED reason (str)."""
    from ..retarget import RetargetSettings

    if retargeter is None:
        st, gains_kp, constants = RetargetSettings(rate_hz=float(result.rate_hz)), np.asarray(result.robot.gains.kp, float), None
    else:
        if retargeter.robot.fingerprint() != result.robot.fingerprint():
            raise InputError("the retargeter's robot model is not the result's; pass the retargeter that produced the result")
        st, gains_kp, constants = retargeter.settings, np.asarray(retargeter.gains.kp, float), retargeter.constants
    holding, switched = None, False
    if isinstance(st.initial_error, str) and st.initial_error == "held":
        holding = np.broadcast_to(gains_kp if st.holding_kp is None else np.asarray(st.holding_kp, float), result.gains.kp.shape)
        switched = not np.array_equal(holding, np.asarray(result.gains.kp, float))
    return st, holding, constants, switched


def _refuted_reason(result, report: FeasibilityReport, delta, eta_bar) -> str:
    """The joint, interval and amounts of the failing re-check, and what to change."""
    ratio = np.nan_to_num(report.normalised, nan=np.inf)
    k, i = np.unravel_index(int(np.argmax(ratio)), ratio.shape)
    span = f"on interval {k} (t = {report.t_grid[k]:.4g}-{report.t_grid[k + 1]:.4g} s)"
    if report.status.name != "TORQUE_LIMIT":
        where = report.reason
    elif report.limit[k, i] > 0:
        where = f"joint {i + 1}: torque bound {report.bound[k, i]:.6g} N m against the limit {report.limit[k, i]:.6g} N m ({ratio[k, i]:.4f}x) {span}"
    else:
        where = (f"joint {i + 1}: the speed-dependent torque limit falls to {report.limit[k, i]:.6g} N m at the joint-speed bound "
                 f"{report.joint_speed[k, i]:.6g} rad/s {span}")
    return (f"at delta + eta_bar the check fails ({report.status.value}): {where}; the intersample allowance on joint {i + 1} is "
            f"eta_bar = {eta_bar[i]:.4g} rad/s^2 ({100.0 * eta_bar[i] / max(delta[i], 1e-300):.1f} % of delta = {delta[i]:.4g}) at "
            f"{result.rate_hz:g} Hz; raise the controller rate, slow the motion, or enlarge delta (retarget with the disturbance "
            "bound delta + eta_bar)")


def certify_sampled(result, retargeter=None) -> SampledCertificate:
    """Certify an accepted motion for the zero-order-hold controller, intersample effect included.

    Computes :func:`intersample_bound` and re-checks the same motion with a
    :class:`~deformopt.feasibility.FeasibilityChecker` at the disturbance bound
    ``delta + eta_bar``, the result's gains and rate, and the retargeter's settings (form,
    scope, pieces, the larger of ``max_pieces`` and ``fallback_pieces``, joint tolerance,
    holding gains).

    Parameters
    ----------
    result : deformopt.retarget.RetargetResult
        An accepted result.
    retargeter : deformopt.retarget.Retargeter, optional
        The retargeter that produced ``result`` (its settings, holding gains and constants).
        Default: those of ``Retargeter(result.robot.name)`` at the result's rate.

    Returns
    -------
    SampledCertificate
        ``PROVEN`` when the re-check passes; ``REFUTED`` when it fails or no bound exists at
        this rate (the reason names the joint and the amount); ``NOT_COVERED`` for what the
        bound refuses (paper mode, friction, a held start in motion).  A stated
        ``initial_error`` box and a gain switch at the start (re-tuned gains with the held
        start) are covered (module docstring, section 6).

    Raises
    ------
    InputError
        A rejected result, or a retargeter of another robot model.
    """
    if not getattr(result, "accepted", False):
        raise InputError(f"the result was rejected ({getattr(result, 'reason', '?')}); only an accepted motion can be certified")
    st, holding, constants, switched = _recheck_setup(result, retargeter)
    # The start: held by the motion's own gains (the hold phase is charged in eta_bar), or an
    # error box, stated or the holding loop's bound at a gain switch (section 6).
    box = None if isinstance(st.initial_error, str) else tuple(np.asarray(a, float) for a in st.initial_error)
    try:
        if switched:
            box = holding_box(result, holding, constants=constants)
        b = intersample_bound(result, held=holding is not None and not switched, initial=box, constants=constants)
    except InputError as exc:
        return SampledCertificate(CertificateStatus.NOT_COVERED, str(exc))
    except DeformoptError as exc:
        return SampledCertificate(CertificateStatus.REFUTED, str(exc))
    delta = np.broadcast_to(np.asarray(result.disturbance.bound, float), b.eta_bar.shape)
    checker = FeasibilityChecker(
        result.robot, constants if constants is not None else _default_constants(result.robot), result.gains.kp, result.gains.kv,
        DisturbanceBound.linf(delta + b.eta_bar), form=st.form, scope=st.scope, subdivide=st.pieces,
        max_subdivide=max(st.max_pieces, st.fallback_pieces), joint_tolerance=st.joint_tolerance, rate_hz=float(result.rate_hz),
        initial_error=box, holding_kp=None if box is not None else holding,
    )
    report = checker.check(result.trajectory)
    if report.accepted:
        reason = (f"the same motion passes the check at delta + eta_bar (eta_bar = {np.round(b.eta_bar, 6).tolist()} rad/s^2, "
                  f"{result.rate_hz:g} Hz): its torque bound holds for the zero-order-hold loop")
        return SampledCertificate(CertificateStatus.PROVEN, reason, b.eta_bar, b, report)
    return SampledCertificate(CertificateStatus.REFUTED, _refuted_reason(result, report, delta, b.eta_bar), b.eta_bar, b, report)
