"""A proven bound of the sampled controller's intersample effect, and the certificate built on it.

The checker's sampled-data proof (:mod:`deformopt.feasibility`, "Sampled-data controller")
treats ``edd = -u_p - w`` inside a control period.  The true loop has an extra term ``eta``: the
controller holds ``qdd_d(t_p)`` and the torque of the sampled state while the reference and the
plant move on.  :func:`intersample_bound` proves an amount ``eta_bar`` (per joint) such that the
checker's proof holds for the zero-order-hold loop when it uses ``delta + eta_bar`` in place of
``delta``; :func:`~deformopt.feasibility.certify_sampled` re-checks an accepted motion at that disturbance bound.

Scope: ``linf`` mode; the controller's model equal to the plant's; inverse dynamics of the form
``M(q) qdd + Gamma(q)[qd, qd] + g(q) + visc qd`` with every entry a trigonometric polynomial of
degree <= 1 per angle (checked by :func:`deformopt.feasibility.torus.torus_sums`; Coulomb or
other friction is refused); the robot held at rest at the start pose before the start by the
result's own gains under the same disturbance class (``held``: the holding phase's own
intersample effect, B at rest, is charged), or started with zero error, or from an error box
(stated, or the holding loop's bound at a gain switch: section 6).

Samples: the controller acts at ``t_k = t_0 + k dt``.  ``RetargetResult.t`` holds them, plus the
end time ``t_end`` when the duration is no multiple of ``dt``.  The last period
``[t_{P-1}, t_{P-1} + dt)`` then extends past ``t_end``, where the motion (and its reference) ends;
it carries a flat bound of ``|eta|`` over ``[t_{P-1}, t_end]`` only (sections 3-4 on a period of
length ``h = t_end - t_{P-1}``).  That is enough (RIGOROUS, causality): the errors up to ``t_end``
do not depend on ``eta`` after it, so they are those of a loop whose ``eta`` after ``t_end`` is
any signal inside the same flat bound, and for that loop the envelope holds on every period.
What the controller commands after ``t_end`` (holding the goal) is no part of the motion's proof.

Notation: ``P`` periods ``[t_p, t_p + dt)``, ``s in [0, 1]`` the normalised time in a period,
``x = (q, qd)``, ``D(x, tau) = M(q)^-1 (tau - N(x))``, ``|w_i| <= delta_i``.  The controller
holds ``tau_p = M(q_p)(a_p + u_p) + N(x_p)``, ``a_p = qdd_d(t_p)``, ``u = kp e + kv ed``, ``e = q_d - q``.

1. The identity (RIGOROUS, exact algebra)
-----------------------------------------
Between samples the reference is the C2 quintic Hermite through the samples ``(q, qd, qdd)(t_p)``
(what :func:`deformopt.simulate.simulate` runs); any C1 interpolant with ``qdd(t_p+) = a_p`` would
do, only the sampled state enters the torque.  ``D(x_p, tau_p) = a_p + u_p``, so::

    edd(s) = -u_p - w(s) + eta(s),   eta(s) = [qdd_d(s) - a_p] - [D(x(s), tau_p) - D(x_p, tau_p)].

``tau_d = ID(x_d, qdd_d)`` along the interpolant and ``D`` affine in ``tau`` give exactly
``D(x_d(s), tau_d(t_p)) = qdd_d(s) - M(q_d(s))^-1 (tau_d(s) - tau_d(t_p))``, hence ``eta = A + B``::

    A(s) = M(q_d(s))^-1 (tau_d(s) - tau_d(t_p)),
    B(s) = int_{t_p}^{s} [Psi(P1(r)) - Psi(P2(r))] dr,   Psi = (dD/dx) xdot = -M^-1 [(d_v M) D + d_v N],

``P1 = (x_d, xdot_d, D1)``, ``D1 = D(x_d, tau_d(t_p)) = qdd_d - A``; ``P2 = (x, xdot, D2)``,
``D2 = D(x, tau_p) = qdd_d + u_p - eta``.  A is the reference's torque change (the jerk and the
plant's drift along the reference cancel in it); B is ``O(dt x tracking error)``.

2. From a per-period envelope to eta_bar (RIGOROUS)
---------------------------------------------------
Per joint, ``z = (e, ed dt)`` obeys ``z_{k+1} = Phi z_k - dt^2 int_0^1 (1 - s, 1)(w - eta) ds``
(:mod:`deformopt.feasibility.disturbance`).  An output ``c^T z_k`` (``c = (1, 0)``: e; ``(0, 1)``:
ed dt; ``(x^2, 2x)``: u dt^2) is ``-dt^2 sum_m int k_m(s) (w - eta)(t_{k-1-m} + s dt) ds`` with the
kernel ``k_m(s) = c^T Phi^m (1 - s, 1)`` (:func:`~deformopt.feasibility.held_loop_rows`), linear in
``s``.  Each period carries one of three bounds (sections 3-4), charged with its own exact weight::

    |eta_i(t_p + s dt)| <= s rho_s[p]    ->  Ws_m = int |k_m| s ds
    |eta_i(t_p + s dt)| <= rho_1[p]      ->  W1_m = int |k_m| ds
    int_0^1 |eta_i| ds  <= rho_m[p]      ->  Wi_m = max_s |k_m(s)|   (int |k eta| <= max|k| int |eta|)

    |c^T z_k| / dt^2 <= L1(c) delta + sum_m [Ws_m rho_s + W1_m rho_1 + Wi_m rho_m][k-1-m],

periods before the start carrying the holding phase's flat ``rho_hold``, and beyond the series'
truncation at ``60 / x`` terms its tail bound times ``max rho``.  The checker's bounds are
``L1_chk(c) (delta + eta_bar)`` with ``L1_chk >= L1 >= L1_trunc = sum_{m < Mt} W1_m``, so::

    eta_bar_i = max over c in {e, ed, u} and samples k of the sum above / L1_trunc(c)

makes every error bound of the checker (``e``, ``ed``, ``u``) cover the sampled loop with eta.
It is tight because the ``s`` weight halves a ramp (what A is on smooth stretches), and the
convolution charges an isolated large period (the library's acceleration jumps at its knots, the
start from rest) by its one-period kernel weight, not ``L1 x peak``; the mean bound charges a jump
inside a period for the part of the period after it.  The kind per period is a free choice (each
is valid): the one with the smallest total ``u`` weight.

3. Bounding A (RIGOROUS given exact constants; leading terms exact at the samples)
---------------------------------------------------------------------------------
* Torus constants (:mod:`deformopt.feasibility.torus`): every entry of ``M``, ``Gamma``, ``g`` is a
  trigonometric polynomial of degree <= 1 per angle, so its Fourier coefficients from a ``3^n``
  grid bound every derivative and evaluate the model exactly at any point.
* Per-period sups ``V, A, J, S`` of the quintic's derivatives 1..4 per joint: Bezier control-point
  bounds (convex hull, exact).  ``T2 >= sup |tau_d''|`` by the product rule.
* ``N >= |M^-1(q_d(s))|`` elementwise on the period: ``|d/dt M^-1| <= N Mdb N``
  (``Mdb = sum_l M1[., ., l] V_l``), so any ``N >= max_m |M^-1(q_m)| + h N Mdb N`` works (``q_m``
  exact values at points within ``h`` of every point of the period); found by iteration, checked.
* Slope, every period: ``tau_d(s) - tau_d(t_p) = s Dtau_p + r(s)``, ``Dtau_p`` exact (inverse
  dynamics at the samples), ``|r| <= s (1 - s) dt^2 T2 / 2``, ``M^-1(s) = M^-1(q_p) + O(s dt Dm)``:
  ``|A_i(s)| / s <= |(M^-1(q_p) Dtau_p)_i| + dt (Dm |Dtau_p|)_i + (N dt^2 T2 / 2)_i``.
  Flat: ``(N (|Dtau_p| + dt^2 T2 / 8))_i``.
* Where that remainder exceeds a tenth of ``|Dtau_p|`` (knots; most periods at 100 Hz), ``A`` is
  evaluated exactly at ``S`` points ``s_m = m / S``; between them a linear-fractional bound, maximal
  at an end, plus an ``O(dt^2 / S^2)`` remainder (:func:`.intersample_terms._a_subpoints`).

4. Bounding B (RIGOROUS; exact local values, crude second-order terms)
----------------------------------------------------------------------
``|B_i(s)| <= s dt sup_r |Psi1_i - Psi2_i| =: s beta``.  ``Psi = -sum_f h_f(q) prod(factors)`` with
``h_f = M^-1 f`` for the coefficient functions of ``K = (d_v M) D + d_v N``: ``d_l M_ij`` (factors
``v_l, D_j``), ``d_l Gamma_ijk`` (``qd_j, qd_k, v_l``), ``d_l g_i`` (``v_l``),
``Gamma_ijk + Gamma_ikj`` (``a_j, qd_k``), ``visc_j`` (``a_j``).  Each product's difference
between P1 and P2 is bounded by telescoping.  ``h_f`` and its gradient are exact at the midpoints
of ``S_B`` parts of the period; around them a second-order remainder with a norm bound from
``||M^-1|| <= ||N||_2`` and the torus sums.  Changes and magnitudes: ``|e| <= E + dt ED`` within the
period, ``|ed| <= ED`` (the sampled loop's velocity error peaks at the samples, method.md 6.1),
``|edd| <= U + delta + |eta|``, ``|D1 - D2| <= |A| + U + |eta|``.  ``(E, ED, U)`` are the
checker's sampled-loop bounds (:func:`deformopt.feasibility.error_bounds`) at ``delta + eta_bar``:
a fixed point.

5. The fixed point (RIGOROUS by induction over periods)
-------------------------------------------------------
``rho = F(rho)``, ``F`` monotone, iterated from the A part (B = 0): a loose error cap for B's
coefficients first, then a tight one.  Soundness needs a post-fixed point ``F(rho*) <= rho*``:
``rho`` is inflated (``1e-6`` relative plus ``1e-6`` of its largest value) and the inequality
checked; if it fails (no fixed point: a period too long for the motion) no bound is given.  Then,
if the envelope held on all earlier periods, the errors obey the checker's bounds at
``delta + eta_bar`` at the period's start (section 2), so ``|eta| <= F(rho*) <= rho*`` on the
period (sections 3-4: everything on a period depends on the state at its start, the held torque
and the disturbance).

6. An initial error box and a gain switch (RIGOROUS, linearity)
------------------------------------------------------------------
With an error ``z_0`` at the start inside a box ``(e0, ed0)``, ``z_k = Phi^k z_0 + (forced by w -
eta)``: the response to ``z_0`` is additive, so the equivalence of section 2 is unchanged and
the checker's bounds at ``delta + eta_bar`` with the same box hold.  B (section 4) takes the
error magnitudes of the whole loop: the forced bounds plus the sups of ``|c^T Phi^k z_0|`` over the
motion (the checker's own per-sample bounds, :func:`_initial_terms_sampled`).  At a gain switch
the box is the holding loop's (gains ``kh``, held at rest at the start pose long enough for its
start-up transient to have decayed, same rate and class): its forced bounds at
``delta + rho_h (L1 + tail) / L1``, ``rho_h`` a post-fixed point of B at rest with ``kh``
(A is zero at rest), checked as in section 5 (:func:`holding_box`).

7. The certificate
------------------
:func:`~deformopt.feasibility.certify_sampled` builds a :class:`~deformopt.feasibility.FeasibilityChecker` at
``delta + eta_bar`` with the result's gains and rate and the retargeter's settings (its most
refined piece limit) and checks the same motion: a pass proves the torque bound for the sampled
loop (``PROVEN``); a failure means this motion at this rate is not certified (``REFUTED``: the
reason names the joint and the amount); inputs the bound does not cover give ``NOT_COVERED``.

Not rigorous / not covered
--------------------------
* Floating-point rounding is not tracked (margins of ``1e-9`` relative in the convolution only);
  the FFT convolution is exact up to rounding, not interval arithmetic.
* ``paper`` mode; a controller model other than the plant's; a held start in motion (what was
  tracked before is unknown); Coulomb friction (a
  held compensation misses a sign change within a period: a jump term); delays.
* ``ED`` between samples relies on method.md 6.1's convexity argument.
* The online check does not include ``eta_bar``: an accepted result is proven for the
  continuous-time loop plus the sampled loop's error bounds, and for the intersample effect only
  after :func:`~deformopt.feasibility.certify_sampled` says ``PROVEN``.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

import numpy as np

from ..errors import DeformoptError, InputError
from .._validate import finite_array
from .disturbance import DisturbanceBound, DisturbanceMode, OMEGA_DT_MAX, _initial_terms_sampled, error_bounds
from .intersample_terms import BBound, Equivalent, a_envelopes, kernel_weights, sampled_reference
from .torus import TorusSums, torus_sums

__all__ = ["IntersampleBound", "intersample_bound", "holding_box"]


@dataclass(frozen=True, eq=False)
class IntersampleBound:
    """What :func:`intersample_bound` returns.

    Attributes
    ----------
    eta_bar : numpy.ndarray, shape (dof,)
        rad/s^2: the proven enlargement of the disturbance bound ``delta``.
    eta_a : numpy.ndarray, shape (dof,)
        rad/s^2: ``eta_bar`` of the reference part A alone (what an undisturbed, error-free run has).
    sup_eta : numpy.ndarray, shape (dof,)
        rad/s^2: a proven bound of ``sup |eta|`` itself (for comparison; ``eta_bar`` is smaller).
    slope, flat : numpy.ndarray, shape (P, dof)
        rad/s^2: the proven per-period envelope ``|eta_i(t_p + s dt)| <= s slope[p, i] + flat[p, i]``
        (one of the two is zero on each period), ``P`` the number of control periods that start
        inside the motion (a last, shorter one: its flat bound up to the motion's end).
    mean : numpy.ndarray, shape (P, dof)
        rad/s^2: a proven bound of ``int_0^1 |eta_i(t_p + s dt)| ds``.
    iterations : int
        Iterations of the fixed point (section 5).
    contraction : float
        Its observed contraction factor (first phase).
    rate_hz : float
        The controller rate the bound is for, Hz.
    """

    eta_bar: np.ndarray
    eta_a: np.ndarray
    sup_eta: np.ndarray
    slope: np.ndarray
    flat: np.ndarray
    mean: np.ndarray
    iterations: int
    contraction: float
    rate_hz: float


_SUMS_CACHE: dict = {}
_CONSTANTS_CACHE: dict = {}
_CACHE_LOCK = threading.Lock()


def _torus_for(robot, minv: float) -> TorusSums:
    """:func:`torus_sums` of ``robot``, cached per model fingerprint and ``minv``."""
    key = (robot.fingerprint(), float(minv))
    with _CACHE_LOCK:
        sums = _SUMS_CACHE.get(key)
    if sums is None:
        sums = torus_sums(robot, minv)
        with _CACHE_LOCK:
            _SUMS_CACHE[key] = sums
    return sums


def _default_constants(robot):
    """The robot constants of the shipped library of ``robot`` (recomputed over its region when the
    model differs; ``minv`` is taken over all configurations either way), cached per fingerprint."""
    from .. import library
    from .constants import RobotConstants, compute_constants

    key = robot.fingerprint()
    with _CACHE_LOCK:
        c = _CONSTANTS_CACHE.get(key)
    if c is None:
        try:
            lib = library.load(robot.name, check_robot=False)
        except DeformoptError as exc:
            raise InputError(f"no shipped library for robot {robot.name!r} to take its constants from ({exc}); pass constants= "
                             "(e.g. Retargeter.constants, or compute_constants(robot))") from None
        stored = lib.extras.get("constants")
        c = RobotConstants.from_dict(stored) if stored is not None else None
        if c is None or c.fingerprint != key:
            c = compute_constants(robot, region=lib.region)
        with _CACHE_LOCK:
            _CONSTANTS_CACHE[key] = c
    return c


def _scope(result) -> tuple:
    """``(dt, kp, kv, delta, samples)`` of an accepted ``linf`` result (``samples``: how many of
    ``result.t`` are controller instants ``t_0 + k dt``), or InputError."""
    if not getattr(result, "accepted", False):
        raise InputError(f"the result was rejected ({getattr(result, 'reason', '?')}); only an accepted motion has an intersample bound")
    n = result.robot.dof
    if DisturbanceMode(result.disturbance.mode) is not DisturbanceMode.LINF:
        raise InputError("the intersample bound covers the 'linf' disturbance mode only; retarget with mode='linf' to certify a sampled controller")
    rate = float(result.rate_hz)
    if not (np.isfinite(rate) and rate > 0):
        raise InputError(f"the result's rate_hz must be a positive finite controller rate, got {result.rate_hz!r}")
    dt = 1.0 / rate
    gaps = np.diff(np.asarray(result.t, float))
    full = np.abs(gaps - dt) <= 1e-9 * dt
    # a last period shorter than dt (a duration that is no multiple of it): module docstring, "Samples"
    if gaps.size == 0 or not (np.all(full[:-1]) and (full[-1] or 0.0 < gaps[-1] < dt)) or (gaps.size == 1 and not full[-1]):
        raise InputError(
            f"the motion's samples are not spaced by the control period {dt:g} s (only the last period may be shorter), or it is "
            "shorter than one period; pass a result sampled at its own rate_hz (RetargetResult.t)"
        )
    samples = gaps.size + 1 if full[-1] else gaps.size
    if samples < 2:
        raise InputError(f"the motion ({result.duration:.6g} s) is shorter than one control period ({dt:g} s): nothing to bound")
    kp, kv = np.asarray(result.gains.kp, float), np.asarray(result.gains.kv, float)
    if np.any(np.sqrt(kp) * dt > OMEGA_DT_MAX):
        raise InputError(f"sqrt(kp) / rate_hz exceeds {OMEGA_DT_MAX} (no sampled-loop bound is proven there); lower kp or raise rate_hz")
    delta = np.broadcast_to(np.asarray(result.disturbance.bound, float), (n,)).copy()
    return dt, kp, kv, delta, samples


class _Envelopes:
    """Section 2: the kind of bound per period and joint, and ``eta_bar`` from the envelopes."""

    def __init__(self, kp, dt, a_slope, a_flat, a_mean):
        self.a_slope, self.a_flat, self.a_mean = a_slope, a_flat, a_mean
        self.a_sup = np.minimum(a_slope, a_flat)  # sup |A_i| on the period
        self.kern = [kernel_weights(float(np.sqrt(k) * dt)) for k in kp]
        w_u = np.array([[k[0][2].sum(), k[1][2].sum(), k[2][2].sum()] for k in self.kern])  # (n, 3): slope, flat, mean weights of u
        self.kind = np.argmin(np.stack([a_slope * w_u[:, 0], a_flat * w_u[:, 1], a_mean * w_u[:, 2]]), axis=0)  # (P, n)
        self._equiv = Equivalent(self.kern, a_slope.shape[0])

    def __call__(self, bb):
        """``(slope, flat, mean, sup)`` (P, n) sequences from the B bound ``bb`` (P, n)."""
        k = self.kind
        return (np.where(k == 0, self.a_slope + bb, 0.0), np.where(k == 1, self.a_flat + bb, 0.0),
                np.where(k == 2, self.a_mean + bb / 2, 0.0), self.a_sup + bb)

    def equiv(self, env, hold) -> np.ndarray:
        """``eta_bar`` (n,) of the envelopes ``env`` with the holding phase's ``hold`` (n,)."""
        rs, r1, rm, _ = env
        return self._equiv(rs, r1, rm, np.asarray(hold, float))


def _fixed_point(env: _Envelopes, beta: BBound, iterations: int, held: bool):
    """Section 5: iterate ``rho = F(rho)``; returns ``(rho, rho_hold, eta_eq, eta_a, iterations,
    contraction)``, ``rho`` None when it diverged.  ``held``: the robot was held at rest before
    the start (``rho_hold`` from B at rest), else zero error at the start (``rho_hold = 0``)."""
    P, n = env.a_sup.shape
    e0 = env(np.zeros((P, n)))
    rho, rho_hold = e0[3], np.zeros(n)
    eta_eq = eta_a = env.equiv(e0, rho_hold)
    changes, first, it = [], None, 0
    for factor in (1.25, 1.0 + 1e-3):  # a loose error cap first (few coefficient evaluations), then a tight one
        if first is None and changes:
            first = list(changes)
        beta.reset(factor)
        for it in range(iterations):
            e = env(beta(eta_eq, rho))
            new_hold = beta(eta_eq, rho_hold[None, :], hold=True)[0] if held else rho_hold
            if not (np.all(np.isfinite(e[3])) and float(e[3].max(initial=0.0)) < 1e6):
                return None, None, None, eta_a, it + 1, np.inf
            new_eq = env.equiv(e, new_hold)
            ch = float(np.max(np.abs(new_eq - eta_eq)))
            changes.append(ch)
            rho, rho_hold, eta_eq = e[3], new_hold, new_eq
            if ch <= 1e-9 * max(1e-3, float(np.max(eta_eq))):
                break
    c1 = first if first is not None else changes
    contraction = max((c1[i + 1] / c1[i] for i in range(len(c1) - 1) if c1[i] > 0), default=0.0)
    return rho, rho_hold, eta_eq, eta_a, it + 1, contraction


def _inflated(x, top: float):
    """``x`` inflated for the post-fixed-point check (section 5): ``1e-6`` relative plus ``1e-6``
    of ``top``, the largest value of the envelope."""
    return x * (1 + 1e-6) + 1e-6 * max(top, 1e-12)


def _post_fixed(env: _Envelopes, beta: BBound, rho, rho_hold, held: bool):
    """Inflate the fixed point and verify ``F(rho*) <= rho*``: ``(eta_bar, envelope)`` or None."""
    top = max(float(rho.max(initial=0.0)), float(rho_hold.max()))
    b_s = _inflated(rho - env.a_sup, top)  # the B part of the envelope
    hold_s = _inflated(rho_hold, top) if held else rho_hold
    e_s = env(b_s)
    eq_s = env.equiv(e_s, hold_s)
    if np.all(beta(eq_s, e_s[3]) <= b_s) and (not held or np.all(beta(eq_s, hold_s[None, :], hold=True)[0] <= hold_s)):
        return eq_s, e_s, b_s
    return None


class _JoinedB:
    """The B bound of the full periods followed by that of a last, shorter period (flat only)."""

    def __init__(self, full: BBound, last: BBound):
        self.full, self.last = full, last

    def reset(self, factor: float) -> None:
        self.full.reset(factor)
        self.last.reset(factor)

    def __call__(self, eta_eq, rho, hold: bool = False) -> np.ndarray:
        if hold:
            return self.full(eta_eq, rho, hold=True)
        return np.concatenate([self.full(eta_eq, rho[:-1]), self.last(eta_eq, rho[-1:])])


def _terms(result, sums, dt, kp, kv, delta, m: int, sub: int, initial=None):
    """``(_Envelopes, B bound)`` of the motion's ``m`` uniform samples and, when the duration is no
    multiple of ``dt``, of its last, shorter period (module docstring, "Samples"); ``initial``:
    the sups of the initial error's response (section 6)."""
    q, qd, qdd = result.q, result.qd, result.qdd
    rate = float(result.rate_hz)
    try:
        ref = sampled_reference(sums, q[:m], qd[:m], qdd[:m], dt, sub)
        slope, flat, mean = a_envelopes(sums, ref, sub)
        last = None
        if q.shape[0] > m:  # one period of length h = t_end - t_{m-1} < dt: its flat bound only
            h = float(result.t[-1] - result.t[m - 1])
            last = sampled_reference(sums, q[m - 1:], qd[m - 1:], qdd[m - 1:], h, sub)
            inf = np.full((1, kp.size), np.inf)
            slope, flat, mean = (np.concatenate([a, b]) for a, b in ((slope, inf), (flat, a_envelopes(sums, last, sub)[1]), (mean, inf)))
    except ValueError as exc:
        raise DeformoptError(f"no intersample bound at {rate:g} Hz: {exc}; raise the controller rate or slow the motion") from None
    env = _Envelopes(kp, dt, slope, flat, mean)
    if last is None:
        return env, BBound(sums, ref, kp, kv, delta, rate, env.a_sup, initial)
    return env, _JoinedB(BBound(sums, ref, kp, kv, delta, rate, env.a_sup[:-1], initial), BBound(sums, last, kp, kv, delta, rate, env.a_sup[-1:], initial))


def _initial_sups(result, kp, dt: float, box) -> tuple:
    """Sups over the motion ``(e, ed, u)`` (n,) of the sampled loop's response to an initial error
    in ``box = (e0, ed0)`` (the checker's own per-interval bounds, on the controller's samples)."""
    e0, ed0 = (np.broadcast_to(np.asarray(a, float), kp.shape) for a in box)
    return tuple(a.max(axis=0) for a in _initial_terms_sampled(np.asarray(result.t, float), kp, e0, ed0, dt))


def intersample_bound(result, *, held: bool = True, initial=None, constants=None, iterations: int = 60, subpoints: int = 8) -> IntersampleBound:
    """The proven intersample bound ``eta_bar`` of an accepted result at its own rate and gains.

    Parameters
    ----------
    result : deformopt.retarget.RetargetResult
        An accepted ``linf`` result, sampled at its ``rate_hz`` (``result.t``: spaced by
        ``1 / rate_hz``, the last period possibly shorter: module docstring, "Samples").
    held : bool
        True: before the start the robot was held at rest at the start pose by the result's own
        gains, under the same disturbance class (``RetargetSettings.initial_error="held"``); the
        start must then be at rest.  False: the error is zero at the start (``"zero"``; the
        caller guarantees it), and nothing before the start is charged.
    initial : (e0, ed0), optional
        Per-joint bounds (rad, rad/s; (dof,) each) of the error at the start, in place of the
        held start (``held`` must then be False): a stated box, or the holding loop's bound at
        a gain switch (:func:`holding_box`).  Its response enters the error magnitudes of B
        (module docstring, section 6); the checker then takes the same box.
    constants : deformopt.feasibility.RobotConstants, optional
        For the proven ``sup ||M^-1||`` (e.g. ``Retargeter.constants``); default: those of the
        robot's shipped library.
    iterations : int
        Most iterations per phase of the fixed point.
    subpoints : int
        Where the linear interpolation of the sampled ``tau_d`` is loose (the library's
        acceleration jumps at knots), the inverse dynamics along the quintic is evaluated
        exactly at that many points of the period.

    Returns
    -------
    IntersampleBound

    Raises
    ------
    InputError
        A rejected result, ``paper`` mode, samples not spaced by the control period, gains
        outside the sampled proof's range, or a model the bound does not cover (Coulomb
        friction, entries not of degree <= 1 per angle).
    DeformoptError
        No bound exists at this rate (the fixed point diverges, or no elementwise bound of
        ``M^-1`` over a period): raise the controller rate or slow the motion.
    """
    dt, kp, kv, delta, m = _scope(result)
    if held and np.any(np.abs(result.qd[0]) > 1e-9):
        raise InputError(
            "the motion starts in motion (joint speeds " + str(np.round(result.qd[0], 6).tolist()) + " rad/s) but held=True assumes the "
            "robot held at rest before the start; the intersample effect of what it tracked before is not covered: pass "
            "held=False (initial_error='zero') when the error at the start is guaranteed zero"
        )
    if int(iterations) < 1 or int(subpoints) < 1:
        raise InputError(f"iterations and subpoints must be positive integers, got {iterations!r}, {subpoints!r}")
    sups = None
    if initial is not None:
        if held:
            raise InputError("initial= replaces the held start: pass held=False with it")
        box = [finite_array(name, a, shape=kp.shape) for name, a in zip(("initial e0", "initial ed0"), initial)]
        if any(np.any(a < 0) for a in box):
            raise InputError(f"initial (e0, ed0) are bounds of |e| and |ed| at the start and must be >= 0, got {[a.tolist() for a in box]}")
        sups = _initial_sups(result, kp, dt, box)
    consts = constants if constants is not None else _default_constants(result.robot)
    sums = _torus_for(result.robot, consts.minv)
    env, beta = _terms(result, sums, dt, kp, kv, delta, m, int(subpoints), sups)
    rho, rho_hold, _, eta_a, its, contraction = _fixed_point(env, beta, int(iterations), held)
    post = None if rho is None else _post_fixed(env, beta, rho, rho_hold, held)
    if post is None:
        raise DeformoptError(
            f"no intersample bound at {result.rate_hz:g} Hz: the error loop with the intersample term has no proven fixed point "
            "(a control period too long for this motion's speed and the gains); raise the controller rate or slow the motion"
        )
    eta_bar, e_s, b_s = post
    kind = env.kind
    return IntersampleBound(
        eta_bar=eta_bar, eta_a=eta_a, sup_eta=e_s[3].max(axis=0, initial=0.0),
        slope=np.where(kind == 0, env.a_slope + b_s, 0.0), flat=np.where(kind == 0, 0.0, env.a_flat + b_s),
        mean=np.minimum(np.minimum(env.a_mean + b_s / 2, (env.a_slope + b_s) / 2), env.a_sup + b_s), iterations=its, contraction=contraction,
        rate_hz=float(result.rate_hz),
    )


def holding_box(result, holding_kp, *, constants=None, iterations: int = 60) -> tuple[np.ndarray, np.ndarray]:
    """The error bound ``(e0, ed0)`` at the start of a motion whose robot was held at rest at its
    start pose by other PD gains before it (a gain switch at the start), intersample effect of
    the holding loop included (module docstring, section 6).

    Parameters
    ----------
    result : deformopt.retarget.RetargetResult
        An accepted ``linf`` result sampled at its rate, starting at rest.
    holding_kp : array_like, shape (dof,)
        1/s^2: the holding loop's gains (``kv = 2 sqrt(kp)``), at the result's rate, under the
        result's disturbance class, held long enough for its start-up transient to have decayed.
    constants : deformopt.feasibility.RobotConstants, optional
        As for :func:`intersample_bound`.

    Returns
    -------
    e0, ed0 : numpy.ndarray, shape (dof,)
        rad, rad/s: the holding loop's forced bounds at ``delta + eta_hold``.

    Raises
    ------
    InputError
        As :func:`intersample_bound`, a start in motion, or holding gains outside the sampled
        proof's range.
    DeformoptError
        No proven bound of the holding loop's intersample effect (no fixed point).
    """
    dt, kp, _, delta, _ = _scope(result)
    kh = finite_array("holding_kp", holding_kp, shape=kp.shape)
    if np.any(kh <= 0) or np.any(np.sqrt(kh) * dt > OMEGA_DT_MAX):
        raise InputError(f"holding_kp must be positive with sqrt(kp) / rate_hz <= {OMEGA_DT_MAX}, got {kh.tolist()} at {result.rate_hz:g} Hz")
    if np.any(np.abs(result.qd[0]) > 1e-9):
        raise InputError("the motion starts in motion, not held at rest: the holding loop's error before it is not covered")
    kvh = 2.0 * np.sqrt(kh)
    consts = constants if constants is not None else _default_constants(result.robot)
    sums = _torus_for(result.robot, consts.minv)
    rate = float(result.rate_hz)
    try:
        ref = sampled_reference(sums, result.q[:2], result.qd[:2], result.qdd[:2], dt, 8)
    except ValueError as exc:
        raise DeformoptError(f"no intersample bound of the holding loop at {rate:g} Hz: {exc}") from None
    beta = BBound(sums, ref, kh, kvh, delta, rate, np.zeros((1, kh.size)))
    # A flat bound rho over the whole holding phase is the disturbance rho (L1 + tail) / L1 for the
    # checker's bounds (section 2, every lag charged with the flat kernel weight).
    kern = [kernel_weights(float(np.sqrt(k) * dt)) for k in kh]
    gain = np.array([float(np.max((k[3] + k[4]) / k[3])) for k in kern])
    rho = np.zeros(kh.size)
    for factor in (1.25, 1.0 + 1e-3):
        beta.reset(factor)
        for _ in range(int(iterations)):
            new = beta(rho * gain, rho[None, :], hold=True)[0]
            done = float(np.max(np.abs(new - rho))) <= 1e-9 * max(1e-3, float(np.max(new)))
            rho = new
            if done:
                break
    rho_s = _inflated(rho, float(rho.max(initial=0.0)))
    if not (np.all(np.isfinite(rho_s)) and np.all(beta(rho_s * gain, rho_s[None, :], hold=True)[0] <= rho_s)):
        raise DeformoptError(f"no intersample bound of the holding loop at {rate:g} Hz (no proven fixed point): raise the controller rate")
    eb = error_bounds(kh, kvh, DisturbanceBound.linf(delta + rho_s * gain), rate_hz=rate)
    return eb.e, eb.ed
