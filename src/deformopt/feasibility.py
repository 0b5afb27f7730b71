"""Segment-wise torque feasibility of a deformed trajectory under computed-torque + PD control.

The check of method.md §5-6 (paper theorem (P34)-(P35)), rebuilt so that every step is an
upper bound that can be proven, and so that the online part is a few vectorised numpy
operations on the superimposed grid.

Closed loop and the quantity bounded
------------------------------------
The controller is computed torque with an outer PD loop (P22)-(P24)::

    tau = M(q) (qdd_d + u) + C(q, qd) qd + G(q) + F(qd),    u = kv ed + kp e,   e = q_d - q

and the plant is the model plus a joint-acceleration disturbance, ``qdd = FD(q, qd, tau) + w``,
so that ``edd + kv ed + kp e = -w`` per joint.  The bounded quantity is the *commanded* torque
``tau`` (controller output).  If its bound is below the torque limit at every instant the
drive never saturates, the error equation above holds exactly, and so do the bounds that
assumed it (the usual continuity argument: the first saturation instant would contradict the
bound that holds up to it).  All gains must be critically damped, ``kv = 2 sqrt(kp)``
(``omega = sqrt(kp)``); the closed forms below use it.

Tracking-error bounds (per joint, ``g(t) = t exp(-omega t)`` the impulse response of
``G(s) = 1 / (s + omega)^2``):

``linf`` mode, ``|w_i(t)| <= delta_i`` (rad/s^2).  Induced L-infinity gains are the L1 norms
of the impulse responses:
    ``|e_i| <= delta_i / kp_i``                       (``||g||_1 = 1/omega^2``)
    ``|ed_i| <= 2 delta_i / (e omega_i)``             (``||g'||_1 = 2 max g = 2/(e omega)``)
    ``|u_i| <= (1 + 2 e^-2) delta_i``                 (``(kv s + kp) G`` has impulse response
    ``omega e^-tau (2 - tau)``, ``tau = omega t``, whose L1 norm is ``1 + 2/e^2 = 1.2707``).
The direct bound on ``u`` is 2x tighter than ``kp |e| + kv |ed| = (1 + 4/e) delta`` and does
not grow with the gains: rejecting a disturbance costs about ``delta`` of commanded
acceleration whatever the gains.

``paper`` mode, ``||tau_d||_2 <= d`` (energy bound, N m s^1/2), so ``||w_i||_2 <= ||w||_2 <=
minv d`` with ``minv >= ||M^-1||``.  By Cauchy-Schwarz the induced L2 -> L-infinity gains are
H2 norms (P26)-(P32): ``||G||_2 = (4 omega^3)^-1/2``, ``||s G||_2 = (4 omega)^-1/2`` and
``||(kv s + kp) G||_2 = (5 omega / 4)^1/2``.

An initial error ``(e0, ed0)`` adds the homogeneous response
``e_h = (e0 + (ed0 + omega e0) t) e^-omega t``, ``ed_h = (ed0 (1 - tau) - omega e0 tau) e^-tau``,
``u_h = omega e^-tau (ed0 (2 - tau) + omega e0 (1 - tau))``; each is bounded on every
superimposed interval by the exact sup of ``|c - tau| e^-tau`` and ``tau e^-tau`` over the
interval (end points and the interior stationary point), so the bound decays along the motion.

Torque bound (per superimposed interval ``k``, per joint ``i``)
----------------------------------------------------------------
Kinematics (P9)-(P21): ``qd = J^-1 xd`` and ``qdd = J^-1 (xdd - Jd qd)``.  The paper's form
uses ``||J^-1|| <= 1/sigma`` and ``||Jd qd|| <= j ||qd||^2`` (``Jd qd = sum_a e_a qd^T H_a qd``,
``H_a`` the Hessian of the forward kinematics, ``j = sup sqrt(sum_a ||H_a||^2)``), so with the
deformation's bounds ``X1_k >= ||xd_d||``, ``X2_k >= ||xdd_d||`` on the interval::

    ||qd_d|| <= V_k = X1_k / sigma_k,    ||qdd_d|| <= A_k = (X2_k + j_k V_k^2) / sigma_k

This is loose by up to ``cond(J)`` (about 10 on the planar arm, where ``J`` mixes metres and
radians).  When the deformed trajectory's Bezier control points are available (``scope=
"segment"``) the check uses instead, on each piece with joint-box centre ``p``:
``||J^-1(q) xd|| <= max_c ||J^-1(p) a'_c|| + ||J^-1(q) - J^-1(p)|| ||xd||`` (convex hull of the
mapped velocity control points ``a'_c``; ``||J^-1(q) - J^-1(p)|| <= ||D|| / (sigma_lo sigma_p)``
with ``||D|| <= Lip r + r_1 ||J0(p)||``), the same per joint, the same for ``xdd``, and for the
centripetal part the quartic Bezier ``J0(p)^-1 w0(p, y(t))`` with ``y = J(p)^-1 xd(t)``
(control points of the product of two quadratics) plus its perturbation; the inertial and
feedback terms then also have the entry-wise form ``sum_j |M_ij| |a_j|`` with per-joint
acceleration bounds, and the smaller of the two is used.  Intervals whose bound still
exceeds the limit, or looks singular, are re-bounded on 4x finer pieces (de Casteljau),
repeatedly up to ``max_subdivide`` pieces — the paper's "more segments" remedy applied where
it is needed; every subdivision gives valid bounds, so their minimum is one.  A torque
failure whose last refinement improved it by less than its remaining excess is not refined
further (the motion is rejected either way; this saves the 64-piece rounds on hopeless
intervals).

The actual state is ``q = q_d - e``, ``qd = qd_d - ed``, hence per joint (``form="per_joint"``,
Cauchy-Schwarz on row ``i``; ``(C qd)_i = qd^T Gamma_i qd`` with the Christoffel matrices
``Gamma_i``; friction ``|F_i| <= v_i |qd_i| + k_i``)::

    |tau_i| <= m_i (A_k + ||u||) + c_i (V_k + ||ed||)^2 + g_i + v_i (V_k + |ed_i|) + k_i
               inertial  feedback   coriolis               gravity  friction

with ``m_i >= ||M_i.||_2``, ``c_i >= ||Gamma_i||_2``, ``g_i >= |G_i|`` over the interval's
joint range inflated by the position-error bound, divided by the ``torque_gain`` effect when
present.  ``form="paper"`` is the theorem's all-joint form: one scalar per interval with
``m >= ||M||``, ``c >= sqrt(sum_i c_i^2)``, ``g >= ||G||``, ``v = max v_i``, ``k = ||k||``
and the paper's feedback term ``kp |e| + kv |ed|``, compared with every joint's limit.  The
SCARA's speed-dependent limit is taken at the joint-speed bound ``V_k + |ed_i|``:
``min(peak, stall - slope (V_k + |ed_i|))``.

Robot constants: sampling plus a proven Lipschitz margin
--------------------------------------------------------
Every entry of ``M``, ``Gamma``, ``G``, ``J`` and the Hessians ``H_a`` of a deformopt planar
chain (links, armature, payload, joint offsets; the SCARA's lumped model) is a
trigonometric polynomial of degree <= 1 in each joint angle: all of them are sums of
``cos``/``sin`` of sums of joint angles with coefficients 0 or 1 (the lumped SCARA model is
``a + b cos q2 + c sin q2``).  For such ``f`` Bernstein's inequality gives
``|df/dq_j| <= sup |f|`` along every line, so from samples on a torus grid of spacing ``h_j``,
``sup |f| <= max_samples |f| / (1 - sum_j h_j / 2)``.  Applied to the derivatives
(which have the same structure) this gives *proven* Lipschitz constants
``L_j >= sup |df/dq_j|`` of every entry.  :func:`compute_constants` checks the
structural assumption numerically (harmonics >= 2 along random lines must vanish) and refuses a
model that violates it.

Over a box with centre ``p`` and half-widths ``r``, each entry deviates from its value at
``p`` by at most ``delta = sum_j L_j r_j``; matrix-norm bounds follow from
``| ||A(q)|| - ||A(p)|| | <= ||A(q) - A(p)||_F <= ||delta||_F`` (and Weyl's inequality for
``sigma_min``).  The same constants inflate a bound from the desired joint range to the
actual one (``|q_j - q_d,j| <= E_j``) online.

Per-interval joint ranges (why not IK of the ``x_range`` corners): the IK of a task box's
corners does not bound the joint range of the box (the IK is not monotone: ``q1`` has
interior extrema, ``q2`` depends on the distance to the base, which is smallest inside the
box).  Instead the task region is cut into cells; for every cell a sound joint box comes
from *interval* IK of the planar chain (exact ranges of ``cos``/``sin`` of the orientation
interval, the wrist box, the exact distance range of a box to the base, the monotone ``acos``,
the angular range of a box that does not contain the base, the stationary points of the
elbow angle ``beta(q2)``), and the constants over that box come from its centre sample plus
the Lipschitz margin.  Cells the arm cannot reach carry no constants.  Online, an
interval's ``x_range`` selects the cells it touches through a max-pyramid (level ``L``
holds the maximum over ``2^L + 1`` cells per axis), so the per-interval constants cost one
gather.  ``scope="region"`` uses the maxima over the whole region instead (the paper's
workspace constants).  A segment whose range leaves the region, or whose ``sigma_min`` lower
bound is not positive (a singular pose may lie on it), is rejected with that reason.

Dynamics terms are periodic, so the joint boxes are not wrapped; ``minv`` is taken over all
configurations.  A planar chain rotated about its base has ``J(q + s e1) = diag(R(s), 1)
J(q)``, so ``J`` and the Hessians are evaluated at ``q1 = 0`` (their singular values and
``||Jd qd||`` do not depend on ``q1``), which makes wide ``q1`` ranges free.

Scopes and cost
---------------
``scope="segment"`` (default) evaluates the model at every piece's joint-box centre and is
the tight mode: the whole per-piece computation (interval IK, model entries at the centre,
Lipschitz margins, refined kinematic bounds) is one scalar casadi graph
(:func:`_piece_function`), mapped over the pieces and JIT-compiled.  For the per-joint form
at the checker's gains the torque bounds are compiled into the same graph
(:func:`_fused_function`; :func:`_interval_function` cuts an interval into its ``subdivide``
pieces and reduces them inside the graph).  The first pass screens every interval as one
piece (:func:`_screen_function`), takes the flagged ones at ``subdivide`` pieces, and refines
those that still fail: only the pieces that still fail are cut again
(:meth:`FeasibilityChecker._refine_pieces`).  With the SIMD kernels (:mod:`deformopt._native`)
that whole pass is one compiled call (its cost per piece is in the README's benchmark table;
large refinement rounds on ``DEFORMOPT_THREADS`` threads); on
casadi's JIT it is one call per stage and numpy in between, with the same reports.  The
bound of a piece uses the piece's own kinematic bounds, so it is never looser than the
step-by-step route (which takes the maxima over the interval's pieces first).  A check that
fails there is redone step by step (numpy arithmetic on the kernel's rows), which also writes
the reject's detail.
``scope="cells"`` looks the constants up in the precomputed task-cell table (no model
evaluation; a few hundred microseconds, but the cells' joint boxes are wide, so it is loose
and near-singular cells reject).  ``scope="region"`` uses the maxima over the whole region
(the paper's workspace constants; usable only for regions far from singular poses).

Sampled-data controller (``rate_hz``)
-------------------------------------
Users run the controller as a zero-order hold at ``rate_hz``: at the instants ``t_k = t0 +
k dt`` it samples the state and the reference, computes ``tau_k`` by the formula above and
holds it over ``[t_k, t_k + dt)`` (:func:`deformopt.simulate.simulate` models exactly this).
Within a period the plant sees ``qdd = qdd_d(t_k) + u_k + w(t)`` (same model; up to the two
``O(dt)`` effects under "Limits of the proof"), so with
``z = (e, ed dt)`` and ``x = omega dt``::

    z_{k+1} = Phi z_k - dt^2 int_0^1 (1 - s, 1) w(t_k + s dt) ds,
    Phi = [[1 - x^2/2, 1 - x], [-x^2, 1 - 2x]]        (kv = 2 omega, kp = omega^2)

and the commanded torque ``tau_k`` uses only ``e_k``, ``ed_k``, ``u_k = kp e_k + kv ed_k``
and the reference at ``t_k``.  The induced norms from ``w`` (any measurable signal, not only
held ones) to ``c^T z_k`` are exact sums over the past periods of the kernels
``c^T Phi^m (1 - s, 1)``: ``sum_m int_0^1 |a_m s + b_m| ds`` (L1; each integral of a linear
function in closed form) and ``(sum_m int (a_m s + b_m)^2 ds)^1/2`` (L2, paper mode, by
Cauchy-Schwarz).  ``Phi^m`` has the closed form ``s_m Phi - det s_{m-1} I`` (real poles
``0 < l2 < l1 < 1`` for ``x < 2 - sqrt 2``); the series is summed to ``60 / x`` terms and
its tail bounded with ``|s_m| <= m l1^(m-1)``.  Within a period, ``ed(t_k + s dt)`` has the
norm ``N(c_s) + s`` with ``N(c_s)`` convex in ``s``, so its supremum is at the sample
instants: the sampled bounds also bound the speeds between them.  The bounds are the
continuous-time ones times a factor of ``x`` alone (:func:`sampled_ratio`, tabulated on a
log grid of ``x`` in ``[1e-3, 0.5]`` and taken at the next grid point up; the factors rise
monotonically, which the table's construction checks): at 1 kHz 1.005 for ``|u|`` and 1.013
for ``|ed|`` at ``kp = 1369``, 1.008 / 1.018 at ``kp = 2500``, 1.08 / 1.20 at 100 Hz and
``kp = 1369``.  No bound is proven for ``x > OMEGA_DT_MAX = 0.5`` (the checker refuses such
gains and :func:`deformopt.tuning.retune` stays below them).  ``rate_hz=None`` (or ``inf``)
gives the continuous-time loop.  An initial error's response at the sample instants is
``c^T Phi^k z0``, bounded exactly per interval (:func:`_initial_terms_sampled`).

Initial error and gain switch
-----------------------------
``initial_error`` bounds ``|e(0)|``, ``|ed(0)|``; its decaying response is added (triangle
inequality).  ``holding_kp``: the robot was held (or tracked) up to the start by that PD
loop under the same disturbance class, unsaturated and long enough for its start-up transient
to decay.  With unchanged gains nothing is added: the error is the forced response of one
loop since holding began, inside the forced bounds.  After a switch to other gains the
start error lies inside the holding loop's forced bounds, whose response at the new gains is
added.

Limits of the proof
-------------------
Two effects of the sampling are of order ``dt`` and are *not* in the bound; the disturbance
class must cover them: the change of the reference acceleration within a period (the
controller holds ``qdd_d(t_k)``), and the change of the plant's ``M^-1 (tau_k - N)`` within a
period as the state moves.  Both vanish with ``dt`` and are small for the shipped robots
(README, "Guarantees").  The model must be the controller's model (the disturbance class covers
everything else).
"""

from __future__ import annotations

import base64
import copy
import enum
import functools
import logging
import math
import os
import threading
import time
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from .compiled import RowEvaluator
from ._validate import finite_array
from .bernstein import restriction_matrices
from .errors import InputError, RobotDescriptionError
from .models.effects import BoundRole, bound_part

__all__ = [
    "TERMS",
    "joint_limit_thresholds",
    "DisturbanceMode",
    "DisturbanceBound",
    "ErrorBounds",
    "error_bounds",
    "OMEGA_DT_MAX",
    "sampled_ratio",
    "max_kp_for_rate",
    "held_loop_rows",
    "RobotConstants",
    "compute_constants",
    "interval_ik",
    "FeasibilityStatus",
    "FeasibilityReport",
    "FeasibilityChecker",
    "check_feasibility",
    "interval_maxima",
    "LIBRARY_REGION_MARGIN",
]

logger = logging.getLogger(__name__)

#: Names of the torque-bound terms, in the order of :attr:`FeasibilityReport.terms`.
TERMS = ("inertial", "feedback", "coriolis", "gravity", "friction")

_U_L1 = 1.0 + 2.0 * math.exp(-2.0)  # L1 norm of the impulse response of (kv s + kp) G, critical damping
_E = math.e


def _quartic_product_weights() -> np.ndarray:
    """``W[i, k, m]``: control point ``m`` of the product of two quadratic Beziers (indices i, k)."""
    w = np.zeros((3, 3, 5))
    for i in range(3):
        for k in range(3):
            w[i, k, i + k] = math.comb(2, i) * math.comb(2, k) / math.comb(4, i + k)
    return w


_QUARTIC_W = _quartic_product_weights()


# ----------------------------------------------------------------------------- disturbance


class DisturbanceMode(str, enum.Enum):
    """Disturbance class the error bounds assume."""

    #: Amplitude bound per joint on the joint-acceleration disturbance, rad/s^2.
    LINF = "linf"
    #: The paper's energy bound ``||tau_d||_2 <= d`` (N m s^1/2), ``||w||_2 <= minv d``.
    PAPER = "paper"


@dataclass(frozen=True, eq=False)
class DisturbanceBound:
    """The disturbance the feasibility check is proven for.

    Attributes
    ----------
    mode : DisturbanceMode
        ``"linf"`` or ``"paper"`` (a string is accepted).
    bound : numpy.ndarray or float
        ``linf``: (dof,) amplitude bound ``delta`` of ``w = M^-1 tau_d`` in rad/s^2 (a scalar
        is broadcast when the checker is built); ``paper``: the energy bound ``d`` of
        ``||tau_d||_2`` in N m s^1/2.
    """

    mode: DisturbanceMode
    bound: object

    def __post_init__(self):
        try:
            mode = DisturbanceMode(self.mode)
        except ValueError:
            raise InputError(f"disturbance mode must be 'linf' or 'paper', got {self.mode!r}") from None
        object.__setattr__(self, "mode", mode)
        try:
            b = np.asarray(self.bound, dtype=float)
        except (TypeError, ValueError):
            raise InputError(f"disturbance bound must be numeric, got {self.bound!r}") from None
        if np.any(np.isnan(b)) or np.any(~np.isfinite(b)):
            raise InputError(f"disturbance bound must be finite (not NaN/inf), got {self.bound!r}")
        if np.any(b < 0):
            raise InputError(f"disturbance bound must be >= 0, got {self.bound!r}")
        if mode is DisturbanceMode.PAPER:
            if b.ndim != 0:
                raise InputError(f"the paper-mode disturbance bound d is one number (N m s^1/2), got shape {b.shape}")
            object.__setattr__(self, "bound", float(b))
        else:
            if b.ndim > 1:
                raise InputError(f"the linf disturbance bound is (dof,) rad/s^2 or a scalar, got shape {b.shape}")
            b = b.copy()
            b.setflags(write=False)
            object.__setattr__(self, "bound", b)

    @classmethod
    def linf(cls, delta) -> "DisturbanceBound":
        """Amplitude-bounded joint-acceleration disturbance ``|w_i| <= delta_i`` (rad/s^2)."""
        return cls(DisturbanceMode.LINF, delta)

    @classmethod
    def paper(cls, d: float) -> "DisturbanceBound":
        """The paper's energy-bounded disturbance torque ``||tau_d||_2 <= d``."""
        return cls(DisturbanceMode.PAPER, d)

    @classmethod
    def from_robot(cls, robot, mode="linf") -> "DisturbanceBound":
        """The robot description's documented default for ``mode``."""
        mode = DisturbanceMode(mode)
        return cls(mode, robot.disturbance.linf if mode is DisturbanceMode.LINF else robot.disturbance.paper)

    def to_dict(self) -> dict:
        b = self.bound
        return {"mode": self.mode.value, "bound": float(b) if np.ndim(b) == 0 else [float(v) for v in b]}


@dataclass(frozen=True, eq=False)
class ErrorBounds:
    """Forced-response tracking-error bounds per joint (no initial error).

    Attributes
    ----------
    e : numpy.ndarray, shape (dof,)
        ``sup |e_i|`` in rad.
    ed : numpy.ndarray, shape (dof,)
        ``sup |ed_i|`` in rad/s.
    u : numpy.ndarray, shape (dof,)
        ``sup |u_i|`` (PD output, rad/s^2) from the direct bound of ``(kv s + kp) G``.
    u_paper : numpy.ndarray, shape (dof,)
        The paper's looser ``kp_i sup|e_i| + kv_i sup|ed_i|`` (P33).
    """

    e: np.ndarray
    ed: np.ndarray
    u: np.ndarray
    u_paper: np.ndarray


