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
acceleration bounds, and the smaller of the two is used.  On fast motions ``J^-1 xdd`` and the
centripetal part largely cancel (the arm's acceleration mostly turns its velocity), and so do the
joints' inertial torques, so both are also bounded signed: ``qdd`` by the quartic Bezier
``sig = J(p)^-1 xdd - J0(p)^-1 w0`` (the linear ``xdd`` part degree-elevated) plus the same
perturbations ``eps``, and the inertial term by ``max_m |(M(p) sig_m)_i| + sum_j |M_ij(p)| eps +
dM_i sum_j |qdd_j|`` (``dM_i`` row ``i``'s entry change over the joint box); each is a sound
bound, the smallest is used.  On the library's minimum-time entries this lowers the time
scale at which their own motion passes from a median 1.73 to 1.47 (planar arm) and 1.38 to
1.27 (SCARA).  Intervals whose bound still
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
(:func:`_fused_function`).  The first pass screens every interval as one piece
(:func:`_screen_function`), then refines the flagged ones from ``subdivide`` pieces: only the
pieces that still fail are cut again, and an interval is the reduction of its pieces (``check.c``'s
``fold``, the only one: the maximum of every column, the worst piece's terms, the limit at the
largest speed bound).  An interval whose pieces all pass but whose reduction fails is refined
again from four times as many pieces.  That whole pass is one
compiled call (``native/check.c``, in the kernels of :mod:`deformopt._native`: AVX2 or portable,
wherever a C compiler is; its cost per piece is in the README's benchmark table; large
refinement rounds on ``DEFORMOPT_THREADS`` threads).  Without translated kernels (no C
compiler, or a casadi version the translator was not tested on) the check takes the
step-by-step route below: sound, with its own, possibly looser verdicts.  The
bound of a piece uses the piece's own kinematic bounds, so it is never looser than the
step-by-step route (which takes the maxima over the interval's pieces first).  The
refinement stops at the first piece that cannot pass (still failing at ``1 / max_subdivide``
of its interval, or its last cut improved it by less than its excess): the motion is rejected
either way, and the reject reports every interval as bounded so far.  A check that fails
otherwise (every piece passes but an interval's reduction does not, a singular or unreachable
piece) is redone step by step: the same bound graph (:func:`bound._core_function`) evaluated
on the kernel's rows, which also writes the reject's detail.
``scope="cells"`` looks the constants up in the precomputed task-cell table (no model
evaluation; cheap, but the cells' joint boxes are wide, so it is loose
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
Two effects of the sampling are of order ``dt`` and are *not* in the online check's bound:
the change of the reference acceleration within a period (the controller holds
``qdd_d(t_k)``), and the change of the plant's ``M^-1 (tau_k - N)`` within a period as the state
moves.  :func:`intersample_bound` proves them per motion, offline, as an enlargement
``eta_bar`` of the disturbance bound, and :func:`certify_sampled` re-checks the accepted motion
at ``delta + eta_bar`` (:mod:`deformopt.feasibility.intersample`: the derivation, and what it
does not cover); :func:`deformopt.simulate.intersample_disturbance` measures them.  The model
must be the controller's model (the disturbance class covers everything else).
"""

from .disturbance import DisturbanceMode, DisturbanceBound, ErrorBounds, error_bounds, OMEGA_DT_MAX, sampled_ratio, max_kp_for_rate, held_loop_rows
from .interval_ik import interval_ik
from .constants import RobotConstants, compute_constants, LIBRARY_REGION_MARGIN
from .bound import TERMS
from .report import FeasibilityStatus, FeasibilityReport, interval_maxima
from .checker import joint_limit_thresholds, FeasibilityChecker, check_feasibility
from .intersample import IntersampleBound, intersample_bound, holding_box
from .certificate import CertificateStatus, SampledCertificate, certify_sampled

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
    "IntersampleBound",
    "intersample_bound",
    "holding_box",
    "CertificateStatus",
    "SampledCertificate",
    "certify_sampled",
]