def _check_gains(kp, kv, dof: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    kp = finite_array("kp", kp)
    kv = finite_array("kv", kv, shape=kp.shape)
    if kp.ndim != 1 or (dof is not None and kp.shape[0] != dof):
        raise InputError(f"kp and kv must have shape ({dof},), got {kp.shape}")
    if np.any(kp <= 0) or np.any(kv <= 0):
        raise InputError(f"PD gains must be positive, got kp = {kp.tolist()}, kv = {kv.tolist()}")
    crit = 2.0 * np.sqrt(kp)
    if np.any(np.abs(kv - crit) > 1e-6 * crit):
        raise InputError(
            f"the error bounds assume critically damped gains kv = 2 sqrt(kp): for kp = {kp.tolist()} "
            f"use kv = {crit.tolist()} (got {kv.tolist()})"
        )
    return kp, kv


def _forced(kp: np.ndarray, mode: DisturbanceMode, delta, minv: float, dt: float = 0.0):
    """Forced bounds (e, ed, u_direct, u_paper), broadcasting over leading axes of ``kp``.

    ``dt > 0``: the held (sampled-data) loop's bounds at the controller instants, the
    continuous-time ones times :func:`sampled_ratio`; ``inf`` where ``omega dt`` exceeds
    :data:`OMEGA_DT_MAX` (no bound is proven there, so such gains are never accepted).
    """
    w = np.sqrt(kp)
    if mode is DisturbanceMode.LINF:
        e = delta / kp
        ed = 2.0 * delta / (_E * w)
        u = _U_L1 * delta * np.ones_like(kp)
    else:
        s = minv * delta
        e = s / np.sqrt(4.0 * w**3)
        ed = s / np.sqrt(4.0 * w)
        u = s * np.sqrt(1.25 * w)
    if dt > 0:
        r = np.nan_to_num(sampled_ratio(w * dt, 0 if mode is DisturbanceMode.LINF else 1), nan=np.inf)
        e, ed, u = e * r[..., 0], ed * r[..., 1], u * r[..., 2]
    return e, ed, u, kp * e + 2.0 * w * ed


def error_bounds(kp, kv, disturbance: DisturbanceBound, *, minv: float = 1.0, rate_hz=None) -> ErrorBounds:
    """Tracking-error bounds of the critically damped PD loop under ``disturbance``.

    Parameters
    ----------
    kp, kv : array_like, shape (dof,)
        Gains (1/s^2, 1/s), ``kv = 2 sqrt(kp)``.
    disturbance : DisturbanceBound
    minv : float
        Upper bound of ``||M^-1||`` (paper mode only; :attr:`RobotConstants.minv`).
    rate_hz : float, optional
        Controller rate (Hz) of a zero-order-hold controller: the bounds are then those of the
        sampled-data loop (module docstring); ``None`` or ``inf``: continuous time.

    Returns
    -------
    ErrorBounds

    Raises
    ------
    InputError
        ``sqrt(kp) / rate_hz`` above :data:`OMEGA_DT_MAX` (no bound is proven there).
    """
    kp, kv = _check_gains(kp, kv)
    dt = _period(rate_hz)
    _check_omega_dt(kp, dt)
    delta = np.broadcast_to(disturbance.bound, kp.shape) if disturbance.mode is DisturbanceMode.LINF else disturbance.bound
    e, ed, u, up = _forced(kp, disturbance.mode, delta, float(minv), dt)
    return ErrorBounds(e=e, ed=ed, u=u, u_paper=up)


def _period(rate_hz) -> float:
    """Control period (s) of ``rate_hz``; 0.0 for continuous time (``None`` or ``inf``)."""
    if rate_hz is None:
        return 0.0
    try:
        r = float(rate_hz)
    except (TypeError, ValueError):
        raise InputError(f"rate_hz must be a number of Hz (or None for continuous time), got {rate_hz!r}") from None
    if math.isnan(r) or r <= 0:
        raise InputError(f"rate_hz must be > 0 Hz (or None / inf for continuous time), got {rate_hz!r}")
    return 0.0 if math.isinf(r) else 1.0 / r


def max_kp_for_rate(rate_hz) -> float:
    """Largest ``kp`` (1/s^2) whose sampled-data bounds are proven at ``rate_hz``: ``(OMEGA_DT_MAX rate_hz)^2``
    (``inf`` for continuous time)."""
    dt = _period(rate_hz)
    return math.inf if dt == 0 else (OMEGA_DT_MAX / dt) ** 2


def _check_omega_dt(kp: np.ndarray, dt: float) -> None:
    if dt > 0 and np.any(np.sqrt(kp) * dt > OMEGA_DT_MAX):
        raise InputError(
            f"kp = {np.round(kp, 1).tolist()} at {1.0 / dt:g} Hz gives omega dt = {np.round(np.sqrt(kp) * dt, 3).tolist()}; "
            f"the sampled-data torque bounds are proven for omega dt <= {OMEGA_DT_MAX} only: use kp <= "
            f"{(OMEGA_DT_MAX / dt) ** 2:.4g} or a faster controller"
        )


def _sup_abs_lin_exp(c: float, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``sup_{tau in [a, b]} |c - tau| e^-tau`` (stationary point at ``tau = c + 1``)."""
    f = lambda t: np.abs(c - t) * np.exp(-t)  # noqa: E731
    inside = (a <= c + 1.0) & (c + 1.0 <= b)
    return np.maximum(np.maximum(f(a), f(b)), np.where(inside, math.exp(-(c + 1.0)), 0.0))


def _sup_t_exp(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``sup_{tau in [a, b]} tau e^-tau`` (``a >= 0``)."""
    t = np.clip(1.0, a, b)
    return t * np.exp(-t)


def _initial_terms(t_grid: np.ndarray, kp: np.ndarray, e0: np.ndarray, ed0: np.ndarray):
    """Per-interval bounds (K, dof) of the homogeneous response to the initial error."""
    w = np.sqrt(kp)
    rel = t_grid - t_grid[0]
    a = rel[:-1, None] * w
    b = rel[1:, None] * w
    e0, ed0 = np.abs(e0), np.abs(ed0)
    te = _sup_t_exp(a, b)
    s1 = _sup_abs_lin_exp(1.0, a, b)
    e_h = e0 * (1.0 + a) * np.exp(-a) + ed0 * te / w
    ed_h = ed0 * s1 + w * e0 * te
    u_h = w * ed0 * _sup_abs_lin_exp(2.0, a, b) + w * w * e0 * s1
    return e_h, ed_h, u_h


# ----------------------------------------------------------------------------- sampled-data loop

#: Largest ``omega dt`` (``sqrt(kp) / rate_hz``) for which the sampled-data error bounds are
#: tabulated.  The held PD loop is stable up to ``omega dt ~ 1`` but its bounds grow fast
#: beyond 0.5 (the commanded-acceleration bound is 1.16x the continuous one at 0.5, 1.9x at
#: 0.7, unbounded near 1), and for ``omega dt < 2 - sqrt 2`` both closed-loop poles are real
#: and positive, which the closed forms below use.
OMEGA_DT_MAX = 0.5

# Tabulation grid of x = omega dt (log-spaced); below its first point the table's first value
# is used (the ratios rise monotonically from 1 at x = 0, checked when the table is built).
_X_GRID = np.geomspace(1e-3, OMEGA_DT_MAX, 400)


def _sampled_powers(x: np.ndarray, m: np.ndarray):
    """``s_m`` and ``det`` of the normalised held loop (``dt = 1``, ``omega = x``).

    The one-period transition of ``z = (e, ed dt)`` under the held PD output is
    ``Phi = [[1 - x^2/2, 1 - x], [-x^2, 1 - 2x]]`` with real eigenvalues
    ``l1 > l2 > 0`` (discriminant ``x^3 (2 + x/4)``), so by Cayley-Hamilton
    ``Phi^m = s_m Phi - det s_{m-1} I`` with ``s_m = (l1^m - l2^m) / (l1 - l2)``, evaluated
    without cancellation as ``l1^m (-expm1(m log(l2/l1))) / (l1 - l2)``.
    """
    tr = 2.0 - 2.0 * x - 0.5 * x * x
    det = 1.0 - 2.0 * x + 0.5 * x * x
    sep = x**1.5 * np.sqrt(2.0 + 0.25 * x)
    l1, l2 = 0.5 * (tr + sep), 0.5 * (tr - sep)
    with np.errstate(under="ignore"):
        s = np.exp(m * np.log(l1)) * -np.expm1(m * np.log(l2 / l1)) / sep
    return s, det, l1


def held_loop_rows(c, x, m):
    """``c^T Phi^m = (a_m, b_m)`` of the held PD loop, normalised to ``dt = 1``.

    Parameters
    ----------
    c : pair of array_like
        Row vector ``(c0, c1)`` acting on ``z = (e, ed dt)`` (broadcast with ``x`` and ``m``).
    x : array_like
        ``omega dt`` (``0 < x <= OMEGA_DT_MAX``).
    m : array_like
        Number of periods (``>= 0``).

    Returns
    -------
    a, b : numpy.ndarray
        The coefficients of ``e_0`` and ``ed_0 dt`` in ``c^T z_m`` for the unforced loop; a
        unit joint-acceleration disturbance held over one period enters ``z`` as
        ``-(1/2, 1) dt^2``.
    """
    s, det, _ = _sampled_powers(x, m)
    s1, _, _ = _sampled_powers(x, m - 1.0)
    s1 = np.where(m == 0, -1.0 / det, s1)  # s_{-1} = -1/det makes Phi^0 = I
    c0, c1 = c
    p00, p01, p10, p11 = 1.0 - 0.5 * x * x, 1.0 - x, -x * x, 1.0 - 2.0 * x
    a = s * (c0 * p00 + c1 * p10) - det * s1 * c0
    b = s * (c0 * p01 + c1 * p11) - det * s1 * c1
    return a, b


def _abs_lin_integral(a, b):
    """``int_0^1 |a s + b| ds`` elementwise (exact)."""
    full = np.abs(0.5 * a + b)
    with np.errstate(divide="ignore", invalid="ignore"):
        s0 = np.where(a != 0, -b / np.where(a != 0, a, 1.0), -1.0)
    cross = (s0 > 0) & (s0 < 1)
    return np.where(cross, 0.5 * (np.abs(b) * s0 + np.abs(a + b) * (1.0 - s0)), full)


def _sampled_norms(x: float) -> np.ndarray:
    """Exact induced norms of the held loop at ``omega dt = x`` (normalised: ``dt = 1``).

    Returns (2, 3): rows L1 (induced L-infinity gain) and L2 (L2 -> L-infinity gain, the
    kernel's L2 norm), columns ``e_k``, ``ed_k dt``, ``u_k dt^2`` at the sample instants, for a
    disturbance ``|w| <= 1`` resp. ``||w||_2 <= 1`` of any shape (not only held ones).  The
    kernel of period ``k - 1 - m`` is ``c^T Phi^m (1 - s, 1)`` on ``s in [0, 1]``; the series is
    summed to ``M`` terms and its tail bounded with ``|s_m| <= m l1^(m-1)``.
    """
    m_count = int(math.ceil(60.0 / x)) + 8
    m = np.arange(m_count, dtype=float)
    out = np.empty((2, 3))
    s, det, l1 = _sampled_powers(np.float64(x), np.float64(m_count))
    # Tail: ||c^T Phi^m||_1 <= ||c||_1 (|s_m| ||Phi||_inf + det |s_{m-1}|), and
    # sum_{m >= M} m l^(m-1) = (M l^(M-1) (1 - l) + l^M) / (1 - l)^2.
    phi_inf = max(abs(1.0 - 0.5 * x * x) + abs(1.0 - x), x * x + abs(1.0 - 2.0 * x))
    geo = (m_count * l1 ** (m_count - 2) * (1.0 - l1) + l1 ** (m_count - 1)) / (1.0 - l1) ** 2
    tail_unit = (phi_inf + det) * geo
    for j, c in enumerate(((1.0, 0.0), (0.0, 1.0), (x * x, 2.0 * x))):
        a, b = held_loop_rows(np.array(c, dtype=float), np.float64(x), m)
        tail = (abs(c[0]) + abs(c[1])) * tail_unit  # bounds sum of int |a s + b| <= |a| + |b|
        out[0, j] = float(np.sum(_abs_lin_integral(a, b))) + tail
        out[1, j] = math.sqrt(float(np.sum(a * a / 3.0 + a * b + b * b)) + tail * tail)
    return out


@functools.cache
def _sampled_ratio_table() -> np.ndarray:
    """(400, 2, 3): sampled / continuous-time error bound on :data:`_X_GRID` (>= 1).

    Continuous-time values in the same normalisation: L1 ``1/x^2, 2/(e x), 1 + 2/e^2``;
    L2 ``(4 x^3)^-1/2, (4 x)^-1/2, (5 x / 4)^1/2``.
    """
    rows = []
    for x in _X_GRID:
        cont = np.array([[1.0 / x**2, 2.0 / (_E * x), _U_L1], [(4.0 * x**3) ** -0.5, (4.0 * x) ** -0.5, (1.25 * x) ** 0.5]])
        rows.append(_sampled_norms(float(x)) / cont)
    table = np.maximum(np.array(rows), 1.0)  # the sampled loop is never better than the continuous one
    # Upper envelope between grid points: for x in (x_{j-1}, x_j] use max(R_{j-1}, R_j); a ratio
    # that rises with x (verified here) is bounded by R_j there.
    if np.any(np.diff(table, axis=0) < -1e-9):
        logger.warning("sampled-data error-bound ratios are not monotone in omega dt on the table grid")
    return np.maximum(table, np.vstack([table[:1], table[:-1]]))


def sampled_ratio(x, norm: int) -> np.ndarray:
    """Factor by which the held loop's error bounds exceed the continuous-time ones.

    Parameters
    ----------
    x : array_like
        ``omega dt = sqrt(kp) / rate_hz`` (any shape), ``0 <= x <= OMEGA_DT_MAX``; 0 means
        continuous time (factor 1).
    norm : {0, 1}
        0: amplitude (``linf``) bounds; 1: energy (``paper``) bounds.

    Returns
    -------
    numpy.ndarray, shape ``x.shape + (3,)``
        Factors for ``|e|``, ``|ed|``, ``|u|`` (each >= 1); NaN where ``x > OMEGA_DT_MAX``.
    """
    x = np.asarray(x, dtype=float)
    table = _sampled_ratio_table()[:, norm, :]
    j = np.clip(np.searchsorted(_X_GRID, x, side="left"), 0, _X_GRID.size - 1)
    out = table[j]
    out = np.where((x == 0)[..., None], 1.0, out)
    return np.where((x > OMEGA_DT_MAX * (1.0 + 1e-12))[..., None], np.nan, out)


def _initial_terms_sampled(t_grid: np.ndarray, kp: np.ndarray, e0: np.ndarray, ed0: np.ndarray, dt: float):
    """:func:`_initial_terms` for the held loop: per-interval bounds (K, ...) at the controller
    instants ``t_grid[0] + j dt`` from ``floor`` of an interval's start to ``ceil`` of its end.

    ``|c^T Phi^j z0| <= |a_j| |e0| + |b_j| |ed0| dt`` exactly on the samples up to
    ``j_cut = 40 / (omega dt)`` (capped at the motion's end); past it the response is below
    ``||c||_1 (||Phi||_inf + det) j l1^(j-1) ||z0||_inf``, decreasing there, which is used as one
    constant for every later sample.
    """
    kp = np.asarray(kp, dtype=float)
    if kp.ndim == 3:  # a batch (B, 1, dof) of gains, as the tuner passes it: (B, K, dof) out
        e0, ed0 = (np.broadcast_to(a, kp.shape)[:, 0, :] for a in (e0, ed0))
        out = _initial_terms_sampled(t_grid, kp[:, 0, :], e0, ed0, dt)
        return tuple(np.moveaxis(a, 0, 1) for a in out)
    x = np.sqrt(kp) * dt
    e0 = np.abs(np.broadcast_to(e0, kp.shape))
    v0 = np.abs(np.broadcast_to(ed0, kp.shape)) * dt
    rel = (t_grid - t_grid[0]) / dt
    ka = np.floor(rel[:-1] + 1e-9).astype(np.int64)
    kb = np.ceil(rel[1:] - 1e-9).astype(np.int64)
    n_last = int(kb[-1])
    x_min = float(np.min(x))
    cut = min(n_last, int(math.ceil(40.0 / max(x_min, 1e-6))))
    j = np.arange(cut + 1, dtype=float).reshape((-1,) + (1,) * x.ndim)
    outs = []
    for c in ((1.0, 0.0), (0.0, 1.0), (x * x, 2.0 * x)):
        a, b = held_loop_rows(c, x, j)
        v = np.abs(a) * e0 + np.abs(b) * v0  # (cut + 1,) + kp.shape
        k_lo = np.minimum(ka, cut)
        peak = np.maximum(np.maximum.reduceat(v, k_lo, axis=0), v[np.minimum(kb, cut)])
        if cut < n_last:
            _, det, l1 = _sampled_powers(x, np.float64(cut))
            phi_inf = np.maximum(np.abs(1.0 - 0.5 * x * x) + np.abs(1.0 - x), x * x + np.abs(1.0 - 2.0 * x))
            env = (np.abs(c[0]) + np.abs(c[1])) * (phi_inf + det) * cut * l1 ** (cut - 1) * np.maximum(e0, v0)
            peak = np.where((kb > cut).reshape((-1,) + (1,) * x.ndim), np.maximum(peak, env), peak)
        outs.append(peak)
    e_h, v_h, u_h = outs
    return e_h, v_h / dt, u_h / (dt * dt)


# ----------------------------------------------------------------------------- kinematics


def _cos_range(lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exact range of ``cos`` over ``[lo, hi]`` (elementwise)."""
    two_pi = 2.0 * np.pi
    c_lo, c_hi = np.cos(lo), np.cos(hi)
    vmin, vmax = np.minimum(c_lo, c_hi), np.maximum(c_lo, c_hi)
    has_max = two_pi * np.ceil(lo / two_pi) <= hi
    has_min = np.pi + two_pi * np.ceil((lo - np.pi) / two_pi) <= hi
    return np.where(has_min, -1.0, vmin), np.where(has_max, 1.0, vmax)


def _dist_range(lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Range of ``|s|`` for ``s`` in ``[lo, hi]``."""
    dmin = np.maximum(0.0, np.maximum(lo, -hi))
    dmax = np.maximum(np.abs(lo), np.abs(hi))
    return dmin, dmax


def interval_ik(robot, box) -> tuple[np.ndarray, np.ndarray]:
    """Sound joint ranges of the set of task poses in a box (interval IK of a planar chain).

    Parameters
    ----------
    robot : Robot
        A planar 2R or 3R chain (task ``(x, y)`` or ``(x, y, phi)``).
    box : array_like, shape (N, dim, 2)
        Task-space boxes (m, m[, rad]): lower and upper bound per coordinate.

    Returns
    -------
    q_box : numpy.ndarray, shape (N, dof, 2)
        For every reachable pose ``x`` in box ``n``, ``IK(x)`` (on the configured elbow branch,
        up to multiples of 2 pi in ``q1`` and ``q3``) lies in ``q_box[n]`` (rad).
    reachable : numpy.ndarray of bool, shape (N,)
        False when no pose of the box is reachable (``q_box`` is NaN there).
    """
    kin = robot.kinematics
    box = finite_array("box", box)
    dof = kin.dof
    if box.ndim != 3 or box.shape[1:] != (dof, 2):
        raise InputError(f"box must have shape (N, {dof}, 2), got {box.shape}")
    l = kin.link_lengths
    if dof == 3:
        phi_lo, phi_hi = box[:, 2, 0], box[:, 2, 1]
        c_lo, c_hi = _cos_range(phi_lo, phi_hi)
        s_lo, s_hi = _cos_range(phi_lo - np.pi / 2, phi_hi - np.pi / 2)
        wx_lo, wx_hi = box[:, 0, 0] - l[2] * c_hi, box[:, 0, 1] - l[2] * c_lo
        wy_lo, wy_hi = box[:, 1, 0] - l[2] * s_hi, box[:, 1, 1] - l[2] * s_lo
    else:
        wx_lo, wx_hi, wy_lo, wy_hi = box[:, 0, 0], box[:, 0, 1], box[:, 1, 0], box[:, 1, 1]
    dx_min, dx_max = _dist_range(wx_lo, wx_hi)
    dy_min, dy_max = _dist_range(wy_lo, wy_hi)
    r2_lo, r2_hi = dx_min**2 + dy_min**2, dx_max**2 + dy_max**2
    den = 2.0 * l[0] * l[1]
    c2_lo, c2_hi = (r2_lo - l[0] ** 2 - l[1] ** 2) / den, (r2_hi - l[0] ** 2 - l[1] ** 2) / den
    reachable = (c2_lo <= 1.0) & (c2_hi >= -1.0)
    a2_lo = np.arccos(np.clip(c2_hi, -1.0, 1.0))  # |q2| range: acos is decreasing
    a2_hi = np.arccos(np.clip(c2_lo, -1.0, 1.0))
    if kin.elbow > 0:
        q2_lo, q2_hi = a2_lo, a2_hi
    else:
        q2_lo, q2_hi = -a2_hi, -a2_lo
    # Direction of the wrist point: a box not containing the base spans less than pi, with its
    # extreme directions at corners; relative to the centre direction there is no wrap.
    cx, cy = 0.5 * (wx_lo + wx_hi), 0.5 * (wy_lo + wy_hi)
    ac = np.arctan2(cy, cx)
    corners = [(wx_lo, wy_lo), (wx_lo, wy_hi), (wx_hi, wy_lo), (wx_hi, wy_hi)]
    rel = np.stack([np.angle(np.exp(1j * (np.arctan2(y, x) - ac))) for x, y in corners])
    contains = (wx_lo <= 0) & (wx_hi >= 0) & (wy_lo <= 0) & (wy_hi >= 0)
    al_lo = np.where(contains, ac - np.pi, ac + rel.min(axis=0))
    al_hi = np.where(contains, ac + np.pi, ac + rel.max(axis=0))
    # beta(q2) = atan2(l2 sin q2, l1 + l2 cos q2) is continuous on one elbow branch; stationary
    # where cos q2 = -l2 / l1.
    beta = lambda q2: np.arctan2(l[1] * np.sin(q2), l[0] + l[1] * np.cos(q2))  # noqa: E731
    cand = [beta(q2_lo), beta(q2_hi)]
    if l[1] <= l[0]:
        qs = kin.elbow * math.acos(-l[1] / l[0])
        inside = (q2_lo <= qs) & (qs <= q2_hi)
        bs = beta(np.full_like(q2_lo, qs))
        cand.append(np.where(inside, bs, cand[0]))
    cand = np.stack(cand)
    b_lo, b_hi = cand.min(axis=0), cand.max(axis=0)
    q1_lo, q1_hi = al_lo - b_hi, al_hi - b_lo
    cols = [(q1_lo, q1_hi), (q2_lo, q2_hi)]
    if dof == 3:
        # q1 + q2 = alpha + gamma(q2), gamma = q2 - beta(q2), stationary where cos q2 = -l1 / l2:
        # much tighter than adding the q1 and q2 ranges (they move together).
        gamma = lambda q2: q2 - beta(q2)  # noqa: E731
        gc = [gamma(q2_lo), gamma(q2_hi)]
        if l[0] <= l[1]:
            qs = kin.elbow * math.acos(-l[0] / l[1])
            inside = (q2_lo <= qs) & (qs <= q2_hi)
            gc.append(np.where(inside, gamma(np.full_like(q2_lo, qs)), gc[0]))
        gc = np.stack(gc)
        q12_lo, q12_hi = al_lo + gc.min(axis=0), al_hi + gc.max(axis=0)
        cols.append((phi_lo - q12_hi, phi_hi - q12_lo))
    q_box = np.stack([np.stack(c, axis=-1) for c in cols], axis=1)
    q_box[~reachable] = np.nan
    return q_box, reachable


# ----------------------------------------------------------------------------- constants

# Table columns: -sigma (so that every column is a maximum), j, then per joint m_i, c_i, g_i,
# then the all-joint m, c, g.
def _columns(dof: int) -> dict:
    return {
        "negsig": 0,
        "j": 1,
        "m_row": slice(2, 2 + dof),
        "c_row": slice(2 + dof, 2 + 2 * dof),
        "g_row": slice(2 + 2 * dof, 2 + 3 * dof),
        "m": 2 + 3 * dof,
        "c": 3 + 3 * dof,
        "g": 4 + 3 * dof,
    }


def _entry_functions(robot):
    """casadi functions of the stacked entries (M, Gamma, G, J, H) and of their q-derivatives."""
    n = robot.dof
    q = ca.SX.sym("q", n)
    M = robot.functions.M(q)
    dM = [ca.jacobian(M[:, j], q) for j in range(n)]  # dM[j][i, k] = dM_ij / dq_k
    gam = [0.5 * (dM[j][i, k] + dM[k][i, j] - dM[j][k, i]) for i in range(n) for j in range(n) for k in range(n)]
    G = robot.functions.G(q)
    x = robot.functions.fk(q)
    # A planar chain rotated about its base joint has J(q + s e1) = diag(R(s), 1) J(q): the
    # singular values of J and ||Jd qd|| do not depend on q1.  Evaluating J and the Hessians at
    # q1 = 0 makes their Lipschitz constant along q1 zero, so wide q1 ranges cost nothing.
    at0 = lambda e: ca.substitute(e, q[0], ca.SX(0.0))  # noqa: E731
    J = at0(ca.jacobian(x, q))
    H = [at0(ca.hessian(x[a], q)[0]) for a in range(n)]
    # Row-major stacking so numpy reshapes match the math indices.
    entries = ca.vertcat(ca.vec(M.T), *gam, G, ca.vec(J.T), *[ca.vec(h.T) for h in H])
    opts = {"cse": True}
    f = ca.Function("entries", [q], [entries], opts)
    df = ca.Function("entries_dq", [q], [ca.jacobian(entries, q)], opts)
    return f, df


def _split(values: np.ndarray, n: int):
    """(N, n_entries) -> M (N,n,n), Gamma (N,n,n,n), G (N,n), J (N,n,n), H (N,n,n,n)."""
    o = 0
    out = []
    for shape in ((n, n), (n, n, n), (n,), (n, n), (n, n, n)):
        size = int(np.prod(shape))
        out.append(values[:, o : o + size].reshape((values.shape[0],) + shape))
        o += size
    return out


def _check_trig_degree(fun: ca.Function, dof: int, rng) -> None:
    """Harmonics >= 2 of every entry along random coordinate lines must vanish (see module doc)."""
    n_pts = 7
    base = rng.uniform(-np.pi, np.pi, (4, dof))
    ang = 2 * np.pi * np.arange(n_pts) / n_pts
    pts = []
    for j in range(dof):
        p = np.repeat(base, n_pts, axis=0)
        p[:, j] += np.tile(ang, base.shape[0])
        pts.append(p)
    vals = fun(np.concatenate(pts))  # (dof * 4 * n_pts, n_e)
    vals = vals.reshape(dof * base.shape[0], n_pts, -1)
    spec = np.abs(np.fft.rfft(vals, axis=1))
    scale = np.maximum(spec.max(axis=(0, 1)), 1e-12 * spec.max() + 1e-300)
    rel_high = (spec[:, 2:, :].max(axis=(0, 1)) / scale).max()
    if rel_high > 1e-8:
        raise RobotDescriptionError(
            "the robot model has terms that are not trigonometric polynomials of degree <= 1 per joint angle; "
            "the proven Lipschitz constants of compute_constants do not apply to it (relative harmonic-2+ "
            f"amplitude {rel_high:.2g}); use a planar-chain model"
        )


def _sym_eigvals(a: np.ndarray) -> np.ndarray:
    """Eigenvalues (ascending) of symmetric matrices (..., n, n), closed form for n <= 3.

    numpy's batched LAPACK call costs microseconds per 3x3 matrix, which dominated the online
    check; the closed forms (2x2 directly, 3x3 by the trigonometric method) are a few array
    operations, exact to rounding.
    """
    n = a.shape[-1]
    if n == 1:
        return a[..., 0]
    if n == 2:
        m = 0.5 * (a[..., 0, 0] + a[..., 1, 1])
        r = np.hypot(0.5 * (a[..., 0, 0] - a[..., 1, 1]), a[..., 0, 1])
        return np.stack([m - r, m + r], axis=-1)
    if n != 3:
        return np.linalg.eigvalsh(a)
    p1 = a[..., 0, 1] ** 2 + a[..., 0, 2] ** 2 + a[..., 1, 2] ** 2
    q = (a[..., 0, 0] + a[..., 1, 1] + a[..., 2, 2]) / 3.0
    d0, d1, d2 = a[..., 0, 0] - q, a[..., 1, 1] - q, a[..., 2, 2] - q
    p = np.sqrt((d0 * d0 + d1 * d1 + d2 * d2 + 2.0 * p1) / 6.0)
    safe = np.where(p > 0, p, 1.0)
    b01, b02, b12 = a[..., 0, 1] / safe, a[..., 0, 2] / safe, a[..., 1, 2] / safe
    e0, e1, e2 = d0 / safe, d1 / safe, d2 / safe
    det = e0 * (e1 * e2 - b12 * b12) - b01 * (b01 * e2 - b12 * b02) + b02 * (b01 * b12 - e1 * b02)
    phi = np.arccos(np.clip(0.5 * det, -1.0, 1.0)) / 3.0
    hi = q + 2.0 * p * np.cos(phi)
    lo = q + 2.0 * p * np.cos(phi + 2.0 * np.pi / 3.0)
    return np.stack([lo, 3.0 * q - hi - lo, hi], axis=-1)


# Relative allowance for rounding in the closed forms (kept on the safe side of every bound).
# The trigonometric 3x3 method loses accuracy where two eigenvalues meet: acos is evaluated
# near +-1, where a rounding error eps in its argument moves the angle by sqrt(2 eps), so the
# eigenvalues move by up to about 2 p sqrt(20 eps) / 3 ~ 5e-8 p (p <= the spectral radius);
# 1e-7 of the largest magnitude covers it.
_ROUND = 1e-7


def _spectral_sym(a: np.ndarray) -> np.ndarray:
    """Spectral norm of symmetric matrices (..., n, n) (rounded up)."""
    ev = _sym_eigvals(a)
    return np.maximum(np.abs(ev[..., 0]), np.abs(ev[..., -1])) * (1.0 + _ROUND)


def _singular_extremes(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(smallest, largest) singular values of square matrices (..., n, n), rounded outward."""
    ev = _sym_eigvals(np.swapaxes(a, -1, -2) @ a)
    top = np.maximum(ev[..., -1], 0.0)
    # Eigenvalues of A^T A carry an absolute rounding error of up to _ROUND ||A||^2 (above).
    lo = np.sqrt(np.maximum(ev[..., 0] - _ROUND * top, 0.0))
    return lo, np.sqrt(top) * (1.0 + _ROUND)


def _inv_small(a: np.ndarray) -> np.ndarray:
    """Inverses of (..., n, n) matrices, closed form (adjugate) for n <= 3."""
    n = a.shape[-1]
    if n == 2:
        det = a[..., 0, 0] * a[..., 1, 1] - a[..., 0, 1] * a[..., 1, 0]
        adj = np.stack([np.stack([a[..., 1, 1], -a[..., 0, 1]], -1), np.stack([-a[..., 1, 0], a[..., 0, 0]], -1)], -2)
        return adj / det[..., None, None]
    if n == 3:
        c0 = np.cross(a[..., 1, :], a[..., 2, :])
        c1 = np.cross(a[..., 2, :], a[..., 0, :])
        c2 = np.cross(a[..., 0, :], a[..., 1, :])
        det = np.sum(a[..., 0, :] * c0, axis=-1)
        return np.stack([c0, c1, c2], axis=-1) / det[..., None, None]
    return np.linalg.inv(a)


def _fro(a: np.ndarray, axes) -> np.ndarray:
    return np.sqrt(np.sum(a * a, axis=axes))


def _box_rows(f: ca.Function, lipschitz: np.ndarray, centre: np.ndarray, half: np.ndarray, *, with_jacobian: bool = False):
    """Table rows (N, n_columns) of joint boxes ``centre +- half`` (N, dof).

    Each column is its value at the centre plus ``lipschitz @ half`` (the column-wise
    Lipschitz constants of :func:`_lipschitz_columns`).  With ``with_jacobian`` also the
    Jacobian at the centre with ``q1 = 0`` (N, dof, dof).
    """
    n = centre.shape[1]
    M, Gam, G, J, H = _split(f(centre), n)
    cols = _columns(n)
    out = np.empty((centre.shape[0], 5 + 3 * n))
    out[:, cols["negsig"]] = -_singular_extremes(J)[0]
    out[:, cols["j"]] = _fro(_spectral_sym(H), -1)
    out[:, cols["m_row"]] = _fro(M, -1)
    out[:, cols["c_row"]] = _spectral_sym(Gam)
    out[:, cols["g_row"]] = np.abs(G)
    out[:, cols["m"]] = _spectral_sym(M)
    out[:, cols["c"]] = _fro(out[:, cols["c_row"]], -1)
    out[:, cols["g"]] = _fro(out[:, cols["g_row"]], -1)
    out += half @ lipschitz.T
    return (out, J, H, M) if with_jacobian else out


def _lipschitz_columns(d_all: np.ndarray, n: int, factor: float) -> np.ndarray:
    """Column-wise Lipschitz constants (n_columns, dof) from torus samples of the entry derivatives.

    ``d_all`` (N, n_entries, dof) holds ``d entry / d q_j``.  For every column the constant
    along ``q_j`` bounds ``sup ||d A / d q_j||`` in the column's norm (spectral for matrices,
    Euclidean for rows, absolute value for scalars), from the samples times the Bernstein
    factor; derived columns (``j``, ``c``, ``g``) combine them by Minkowski's inequality.
    """
    blocks = _split(np.moveaxis(d_all, -1, 1).reshape(-1, d_all.shape[1]), n)
    N = d_all.shape[0]
    dM, dGam, dG, dJ, dH = (b.reshape((N, n) + b.shape[1:]) for b in blocks)  # axis 1 = q_j
    cols = _columns(n)
    lip = np.zeros((5 + 3 * n, n))
    lip[cols["negsig"]] = _singular_extremes(dJ)[1].max(axis=0)
    lam_h = _spectral_sym(dH).max(axis=0).T  # (a, j)
    lip[cols["j"]] = _fro(lam_h, 0)
    lip[cols["m_row"]] = _fro(dM, -1).max(axis=0).T
    lip[cols["c_row"]] = _spectral_sym(dGam).max(axis=0).T
    lip[cols["g_row"]] = np.abs(dG).max(axis=0).T
    lip[cols["m"]] = _spectral_sym(dM).max(axis=0)
    lip[cols["c"]] = _fro(lip[cols["c_row"]], 0)
    lip[cols["g"]] = _fro(lip[cols["g_row"]], 0)
    return lip * factor


def _friction_params(robot) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(viscous v, speed-independent friction k, torque gain) per joint, from the parts in the
    torque bound that the model's effects declare (:func:`deformopt.models.effects.bound_part`,
    which refuses an effect that declares none or one the proof does not cover)."""
    n = robot.dof
    v, k, gain = np.zeros(n), np.zeros(n), np.ones(n)
    for e in robot.effects:
        part = bound_part(e)
        if part.role is BoundRole.FRICTION:
            v = v + (np.asarray(getattr(e, part.viscous), float) if part.viscous else 0.0)
            k = k + (np.asarray(getattr(e, part.coulomb), float) if part.coulomb else 0.0)
        elif part.role is BoundRole.GAIN:
            gain = gain * np.asarray(getattr(e, part.gain), float)
    return v, k, gain


def _round_up32(a: np.ndarray) -> np.ndarray:
    """float32 copy rounded toward +inf (keeps upper bounds upper bounds)."""
    b = a.astype(np.float32)
    low = np.isfinite(a) & (b.astype(float) < a)
    b[low] = np.nextafter(b[low], np.float32(np.inf))
    return b


# ----------------------------------------------------------------------------- fused online kernel
#
# The tight check (scope="segment") bounds every piece of the deformed trajectory from its
# Bezier control points alone.  Doing that with numpy costs a few hundred array operations on
# small (P, 3, 3) arrays, i.e. milliseconds of interpreter overhead.  The kernel below is the
# same arithmetic (interval IK, entries at the joint-box centre, Lipschitz margins, refined
# kinematic bounds) written once as a scalar casadi SX graph per piece, mapped over the pieces
# and JIT-compiled: one call per check.  ``tests/test_feasibility.py`` checks it against the
# numpy implementation (``_piece_rows`` + ``_refined_kinematics``), which stays as the
# reference and serves objects without control points.


def _sx_fmax(vals):
    out = vals[0]
    for v in vals[1:]:
        out = ca.fmax(out, v)
    return out


def _sx_fmin(vals):
    out = vals[0]
    for v in vals[1:]:
        out = ca.fmin(out, v)
    return out


def _sx_norm(vals):
    return ca.sqrt(sum(v * v for v in vals))


def _sx_sym_eigvals(a):
    """Extreme eigenvalues (lo, hi) of a symmetric matrix given as nested lists (n <= 3), as in :func:`_sym_eigvals`."""
    n = len(a)
    if n == 1:
        return a[0][0], a[0][0]
    if n == 2:
        m = 0.5 * (a[0][0] + a[1][1])
        d = 0.5 * (a[0][0] - a[1][1])
        r = ca.sqrt(d * d + a[0][1] * a[0][1])
        return m - r, m + r
    p1 = a[0][1] ** 2 + a[0][2] ** 2 + a[1][2] ** 2
    q = (a[0][0] + a[1][1] + a[2][2]) / 3.0
    d0, d1, d2 = a[0][0] - q, a[1][1] - q, a[2][2] - q
    p = ca.sqrt((d0 * d0 + d1 * d1 + d2 * d2 + 2.0 * p1) / 6.0)
    safe = ca.if_else(p > 0, p, 1.0)
    b01, b02, b12 = a[0][1] / safe, a[0][2] / safe, a[1][2] / safe
    e0, e1, e2 = d0 / safe, d1 / safe, d2 / safe
    det = e0 * (e1 * e2 - b12 * b12) - b01 * (b01 * e2 - b12 * b02) + b02 * (b01 * b12 - e1 * b02)
    phi = ca.acos(ca.fmin(ca.fmax(0.5 * det, -1.0), 1.0)) / 3.0
    return q + 2.0 * p * ca.cos(phi + 2.0 * np.pi / 3.0), q + 2.0 * p * ca.cos(phi)


def _sx_spectral_sym(a):
    lo, hi = _sx_sym_eigvals(a)
    return ca.fmax(ca.fabs(lo), ca.fabs(hi)) * (1.0 + _ROUND)


def _sx_matmul(a, b):
    return [[sum(a[i][k] * b[k][j] for k in range(len(b))) for j in range(len(b[0]))] for i in range(len(a))]


def _sx_transpose(a):
    return [list(r) for r in zip(*a)]


def _sx_singular_extremes(a):
    ev_lo, ev_hi = _sx_sym_eigvals(_sx_matmul(_sx_transpose(a), a))
    top = ca.fmax(ev_hi, 0.0)
    return ca.sqrt(ca.fmax(ev_lo - _ROUND * top, 0.0)), ca.sqrt(top) * (1.0 + _ROUND)


def _sx_inv(a):
    n = len(a)
    if n == 1:
        return [[1.0 / a[0][0]]]
    if n == 2:
        det = a[0][0] * a[1][1] - a[0][1] * a[1][0]
        return [[a[1][1] / det, -a[0][1] / det], [-a[1][0] / det, a[0][0] / det]]

    def cross(u, v):
        return [u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0]]

    c0, c1, c2 = cross(a[1], a[2]), cross(a[2], a[0]), cross(a[0], a[1])
    det = sum(a[0][k] * c0[k] for k in range(3))
    return [[c0[i] / det, c1[i] / det, c2[i] / det] for i in range(3)]


def _sx_cos_range(lo, hi):
    two_pi = 2.0 * np.pi
    c_lo, c_hi = ca.cos(lo), ca.cos(hi)
    has_max = two_pi * ca.ceil(lo / two_pi) <= hi
    has_min = np.pi + two_pi * ca.ceil((lo - np.pi) / two_pi) <= hi
    return ca.if_else(has_min, -1.0, ca.fmin(c_lo, c_hi)), ca.if_else(has_max, 1.0, ca.fmax(c_lo, c_hi))


def _sx_interval_ik(kin, lo, hi):
    """:func:`interval_ik` of one task box (lists of SX scalars): (q_lo, q_hi, reachable)."""
    n = kin.dof
    l = [float(v) for v in kin.link_lengths]
    if n == 3:
        c_lo, c_hi = _sx_cos_range(lo[2], hi[2])
        s_lo, s_hi = _sx_cos_range(lo[2] - np.pi / 2, hi[2] - np.pi / 2)
        wx_lo, wx_hi = lo[0] - l[2] * c_hi, hi[0] - l[2] * c_lo
        wy_lo, wy_hi = lo[1] - l[2] * s_hi, hi[1] - l[2] * s_lo
    else:
        wx_lo, wx_hi, wy_lo, wy_hi = lo[0], hi[0], lo[1], hi[1]

    def dist_range(a, b):
        return ca.fmax(0.0, ca.fmax(a, -b)), ca.fmax(ca.fabs(a), ca.fabs(b))

    dx_min, dx_max = dist_range(wx_lo, wx_hi)
    dy_min, dy_max = dist_range(wy_lo, wy_hi)
    den = 2.0 * l[0] * l[1]
    c2_lo = (dx_min**2 + dy_min**2 - l[0] ** 2 - l[1] ** 2) / den
    c2_hi = (dx_max**2 + dy_max**2 - l[0] ** 2 - l[1] ** 2) / den
    reachable = ca.logic_and(c2_lo <= 1.0, c2_hi >= -1.0)
    clip = lambda v: ca.fmin(ca.fmax(v, -1.0), 1.0)  # noqa: E731
    a2_lo, a2_hi = ca.acos(clip(c2_hi)), ca.acos(clip(c2_lo))
    q2_lo, q2_hi = (a2_lo, a2_hi) if kin.elbow > 0 else (-a2_hi, -a2_lo)
    cx, cy = 0.5 * (wx_lo + wx_hi), 0.5 * (wy_lo + wy_hi)
    ac = ca.atan2(cy, cx)
    # A corner's direction relative to the centre's, wrapped to (-pi, pi] like numpy's
    # angle(exp(1j (atan2(y, x) - ac))), with one atan2 instead of four trig calls.
    rel = [ca.atan2(cx * y - cy * x, cx * x + cy * y) for x, y in ((wx_lo, wy_lo), (wx_lo, wy_hi), (wx_hi, wy_lo), (wx_hi, wy_hi))]
    contains = ca.logic_and(ca.logic_and(wx_lo <= 0, wx_hi >= 0), ca.logic_and(wy_lo <= 0, wy_hi >= 0))
    al_lo = ca.if_else(contains, ac - np.pi, ac + _sx_fmin(rel))
    al_hi = ca.if_else(contains, ac + np.pi, ac + _sx_fmax(rel))
    beta = lambda q2: ca.atan2(l[1] * ca.sin(q2), l[0] + l[1] * ca.cos(q2))  # noqa: E731
    cand = [beta(q2_lo), beta(q2_hi)]
    if l[1] <= l[0]:
        qs = kin.elbow * math.acos(-l[1] / l[0])
        cand.append(ca.if_else(ca.logic_and(q2_lo <= qs, qs <= q2_hi), beta(ca.SX(qs)), cand[0]))
    q_lo, q_hi = [al_lo - _sx_fmax(cand), q2_lo], [al_hi - _sx_fmin(cand), q2_hi]
    if n == 3:
        gamma = lambda q2: q2 - beta(q2)  # noqa: E731
        gc = [gamma(q2_lo), gamma(q2_hi)]
        if l[0] <= l[1]:
            qs = kin.elbow * math.acos(-l[0] / l[1])
            gc.append(ca.if_else(ca.logic_and(q2_lo <= qs, qs <= q2_hi), gamma(ca.SX(qs)), gc[0]))
        q_lo.append(lo[2] - (al_hi + _sx_fmax(gc)))
        q_hi.append(hi[2] - (al_lo + _sx_fmin(gc)))
    return q_lo, q_hi, reachable


def _piece_layout(n: int) -> dict:
    """Column layout of the fused kernel's output per piece."""
    nc = 5 + 3 * n
    o = {"outside": 0, "rows": slice(1, 1 + nc)}
    o["qd"] = 1 + nc
    o["qd_joint"] = slice(2 + nc, 2 + nc + n)
    o["qdd"] = 2 + nc + n
    o["qdd_joint"] = slice(3 + nc + n, 3 + nc + 2 * n)
    o["m_abs"] = slice(3 + nc + 2 * n, 3 + nc + 2 * n + n * n)
    end = 3 + nc + 2 * n + n * n
    # The joint range as (-q_lo, q_hi), so the max over a piece's sub-pieces is their hull.
    o["neg_q_lo"] = slice(end, end + n)
    o["q_hi"] = slice(end + n, end + 2 * n)
    o["size"] = end + 2 * n
    return o


def _piece_function(robot) -> ca.Function:
    """The fused per-piece kernel as a scalar SX function.

    Input ``z`` = (control points (4, dof) row-major, piece duration h, Lipschitz table
    (n_columns, dof) row-major, task box (dof, 2) row-major, sigma_tol); output
    laid out as :func:`_piece_layout`: outside flag (1.0: the box leaves the region or no pose
    of it is reachable), the constants row, ``||qd||``, ``|qd_i|``, ``||qdd||``, ``|qdd_i|``
    bounds, the entry bounds ``|M_ij|`` and the joint range.  Kinematic bounds are NaN where the
    piece may be singular, everything is NaN where it is unreachable (NaN propagates through
    the max over pieces, so such an interval can never borrow a bound from its other pieces).

    The joint range is shifted by a multiple of 2 pi so that its centre is within pi of the
    middle of the joint limits (so the hull over pieces stays in one branch).
    """
    n = robot.dof
    nc = 5 + 3 * n
    cols = _columns(n)
    z = ca.SX.sym("z", 4 * n + 1 + nc * n + 2 * n + 1)
    ctrl = [[z[m * n + d] for d in range(n)] for m in range(4)]
    h = z[4 * n]
    o = 4 * n + 1
    lip = [[z[o + c * n + j] for j in range(n)] for c in range(nc)]
    o += nc * n
    box = [(z[o + 2 * d], z[o + 2 * d + 1]) for d in range(n)]
    tol = z[o + 2 * n]
    lo = [_sx_fmin([ctrl[m][d] for m in range(4)]) for d in range(n)]
    hi = [_sx_fmax([ctrl[m][d] for m in range(4)]) for d in range(n)]
    outside = 0
    for d in range(n):
        outside = ca.logic_or(outside, ca.logic_or(lo[d] < box[d][0] - 1e-9, hi[d] > box[d][1] + 1e-9))
    q_lo, q_hi, reach = _sx_interval_ik(robot.kinematics, lo, hi)
    centre = [0.5 * (a + b) for a, b in zip(q_lo, q_hi)]
    r = [0.5 * (b - a) for a, b in zip(q_lo, q_hi)]
    ent = _entry_functions(robot)[0](ca.vertcat(*centre))
    k = 0

    def take(shape):
        nonlocal k
        size = int(np.prod(shape))
        vals = [ent[k + s] for s in range(size)]
        k += size
        for dim in reversed(shape[1:]):  # row-major nesting
            vals = [vals[s : s + dim] for s in range(0, len(vals), dim)]
        return vals

    M, Gam, G, J0, H0 = take((n, n)), take((n, n, n)), take((n,)), take((n, n)), take((n, n, n))
    # Constants row at the centre plus the Lipschitz margin (as _box_rows).
    row = [None] * nc
    sig_p, sv_max = _sx_singular_extremes(J0)
    row[cols["negsig"]] = -sig_p
    j_p = _sx_norm([_sx_spectral_sym(H0[a]) for a in range(n)])
    row[cols["j"]] = j_p
    m_row = cols["m_row"].start
    c_row = cols["c_row"].start
    g_row = cols["g_row"].start
    for i in range(n):
        row[m_row + i] = _sx_norm(M[i])
        row[c_row + i] = _sx_spectral_sym(Gam[i])
        row[g_row + i] = ca.fabs(G[i])
    row[cols["m"]] = _sx_spectral_sym(M)
    row[cols["c"]] = _sx_norm(row[c_row : c_row + n])
    row[cols["g"]] = _sx_norm(row[g_row : g_row + n])
    dot = lambda a, b: sum(x * y for x, y in zip(a, b))  # noqa: E731
    row = [row[c] + dot(r, lip[c]) for c in range(nc)]
    # Refined kinematics (as _refined_kinematics).
    lip_j, lip_h = lip[cols["negsig"]], lip[cols["j"]]
    c1, s1 = ca.cos(centre[0]), ca.sin(centre[0])
    jp = [list(rw) for rw in J0]
    jp[0] = [c1 * J0[0][j] - s1 * J0[1][j] for j in range(n)]
    jp[1] = [s1 * J0[0][j] + c1 * J0[1][j] for j in range(n)]
    sig_lo = -row[cols["negsig"]]
    ok = sig_lo > tol
    dj = dot(r, lip_j) + r[0] * sv_max
    jinv = _sx_inv(jp)
    delta = dj / (sig_lo * sig_p)
    d1 = [[3.0 * (ctrl[m + 1][d] - ctrl[m][d]) / h for d in range(n)] for m in range(3)]
    d2 = [[2.0 * (d1[m + 1][d] - d1[m][d]) / h for d in range(n)] for m in range(2)]
    v1 = [[dot(jinv[i], d1[m]) for i in range(n)] for m in range(3)]
    v2 = [[dot(jinv[i], d2[m]) for i in range(n)] for m in range(2)]
    x1 = _sx_fmax([_sx_norm(d) for d in d1])
    x2 = _sx_fmax([_sx_norm(d) for d in d2])
    y_max = _sx_fmax([_sx_norm(v) for v in v1])
    qd_n = y_max + delta * x1
    qd_i = [_sx_fmax([ca.fabs(v1[m][i]) for m in range(3)]) + delta * x1 for i in range(n)]
    # Quartic Bezier J0(p)^-1 w0(p, y(t)), w0_a = y^T H0_a y with y the quadratic Bezier v1.
    quart = [[0] * 5 for _ in range(n)]
    for a in range(n):
        for c in range(3):
            hy = [dot(H0[a][row_], v1[c]) for row_ in range(n)]  # H_a y_c
            for d in range(3):
                w = _QUARTIC_W[c, d]
                yhy = dot(v1[d], hy)  # y_d^T H_a y_c (H_a symmetric)
                for m in range(5):
                    if w[m]:
                        quart[a][m] = quart[a][m] + float(w[m]) * yhy
    j0inv = _sx_inv(J0)
    jq = [[dot(j0inv[i], [quart[a][m] for a in range(n)]) for m in range(5)] for i in range(n)]
    main = _sx_fmax([_sx_norm([jq[i][m] for i in range(n)]) for m in range(5)])
    delta0 = dot(r, lip_j) / (sig_lo * sig_p)
    inv_p = 1.0 / sig_p
    v_sq = qd_n * qd_n
    j_row = row[cols["j"]]
    cent = main + delta0 * j_row * v_sq + inv_p * (dot(r, lip_h) * v_sq + j_p * (qd_n + y_max) * delta * x1)
    cent_alt = j_row * v_sq / sig_lo
    qdd_n = _sx_fmax([_sx_norm(v) for v in v2]) + delta * x2 + ca.fmin(cent, cent_alt)
    rest = cent - main
    qdd_i = [
        _sx_fmax([ca.fabs(v2[m][i]) for m in range(2)]) + delta * x2
        + ca.fmin(_sx_fmax([ca.fabs(jq[i][m]) for m in range(5)]) + rest, cent_alt)
        for i in range(n)
    ]
    m_abs = [ca.fabs(M[i][j]) + dot(r, lip[m_row + i]) for i in range(n) for j in range(n)]
    nan = float("nan")
    kin_out = [ca.if_else(ok, v, nan) for v in [qd_n, *qd_i, qdd_n, *qdd_i, *m_abs]]
    row_out = [ca.if_else(reach, v, nan) for v in row]
    kin_out = [ca.if_else(reach, v, nan) for v in kin_out]
    lim = robot.limits
    q_out_lo, q_out_hi = [], []
    for j in range(n):
        mid = 0.5 * (float(lim.q_min[j]) + float(lim.q_max[j]))
        shift = 2.0 * np.pi * ca.floor((mid - centre[j]) / (2.0 * np.pi) + 0.5)
        q_out_lo.append(ca.if_else(reach, -(q_lo[j] + shift), nan))
        q_out_hi.append(ca.if_else(reach, q_hi[j] + shift, nan))
    out = ca.vertcat(ca.logic_or(outside, ca.logic_not(reach)), *row_out, *kin_out, *q_out_lo, *q_out_hi)
    assert out.numel() == _piece_layout(n)["size"]
    return ca.Function("piece_bounds", [z], [out], {"cse": True})


#: The gain-dependent fixed inputs of :func:`_fused_function`, in order (each dof values but
#: the constants' inflation row); :meth:`FeasibilityChecker._fused_fixed` writes them.
_CORE_FIXED = ("e", "ed", "u", "infl", "visc", "coul", "gain", "la", "lb", "lc")


def _core_fixed_size(n: int) -> int:
    """Length of the gain-dependent fixed part of :func:`_fused_function`'s input."""
    return (len(_CORE_FIXED) - 1) * n + 5 + 3 * n


def _core_fixed_parts(fixed, n: int) -> dict:
    """The gain-dependent fixed inputs (a sequence of SX scalars) by name (:data:`_CORE_FIXED`)."""
    out, o = {}, 0
    for name in _CORE_FIXED:
        m = 5 + 3 * n if name == "infl" else n
        out[name] = [fixed[o + i] for i in range(m)]
        o += m
    return out


def _core_terms(robot, row, fixed):
    """Torque bounds of one piece from its kernel row (SX scalars; see :func:`_fused_function`)."""
    n = robot.dof
    nc = 5 + 3 * n
    cols = _columns(n)
    lay = _piece_layout(n)
    f = _core_fixed_parts(fixed, n)
    e, ed, u, infl = f["e"], f["ed"], f["u"], f["infl"]
    visc, coul, gain, la, lb, lc = f["visc"], f["coul"], f["gain"], f["la"], f["lb"], f["lc"]
    r0 = lay["rows"].start
    rows = row[r0 : r0 + nc]
    qd = row[lay["qd"]]
    qdj = [row[lay["qd_joint"].start + i] for i in range(n)]
    qdd = row[lay["qdd"]]
    qddj = [row[lay["qdd_joint"].start + i] for i in range(n)]
    m_abs = [[row[lay["m_abs"].start + i * n + j] for j in range(n)] for i in range(n)]
    ed_norm, u_norm = _sx_norm(ed), _sx_norm(u)
    vq = qd + ed_norm
    qdd_sum, u_sum = sum(qddj), sum(u)
    terms = [[None] * n for _ in range(5)]
    bound, limit, speed = [], [], []
    m0, c0, g0 = cols["m_row"].start, cols["c_row"].start, cols["g_row"].start
    for i in range(n):
        m_i = rows[m0 + i] + infl[m0 + i]
        inertial = ca.fmin(m_i * qdd, sum(m_abs[i][j] * qddj[j] for j in range(n)) + infl[m0 + i] * qdd_sum)
        feedback = ca.fmin(m_i * u_norm, sum(m_abs[i][j] * u[j] for j in range(n)) + infl[m0 + i] * u_sum)
        coriolis = (rows[c0 + i] + infl[c0 + i]) * vq * vq
        gravity = rows[g0 + i] + infl[g0 + i]
        sp = qdj[i] + ed[i]
        friction = visc[i] * sp + coul[i]
        for slot, a in zip(terms, (inertial, feedback, coriolis, gravity, friction)):
            slot[i] = a
        bound.append((inertial + feedback + coriolis + gravity + friction) / gain[i])
        limit.append(ca.fmin(la[i], lb[i] - lc[i] * sp) if robot.limits.torque.type != "box" else la[i])
        speed.append(sp)
    return terms, bound, limit, speed


def _fused_function(robot) -> ca.Function:
    """The whole check of one piece (kernel and torque bounds) as a scalar SX function.

    Input: the kernel's input (:func:`_piece_function`: control points, duration, Lipschitz
    table, task box, ``sigma_tol``) followed by the gain-dependent part: forced error
    bounds ``e``, ``ed``, ``u``, the constants' inflation row, viscous and Coulomb bounds, the
    torque gain and the three torque-limit parameters (``peak``, ``stall``, ``slope``; for a
    box limit ``tau_max`` and two unused), dof values each but the inflation row.
    Output: ``fail`` (1 unless the piece is inside the region, reachable, provably regular and
    every joint's bound within its limit), the terms (5, dof), the bound, the limit, the
    joint-speed bound and the joint range as ``(-q_lo, q_hi)`` (dof each): the max over an
    interval's pieces is the interval's verdict, bound and range.  The arithmetic is
    :meth:`FeasibilityChecker._finish` and :meth:`FeasibilityChecker._core` (per-joint form, the
    checker's own gains, no initial error) on one piece; a test holds them equal.
    """
    n = robot.dof
    kern = _piece_function(robot)
    nk = int(kern.size1_in(0))
    z = ca.SX.sym("z", nk + _core_fixed_size(n))
    row = kern(z[:nk])
    row = [row[i] for i in range(row.numel())]
    lay = _piece_layout(n)
    cols = _columns(n)
    tol = z[nk - 1]
    sig_lo = -row[lay["rows"].start + cols["negsig"]]
    terms, bound, limit, speed = _core_terms(robot, row, [z[nk + i] for i in range(_core_fixed_size(n))])
    ok = ca.logic_and(ca.logic_not(row[lay["outside"]] > 0), sig_lo > tol)
    for b_, lim in zip(bound, limit):
        ok = ca.logic_and(ok, b_ <= lim)
    q = [row[lay["neg_q_lo"].start + i] for i in range(n)] + [row[lay["q_hi"].start + i] for i in range(n)]
    out = ca.vertcat(ca.logic_not(ok), *[t for tt in terms for t in tt], *bound, *limit, *speed, *q)
    return ca.Function("piece_check", [z], [out], {"cse": True})


def _interval_function(robot, pieces: int) -> ca.Function:
    """:func:`_fused_function` on ``pieces`` equal pieces of one interval, reduced in the graph.

    Input: the interval's control points (4, dof) row-major, its duration, then the fixed part
    of :func:`_fused_function`.  Output: the per-piece layout of :func:`_fused_function` for
    the whole interval, with the meaning of :meth:`FeasibilityChecker._interval_verdict`: the
    joint-speed bound and the joint-range hull are the max over the pieces, the limit is
    taken at that speed bound, the bound is the largest piece bound with that piece's terms,
    and ``fail`` is set when any piece fails or the bound exceeds the limit.  (A NaN piece
    always fails, so the graph's NaN-ignoring ``fmax`` never hides one.)
    """
    n = robot.dof
    piece = _fused_function(robot)
    n_fixed = int(piece.size1_in(0)) - (4 * n + 1)
    z = ca.SX.sym("z", 4 * n + 1 + n_fixed)
    ctrl = ca.reshape(z[: 4 * n], n, 4).T  # (4, n): row-major input
    h = z[4 * n]
    fixed = z[4 * n + 1 :]
    edges = np.arange(pieces + 1) / pieces
    restrict = restriction_matrices(3, edges[:-1], edges[1:])
    outs = [piece(ca.vertcat(ca.vec(ca.mtimes(ca.DM(restrict[p]), ctrl).T), h / pieces, fixed)) for p in range(pieces)]
    o = 1 + 5 * n
    fail = outs[0][0]
    best_b = [outs[0][o + i] for i in range(n)]
    best_t = [[outs[0][1 + t * n + i] for i in range(n)] for t in range(5)]
    speed = [outs[0][o + 2 * n + i] for i in range(n)]
    q = [outs[0][o + 3 * n + i] for i in range(2 * n)]
    for out in outs[1:]:
        fail = ca.fmax(fail, out[0])
        for i in range(n):
            take = out[o + i] > best_b[i]
            best_b[i] = ca.if_else(take, out[o + i], best_b[i])
            for t in range(5):
                best_t[t][i] = ca.if_else(take, out[1 + t * n + i], best_t[t][i])
            speed[i] = ca.fmax(speed[i], out[o + 2 * n + i])
        q = [ca.fmax(a, out[o + 3 * n + j]) for j, a in enumerate(q)]
    # The limit at the interval's speed bound (the gain-dependent part follows the kernel's).
    core = _core_fixed_parts(fixed[n_fixed - _core_fixed_size(n) :], n)
    la, lb, lc = core["la"], core["lb"], core["lc"]
    if robot.limits.torque.type != "box":
        limit = [ca.fmin(la[i], lb[i] - lc[i] * speed[i]) for i in range(n)]
    else:
        limit = la
    for b_, lim in zip(best_b, limit):
        fail = ca.fmax(fail, ca.logic_not(b_ <= lim))
    out = ca.vertcat(fail, *[t for tt in best_t for t in tt], *best_b, *limit, *speed, *q)
    return ca.Function("interval_check", [z], [out], {"cse": True})


def _screen_function(robot) -> ca.Function:
    """:func:`_fused_function` on a whole interval (one piece), with ``fail`` also set where
    the joint range is not inside the joint limits.

    The compiled check's first pass: an interval that passes it is proven feasible with its
    one-piece bound, and its joint range already clears the limits, so the 2-piece bounds (and
    ranges) that :attr:`FeasibilityChecker.subdivide` asks for are computed only for the
    intervals it flags.  The input is that of :func:`_interval_function`.
    """
    n = robot.dof
    piece = _fused_function(robot)
    z = ca.SX.sym("z", int(piece.size1_in(0)))
    out = piece(z)
    o = 1 + 5 * n
    flag = out[0]
    for j in range(n):
        flag = ca.fmax(flag, ca.logic_not(out[o + 3 * n + j] <= -float(robot.limits.q_min[j])))
        flag = ca.fmax(flag, ca.logic_not(out[o + 4 * n + j] <= float(robot.limits.q_max[j])))
    return ca.Function("screen_check", [z], [ca.vertcat(flag, out[1:])], {"cse": True})


@dataclass(frozen=True, eq=False)
class RobotConstants:
    """Proven upper bounds of the robot's matrices over a task region, globally and per cell.

    Build with :func:`compute_constants`; store with :meth:`to_dict` (JSON-serialisable) and
    restore with :meth:`from_dict`.

    Attributes
    ----------
    robot_name, fingerprint : str
        The robot the constants belong to (``Robot.fingerprint()``).
    task_box : numpy.ndarray, shape (dim, 2)
        The region (task units).
    cells : tuple of int
        Cells per task coordinate.
    table : numpy.ndarray, shape (*cells, n_columns)
        Per-cell bounds: ``-sigma_min``, ``j``, ``m_i``, ``c_i``, ``g_i`` (dof each), ``m``,
        ``c``, ``g``; NaN where no pose is reachable.
    lipschitz : numpy.ndarray, shape (n_columns, dof)
        Proven Lipschitz constant of every table column along every joint angle, over all
        configurations (rad^-1 times the column's unit; zero along ``q1`` for the kinematic
        columns, see the module docstring).
    minv : float
        Upper bound of ``||M(q)^-1||_2`` over all configurations.
    viscous, coulomb, gain : numpy.ndarray, shape (dof,)
        Friction bound ``|F_i| <= viscous_i |qd_i| + coulomb_i`` (Coulomb plus Stribeck
        amplitude, N m s/rad and N m) and the ``torque_gain`` (applied / commanded).
    """

    robot_name: str
    fingerprint: str
    dof: int
    task_box: np.ndarray
    cells: tuple
    table: np.ndarray
    lipschitz: np.ndarray
    minv: float
    viscous: np.ndarray
    coulomb: np.ndarray
    gain: np.ndarray
    method: str = "centre sample + proven trig-polynomial Lipschitz margin over interval-IK cell boxes"

    # ---- global constants --------------------------------------------------------------------
    @functools.cached_property
    def region_row(self) -> np.ndarray:
        """Column-wise maximum over all reachable cells, shape (n_columns,)."""
        flat = self.table.reshape(-1, self.table.shape[-1])
        return np.nanmax(flat, axis=0)

    def _col(self, name):
        return self.region_row[_columns(self.dof)[name]]

    @property
    def sigma_min(self) -> float:
        """Lower bound of the smallest singular value of ``J`` over the region (may be <= 0)."""
        return float(-self._col("negsig"))

    @property
    def j_max(self) -> float:
        """Upper bound of ``sqrt(sum_a ||H_a||^2)`` so that ``||Jd qd|| <= j_max ||qd||^2``."""
        return float(self._col("j"))

    @property
    def m(self) -> float:
        """Upper bound of ``||M||_2`` (kg m^2)."""
        return float(self._col("m"))

    @property
    def c(self) -> float:
        """``||C(q, qd) qd|| <= c ||qd||^2``."""
        return float(self._col("c"))

    @property
    def g(self) -> float:
        """Upper bound of ``||G||_2`` (N m)."""
        return float(self._col("g"))

    @property
    def m_row(self) -> np.ndarray:
        """Upper bounds of the row norms ``||M_i.||_2``, shape (dof,)."""
        return self._col("m_row")

    @property
    def c_row(self) -> np.ndarray:
        """Upper bounds of ``||Gamma_i||_2``, shape (dof,)."""
        return self._col("c_row")

    @property
    def g_row(self) -> np.ndarray:
        """Upper bounds of ``|G_i|``, shape (dof,) (N m)."""
        return self._col("g_row")

    # ---- inflation by a joint-position error ---------------------------------------------------
    def inflation(self, e: np.ndarray) -> np.ndarray:
        """Increase of each table column when ``q`` may differ by ``|dq_j| <= e_j`` (rad).

        Parameters
        ----------
        e : numpy.ndarray, shape (..., dof)

        Returns
        -------
        numpy.ndarray, shape (..., n_columns)
            Zero for the kinematic columns (they concern the desired motion).
        """
        out = e @ self.lipschitz.T
        cols = _columns(self.dof)
        out[..., cols["negsig"]] = 0.0
        out[..., cols["j"]] = 0.0
        return out

    # ---- lookup ----------------------------------------------------------------------------------
    @functools.cached_property
    def _pyramid(self):
        """Stacked max-pyramid levels (n_levels * n_cells, n_columns) and the span -> level map."""
        base = np.where(np.isnan(self.table), -np.inf, self.table)
        dims = self.table.shape[:-1]
        levels = []
        cur = base
        n_levels = max(1, int(math.ceil(math.log2(max(max(dims) - 1, 1)))) + 1)
        for level in range(n_levels):
            # level 0 = max over c..c+1 of the cells; level L = max of level L-1 at c and c + 2^(L-1).
            shift = 1 if level == 0 else 2 ** (level - 1)
            nxt = cur.copy()
            for ax in range(len(dims)):
                s = min(shift, dims[ax] - 1)
                if s <= 0:
                    continue
                sl_a = [slice(None)] * nxt.ndim
                sl_b = [slice(None)] * nxt.ndim
                sl_a[ax] = slice(0, dims[ax] - s)
                sl_b[ax] = slice(s, dims[ax])
                nxt[tuple(sl_a)] = np.maximum(nxt[tuple(sl_a)], nxt[tuple(sl_b)])
            levels.append(nxt)
            cur = nxt
        # Level L covers cells c .. c + 2^L per axis; level_of_span[s] = smallest such L >= 0.
        spans = np.arange(max(dims) + 1)
        level_of_span = np.zeros(spans.size, dtype=np.intp)
        level_of_span[2:] = np.ceil(np.log2(spans[2:])).astype(np.intp)
        level_of_span = np.minimum(level_of_span, n_levels - 1)
        ncell = int(np.prod(dims))
        strides = np.array([int(np.prod(dims[a + 1 :])) for a in range(len(dims))], dtype=np.intp)
        stacked = np.concatenate([lv.reshape(ncell, -1) for lv in levels], axis=0)
        return stacked, level_of_span * ncell, strides, np.asarray(dims)

    def lookup(self, x_range: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per-interval constants from task ranges.

        Parameters
        ----------
        x_range : numpy.ndarray, shape (K, dim, 2)
            Lower/upper bound of every task coordinate on each interval.

        Returns
        -------
        rows : numpy.ndarray, shape (K, n_columns)
            Maxima over the cells the ranges touch (``-inf`` if all are unreachable).
        outside : numpy.ndarray of bool, shape (K,)
            Ranges leaving the region.
        """
        stacked, level_offset, strides, dims = self._pyramid
        lo_box = self.task_box[:, 0]
        inv_w = dims / (self.task_box[:, 1] - lo_box)
        lo = (x_range[:, :, 0] - lo_box) * inv_w
        hi = (x_range[:, :, 1] - lo_box) * inv_w
        outside = ((lo < -1e-9) | (hi > dims + 1e-9)).any(axis=1)
        top = dims - 1
        i_lo = np.clip(lo.astype(np.intp), 0, top)
        i_hi = np.clip(hi.astype(np.intp), 0, top)
        span = (i_hi - i_lo).max(axis=1)
        return stacked[level_offset[span] + i_lo @ strides], outside

    # ---- storage ---------------------------------------------------------------------------------
    def to_dict(self) -> dict:
        """JSON-serialisable dict (the table as base64 float32, rounded toward +inf)."""
        tab = _round_up32(self.table)
        return {
            "format": "deformopt.robot_constants/1",
            "robot_name": self.robot_name,
            "fingerprint": self.fingerprint,
            "dof": self.dof,
            "task_box": self.task_box.tolist(),
            "cells": list(self.cells),
            "table_shape": list(self.table.shape),
            "table_float32_b64": base64.b64encode(np.ascontiguousarray(tab).tobytes()).decode("ascii"),
            "lipschitz": self.lipschitz.tolist(),
            "minv": float(self.minv),
            "viscous": self.viscous.tolist(),
            "coulomb": self.coulomb.tolist(),
            "gain": self.gain.tolist(),
            "method": self.method,
        }

    @classmethod
    def from_dict(cls, data: dict) -> "RobotConstants":
        """Inverse of :meth:`to_dict` (:class:`InputError` on a malformed dict)."""
        try:
            if data.get("format") != "deformopt.robot_constants/1":
                raise InputError(f"not a deformopt robot-constants record (format {data.get('format')!r})")
            shape = tuple(int(s) for s in data["table_shape"])
            raw = base64.b64decode(data["table_float32_b64"])
            table = np.frombuffer(raw, dtype=np.float32).astype(float).reshape(shape)
            return cls(
                robot_name=str(data["robot_name"]),
                fingerprint=str(data["fingerprint"]),
                dof=int(data["dof"]),
                task_box=np.asarray(data["task_box"], float),
                cells=tuple(int(c) for c in data["cells"]),
                table=table,
                lipschitz=np.asarray(data["lipschitz"], float),
                minv=float(data["minv"]),
                viscous=np.asarray(data["viscous"], float),
                coulomb=np.asarray(data["coulomb"], float),
                gain=np.asarray(data["gain"], float),
                method=str(data.get("method", "")),
            )
        except (KeyError, TypeError, ValueError) as exc:
            if isinstance(exc, InputError):
                raise
            raise InputError(f"malformed robot-constants record: {exc}") from exc


#: Margin (m, rad) added around a library's region: deformations move goals beyond the entries.
LIBRARY_REGION_MARGIN = 0.1


def _region_box(robot, region, margin) -> np.ndarray:
    n = robot.dof
    if region is None:
        r = float(np.sum(robot.kinematics.link_lengths))
        rows = [[-r, r], [-r, r]] + ([[-np.pi, np.pi]] if n == 3 else [])
        return np.asarray(rows, float)
    default_margin = 0.0
    if hasattr(region, "x_min") and hasattr(region, "x_max"):  # deformopt.library.LibraryRegion
        region = np.stack([np.asarray(region.x_min, float), np.asarray(region.x_max, float)], axis=-1)
        default_margin = LIBRARY_REGION_MARGIN
    elif hasattr(region, "task"):
        region = region.task
    elif isinstance(region, dict) and "task" in region:
        region = region["task"]
    box = finite_array("region", region)
    if box.shape != (n, 2):
        raise InputError(f"region must be a task box of shape ({n}, 2) (lower, upper per coordinate), got shape {box.shape}")
    pad = default_margin if margin is None else float(margin)
    if not (np.isfinite(pad) and pad >= 0):
        raise InputError(f"margin must be >= 0, got {margin!r}")
    box = box + np.array([-pad, pad])
    if np.any(box[:, 1] <= box[:, 0]):
        raise InputError(f"region must have lower < upper on every coordinate, got {box.tolist()}; give a margin")
    return box


def _default_cells(robot) -> tuple:
    return (32, 32, 24) if robot.dof == 3 else (64, 64)


def _minv_bound(robot, lip_m: np.ndarray, budget: int = 60000) -> float:
    """Upper bound of ``||M^-1||`` over all configurations: ``1 / (min lambda_min - margin)``.

    ``M`` is sampled on a torus grid that is fine along the joints it depends on (non-zero
    Lipschitz constant ``lip_m[j] >= sup ||dM/dq_j||``; a planar chain's ``M`` never depends
    on ``q1``) and a single point along the others; Weyl's inequality turns the distance to
    the nearest sample into an eigenvalue margin.
    """
    n = robot.dof
    dep = np.flatnonzero(lip_m > 0)
    pts = max(8, int(budget ** (1.0 / max(dep.size, 1))))
    axes = [2 * np.pi * np.arange(pts) / pts if j in dep else np.zeros(1) for j in range(n)]
    q = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, n)
    M = RowEvaluator(robot.functions.M)(q).reshape(-1, n, n)
    lam_lo = np.linalg.eigvalsh(M)[:, 0].min() - float(np.sum(lip_m[dep])) * np.pi / pts
    if lam_lo <= 0:
        raise RobotDescriptionError(
            f"could not bound the mass matrix away from singular (eigenvalue lower bound {lam_lo:.3g}); "
            "the model needs positive inertia on every joint"
        )
    return float(1.0 / lam_lo)


def compute_constants(
    robot, region=None, *, margin: float | None = None, cells=None, torus_points: int | None = None, seed: int = 0
) -> RobotConstants:
    """Proven robot constants over a task region, per cell and globally (offline, seconds).

    Parameters
    ----------
    robot : Robot
        A deformopt planar-chain model.
    region : array_like (dim, 2), LibraryRegion, object with ``.task``, dict with ``"task"``, or None
        Task box (m, m[, rad]), lower and upper bound per coordinate.  A
        :class:`deformopt.library.LibraryRegion` contributes its ``x_min``/``x_max`` box.
        ``None``: the square of the arm's reach (and ``phi in [-pi, pi]``).  Deformed motions
        that leave the box are rejected (``OUTSIDE_REGION``).
    margin : float, optional
        Added on both sides of every coordinate (task units).  Default 0, or
        :data:`LIBRARY_REGION_MARGIN` (0.1) for a library region, whose box only spans the
        stored entries.
    cells : sequence of int, optional
        Cells per task coordinate (default (32, 32, 24) for 3 joints, (64, 64) for 2).
    torus_points : int, optional
        Grid points per joint angle on the torus for the Lipschitz constants (default 20 for
        3 joints, 48 for 2); the Bernstein factor ``1 / (1 - dof pi / torus_points)`` makes any
        value sound, larger ones tighter.
    seed : int
        Seed of the structural check's random lines.

    Returns
    -------
    RobotConstants

    Raises
    ------
    RobotDescriptionError
        The model's terms are not trigonometric polynomials of degree <= 1 per joint.
    InputError
        A malformed region or cell count, or an effect of the model whose part in the torque
        bound is undeclared or not covered by the proof (e.g. ``actuator_delay``; see
        :class:`deformopt.models.effects.BoundRole`).
    """
    n = robot.dof
    v, k, gain = _friction_params(robot)  # refuses an uncovered effect before seconds of work
    if robot.task_dim != n:
        raise InputError(f"constants need a square Jacobian; robot {robot.name!r} has dof {n}, task dim {robot.task_dim}")
    box = _region_box(robot, region, margin)
    cells = tuple(_default_cells(robot) if cells is None else (int(c) for c in cells))
    if len(cells) != n or min(cells) < 1:
        raise InputError(f"cells must be {n} positive integers, got {cells}")
    tp = int(torus_points or (20 if n == 3 else 48))
    if n * np.pi / tp >= 0.9:
        raise InputError(f"torus_points = {tp} is too coarse for {n} joints; use more than {int(n * np.pi / 0.9) + 1}")
    t0 = time.perf_counter()
    f_sym, df_sym = _entry_functions(robot)
    f, df = RowEvaluator(f_sym), RowEvaluator(df_sym)
    _check_trig_degree(f, n, np.random.default_rng(seed))

    # Proven Lipschitz constants of every entry (torus grid + Bernstein factor).
    grid1 = 2 * np.pi * np.arange(tp) / tp
    qt = np.stack(np.meshgrid(*([grid1] * n), indexing="ij"), axis=-1).reshape(-1, n)
    factor = 1.0 / (1.0 - n * np.pi / tp)  # sum_j h_j / 2 with h = 2 pi / tp
    n_e = int(f_sym.size1_out(0))
    d_all = df(qt).reshape(qt.shape[0], n_e, n)
    lip = _lipschitz_columns(d_all, n, factor)
    minv = _minv_bound(robot, lip[_columns(n)["m"]])

    # Cells: interval IK -> joint box -> centre sample + Lipschitz margin.
    edges = [np.linspace(box[a, 0], box[a, 1], cells[a] + 1) for a in range(n)]
    lo_idx = np.stack(np.meshgrid(*[np.arange(c) for c in cells], indexing="ij"), axis=-1).reshape(-1, n)
    cbox = np.stack([np.stack([edges[a][lo_idx[:, a]], edges[a][lo_idx[:, a] + 1]], axis=-1) for a in range(n)], axis=1)
    # Pad the cells so that rounding in the online index computation never misses a cell.
    pad = 1e-9 * (box[:, 1] - box[:, 0])
    cbox = cbox + np.stack([-pad, pad], axis=-1)[None]
    q_box, reach = interval_ik(robot, cbox)
    ncell = cbox.shape[0]
    cols = _columns(n)
    table = np.full((ncell, 5 + 3 * n), np.nan)
    idx = np.flatnonzero(reach)
    if idx.size:
        qb = q_box[idx]
        table[idx] = _box_rows(f, lip, qb.mean(axis=-1), 0.5 * (qb[..., 1] - qb[..., 0]))
    out = RobotConstants(
        robot_name=robot.name,
        fingerprint=robot.fingerprint(),
        dof=n,
        task_box=box,
        cells=cells,
        table=table.reshape(cells + (5 + 3 * n,)),
        lipschitz=lip,
        minv=float(minv),
        viscous=v,
        coulomb=k,
        gain=gain,
    )
    logger.info(
        "robot constants for %s: %d cells (%d reachable), %.2f s", robot.name, ncell, idx.size, time.perf_counter() - t0
    )
    return out


# ----------------------------------------------------------------------------- the check


class FeasibilityStatus(enum.Enum):
    """Outcome of a feasibility check."""

    ACCEPTED = "accepted"
    TORQUE_LIMIT = "torque bound above the limit"
    SINGULAR = "near a singular pose"
    OUTSIDE_REGION = "outside the region of the robot constants"


@dataclass(frozen=True, eq=False, slots=True)
class FeasibilityReport:
    """Verdict of the torque-feasibility check on the superimposed grid.

    Attributes
    ----------
    status : FeasibilityStatus
    reason : str
        Human-readable explanation (which segment and joint, which term dominates).
    t_grid : numpy.ndarray, shape (K + 1,)
        Superimposed grid (s).
    bound : numpy.ndarray, shape (K, dof)
        Upper bound of ``|tau_i|`` (commanded, N m) on each interval; NaN where the constants
        are unavailable (rejected intervals).
    limit : numpy.ndarray, shape (K, dof)
        Torque limit magnitude (N m) on each interval (speed-dependent limits at the
        interval's joint-speed bound).
    terms : numpy.ndarray, shape (5, K, dof)
        The bound split into :data:`TERMS` (N m, before division by the torque gain).
    joint_speed : numpy.ndarray, shape (K, dof)
        Bound of the actual joint speed ``|qd_i|`` (rad/s).
    mode : DisturbanceMode
    form : str
        ``"per_joint"`` or ``"paper"``.
    scope : str
        ``"segment"`` or ``"region"`` constants.
    kp, kv : numpy.ndarray, shape (dof,)
    errors : ErrorBounds
        Forced error bounds the report used.
    check_time : float
        Wall time of the check (s).
    prepared : object
        The gain-independent intermediate results (private structure), so that
        :func:`deformopt.tuning.retune` called with ``report=`` does not redo them (None when
        the check took the one-call route of :meth:`FeasibilityChecker.check`).
    joint_range : numpy.ndarray, shape (K, dof, 2), or None
        A sound range of every joint angle on every interval (rad, shifted by multiples of
        2 pi towards the middle of the joint limits), from the kernel's interval IK; None on
        the paths without the kernel.
    extremes : (float, bool) or None
        Computed with the rows by the compiled check: :attr:`worst_ratio`, and whether every
        joint speed bound is within the speed limit (up to a 1e-9 rounding allowance) and every
        :attr:`joint_range` within the position limits widened by the checker's
        ``joint_tolerance``.  None on the other routes.
    """

    status: FeasibilityStatus
    reason: str
    t_grid: np.ndarray
    bound: np.ndarray
    limit: np.ndarray
    terms: np.ndarray
    joint_speed: np.ndarray
    mode: DisturbanceMode
    form: str
    scope: str
    kp: np.ndarray
    kv: np.ndarray
    errors: ErrorBounds
    check_time: float = 0.0
    prepared: object = field(default=None, repr=False, compare=False)
    joint_range: np.ndarray | None = field(default=None, repr=False, compare=False)
    extremes: tuple | None = field(default=None, repr=False, compare=False)

    @property
    def accepted(self) -> bool:
        """True when the motion is proven torque feasible."""
        return self.status is FeasibilityStatus.ACCEPTED

    @property
    def margin(self) -> np.ndarray:
        """``limit - bound`` (K, dof), N m (negative where infeasible)."""
        return self.limit - self.bound

    @property
    def normalised(self) -> np.ndarray:
        """``bound / limit`` (K, dof); feasible where <= 1."""
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(self.limit > 0, self.bound / self.limit, np.inf)

    @property
    def worst_ratio(self) -> float:
        """The largest :attr:`normalised` value (inf where a limit is not positive, a value NaN,
        or there is no interval): at most 1 for an accepted report."""
        if self.extremes is not None:
            return self.extremes[0]
        ratio = self.normalised
        return float(np.max(np.where(np.isnan(ratio), np.inf, ratio))) if ratio.size else math.inf

    @property
    def dominant(self) -> np.ndarray:
        """Name of the largest term per interval and joint, (K, dof) array of str."""
        return np.asarray(TERMS, dtype=object)[np.argmax(np.nan_to_num(self.terms, nan=-np.inf), axis=0)]

    @property
    def timings(self) -> dict:
        """``{"check_s": ...}``."""
        return {"check_s": self.check_time}

    def summary(self) -> str:
        """A short multi-line text: verdict and the tightest interval per joint."""
        lines = [f"{self.status.name}: {self.reason}"]
        ratio = self.normalised
        for i in range(self.bound.shape[1]):
            k = int(np.nanargmax(ratio[:, i])) if np.any(np.isfinite(ratio[:, i])) else 0
            lines.append(
                f"  joint {i + 1}: max bound/limit {ratio[k, i]:.3f} on interval {k} "
                f"(bound {self.bound[k, i]:.3g} N m, limit {self.limit[k, i]:.3g} N m, dominant {self.dominant[k, i]})"
            )
        return "\n".join(lines)


@dataclass(frozen=True, eq=False)
class _Prepared:
    """Gain-independent per-interval quantities of one check (reused by the gain tuner)."""

    t_grid: np.ndarray
    rows: np.ndarray
    outside: np.ndarray
    singular: np.ndarray
    qd: np.ndarray
    qd_joint: np.ndarray
    qdd: np.ndarray
    qdd_joint: np.ndarray
    m_abs: object
    x1: np.ndarray
    x2: np.ndarray
    #: Sound joint range per interval (K, dof, 2), rad, from the fused kernel's interval IK
    #: (None on the paths without it).
    q_range: np.ndarray | None = None
    #: Gain-independent products the bound arithmetic reuses across gain candidates.
    derived: dict = field(default_factory=dict, repr=False, compare=False)


_ACCEPTED = "every interval's torque bound is within the limits"
_FORMS = ("per_joint", "paper")
_SCOPES = ("segment", "cells", "region")
_ENTRY_CACHE: dict = {}
_ENTRY_LOCK = threading.Lock()
#: JIT-compile the online model evaluation (set DEFORMOPT_JIT=0 to use casadi's interpreter).
_JIT = os.environ.get("DEFORMOPT_JIT", "1") != "0"


def joint_limit_thresholds(limits, tol: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """What a joint speed bound and a joint range are compared with: the speed limit with a
    1e-9 relative rounding allowance (rad/s), and the position limits widened by ``tol`` (rad),
    each (dof,)."""
    return limits.qd_max * (1 + 1e-9), limits.q_min - tol, limits.q_max + tol


def _torque_reason(t_grid, bound, limit, terms, speed) -> str:
    """The reason of a torque failure: the interval and joint of the largest bound / limit, its
    dominant term, and how many interval-joint bounds exceed their limits."""
    margin = limit - bound
    ratio = np.where(limit > 0, bound / np.where(limit > 0, limit, 1.0), np.inf)
    k, i = np.unravel_index(int(np.argmax(np.nan_to_num(ratio, nan=np.inf))), ratio.shape)
    dom = TERMS[int(np.argmax(terms[:, k, i]))]
    if limit[k, i] <= 0:  # a speed-dependent limit that leaves no torque at this speed
        what = (
            f"the speed-dependent torque limit at the joint-speed bound {speed[k, i]:.3g} rad/s leaves no torque "
            f"({limit[k, i]:.4g} N m) against a bound of {bound[k, i]:.4g} N m (dominant term: {dom}): too fast for the drive"
        )
    else:
        what = f"torque bound {bound[k, i]:.4g} N m exceeds the limit {limit[k, i]:.4g} N m (dominant term: {dom})"
    return (
        f"interval {k} ([{t_grid[k]:.4g}, {t_grid[k + 1]:.4g}] s), joint {i + 1}: {what}; "
        f"{int((margin < 0).sum())} of {margin.size} interval-joint bounds exceed their limits"
    )


def _compiled(key: tuple, what: str, robot, build) -> RowEvaluator:
    """The evaluator of ``build()`` (a casadi Function), built once per ``key`` and process.

    The lock makes concurrent first calls (threads sharing a fresh checker) build it once; the
    evaluator itself is safe to share (:mod:`deformopt.compiled`).
    """
    got = _ENTRY_CACHE.get(key)
    if got is None:
        with _ENTRY_LOCK:
            got = _ENTRY_CACHE.get(key)
            if got is None:
                t0 = time.perf_counter()
                got = _ENTRY_CACHE[key] = RowEvaluator(build(), jit=_JIT)
                logger.info("%s of %s built in %.2f s (backend %s)", what, robot.name, time.perf_counter() - t0, got.backend)
    return got


def _kernel_for(robot) -> RowEvaluator:
    """The fused per-piece kernel of the robot (:func:`_piece_function`), cached, JIT-compiled when possible."""
    return _compiled(("kernel", robot.fingerprint()), "fused feasibility kernel", robot, lambda: _piece_function(robot))


def _entries_for(robot) -> RowEvaluator:
    """The robot's entry function as a cached (JIT-compiled when possible) batch evaluator."""
    return _compiled(("entries", robot.fingerprint()), "entry function", robot, lambda: _entry_functions(robot)[0])


class FeasibilityChecker:
    """The online torque-feasibility check, with everything motion-independent precomputed.

    Parameters
    ----------
    robot : Robot
        The controller's model (torque limits and friction come from it).
    constants : RobotConstants
        From :func:`compute_constants` for this robot (checked by fingerprint).
    kp, kv : array_like, shape (dof,)
        Positive, critically damped PD gains (1/s^2, 1/s).
    disturbance : DisturbanceBound
    form : {"per_joint", "paper"}
        The tighter per-joint bound or the paper's all-joint bound (P34).
    scope : {"segment", "cells", "region"}
        Where the robot constants come from: ``"segment"`` evaluates them on every
        superimposed interval's own joint box (interval IK of its task range, one batched
        model evaluation: tightest, and the costliest); ``"cells"`` looks them up in the
        precomputed task-cell table (a gather: fastest, looser); ``"region"`` uses the
        maxima over the whole region (the paper's workspace constants).
    initial_error : tuple of array_like (e0, ed0), optional
        Per-joint bounds ``|e_i(0)| <= e0_i`` (rad), ``|ed_i(0)| <= ed0_i`` (rad/s) of the
        tracking error at the first grid time, on top of what ``holding_kp`` implies; default
        zero.  Its decaying response at the checker's gains is added to the forced bounds.
    rate_hz : float, optional
        Rate (Hz) of the zero-order-hold controller that executes the motion (state and
        reference sampled at its instants, the torque held over each period, as
        :func:`deformopt.simulate.simulate` models it): the error bounds are then those of the
        sampled-data loop (module docstring, "Sampled-data controller").  ``None`` or ``inf``:
        the continuous-time loop.  Gains with ``sqrt(kp) / rate_hz > OMEGA_DT_MAX`` are
        refused (no bound is proven there).
    holding_kp : array_like, shape (dof,), optional
        The robot is held at (or tracks up to) the start by a critically damped PD loop with
        these gains, under the same disturbance class and at the same rate, unsaturated and
        long enough for its own start-up transient to have decayed.  At gains equal to
        ``holding_kp`` this adds nothing (the loop runs on unchanged: its error is the forced
        response since the start of holding, inside the forced bounds).  At other gains the
        switch starts from an error inside the holding loop's forced bounds, whose decaying
        response is added.  ``None``: the error is zero at the start (or ``initial_error``);
        the caller guarantees it.
    sigma_tol : float
        Intervals whose ``sigma_min`` lower bound is below this are rejected as singular.
    subdivide : int
        Split every superimposed interval into this many equal pieces (de Casteljau on the
        deformed cubic; only with ``deformed.ctrl``) for the task and joint ranges: smaller joint
        boxes give smaller Lipschitz margins, at ``subdivide`` times the cost.  The default 2
        is within about 1 % of 4 at the median interval (``benchmarks/bench_feasibility.py``)
        at half the cost of the online check.
    max_subdivide : int
        Intervals whose bound exceeds the limit (or that look singular) are re-bounded on
        4x finer pieces (only the pieces that still fail, on the compiled route), repeatedly
        down to ``1 / max_subdivide`` of the interval, before the verdict (needs
        ``deformed.ctrl``; ``max_subdivide = subdivide`` switches it off).
    screen : bool
        On the compiled route, bound every interval on one piece first and compute the
        ``subdivide``-piece bounds only where that fails or the joint range touches the joint
        limits (:func:`_screen_function`).  The verdict is the same; the report then holds the
        one-piece bound (sound; measured a median 2-4 %, at most 11 % looser) where it
        sufficed, at 65-75 % of the cost.  ``False`` gives the tightest bounds everywhere.
    joint_tolerance : float
        rad by which a joint range may leave the position limits in the compiled route's
        :attr:`FeasibilityReport.extremes` (the check's verdict is about torque only).

    Raises
    ------
    InputError
        Non-positive or not critically damped gains, a bad disturbance bound, constants of
        another robot, or a model with an effect whose part in the torque bound is
        undeclared or not covered by the proof (:func:`deformopt.models.effects.bound_part`).

    Notes
    -----
    A checker never changes after construction (:meth:`with_gains` returns a new one), and a
    check keeps its state per call (or per thread: the compiled kernels' buffers, see
    :mod:`deformopt.compiled`), so one checker may be shared by threads and used in forked
    processes.
    """

    def __init__(
        self,
        robot,
        constants: RobotConstants,
        kp,
        kv,
        disturbance: DisturbanceBound,
        *,
        form: str = "per_joint",
        scope: str = "segment",
        initial_error=None,
        rate_hz=None,
        holding_kp=None,
        sigma_tol: float = 1e-6,
        subdivide: int = 2,
        max_subdivide: int = 64,
        screen: bool = True,
        joint_tolerance: float = 0.0,
    ):
        n = robot.dof
        _friction_params(robot)  # refuses an effect the proof does not cover, before anything else
        if not isinstance(constants, RobotConstants):
            raise InputError("constants must be a RobotConstants (see compute_constants)")
        if constants.fingerprint != robot.fingerprint():
            raise InputError(
                f"the constants were computed for another model of {constants.robot_name!r} "
                "(fingerprint differs); recompute them with compute_constants(robot)"
            )
        if form not in _FORMS:
            raise InputError(f"form must be one of {_FORMS}, got {form!r}")
        if scope not in _SCOPES:
            raise InputError(f"scope must be one of {_SCOPES}, got {scope!r}")
        if not isinstance(disturbance, DisturbanceBound):
            raise InputError("disturbance must be a DisturbanceBound (DisturbanceBound.linf(delta) or .paper(d))")
        if disturbance.mode is DisturbanceMode.LINF:
            delta = np.broadcast_to(disturbance.bound, (n,)) if np.ndim(disturbance.bound) == 0 else disturbance.bound
            if delta.shape != (n,):
                raise InputError(f"the linf disturbance bound must have shape ({n},), got {delta.shape}")
            self._delta = np.array(delta, float)
        else:
            self._delta = float(disturbance.bound)
        if not (np.isfinite(sigma_tol) and sigma_tol > 0):
            raise InputError(f"sigma_tol must be positive, got {sigma_tol}")
        self.robot = robot
        self.constants = constants
        self.disturbance = disturbance
        self.form = form
        self.scope = scope
        self.sigma_tol = float(sigma_tol)
        if int(subdivide) != subdivide or subdivide < 1:
            raise InputError(f"subdivide must be a positive integer, got {subdivide!r}")
        self.subdivide = int(subdivide)
        if int(max_subdivide) != max_subdivide or max_subdivide < self.subdivide:
            raise InputError(f"max_subdivide must be an integer >= subdivide = {self.subdivide}, got {max_subdivide!r}")
        self.max_subdivide = int(max_subdivide)
        self.screen = bool(screen)
        self.rate_hz = None if _period(rate_hz) == 0 else float(rate_hz)
        self._dt = _period(rate_hz)
        if initial_error is None:
            self._e0_user = None
        else:
            try:
                e0, ed0 = initial_error
            except (TypeError, ValueError):
                raise InputError("initial_error must be a pair (e0, ed0) of (dof,) bounds in rad and rad/s") from None
            # A signed error (one known initial state) bounds itself: its magnitudes are used.
            e0, ed0 = np.abs(finite_array("e0", e0, shape=(n,))), np.abs(finite_array("ed0", ed0, shape=(n,)))
            self._e0_user = (e0, ed0) if (np.any(e0 > 0) or np.any(ed0 > 0)) else None
        if holding_kp is None:
            self._hold = None
        else:
            kh, _ = _check_gains(holding_kp, 2.0 * np.sqrt(np.abs(finite_array("holding_kp", holding_kp))), n)
            _check_omega_dt(kh, self._dt)
            eh, edh, _, _ = _forced(kh, disturbance.mode, self._delta, constants.minv, self._dt)
            self._hold = (kh, np.broadcast_to(eh, (n,)).copy(), np.broadcast_to(edh, (n,)).copy())
        self._e0 = None
        tl = robot.limits.torque
        self._speed_dep = tl.type != "box"
        if self._speed_dep:
            self._peak, self._stall, self._slope = (np.asarray(a, float) for a in (tl.peak, tl.stall, tl.slope))
            self._torque_curve = np.concatenate([self._peak, self._stall, self._slope])  # for the compiled verdict
        else:
            self._tau_max = np.asarray(tl.max, float)
            with np.errstate(divide="ignore"):
                self._inv_tau_max = np.where(self._tau_max > 0, 1.0 / np.where(self._tau_max > 0, self._tau_max, 1.0), np.inf)
            self._torque_curve = np.zeros(0)
        if not (math.isfinite(joint_tolerance) and joint_tolerance >= 0):
            raise InputError(f"joint_tolerance must be a finite number >= 0 (rad), got {joint_tolerance!r}")
        self._joint_limits = np.concatenate(joint_limit_thresholds(robot.limits, joint_tolerance))
        self._v, self._k, self._gain = constants.viscous, constants.coulomb, constants.gain
        self._cols = _columns(n)
        self._layout = _piece_layout(n)
        self._kernel = None
        self._term_cols = 1 + np.arange(5)[:, None] * n + np.arange(n)[None, :]  # (5, n) in the fused rows
        self._split_cache: dict = {}
        if scope == "segment":
            self._kernel_fixed = np.concatenate([constants.lipschitz.ravel(), constants.task_box.ravel(), [self.sigma_tol]])
            self._kernel = _kernel_for(robot).with_fixed(self._kernel_fixed)
        self._set_gains(kp, kv)

    # ---- gains ---------------------------------------------------------------------------------
    def with_gains(self, kp, kv) -> "FeasibilityChecker":
        """This checker at other PD gains: a new checker (``self`` is not changed).

        It shares with ``self`` only what is immutable or safe to share (robot, constants,
        compiled code, idempotent caches); its gain-dependent state (error bounds, inflation,
        the initial-error box of a gain switch, the compiled check's fixed inputs) is its own.
        Cheaper than a new :class:`FeasibilityChecker`: nothing is compiled.

        Parameters
        ----------
        kp, kv : array_like, shape (dof,)
            Positive, critically damped gains (1/s^2, 1/s).

        Raises
        ------
        InputError
            Gains that are not positive and critically damped, or whose ``omega dt`` at the
            checker's ``rate_hz`` exceeds :data:`OMEGA_DT_MAX`.
        """
        other = copy.copy(self)
        other._set_gains(kp, kv)
        return other

    def _set_gains(self, kp, kv) -> None:
        """The gain-dependent state; only ever called on a checker nobody else holds yet (its
        constructor and :meth:`with_gains`), so a checker never changes after it is built."""
        kp, kv = (np.array(a, float) for a in _check_gains(kp, kv, self.robot.dof))  # own copies, read-only
        _check_omega_dt(kp, self._dt)
        kp.flags.writeable = kv.flags.writeable = False
        self.kp, self.kv = kp, kv
        # The last (prep, core) of _own_core, per thread: threads sharing this checker must
        # not read each other's.
        self._memo = threading.local()
        e, ed, u, up = _forced(kp, self.disturbance.mode, self._delta, self.constants.minv, self._dt)
        self.errors = ErrorBounds(e=e, ed=ed, u=u, u_paper=up)
        self._infl = self.constants.inflation(e)
        # With an initial error the inflation depends on the grid: computed per check.
        self._e0 = self._initial_box(kp)
        self._fused = None
        self._bound_check = None
        if self._fused_evaluator() is not None:  # None with an initial error (the numpy route)
            self._bound_check = self._bind_first_pass()  # bound once: the online call only runs it

    def _initial_box(self, kp: np.ndarray):
        """Bounds ``(e0, ed0)`` (shape of ``kp``: (dof,) or (B, dof)) of the error at the start
        for gains ``kp``, or None when it is zero for every row (see ``holding_kp``)."""
        parts = []
        if self._e0_user is not None:
            parts.append(self._e0_user)
        if self._hold is not None:
            kh, eh, edh = self._hold
            switched = np.any(kp != kh, axis=-1, keepdims=True)  # same gains: nothing is switched
            if np.any(switched):
                parts.append((eh * switched, edh * switched))
        if not parts:
            return None
        e0 = np.broadcast_to(sum(p[0] for p in parts), kp.shape)
        ed0 = np.broadcast_to(sum(p[1] for p in parts), kp.shape)
        return e0, ed0

    def _homogeneous(self, t_grid, kp, e0, ed0):
        """Per-interval bounds of the initial error's response (continuous or held loop)."""
        if self._dt > 0:
            return _initial_terms_sampled(t_grid, kp, e0, ed0, self._dt)
        return _initial_terms(t_grid, kp, e0, ed0)

    def _fused_fixed(self) -> np.ndarray:
        """The whole fixed input of :func:`_fused_function` at the current gains."""
        n = self.robot.dof
        if self._speed_dep:
            lim = (self._peak, self._stall, self._slope)
        else:
            lim = (self._tau_max, np.zeros(n), np.zeros(n))
        eb = self.errors
        parts = (eb.e, eb.ed, eb.u, self._infl, self._v, self._k, self._gain) + lim  # the order of _CORE_FIXED
        core = np.concatenate([np.broadcast_to(np.asarray(a, float), (np.size(a),)) for a in parts])
        return np.concatenate([self._kernel_fixed, core])

    def _fused_evaluator(self) -> "tuple[RowEvaluator, RowEvaluator] | None":
        """The compiled whole check (per-joint form, own gains, no initial error) per piece
        and per interval of ``subdivide`` pieces, or None (the first-pass screen, see
        :func:`_screen_function`, is ``self._fused[2]``)."""
        if self.form != "per_joint" or self._e0 is not None or self._kernel is None:
            return None
        if self._fused is None:
            fixed = self._fused_fixed()
            evaluators = []
            for key, build in (
                (("fused", self.robot.fingerprint()), lambda: _fused_function(self.robot)),
                (("interval", self.subdivide, self.robot.fingerprint()), lambda: _interval_function(self.robot, self.subdivide)),
                (("screen", self.robot.fingerprint()), lambda: _screen_function(self.robot)),
            ):
                evaluators.append(_compiled(key, f"compiled check {key[0]}", self.robot, build).with_fixed(fixed))
            self._fused = tuple(evaluators)
        return self._fused[:2]

    def error_envelope(self, t_grid) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Bounds of ``|e_i|``, ``|ed_i|`` and ``|u_i|`` on every interval of ``t_grid``.

        Parameters
        ----------
        t_grid : array_like, shape (K + 1,)
            Interval grid in s; the initial error acts at ``t_grid[0]``.

        Returns
        -------
        e, ed, u : numpy.ndarray, each shape (K, dof)
            rad, rad/s, rad/s^2: forced bounds plus the decaying initial-error response
            (``u`` is the direct bound, see the module docstring).
        """
        t_grid = finite_array("t_grid", t_grid)
        kk = t_grid.size - 1
        e, ed, u = (np.broadcast_to(a, (kk, a.size)).copy() for a in (self.errors.e, self.errors.ed, self.errors.u))
        if self._e0 is not None:
            eh, edh, uh = self._homogeneous(t_grid, self.kp, *self._e0)
            e, ed, u = e + eh, ed + edh, u + uh
        return e, ed, u

    # ---- the check -------------------------------------------------------------------------------
    def check(self, deformed) -> FeasibilityReport:
        """Check a deformed trajectory.

        Parameters
        ----------
        deformed : DeformedTrajectory or any object with ``t_grid`` (K+1,), ``x_range``
            (K, dim, 2), ``xd_bound`` and ``xdd_bound`` (K,).  When it also has ``ctrl``
            (K, 4, dim), the Bezier control points of each interval, the refined kinematic
            bound, the subdivision and the refinement of failing intervals are used;
            without, the (looser, still sound) ``sigma_min`` bounds on whole intervals.

        Returns
        -------
        FeasibilityReport

        Notes
        -----
        With control points, the per-joint form, the checker's gains and no initial error, the
        whole check is first one compiled call over all pieces (:func:`_fused_function`); when
        every piece passes, that is the report (``prepared`` is then None).  A piece that
        cannot pass (it fails at ``1 / max_subdivide`` of its interval, or its last cut
        improved it by less than its excess) ends the check there with a reject whose failing
        intervals are bounded as refined so far (``prepared`` None too).  Otherwise (a
        reduction that fails while every piece passes, a singular or unreachable interval, or
        another form, gains or an initial error) the same bounds are computed step by step and
        the failing intervals refined, which gives the report its full detail.
        """
        t_start = time.perf_counter()
        ctrl = getattr(deformed, "ctrl", None)
        fused = self._fused_evaluator() if ctrl is not None else None
        refine = True
        if fused is not None:
            t_grid = np.asarray(deformed.t_grid, float)
            ctrl = np.asarray(ctrl, float)
            if t_grid.ndim == 1 and ctrl.shape == (t_grid.shape[0] - 1, 4, self.robot.dof):
                rep, refine = self._fused_check(fused, t_grid, ctrl, t_start)
                if rep is not None:
                    return rep
        return self._report(self.prepare_deformed(deformed, refine=refine), t_start)

    def _interval_verdict(self, out: np.ndarray) -> np.ndarray:
        """Rows reduced over an interval's pieces (the max of every column, the worst piece's
        terms): the limit at the interval's speed bound, and ``fail`` where a piece failed or the
        bound exceeds that limit (in place; returned).  The meaning of :func:`_interval_function`."""
        n = self.robot.dof
        o = 1 + 5 * n
        speed = out[:, o + 2 * n : o + 3 * n]
        if self._speed_dep:
            out[:, o + n : o + 2 * n] = np.minimum(self._peak, self._stall - self._slope * speed)
        over = ~(out[:, o : o + n] <= out[:, o + n : o + 2 * n]).all(axis=1)  # NaN compares False
        out[:, 0] = np.maximum(out[:, 0], over)
        return out

    def _leaf_rows(self, per_piece, ctrl, h):
        """Per-piece rows (P, width) of pieces with control points (P, 4, dim) and durations (P,)."""
        return self._eval_pieces(per_piece, ctrl.reshape(ctrl.shape[0], -1), h).copy()

    @staticmethod
    def _eval_pieces(evaluator, ctrl_rows, h):
        """Any of the per-piece graphs on control points (P, 4 dim) row-major and durations
        (P,), the inputs every one of them starts with; the output is a view of the buffer
        when it fits one (valid until the next call)."""
        width = ctrl_rows.shape[1]

        def fill(z):
            z[:, :width] = ctrl_rows
            z[:, width] = h

        return evaluator.rows(ctrl_rows.shape[0], fill)

    def _cut(self, ctrl, parts: int) -> np.ndarray:
        """Cubic pieces (P, 4, dim) cut into ``parts`` equal pieces each, (P, parts, 4, dim): de
        Casteljau as one product with a cached matrix."""
        flat = self._split_cache.get(parts)
        if flat is None:
            edges = np.arange(parts + 1) / parts
            flat = np.ascontiguousarray(restriction_matrices(3, edges[:-1], edges[1:]).reshape(-1, 4))
            self._split_cache[parts] = flat
        return (flat @ ctrl).reshape(ctrl.shape[0], parts, 4, ctrl.shape[2])

    def _refine_plan(self, m0: int) -> np.ndarray:
        """What the compiled refinement needs besides the pieces: the de Casteljau matrices of
        :meth:`_cut` for ``m0``, 2, 3 and 4 parts, and for every output column the joint whose
        worst piece it is taken from (-1: the maximum over the pieces)."""
        plan = self._split_cache.get(("plan", m0))
        if plan is None:
            for parts in (m0, 2, 3, 4):
                self._cut(np.zeros((1, 4, 1)), parts)  # fills the matrix cache
            joint = np.full(self._fused[0].n_out, -1.0)
            joint[self._term_cols] = np.arange(self.robot.dof)[None, :]
            plan = np.concatenate([self._split_cache[m].ravel() for m in (m0, 2, 3, 4)] + [joint])
            self._split_cache[("plan", m0)] = plan
        return plan

    def _split(self, ctrl, h, parts: int):
        """:meth:`_cut` flattened, piece by piece in order, with the pieces' durations (P parts,)."""
        sub = self._cut(ctrl, parts)
        return sub.reshape(-1, 4, ctrl.shape[2]), np.repeat(h / parts, parts)

    def _reduce_leaves(self, iv: np.ndarray, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per-interval rows from pieces of any widths, as :func:`_interval_function` reduces
        them: (the intervals, their rows)."""
        n = self.robot.dof
        o = 1 + 5 * n
        order = np.argsort(iv, kind="stable")
        iv, rows = iv[order], rows[order]
        first = np.empty(iv.size, dtype=bool)
        first[0] = True
        np.not_equal(iv[1:], iv[:-1], out=first[1:])
        starts = np.flatnonzero(first)
        out = np.maximum.reduceat(rows, starts, axis=0)
        # Each interval's worst piece per joint: the last of its pieces whose bound is the
        # interval's max (a NaN bound, which the max propagates, is the worst), all joints at once.
        bound = rows[:, o : o + n]
        top = out[:, o : o + n][np.cumsum(first) - 1]
        hit = (bound == top) | (np.isnan(bound) & np.isnan(top))
        worst = np.maximum.reduceat(np.where(hit, np.arange(iv.size)[:, None], -1), starts, axis=0)  # (intervals, n)
        out[:, self._term_cols] = rows[worst[:, None, :], self._term_cols[None]]
        return iv[starts], self._interval_verdict(out)

    def _refine_pieces(self, per_piece, ctrl, h, out):
        """Re-bound the failing intervals on finer pieces, refining only the pieces that fail.

        The failing intervals are cut into ``4 subdivide`` pieces; every piece that still
        fails is cut into 4 (at the end into 2), down to ``1 / max_subdivide`` of its interval.
        Every piece's row bounds its own stretch, so an interval is bounded by the reduction of
        its current pieces (:meth:`_reduce_leaves`).  The refinement stops as soon as a piece
        cannot pass: it fails at the finest width, or its last cut improved its bound / limit
        ratio by less than its remaining excess (the motion is rejected either way).  Every
        interval's row then reduces all of its current pieces, failing ones included: a sound
        bound of the interval as refined so far.

        Returns ``(rows, stopped)``: every interval's rows (``out``, updated in place), and
        whether the refinement stopped at a piece that cannot pass (``rows`` may also fail
        where every piece passes: the reduction's verdict, see :meth:`_interval_verdict`).
        """
        n = self.robot.dof
        o = 1 + 5 * n
        idx = np.flatnonzero(out[:, 0] > 0)
        m = 4 * self.subdivide
        if m > self.max_subdivide:
            return out, True  # no refinement allowed: the intervals' own rows are the verdict
        iv = np.repeat(idx, m)
        pc, ph = self._split(ctrl[idx], h[idx], m)
        width = m  # pieces per interval at the current depth
        parent = None
        done_iv, done_rows = [], []
        stopped = False
        while iv.size:
            rows = self._leaf_rows(per_piece, pc, ph)
            bad = rows[:, 0] > 0
            split = min(4, self.max_subdivide // width)
            if bad.any():
                with np.errstate(divide="ignore", invalid="ignore"):
                    ratio = np.nan_to_num(np.max(rows[bad, o : o + n] / rows[bad, o + n : o + 2 * n], axis=1), nan=np.inf)
                    # as fine as allowed and still failing, or a refinement that will not get there
                    stopped = split < 2 or (parent is not None and bool(np.any(np.isfinite(ratio) & (ratio - 1.0 > parent[bad] - ratio))))
            if stopped:
                done_iv.append(iv)
                done_rows.append(rows)
                break
            done_iv.append(iv[~bad])
            done_rows.append(rows[~bad])
            if not bad.any():
                break
            width *= split
            parent = np.repeat(ratio, split)
            iv = np.repeat(iv[bad], split)
            pc, ph = self._split(pc[bad], ph[bad], split)
        which, rows = self._reduce_leaves(np.concatenate(done_iv), np.concatenate(done_rows))
        out[which] = rows
        return out, stopped

    def _fused_check(self, fused, t_grid, ctrl, t_start) -> "tuple[FeasibilityReport | None, bool]":
        """The compiled check: the screen, the flagged intervals on ``subdivide`` pieces, then
        the failing ones refined piece by piece (:meth:`_refine_pieces`), in one call with the
        SIMD kernels (bound by :meth:`_bind_first_pass`), else stage by stage with numpy in between.
        A piece that cannot pass stops it with a reject (:meth:`_stopped_report`).  Returns
        ``(report, refine)``: the report, or None for the step-by-step route (``refine``: with
        its refinement).  None when every piece passes but an interval's reduction fails (the
        refined step-by-step route may pass it), or when the refinement stopped at a piece whose
        bound is not finite (singular or outside the region at the finest width, or a cut that
        did not help: the step-by-step route names it on the unrefined pieces, whose boxes
        contain the refined ones)."""
        run = self._first_pass()
        whole = None if run is None else run(np.ascontiguousarray(ctrl), np.ascontiguousarray(t_grid))
        if whole is not None and whole[0] != 3:
            if whole[0] == 5:  # a piece cannot pass: rejected
                rep = self._stopped_report(whole[1], t_grid, t_start)
                return rep, False
            if whole[0]:
                return None, True  # not finite, not increasing, or failing by the reduction: the step-by-step route
            return self._accepted_report(whole[1], t_grid, t_start, (float(whole[2][0]), bool(whole[2][1])), negated=True), False
        n = self.robot.dof
        fused, per_interval = fused
        kk = ctrl.shape[0]
        screen = self._screen_evaluator()
        # One scalar test for the whole input (NaN or inf anywhere makes the sum non-finite).
        h = np.diff(t_grid)
        if h.size == 0 or not h.min() > 0 or not math.isfinite(ctrl.sum() + t_grid.sum()):
            return None, True
        out = self._eval_pieces(screen, ctrl.reshape(kk, 4 * n), h).copy()
        flagged = (out[:, 0] > 0).any()
        if flagged and screen is not per_interval:
            # The flagged intervals at ``subdivide`` pieces, as without the screen.
            idx = np.flatnonzero(out[:, 0] > 0)
            out[idx] = self._eval_pieces(per_interval, ctrl[idx].reshape(idx.size, 4 * n), h[idx])
            flagged = (out[:, 0] > 0).any()
        if flagged:
            out, stopped = self._refine_pieces(fused, ctrl, h, out)
            if stopped:
                return self._stopped_report(out, t_grid, t_start), False
            if (out[:, 0] > 0).any():
                return None, True  # every piece passes, the reduction fails: the step-by-step route may pass it
        return self._accepted_report(out, t_grid, t_start), False

    def _stopped_report(self, out: np.ndarray, t_grid, t_start) -> "FeasibilityReport | None":
        """The reject of a check whose refinement stopped at a piece that cannot pass, from its
        rows ``out`` (K, width; the kernel's -q_lo columns), which it takes over: every bound
        is sound, the failing intervals' as refined when the check stopped (their pieces were
        not all refined to the finest width).  None when a failing interval's bound is not
        finite or none exceeds its limit (singular or outside the region: the step-by-step
        route names it)."""
        n = self.robot.dof
        kk = out.shape[0]
        o = 1 + 5 * n
        bound, limit = out[:, o : o + n], out[:, o + n : o + 2 * n]
        failing = out[:, 0] > 0
        if not (np.isfinite(bound[failing]).all() and np.isfinite(limit[failing]).all() and (bound > limit).any()):
            return None
        terms = out[:, 1:o].reshape(kk, 5, n).transpose(1, 0, 2)
        np.negative(out[:, o + 3 * n : o + 4 * n], out=out[:, o + 3 * n : o + 4 * n])
        q_range = out[:, o + 3 * n :].reshape(kk, 2, n).transpose(0, 2, 1)
        speed = out[:, o + 2 * n : o + 3 * n]
        reason = _torque_reason(t_grid, bound, limit, terms, speed) + " (the check stopped at a piece that cannot pass; failing intervals bounded as refined so far)"
        return self._new_report(FeasibilityStatus.TORQUE_LIMIT, reason, t_grid, bound, limit, terms, speed, t_start, None, q_range)

    def _screen_evaluator(self) -> "RowEvaluator":
        """The first pass's graph: the one-piece screen, or the interval graph itself when the
        screen is off (or ``subdivide`` is 1, where the two are the same bound)."""
        return self._fused[2] if self.screen and self.subdivide > 1 else self._fused[1]

    def _first_pass(self):
        """The compiled first pass bound to this checker (``run(ctrl, t_grid)``), or None."""
        return self._bound_check

    def _bind_first_pass(self):
        """:meth:`RowEvaluator.bind_check` for this checker's evaluators and settings, or None
        (bound once per checker, by :meth:`_set_gains`)."""
        fused, per_interval, _ = self._fused
        screen = self._screen_evaluator()
        m0 = 4 * self.subdivide
        return fused.bind_check(screen, per_interval, screen is not per_interval, m0, self.max_subdivide,
                                self._refine_plan(m0), self.robot.dof, self._torque_curve, self._joint_limits)

    def _accepted_report(self, out: np.ndarray, t_grid, t_start, extremes=None, negated: bool = False) -> FeasibilityReport:
        """The report of a check whose every interval passed, from its rows ``out`` (K, width),
        which it takes over (its arrays are views of them); ``extremes`` as in the report;
        ``negated``: the kernel's -q_lo columns already hold q_lo."""
        n = self.robot.dof
        kk = out.shape[0]
        o = 1 + 5 * n
        terms = out[:, 1:o].reshape(kk, 5, n).transpose(1, 0, 2)
        # The kernel's (-q_lo, q_hi) as (K, dof, 2) ranges: a view of ``out``, which the report owns.
        if not negated:
            np.negative(out[:, o + 3 * n : o + 4 * n], out=out[:, o + 3 * n : o + 4 * n])
        q_range = out[:, o + 3 * n :].reshape(kk, 2, n).transpose(0, 2, 1)
        return self._new_report(
            FeasibilityStatus.ACCEPTED, _ACCEPTED, t_grid, out[:, o : o + n], out[:, o + n : o + 2 * n], terms,
            out[:, o + 2 * n : o + 3 * n], t_start, None, q_range, extremes,
        )

    def _new_report(self, status, reason, t_grid, bound, limit, terms, speed, t_start, prep, q_range, extremes=None) -> FeasibilityReport:
        return FeasibilityReport(
            status=status,
            reason=reason,
            t_grid=t_grid,
            bound=bound,
            limit=limit,
            terms=terms,
            joint_speed=speed,
            mode=self.disturbance.mode,
            form=self.form,
            scope=self.scope,
            kp=self.kp,
            kv=self.kv,
            errors=self.errors,
            check_time=time.perf_counter() - t_start,
            prepared=prep,
            joint_range=q_range,
            extremes=extremes,
        )

    def _pieces(self, deformed):
        """Task ranges (K, S, dim, 2) and control points (K, S, 4, dim) or None of the pieces."""
        x_range = deformed.x_range
        ctrl = getattr(deformed, "ctrl", None)
        if ctrl is None:
            # Plain ranges only (no control points): sound, without the refined kinematic bound.
            return x_range, None
        if self.subdivide > 1:
            sub = self._cut(np.asarray(ctrl, float), self.subdivide)
            return np.stack([sub.min(axis=2), sub.max(axis=2)], axis=-1), sub
        return x_range, (None if ctrl is None else np.asarray(ctrl, float)[:, None])

    def prepare_deformed(self, deformed, *, refine: bool = True) -> "_Prepared":
        """:meth:`prepare` for a deformed trajectory (what :func:`deformopt.tuning.retune` reuses).

        With ``refine`` the intervals failing at the checker's gains are re-bounded on finer
        pieces (:meth:`refine`); the gain tuner prepares without and refines at its result.
        """
        ctrl = getattr(deformed, "ctrl", None)
        if ctrl is not None and self._kernel is not None:
            # The fused kernel needs only the control points (it bounds the ranges itself).
            t_grid, ctrl, x1, x2 = self._validated_ctrl(deformed.t_grid, ctrl, deformed.xd_bound, deformed.xdd_bound)
            prep = self._finish(t_grid, *self._kernel_rows(self._cut(ctrl, self.subdivide), np.diff(t_grid)), x1, x2)
        else:
            x_range, sub = self._pieces(deformed)
            t_grid, x_range, x1, x2, ctrl = self._validated(deformed.t_grid, x_range, deformed.xd_bound, deformed.xdd_bound, sub)
            prep = self.prepare(t_grid, x_range, x1, x2, ctrl)
        return self.refine(prep, deformed) if refine else prep

    @staticmethod
    def _grid_and_bounds(t_grid, xd_bound, xdd_bound):
        """Float arrays t_grid (K+1,), xd_bound, xdd_bound (K,), checked for shape and finiteness."""
        t_grid = np.asarray(t_grid, float)
        x1 = np.asarray(xd_bound, float)
        x2 = np.asarray(xdd_bound, float)
        if t_grid.ndim != 1 or t_grid.shape[0] < 2:
            raise InputError(f"t_grid must be a 1-D grid of at least 2 times (one interval), got shape {t_grid.shape}")
        kk = t_grid.shape[0] - 1
        if x1.shape != (kk,) or x2.shape != (kk,):
            raise InputError(f"xd_bound {x1.shape} and xdd_bound {x2.shape} must have one value per interval of t_grid, ({kk},)")
        if not (np.isfinite(x1).all() and np.isfinite(x2).all() and np.isfinite(t_grid).all()):
            raise InputError("the deformed trajectory's grid or bounds contain NaN or inf")
        if not np.all(np.diff(t_grid) > 0):
            raise InputError("the deformed trajectory's t_grid must be strictly increasing")
        return t_grid, x1, x2, kk

    def _validated_ctrl(self, t_grid, ctrl, xd_bound, xdd_bound):
        t_grid, x1, x2, kk = self._grid_and_bounds(t_grid, xd_bound, xdd_bound)
        ctrl = np.asarray(ctrl, float)
        n = self.robot.dof
        if ctrl.shape != (kk, 4, n):
            raise InputError(f"ctrl must have shape ({kk}, 4, {n}) (control points per interval of t_grid), got {ctrl.shape}")
        if not np.isfinite(ctrl).all():
            raise InputError("the deformed trajectory's control points contain NaN or inf")
        return t_grid, ctrl, x1, x2

    def refine(self, prep: "_Prepared", deformed) -> "_Prepared":
        """``prep`` with the intervals that fail at the checker's gains re-bounded on finer pieces.

        A no-op without control points or with ``max_subdivide == subdivide``; refining an
        already refined ``prep`` again is sound (every subdivision bounds the same quantities).
        """
        full = getattr(deformed, "ctrl", None)
        if self.max_subdivide > self.subdivide and full is not None:
            prep = self._refine(prep, np.asarray(full, float))
        return prep


    def check_arrays(self, t_grid, x_range, xd_bound, xdd_bound, *, ctrl=None) -> FeasibilityReport:
        """Check from plain per-interval arrays.

        Parameters
        ----------
        t_grid : array_like, shape (K + 1,)
            Interval grid (s), increasing.
        x_range : array_like, shape (K, dim, 2) or (K, S, dim, 2)
            Task-coordinate range on each interval (or on ``S`` pieces of each interval).
        xd_bound, xdd_bound : array_like, shape (K,)
            Upper bounds of ``||xd||_2`` and ``||xdd||_2`` on each interval.
        ctrl : array_like, shape (K, S, 4, dim), optional
            Bezier control points of the trajectory on each piece (interval duration / S).
            With ``scope="segment"`` they give the tighter kinematic bound
            ``||J^-1(q) xd|| <= max_k ||J^-1(p) a'_k|| + ||J^-1(q) - J^-1(p)|| ||xd||`` at the
            piece's joint-box centre ``p`` instead of ``||xd|| / sigma_min``.

        Returns
        -------
        FeasibilityReport
        """
        t_start = time.perf_counter()
        prep = self.prepare(*self._validated(t_grid, x_range, xd_bound, xdd_bound, ctrl))
        return self._report(prep, t_start)

    def _validated(self, t_grid, x_range, xd_bound, xdd_bound, ctrl):
        t_grid, x1, x2, kk = self._grid_and_bounds(t_grid, xd_bound, xdd_bound)
        x_range = np.asarray(x_range, float)
        n = self.robot.dof
        if x_range.ndim == 3:
            x_range = x_range[:, None]
        if x_range.ndim != 4 or x_range.shape[0] != kk or x_range.shape[2:] != (n, 2):
            raise InputError(f"x_range must match t_grid ({kk} intervals): got {x_range.shape}, want ({kk}, {n}, 2)")
        if not np.isfinite(x_range).all():
            raise InputError("the deformed trajectory's task ranges contain NaN or inf")
        if ctrl is not None:
            ctrl = np.asarray(ctrl, float)
            if ctrl.shape != x_range.shape[:2] + (4, n):
                raise InputError(f"ctrl must have shape {x_range.shape[:2] + (4, n)}, got {ctrl.shape}")
        return t_grid, x_range, x1, x2, ctrl


    def _rows(self, x_range, h, ctrl):
        """Per-interval constants (K, n_columns), outside mask (K,) and refined kinematic bounds.

        ``x_range`` is (K, S, dim, 2); the kinematic bounds ``(||qd||, |qd_i|, ||qdd||)`` are
        refined only for ``scope="segment"`` with control points, else ``None``.
        """
        kk, ns = x_range.shape[:2]
        if ctrl is not None and self._kernel is not None:
            return self._kernel_rows(ctrl, h)
        flat = x_range.reshape((kk * ns,) + x_range.shape[2:])
        use_ctrl = ctrl is not None and self.scope == "segment"
        rows, outside, boxes = self._piece_rows(flat)
        kin = None
        if use_ctrl:
            kin = self._refined_kinematics(rows, boxes, ctrl.reshape((kk * ns,) + ctrl.shape[2:]), np.repeat(h / ns, ns))
            kin = tuple(None if a is None else a.reshape((kk, ns) + a.shape[1:]).max(axis=1) for a in kin)
        if ns > 1:
            rows = rows.reshape(kk, ns, -1).max(axis=1)
            outside = outside.reshape(kk, ns).any(axis=1)
        return rows, outside, kin

    def _kernel_rows(self, ctrl, h):
        """:meth:`_rows` from control points (K, S, 4, dim) with the fused kernel (one call)."""
        kk, ns = ctrl.shape[:2]
        n = self.robot.dof
        out = self._eval_pieces(self._kernel, ctrl.reshape(kk * ns, 4 * n), np.repeat(h / ns, ns))
        if ns > 1:
            out = out.reshape(kk, ns, -1).max(axis=1)  # NaN (unreachable / singular piece) propagates
        return self._unpack(out)

    def _unpack(self, out):
        """Kernel rows (K, layout size) -> (constants rows, outside, kinematic bounds)."""
        lay = self._layout
        kk, n = out.shape[0], self.robot.dof
        q_range = np.stack([-out[:, lay["neg_q_lo"]], out[:, lay["q_hi"]]], axis=-1)
        kin = (out[:, lay["qd"]].copy(), out[:, lay["qd_joint"]].copy(), out[:, lay["qdd"]].copy(), out[:, lay["qdd_joint"]].copy(),
               out[:, lay["m_abs"]].reshape(kk, n, n).copy(), q_range)
        return out[:, lay["rows"]].copy(), out[:, 0] > 0, kin

    def _refined_kinematics(self, rows, boxes, ctrl, h):
        """Kinematic bounds per piece from ``J^-1`` at the box centre plus its perturbation.

        ``boxes = (J0, H0, centre, half)``: the Jacobian and the forward-kinematics Hessians
        at the joint-box centre with ``q1 = 0``, the centre and the half-widths (P, dof).  With
        ``J(q) = J(p) + D``, ``||D|| <= lip . r + r_1 ||J0(p)||`` and
        ``||J^-1(q) - J^-1(p)|| <= ||D|| / (sigma_lo sigma_p)``.  The centripetal part
        ``J^-1 Jd qd = J0^-1 w0`` with ``w0_a = qd^T H0_a qd`` (the base rotation cancels) is
        bounded entry by entry from the per-joint speed bounds:
        ``|w0_a| <= |qd|^T (|H0_a(p)| + lip_j . r) |qd|``.
        """
        n = self.robot.dof
        j0, h0, centre, r, m0 = boxes
        cols = self._cols
        lip_j = self.constants.lipschitz[cols["negsig"]]
        # J(p) = diag(R(p1), 1) J0(p) for a planar chain (position rows rotate with q1).
        c1, s1 = np.cos(centre[:, 0]), np.sin(centre[:, 0])
        jp = j0.copy()
        jp[:, 0] = c1[:, None] * j0[:, 0] - s1[:, None] * j0[:, 1]
        jp[:, 1] = s1[:, None] * j0[:, 0] + c1[:, None] * j0[:, 1]
        sig_p, sv_max = _singular_extremes(j0)
        sig_lo = -rows[:, cols["negsig"]]
        dj = r @ lip_j + r[:, 0] * sv_max  # ||J(q) - J(p)|| <= Lip r + |q1 - p1| ||J0(p)||
        with np.errstate(divide="ignore", invalid="ignore"):
            jinv = _inv_small(np.where((sig_p > self.sigma_tol)[:, None, None], jp, np.eye(n)))
            delta = np.where(sig_lo > self.sigma_tol, dj / (sig_lo * sig_p), np.nan)
            inv_lo = np.where(sig_lo > self.sigma_tol, 1.0 / sig_lo, np.nan)
        d1 = 3.0 * np.diff(ctrl, axis=1) / h[:, None, None]  # (P, 3, n) velocity control points
        d2 = 2.0 * np.diff(d1, axis=1) / h[:, None, None]  # (P, 2, n)
        jinv_t = np.swapaxes(jinv, 1, 2)
        v1 = d1 @ jinv_t  # (P, 3, n): J(p)^-1 applied to every control point
        v2 = d2 @ jinv_t
        x1 = _fro(d1, -1).max(axis=1)
        x2 = _fro(d2, -1).max(axis=1)
        qd_n = _fro(v1, -1).max(axis=1) + delta * x1
        qd_i = np.abs(v1).max(axis=1) + (delta * x1)[:, None]
        # Centripetal term J^-1 Jd qd = J0(q)^-1 w0(q, qd), w0_a = qd^T H0_a qd (the base rotation
        # cancels).  Its main part at the centre, J0(p)^-1 w0(p, y) with y = J(p)^-1 xd(t) a
        # quadratic Bezier, is a quartic Bezier: bounded by its control points.  The rest:
        # ||J0(q)^-1 - J0(p)^-1|| j V^2 + ||J0(p)^-1|| ((lip_j . r) V^2 + j_p (V + Y) delta x1).
        lip_h = self.constants.lipschitz[cols["j"]]
        yhy = (v1[:, None] @ h0) @ np.swapaxes(v1, 1, 2)[:, None]  # (P, a, 3, 3): y_c^T H_a y_d
        quart = yhy.reshape(yhy.shape[0], yhy.shape[1], 9) @ _QUARTIC_W.reshape(9, 5)  # (P, a, 5)
        with np.errstate(divide="ignore", invalid="ignore"):
            j0inv = _inv_small(np.where((sig_p > self.sigma_tol)[:, None, None], j0, np.eye(n)))
            delta0 = np.where(sig_lo > self.sigma_tol, (r @ lip_j) / (sig_lo * sig_p), np.nan)
            inv_p = np.where(sig_p > self.sigma_tol, 1.0 / sig_p, np.nan)
        main = _fro(j0inv @ quart, 1).max(axis=-1)
        j_p = _fro(_spectral_sym(h0), -1)
        y_max = _fro(v1, -1).max(axis=1)
        v_sq = qd_n * qd_n
        # NaN marks singular or unreachable pieces (rejected downstream); inf * 0 there is expected.
        with np.errstate(invalid="ignore"):
            cent = main + delta0 * rows[:, cols["j"]] * v_sq + inv_p * ((r @ lip_h) * v_sq + j_p * (qd_n + y_max) * delta * x1)
            cent_alt = inv_lo * rows[:, cols["j"]] * v_sq
        qdd_n = _fro(v2, -1).max(axis=1) + delta * x2 + np.minimum(cent, cent_alt)
        # Per joint: the same pieces, the joint's component of the main parts.
        rest = cent - main
        main_i = np.abs(j0inv @ quart).max(axis=-1)
        qdd_i = np.abs(v2).max(axis=1) + (delta * x2)[:, None] + np.minimum(main_i + rest[:, None], cent_alt[:, None])
        # Entry bounds of M on the box (an entry moves no more than its row's norm).
        m_abs = np.abs(m0) + (r @ self.constants.lipschitz[cols["m_row"]].T)[:, :, None]
        return qd_n, qd_i, qdd_n, qdd_i, m_abs, None

    def _piece_rows(self, x_range):
        c = self.constants
        if self.scope == "cells":
            return c.lookup(x_range) + (None,)
        if self.scope == "region":
            rows, outside = c.lookup(x_range)
            return np.broadcast_to(c.region_row, rows.shape), outside, None
        # "segment": interval IK of each interval's own task range, constants at the box centre
        # plus the Lipschitz margin (one batched model evaluation).
        lo_box, hi_box = c.task_box[:, 0], c.task_box[:, 1]
        outside = ((x_range[:, :, 0] < lo_box - 1e-9) | (x_range[:, :, 1] > hi_box + 1e-9)).any(axis=1)
        n = self.robot.dof
        q_box, reach = interval_ik(self.robot, x_range)
        rows = np.full((x_range.shape[0], 5 + 3 * n), -np.inf)
        j0 = np.tile(np.eye(n), (x_range.shape[0], 1, 1))
        h0 = np.zeros((x_range.shape[0], n, n, n))
        m0 = np.zeros((x_range.shape[0], n, n))
        centre = np.zeros((x_range.shape[0], n))
        half = np.zeros((x_range.shape[0], n))
        idx = np.flatnonzero(reach)
        if idx.size:
            qb = q_box[idx]
            centre[idx] = qb.mean(axis=-1)
            half[idx] = 0.5 * (qb[..., 1] - qb[..., 0])
            rows[idx], j0[idx], h0[idx], m0[idx] = _box_rows(_entries_for(self.robot), c.lipschitz, centre[idx], half[idx], with_jacobian=True)
        return rows, outside, (j0, h0, centre, half, m0)

    def prepare(self, t_grid, x_range, x1, x2, ctrl=None) -> "_Prepared":
        """The gain-independent part of a check (constants and kinematic bounds per interval)."""
        rows, outside, kin = self._rows(x_range, np.diff(t_grid), ctrl)
        return self._finish(t_grid, rows, outside, kin, x1, x2)

    def _finish(self, t_grid, rows, outside, kin, x1, x2) -> "_Prepared":
        # All cells touched unreachable: the motion cannot be executed on this arm.
        outside = outside | ~np.isfinite(rows[:, 0])
        cols = self._cols
        sig = -rows[:, cols["negsig"]]
        singular = (sig <= self.sigma_tol) & ~outside
        n = self.robot.dof
        q_range = None
        if kin is None:
            with np.errstate(divide="ignore", invalid="ignore"):
                inv_sig = np.where(sig > self.sigma_tol, 1.0 / np.where(sig > 0, sig, 1.0), np.nan)
            qd_b = x1 * inv_sig
            qdd_b = (x2 + rows[:, cols["j"]] * qd_b * qd_b) * inv_sig
            qd_joint = np.broadcast_to(qd_b[:, None], (qd_b.size, n))
            qdd_joint = np.broadcast_to(qdd_b[:, None], (qdd_b.size, n))
            m_abs = None
        else:
            qd_b, qd_joint, qdd_b, qdd_joint, m_abs, q_range = kin
            bad = singular | outside
            if bad.any():
                qd_b = np.where(bad, np.nan, qd_b)
                qdd_b = np.where(bad, np.nan, qdd_b)
                qd_joint = np.where(bad[:, None], np.nan, qd_joint)
                qdd_joint = np.where(bad[:, None], np.nan, qdd_joint)
                m_abs = np.where(bad[:, None, None], np.nan, m_abs)
        return _Prepared(
            t_grid=t_grid, rows=rows, outside=outside, singular=singular, qd=qd_b, qd_joint=qd_joint, qdd=qdd_b,
            qdd_joint=qdd_joint, m_abs=m_abs, x1=x1, x2=x2, q_range=q_range,
        )

    def _refine(self, prep: "_Prepared", ctrl: np.ndarray) -> "_Prepared":
        """Re-bound the failing intervals on finer pieces (x4 per round, up to ``max_subdivide``).

        Each subdivision gives valid upper bounds of the same quantities, so the elementwise
        minimum over subdivisions is one too (the paper's "more segments" fallback, applied
        only where it is needed).
        """
        pieces = self.subdivide
        prev = None
        while pieces < self.max_subdivide:
            _, bound, limit, _ = self._own_core(prep)
            over = (~(bound[0] <= limit[0])).any(axis=1)
            bad = over | prep.singular | prep.outside
            if not bad.any():
                break
            with np.errstate(divide="ignore", invalid="ignore"):
                ratio = np.nan_to_num(np.max(bound[0] / limit[0], axis=1), nan=np.inf)
            if prev is not None:
                # A torque failure that the last (much finer) round improved by less than its
                # remaining excess is not fixed by the next one (the Lipschitz margins that
                # subdivision removes shrink with the pieces): stop refining it.  This only
                # saves work on motions that are rejected anyway; it never accepts anything.
                with np.errstate(invalid="ignore"):  # inf - inf on rejected intervals: not hopeless
                    hopeless = over & ~(prep.singular | prep.outside) & (ratio - 1.0 > prev - ratio)
                bad &= ~hopeless
            prev = ratio
            idx = np.flatnonzero(bad)
            if idx.size == 0:
                break
            pieces = min(pieces * 4, self.max_subdivide)
            sub = self._cut(ctrl[idx], pieces)
            xr = np.stack([sub.min(axis=2), sub.max(axis=2)], axis=-1)
            rows_i, outside_i, kin_i = self._rows(xr, np.diff(prep.t_grid)[idx], sub if self.scope == "segment" else None)
            rows = prep.rows.copy()
            rows[idx] = np.fmin(rows[idx], rows_i)
            outside = prep.outside.copy()
            outside[idx] = outside_i | ~np.isfinite(rows_i[:, 0])
            kin = None
            if kin_i is not None and prep.m_abs is not None:
                kin = [np.array(a, copy=True) for a in (prep.qd, prep.qd_joint, prep.qdd, prep.qdd_joint, prep.m_abs)]
                for full, part in zip(kin, kin_i[:5]):
                    full[idx] = np.fmin(full[idx], part)
                # Joint ranges are replaced, not intersected: two hulls of one set may sit in
                # different 2 pi branches, and their intersection would then not contain it.
                q_range = None
                if prep.q_range is not None and kin_i[5] is not None:
                    q_range = prep.q_range.copy()
                    q_range[idx] = kin_i[5]
                kin.append(q_range)
            prep = self._finish(prep.t_grid, rows, outside, kin, prep.x1, prep.x2)
        return prep

    def report(self, prepared: "_Prepared", *, t_start: float | None = None) -> FeasibilityReport:
        """The report of a prepared check (:meth:`prepare_deformed`, :meth:`refine`) at this
        checker's gains.

        Parameters
        ----------
        prepared : the result of :meth:`prepare_deformed` or :meth:`prepare`
        t_start : float, optional
            ``time.perf_counter()`` at which the caller's check started (for
            :attr:`FeasibilityReport.check_time`); default now.
        """
        return self._report(prepared, time.perf_counter() if t_start is None else t_start)

    def bound_ratios(self, prepared: "_Prepared", kp) -> np.ndarray:
        """The largest ``bound / limit`` over every interval and joint, for a batch of gains.

        The check's own arithmetic (form, disturbance, initial error, speed-dependent limit) on
        the gain-independent part ``prepared``, vectorised over the candidates: what the gain
        tuner (:func:`deformopt.tuning.retune`) minimises.

        Parameters
        ----------
        prepared : the result of :meth:`prepare_deformed` or :meth:`prepare`
        kp : array_like, shape (B, dof)
            Candidate proportional gains (1/s^2), each with ``kv = 2 sqrt(kp)``.

        Returns
        -------
        numpy.ndarray, shape (B,)
            ``max_{k, i} bound / limit`` per candidate; ``inf`` where a bound is not finite
            (singular or unreachable intervals) or a limit is not positive.  A candidate is
            feasible exactly when its ratio is ``<= 1``.
        """
        kp = np.asarray(kp, float)
        if kp.ndim != 2 or kp.shape[1] != self.robot.dof or not (kp > 0).all():
            raise InputError(f"kp must be positive gains of shape (B, {self.robot.dof}), got shape {kp.shape}")
        _, bound, limit, _ = self._core(prepared, kp, with_terms=False)
        with np.errstate(divide="ignore", invalid="ignore"):
            if not self._speed_dep:
                # A box limit does not depend on the gains: multiply by its inverse (inf where the
                # limit is 0, so any positive bound is infeasible there; NaN -> inf below).
                ratio = bound * self._inv_tau_max
            else:
                ratio = np.where(limit > 0, bound / np.where(limit > 0, limit, 1.0), np.inf)
        ratio = ratio.reshape(kp.shape[0], -1)
        return np.where(np.isnan(ratio), np.inf, ratio).max(axis=1)

    def _report(self, prep: "_Prepared", t_start: float) -> FeasibilityReport:
        t_grid, rows, outside, singular = prep.t_grid, prep.rows, prep.outside, prep.singular
        terms, bound, limit, speed = self._own_core(prep)
        terms, bound, limit, speed = terms[:, 0], bound[0], limit[0], speed[0]
        margin = limit - bound
        if outside.any():
            k = int(np.argmax(outside))
            status = FeasibilityStatus.OUTSIDE_REGION
            reason = (
                f"interval {k} ([{t_grid[k]:.4g}, {t_grid[k + 1]:.4g}] s) leaves the task region "
                f"{self.constants.task_box.tolist()} of the robot constants; compute constants for a larger region"
            )
        elif singular.any():
            k = int(np.argmax(singular))
            status = FeasibilityStatus.SINGULAR
            reason = (
                f"interval {k} ([{t_grid[k]:.4g}, {t_grid[k + 1]:.4g}] s) may pass through or near a singular pose "
                f"(sigma_min lower bound {-rows[k, 0]:.3g} <= {self.sigma_tol:g}); joint velocities are unbounded there"
            )
        elif not (margin >= 0).all():
            status = FeasibilityStatus.TORQUE_LIMIT
            reason = _torque_reason(t_grid, bound, limit, terms, speed)
        else:
            status = FeasibilityStatus.ACCEPTED
            reason = _ACCEPTED
        return self._new_report(status, reason, t_grid, bound, limit, terms, speed, t_start, prep, prep.q_range)

    def _own_core(self, prep: "_Prepared"):
        """:meth:`_core` at the checker's gains, memoised for the last ``prep`` (the refinement's
        last round and the report need the same numbers)."""
        memo = getattr(self._memo, "last", None)
        if memo is not None and memo[0] is prep:
            return memo[1]
        out = self._core(prep, self.kp[None], own=True)
        self._memo.last = (prep, out)
        return out

    def _core(self, prep: "_Prepared", kp, *, with_terms: bool = True, own: bool = False):
        """Vectorised bound arithmetic for a batch of gains ``kp`` (B, dof).

        Returns terms (5, B, K, dof), bound (B, K, dof), limit (B, K, dof) and the joint
        speed bound (B, K, dof).  ``own``: ``kp`` is ``self.kp[None]`` (its error bounds are
        reused).
        """
        t_grid, rows = prep.t_grid, prep.rows
        cols = self._cols
        c = self.constants
        if own:
            eb = self.errors
            e, ed, u = eb.e[None, None], eb.ed[None, None], eb.u[None, None]
            box = self._e0
        else:
            e, ed, u, up = _forced(kp, self.disturbance.mode, self._delta, c.minv, self._dt)  # (B, dof)
            e = e[:, None, :]
            ed = ed[:, None, :]
            u = u[:, None, :]
            box = self._initial_box(kp)
        if box is not None:
            e0, ed0 = (np.broadcast_to(a, kp.shape)[:, None, :] for a in box)
            eh, edh, uh = self._homogeneous(t_grid, kp[:, None, :], e0, ed0)  # broadcast (B, K, dof)
            eh, edh, uh = np.broadcast_arrays(eh, edh, uh)
            e, ed, u = e + eh, ed + edh, u + uh
            infl = c.inflation(e)  # per interval: the initial error decays
        elif own:
            infl = self._infl[None, None, :]
        else:
            infl = c.inflation(e[:, 0, :])[:, None, :]
        if self.form == "paper":
            w = np.sqrt(kp)[:, None, :]
            u = kp[:, None, :] * e + 2.0 * w * ed
        qd_b, qdd_b = prep.qd, prep.qdd
        # np.add.reduce: the ufunc directly (np.sum's Python wrapper costs more than the sum here).
        ed_norm = np.sqrt(np.add.reduce(ed * ed, axis=-1))  # (B, K or 1)
        u_norm = np.sqrt(np.add.reduce(u * u, axis=-1))
        speed = prep.qd_joint[None] + ed  # (B, K, dof) bound of |qd_i|
        vq = (qd_b[None, :] + ed_norm)[..., None]
        if self.form == "per_joint":
            m_i = rows[None, :, cols["m_row"]] + infl[..., cols["m_row"]]
            inertial = m_i * qdd_b[None, :, None]
            feedback = m_i * u_norm[..., None]
            if prep.m_abs is not None:
                # Entry-wise alternative |M_i. a| <= sum_j |M_ij| |a_j| with per-joint bounds.
                # The inflation adds the same amount to every entry of row i, so
                # sum_j (|M_ij| + infl_i) a_j = (|M| a)_i + infl_i sum_j a_j: the gain-independent
                # product is computed once per prepared motion, not per gain candidate.
                d = prep.derived
                if "m_abs_qdd" not in d:
                    d["m_abs_qdd"] = (prep.m_abs @ prep.qdd_joint[..., None])[..., 0]  # (K, n)
                    d["qdd_sum"] = prep.qdd_joint.sum(axis=-1)[:, None]  # (K, 1)
                infl_m = infl[..., cols["m_row"]]  # (B, 1 or K, n)
                inertial = np.minimum(inertial, d["m_abs_qdd"] + infl_m * d["qdd_sum"])
                kk, n = prep.m_abs.shape[:2]
                if u.shape[1] == 1:  # one u per gain vector: one matrix product for the batch
                    m_u = (prep.m_abs.reshape(kk * n, n) @ u[:, 0].T).reshape(kk, n, -1).transpose(2, 0, 1)
                else:
                    m_u = (prep.m_abs[None] @ u[..., None])[..., 0]
                feedback = np.minimum(feedback, m_u + infl_m * np.add.reduce(u, axis=-1, keepdims=True))
            coriolis = (rows[None, :, cols["c_row"]] + infl[..., cols["c_row"]]) * vq * vq
            gravity = rows[None, :, cols["g_row"]] + infl[..., cols["g_row"]]
            friction = self._v * speed + self._k
            gain = self._gain
        else:
            m = rows[None, :, cols["m"]] + infl[..., cols["m"]]
            inertial = (m * qdd_b[None, :])[..., None]
            feedback = (m * u_norm)[..., None]
            coriolis = (rows[None, :, cols["c"]] + infl[..., cols["c"]])[..., None] * vq * vq
            gravity = (rows[None, :, cols["g"]] + infl[..., cols["g"]])[..., None]
            friction = float(np.max(self._v)) * vq + float(np.linalg.norm(self._k))
            gain = float(np.min(self._gain))
        shape = (kp.shape[0], rows.shape[0], self.robot.dof)
        if with_terms:
            terms = np.empty((5,) + shape)  # assignment broadcasts (much cheaper than broadcast_to + stack)
            for slot, a in zip(terms, (inertial, feedback, coriolis, gravity, friction)):
                slot[...] = a
            bound = np.add.reduce(terms, axis=0) / gain
        else:  # the tuner needs only the sum
            terms = None
            bound = (inertial + feedback + coriolis + gravity + friction) / gain
            if bound.shape != shape:
                bound = np.broadcast_to(bound, shape)
        if self._speed_dep:
            limit = np.minimum(self._peak, self._stall - self._slope * speed)
        else:
            limit = np.empty(bound.shape)
            limit[...] = self._tau_max
        return terms, bound, limit, speed


def interval_maxima(t_grid, t, values) -> np.ndarray:
    """Largest ``|values|`` over the samples inside each interval (closed intervals).

    Parameters
    ----------
    t_grid : array_like, shape (K + 1,)
        Interval grid (s).
    t : array_like, shape (N,)
        Sample times (s).
    values : array_like, shape (N, dof)

    Returns
    -------
    numpy.ndarray, shape (K, dof)
        ``nan`` for intervals without samples.  A sample on a knot counts for both
        neighbouring intervals.
    """
    t_grid = finite_array("t_grid", t_grid)
    t = finite_array("t", t)
    v = np.abs(finite_array("values", values, shape=(t.size, None)))
    kk = t_grid.size - 1
    out = np.full((kk, v.shape[1]), -np.inf)
    tol = 1e-12 * max(1.0, abs(t_grid[-1]))
    right = np.clip(np.searchsorted(t_grid, t + tol, side="right") - 1, 0, kk - 1)
    left = np.clip(np.searchsorted(t_grid, t - tol, side="left") - 1, 0, kk - 1)
    inside = (t >= t_grid[0] - tol) & (t <= t_grid[-1] + tol)
    for idx in (left, right):
        np.maximum.at(out, idx[inside], v[inside])
    out[np.isneginf(out)] = np.nan
    return out


def check_feasibility(
    robot,
    deformed,
    *,
    constants: RobotConstants | None = None,
    kp=None,
    kv=None,
    disturbance: DisturbanceBound | None = None,
    form: str = "per_joint",
    scope: str = "segment",
) -> FeasibilityReport:
    """One-shot convenience: build a :class:`FeasibilityChecker` and check ``deformed``.

    Defaults: the robot's gains and documented ``linf`` disturbance; constants over the
    default region (computed here, seconds: pass precomputed ``constants`` online).
    """
    constants = compute_constants(robot) if constants is None else constants
    kp = robot.gains.kp if kp is None else kp
    kv = robot.gains.kv if kv is None else kv
    disturbance = DisturbanceBound.from_robot(robot, "linf") if disturbance is None else disturbance
    return FeasibilityChecker(robot, constants, kp, kv, disturbance, form=form, scope=scope).check(deformed)
