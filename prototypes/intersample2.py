"""Prototype (issue 20): a proven, tight bound of a sampled controller's intersample effect.

Not library code: numpy on top of the public API (``RetargetResult``, the robot's casadi functions
for set-up checks, ``deformopt.feasibility.error_bounds`` / ``held_loop_rows``, ``deformopt.bernstein``).
Scope: ``linf`` mode; the controller's model equal to the plant's; inverse dynamics of the form
``M(q) qdd + Gamma(q)[qd, qd] + g(q) + visc qd`` (checked; Coulomb or other friction is refused);
the robot held before the start by the result's own gains under the same disturbance class (or
started with zero error, a special case).  :func:`intersample_bound` returns ``eta_bar`` (per joint):
the checker's proof holds for the sampled loop when it uses ``delta + eta_bar`` in place of ``delta``.

Notation: ``P`` periods ``[t_p, t_p + dt)``, ``s in [0, 1]`` the normalised time in a period,
``x = (q, qd)``, ``D(x, tau) = M(q)^-1 (tau - N(x))``, ``|w_i| <= delta_i``.  The controller holds
``tau_p = M(q_p)(a_p + u_p) + N(x_p)``, ``a_p = qdd_d(t_p)``, ``u = kp e + kv ed``, ``e = q_d - q``.

1. The identity (RIGOROUS, exact algebra)
------------------------------------------
Between samples the reference is the C2 quintic Hermite through the samples ``(q, qd, qdd)(t_p)``
(what :func:`deformopt.simulate.simulate` runs).  Any C1 interpolant through the samples with
``qdd(t_p+) = a_p`` would do: only the sampled state enters the torque.  ``D(x_p, tau_p) = a_p + u_p``, so

    edd(s) = -u_p - w(s) + eta(s),   eta(s) = [qdd_d(s) - a_p] - [D(x(s), tau_p) - D(x_p, tau_p)].

``tau_d = ID(x_d, qdd_d)`` along the interpolant and ``D`` affine in ``tau`` give exactly
``D(x_d(s), tau_d(t_p)) = qdd_d(s) - M(q_d(s))^-1 (tau_d(s) - tau_d(t_p))``, hence ``eta = A + B``,

    A(s) = M(q_d(s))^-1 (tau_d(s) - tau_d(t_p)),
    B(s) = int_{t_p}^{s} [Psi(P1(r)) - Psi(P2(r))] dr,   Psi = (dD/dx) xdot = -M^-1 [(d_v M) D + d_v N],

``P1 = (x_d, xdot_d, D1)``, ``D1 = D(x_d, tau_d(t_p)) = qdd_d - A``; ``P2 = (x, xdot, D2)``,
``D2 = D(x, tau_p) = qdd_d + u_p - eta``.  A is the reference's torque change (the jerk and the
plant's drift along the reference cancel in it); B is O(dt x tracking error).

2. From a per-period envelope to eta_bar (RIGOROUS)
---------------------------------------------------
Per joint, ``z = (e, ed dt)`` obeys ``z_{k+1} = Phi z_k - dt^2 int_0^1 (1 - s, 1)(w - eta) ds``
(:mod:`deformopt.feasibility.disturbance`).  An output ``c^T z_k`` (``c`` = ``(1, 0)``: e; ``(0, 1)``:
ed dt; ``(x^2, 2x)``: u dt^2) is ``-dt^2 sum_m int k_m(s) (w - eta)(t_{k-1-m} + s dt) ds`` with the
kernel ``k_m(s) = c^T Phi^m (1 - s, 1)`` (:func:`~deformopt.feasibility.held_loop_rows`), linear in
``s``.  Each period carries one of three bounds (sections 3-4), charged with its own exact weight:

    |eta_i(t_p + s dt)| <= s rho_s[p]    ->  Ws_m = int |k_m| s ds
    |eta_i(t_p + s dt)| <= rho_1[p]      ->  W1_m = int |k_m| ds
    int_0^1 |eta_i| ds  <= rho_m[p]      ->  Wi_m = max_s |k_m(s)|   (int |k eta| <= max|k| int |eta|)

    |c^T z_k| / dt^2 <= L1(c) delta + sum_m [Ws_m rho_s + W1_m rho_1 + Wi_m rho_m][k-1-m],

periods before the start carrying the holding phase's flat ``rho_hold``, and beyond the series'
truncation at ``60 / x`` terms its tail bound (that of ``disturbance._sampled_norms``) times
``max rho``.  The checker's bounds are ``L1_chk(c) (delta + eta_bar)`` with
``L1_chk >= L1 >= L1_trunc = sum_{m < Mt} W1_m``, so

    eta_bar_i = max over c in {e, ed, u} and samples k of the sum above / L1_trunc(c)

makes every error bound of the checker (``e``, ``ed``, ``u``) cover the sampled loop with eta.
Why it is tight: the ``s`` weight halves a ramp (what A is on smooth stretches); the convolution
charges an isolated large period (the library's acceleration jumps at its knots, the start from
rest) by its one-period kernel weight (about ``2 omega dt / 1.27`` of it for ``u``), not ``L1 x peak``,
and the mean bound charges such a period by the mean of |eta| over it (a jump inside the period is
charged for the part of the period after it).  The choice per period is free (each is a valid
bound): the one with the smallest total ``u`` weight.

3. Bounding A (RIGOROUS given exact constants; leading terms exact at the samples)
---------------------------------------------------------------------------------
* Torus constants, exact: every entry of ``M``, ``Gamma`` (Christoffel symbols) and ``g`` is a
  trigonometric polynomial of degree <= 1 in each angle (checked on random points against the
  robot's casadi functions), so its Fourier coefficients are the DFT of a ``3^n`` grid and
  ``sup |d^beta f| <= sum_alpha |c_alpha| prod |alpha_l|^beta_l`` (``M1``, ``M2``, ... below); the
  series also evaluates ``M``, ``Gamma``, ``g`` and their derivatives exactly at any point
  (:func:`fourier_values`, numpy).
* Per-period sups ``V, A, J, S`` of the quintic's derivatives 1..4 per joint: Bezier control-point
  bounds (convex hull, exact).  ``T2 >= sup |tau_d''|`` by the product rule on
  ``M qdd + Gamma[qd, qd] + g + visc qd`` with those sups and the torus constants.
* ``N >= |M^-1(q_d(s))|`` elementwise on the period: ``|d/dt M^-1| = |M^-1 M' M^-1| <= N Mdb N``
  (``Mdb = sum_l M1[., ., l] V_l``), so any ``N >= max_m |M^-1(q_m)| + h N Mdb N`` works, ``q_m``
  exact values at points within ``h`` of every point of the period; found by iteration and checked.
  ``Dm = N Mdb N`` bounds ``|d/dt M^-1|``.
* Slope, every period: ``tau_d(s) - tau_d(t_p) = s Dtau_p + r(s)``, ``Dtau_p`` exact (inverse dynamics
  at the samples), ``|r| <= s (1 - s) dt^2 T2 / 2``, and ``M^-1(s) = M^-1(q_p) + O(s dt Dm)``:
  ``|A_i(s)| / s <= |(M^-1(q_p) Dtau_p)_i| + dt (Dm |Dtau_p|)_i + (N dt^2 T2 / 2)_i``.
  Flat: ``(N (|Dtau_p| + dt^2 T2 / 8))_i``.
* Where that remainder exceeds a tenth of ``|Dtau_p|`` (knots; most periods at 100 Hz),
  ``tau_d`` and ``A`` are evaluated exactly at ``S`` points ``s_m = m / S``; between them
  ``A(s) = M^-1(s)[(1 - l) g_m + l g_{m+1} + r]`` with ``|r| <= dt^2 T2 / (8 S^2)`` and
  ``|M^-1(s) g_m| <= |A_m| + (dt / S) Dm |g_m| =: X_m``; ``|A| / s`` is below a linear-fractional
  function on each part, maximal at an end: slope ``max_m X_m / s_m + N dt^2 T2 / (2 S)``, flat
  ``max_m X_m + N dt^2 T2 / (8 S^2)``, mean ``(1/S) sum_m (X_m + X_{m+1}) / 2 + N dt^2 T2 / (8 S^2)``
  (``X_0 = 0``; and the unsigned variants with ``N |g_m|``; the smaller is kept).  Elsewhere the
  mean bound is the slope's ``a / 2``.

4. Bounding B (RIGOROUS; exact local values, crude second-order terms)
----------------------------------------------------------------------
``|B_i(s)| <= s dt sup_r |Psi1_i - Psi2_i| =: s beta`` (slope ``beta``, flat ``beta``, mean ``beta / 2``).  ``Psi = -sum_f h_f(q) prod(factors)`` with
``h_f = M^-1 f`` for the coefficient functions of ``K = (d_v M) D + d_v N``: ``d_l M_ij`` (factors
``v_l, D_j``), ``d_l Gamma_ijk`` (``qd_j, qd_k, v_l``), ``d_l g_i`` (``v_l``),
``Gamma_ijk + Gamma_ikj`` (``a_j, qd_k``: the ``qd``-derivative of the Coriolis term along the
acceleration), ``visc_j`` (``a_j``).  Each product's difference between P1 and P2 is bounded by
telescoping: the sum over factors of the factor's change times the other factors' magnitudes, plus
the coefficient's change.  ``h_f`` and its gradient ``h'_m = -M^-1 (d_m M) h + M^-1 d_m f`` are
exact at the midpoints of ``S_B`` parts of the period (the ``Gamma`` gradient by norms: a small
term); around them, over the reach ``r = V dt / (2 S_B) + E``, ``|h - h(q_m)| <= |h'| r + H[r, r] / 2``
with ``H`` a norm bound of ``(M^-1 f)''`` from ``||M^-1|| <= ||N||_2`` and the torus sums.  Changes
and magnitudes: ``|e| <= E + dt ED`` within the period, ``|ed| <= ED`` (the sampled loop's
velocity error peaks at the samples, method.md 6.1), ``|edd| <= U + delta + |eta|``,
``|D1 - D2| <= |A| + U + |eta|``; the speeds and accelerations are the reference's per-period sups
plus these.  ``(E, ED, U)`` are the checker's sampled-loop bounds
(:func:`deformopt.feasibility.error_bounds`) at ``delta + eta_bar``: a fixed point.

5. The fixed point (RIGOROUS by induction over periods)
-------------------------------------------------------
``rho = F(rho)``, ``F`` monotone; iterated from the A part (B = 0), it converges geometrically
(observed contraction 5e-4 to 1e-2 at 1 kHz, up to about 0.2 on the planar arm at 100 Hz).  Soundness
needs a post-fixed point ``F(rho*) <= rho*``: ``rho`` is inflated (``1e-6`` relative plus ``1e-6`` of
its largest value) and the inequality checked; if it fails (no fixed point: a period too long for
the motion) the result is ``inf``.  Then: if the envelope held on all earlier periods, the errors
obey the checker's bounds at ``delta + eta_bar`` at the period's start (section 2), so
``|eta| <= F(rho*) <= rho*`` on the period (sections 3-4: every quantity on a period depends on the
state at its start, the held torque and the disturbance).

Not rigorous / not covered
--------------------------
* Floating-point rounding is not tracked (margins of 1e-9 relative in the convolution only).
* The FFT convolution is exact up to rounding (not interval arithmetic).
* ``paper`` mode; a controller model other than the plant's; a gain switch at the start (the
  holding phase uses the result's gains); Coulomb friction (a held compensation misses a sign change:
  a jump term, as the old prototype had); delays.
* ``ED`` between samples relies on method.md 6.1's convexity argument.

Checked in ``prototypes/test_intersample2.py``: along finely integrated closed-loop motion under
the worst-case and random bang-bang disturbances, ``|eta|`` stays below the envelope on every
period (up to 0.93-0.996 of it: the envelope is nearly exact per period), so does
``int |eta| ds`` below the mean bound, and the closed loop's ``u``, ``e`` stay below the checker's
bounds at ``delta + eta_bar``.
"""

from __future__ import annotations

import functools
import itertools
import math
import time
from dataclasses import dataclass

import casadi as ca
import numpy as np
from scipy.signal import fftconvolve

from deformopt.bernstein import bernstein_basis, control_point_bound, derivative_control_points
from deformopt.feasibility import DisturbanceBound, error_bounds, held_loop_rows

__all__ = ["TorusSums", "torus_sums", "IntersampleBound", "intersample_bound"]


# ------------------------------------------------------------------------ torus constants
@dataclass(frozen=True)
class TorusSums:
    """Sup bounds over all configurations (exact Fourier sums) of ``M``, ``Gamma``, ``g`` and their
    angle derivatives: ``*0`` the value, ``*1[..., l]`` d/dq_l, ``*2[..., l, m]`` d^2/dq_l dq_m.

    ``Gamma[i, j, k]`` are the Christoffel symbols, ``C(q, qd) qd = Gamma[:, j, k] qd_j qd_k``;
    ``visc`` the viscous coefficients (``F(qd) = visc * qd``); ``minv`` proven ``sup ||M^-1||_2``.
    """

    M0: np.ndarray
    M1: np.ndarray
    M2: np.ndarray
    G0: np.ndarray
    G1: np.ndarray
    G2: np.ndarray
    g0: np.ndarray
    g1: np.ndarray
    g2: np.ndarray
    visc: np.ndarray
    minv: float
    freqs: np.ndarray = None  # (3^n, n) integer frequencies alpha
    coef: np.ndarray = None  # (3^n, entries) complex Fourier coefficients of (vec_C(M), Gamma, g)


def _fourier_sums(values: np.ndarray, n: int):
    """values (3,)*n + shape on the grid q_l in {0, 2pi/3, 4pi/3}: (S0, S1, S2) of every entry."""
    c = np.fft.fftn(values, axes=tuple(range(n))) / 3**n  # coefficient of e^{i alpha q}, alpha mod 3
    alpha = np.array([0.0, 1.0, 1.0])  # |alpha| for fft index 0, 1, 2 (= 0, +1, -1)
    mag = np.abs(c)
    grids = np.meshgrid(*([alpha] * n), indexing="ij")
    extra = (1,) * (values.ndim - n)
    s0 = mag.sum(axis=tuple(range(n)))
    s1 = np.stack([(mag * grids[l].reshape(grids[l].shape + extra)).sum(axis=tuple(range(n))) for l in range(n)], axis=-1)
    s2 = np.stack([np.stack([(mag * (grids[l] * grids[m]).reshape(grids[l].shape + extra)).sum(axis=tuple(range(n))) for m in range(n)], axis=-1) for l in range(n)], axis=-2)
    return s0, s1, s2, c


def torus_sums(robot, minv: float, *, seed: int = 0) -> TorusSums:
    """:class:`TorusSums` of ``robot``; raises if an entry is not of degree <= 1 per angle or the
    inverse dynamics is not ``M qdd + Gamma[qd, qd] + g + visc qd`` (e.g. Coulomb friction)."""
    n = robot.dof
    q = ca.SX.sym("q", n)
    M = robot.functions.M(q)
    dM = [ca.jacobian(M[:, j], q) for j in range(n)]  # dM[j][i, k] = dM_ij/dq_k
    gam = ca.vertcat(*[0.5 * (dM[j][i, k] + dM[k][i, j] - dM[j][k, i]) for i in range(n) for j in range(n) for k in range(n)])
    fun = ca.Function("entries", [q], [ca.vertcat(ca.vec(M), gam, robot.functions.G(q))])
    axis = 2.0 * np.pi * np.arange(3) / 3.0
    pts = np.array(list(itertools.product(axis, repeat=n)))
    vals = np.asarray(fun.map(pts.shape[0])(pts.T)).T  # (3^n, entries)
    grid = vals.reshape((3,) * n + (vals.shape[1],))
    s0, s1, s2, coef = _fourier_sums(grid, n)
    # Degree check: the Fourier series from the 3^n grid must reproduce random points.
    rng = np.random.default_rng(seed)
    qr = rng.uniform(-np.pi, np.pi, (16, n))
    freq = np.array([0.0, 1.0, -1.0])
    recon = np.zeros((16, vals.shape[1]), complex)
    for idx in itertools.product(range(3), repeat=n):
        ph = np.exp(1j * (qr @ freq[list(idx)]))
        recon += ph[:, None] * coef[idx][None, :]
    truth = np.asarray(fun.map(16)(qr.T)).T
    if np.max(np.abs(recon.real - truth)) > 1e-9 * max(1.0, np.max(np.abs(truth))):
        raise ValueError("an entry of M, Gamma or g is not a trigonometric polynomial of degree <= 1 per angle")
    nm, ng = n * n, n**3
    split = lambda s, lo, hi, shape: s[lo:hi].reshape(shape + s.shape[1:])  # noqa: E731
    # ca.vec is column-major: entry (i, j) of M at j * n + i.
    M0 = split(s0, 0, nm, (n, n)).transpose(1, 0)
    M1 = split(s1, 0, nm, (n, n)).transpose(1, 0, 2)
    M2 = split(s2, 0, nm, (n, n)).transpose(1, 0, 2, 3)
    G0, G1, G2 = (split(s, nm, nm + ng, (n, n, n)) for s in (s0, s1, s2))
    g0, g1, g2 = (s[nm + ng :] for s in (s0, s1, s2))
    # The inverse dynamics must be M qdd + Gamma[qd, qd] + g + visc qd.
    x = rng.uniform(-np.pi, np.pi, (8, n))
    v = rng.uniform(-2, 2, (8, n))
    a = rng.uniform(-2, 2, (8, n))
    tau = robot.inverse_dynamics(x, v, a)
    gam_pts = np.asarray(ca.Function("g", [q], [gam]).map(8)(x.T)).T.reshape(8, n, n, n)
    base = np.einsum("pij,pj->pi", robot.mass_matrix(x), a) + np.einsum("pijk,pj,pk->pi", gam_pts, v, v) + robot.gravity_torque(x)
    rest = tau - base  # = F(qd): must be visc * qd
    with np.errstate(divide="ignore", invalid="ignore"):
        visc = np.median(rest / v, axis=0)
    if np.max(np.abs(rest - visc * v)) > 1e-8 * max(1.0, np.max(np.abs(tau))):
        raise ValueError("the inverse dynamics is not M qdd + C qd + g + viscous friction (Coulomb or other friction: not covered)")
    idx = list(itertools.product(range(3), repeat=n))
    freqs = np.array([[freq[i] for i in ix] for ix in idx])
    cflat = np.array([coef[ix] for ix in idx])  # (3^n, entries): entries as in `fun` (vec(M) column-major, Gamma, g)
    # reorder M's entries to C order
    perm = np.concatenate([np.array([j * n + i for i in range(n) for j in range(n)]), np.arange(nm, cflat.shape[1])])
    return TorusSums(M0, M1, M2, G0, G1, G2, g0, g1, g2, np.abs(visc), float(minv), freqs, cflat[:, perm])


@functools.lru_cache(maxsize=8)
def _fourier_tables(key: int, order):
    """Real coefficient tables (cos part, sin part) per block and derivative order (cached per sums)."""
    sums = _SUMS[key]
    n = sums.freqs.shape[1]
    nm, ng = n * n, n**3
    ia = 1j * sums.freqs
    out = {}
    blocks = {"M": (0, nm, (n, n)), "Gam": (nm, nm + ng, (n, n, n)), "g": (nm + ng, nm + ng + n, (n,))}
    orders = dict(zip(blocks, order)) if isinstance(order, tuple) else dict.fromkeys(blocks, order)
    for name, (lo, hi, sh) in blocks.items():
        order = orders[name]
        cc = sums.coef[:, lo:hi]
        tabs = [("", cc, sh)]
        if order >= 1:
            tabs.append(("d", np.einsum("fe,fl->fel", cc, ia).reshape(cc.shape[0], -1), sh + (n,)))
        if order >= 2:
            tabs.append(("d2", np.einsum("fe,fl,fm->felm", cc, ia, ia).reshape(cc.shape[0], -1), sh + (n, n)))
        for pre, c, shape in tabs:
            out[pre + name] = (np.ascontiguousarray(c.real), np.ascontiguousarray(c.imag), shape)
    return out


_SUMS: dict = {}


def fourier_values(sums: TorusSums, q: np.ndarray, order=2) -> dict:
    """Exact M, Gamma, g and their angle derivatives up to ``order`` at q (P, n), from the Fourier
    series (numpy only): keys M, dM, d2M, Gam, dGam, d2Gam, g, dg, d2g; derivative indices last.
    ``order``: one for all, or a tuple (M, Gamma, g).
    ``Re(c e^{i theta}) = Re c cos theta - Im c sin theta``: two real matrix products per table."""
    key = id(sums)
    _SUMS[key] = sums
    P = q.shape[0]
    th = q @ sums.freqs.T  # (P, F)
    co, si = np.cos(th), np.sin(th)
    return {k: (co @ re - si @ im).reshape((P,) + sh) for k, (re, im, sh) in _fourier_tables(key, order).items()}


def _inverse_dynamics(sums: TorusSums, fv: dict, qd, qdd):
    """tau = M qdd + Gamma[qd, qd] + g + visc qd from :func:`fourier_values` (the structure
    :func:`torus_sums` verified against the robot's inverse dynamics)."""
    return np.einsum("pij,pj->pi", fv["M"], qdd) + np.einsum("pijk,pj,pk->pi", fv["Gam"], qd, qd) + fv["g"] + sums.visc * qd


# ------------------------------------------------------------------------ the quintic reference
def _quintic_ctrl(q, qd, qdd, dt):
    """Bezier control points (P, 6, n) of the quintic Hermite on every period."""
    y0, y1 = q[:-1], q[1:]
    v0, v1 = qd[:-1] * dt, qd[1:] * dt
    a0, a1 = qdd[:-1] * dt * dt, qdd[1:] * dt * dt
    return np.stack([y0, y0 + v0 / 5, y0 + 2 * v0 / 5 + a0 / 20, y1 - 2 * v1 / 5 + a1 / 20, y1 - v1 / 5, y1], axis=1)


def _derivative_sups(ctrl, dt):
    """Per-period per-joint sups of |q^(r)|, r = 1..4 (Bezier hulls): (4, P, n)."""
    return np.stack([control_point_bound(ctrl, order=r, duration=dt, axis=True) for r in (1, 2, 3, 4)])


# ------------------------------------------------------------------------ the kernel weights
def _abs_lin(alpha, beta, weight_s: bool):
    """int_0^1 |alpha + beta s| (s if weight_s else 1) ds, exact (elementwise)."""
    if weight_s:
        F = lambda s: alpha * s * s / 2 + beta * s**3 / 3  # noqa: E731
    else:
        F = lambda s: alpha * s + beta * s * s / 2  # noqa: E731
    with np.errstate(divide="ignore", invalid="ignore"):
        s0 = np.where(beta != 0, -alpha / np.where(beta != 0, beta, 1.0), -1.0)
    cross = (s0 > 0) & (s0 < 1)
    s0c = np.clip(s0, 0, 1)
    return np.where(cross, np.abs(F(s0c) - F(0.0)) + np.abs(F(1.0) - F(s0c)), np.abs(F(1.0) - F(0.0)))


def _kernel_weights(x: float):
    """For c in (e, ed dt, u dt^2) at omega dt = x: Ws (3, Mt) = int |k_m| s ds, W1 (3, Mt) =
    int |k_m| ds, L1_trunc (3,) = sum W1, tail (3,) bounding sum_{m >= Mt} int |k_m|."""
    mt = int(math.ceil(60.0 / x)) + 8
    m = np.arange(mt, dtype=float)
    tr = 2.0 - 2.0 * x - 0.5 * x * x
    det = 1.0 - 2.0 * x + 0.5 * x * x
    l1 = 0.5 * (tr + x**1.5 * math.sqrt(2.0 + 0.25 * x))
    phi_inf = max(abs(1.0 - 0.5 * x * x) + abs(1.0 - x), x * x + abs(1.0 - 2.0 * x))
    geo = (mt * l1 ** (mt - 2) * (1.0 - l1) + l1 ** (mt - 1)) / (1.0 - l1) ** 2
    Ws, W1, Wi, L1, tail = np.empty((3, mt)), np.empty((3, mt)), np.empty((3, mt)), np.empty(3), np.empty(3)
    for j, c in enumerate(((1.0, 0.0), (0.0, 1.0), (x * x, 2.0 * x))):
        a, b = held_loop_rows(np.array(c), np.float64(x), m)
        # k_m(s) = a (1 - s) + b = (a + b) - a s
        Ws[j] = _abs_lin(a + b, -a, True)
        W1[j] = _abs_lin(a + b, -a, False)
        Wi[j] = np.maximum(np.abs(a + b), np.abs(b))  # max_s |k_m(s)| (linear in s)
        L1[j] = float(np.sum(W1[j]))
        tail[j] = (abs(c[0]) + abs(c[1])) * (phi_inf + det) * geo
    return Ws, W1, Wi, L1, tail


def _equivalent(rho_s, rho_1, rho_m, rho_hold, Ws, W1, Wi, L1, tail):
    """eta_bar of one joint.  Period p has one of three bounds: |eta(t_p + s dt)| <= s rho_s[p]
    (weight Ws), <= rho_1[p] (weight W1), or int_0^1 |eta| ds <= rho_m[p] (weight Wi = max_s |k_m|);
    the other two are zero.  Before the start rho_hold (flat).  Returns max over outputs c and
    samples k of the bound over L1_trunc(c)."""
    P = rho_s.size
    best = 0.0
    top = max(float(np.max(np.maximum(rho_s, rho_1), initial=0.0)), float(np.max(rho_m, initial=0.0)), rho_hold)
    k = np.arange(P + 1)
    for j in range(3):
        conv = (fftconvolve(rho_s, Ws[j])[:P] + fftconvolve(rho_1, W1[j])[:P] + fftconvolve(rho_m, Wi[j])[:P]) if P else np.zeros(0)
        cum = np.concatenate([[0.0], np.cumsum(W1[j])])  # holding periods: lags m >= k
        hold = rho_hold * (cum[-1] - cum[np.minimum(k, W1[j].size)])
        total = np.concatenate([[0.0], np.maximum(conv, 0.0)]) * (1 + 1e-9) + hold + tail[j] * top
        best = max(best, float(total.max()) / L1[j])
    return best


# ------------------------------------------------------------------------ the bound
@dataclass(frozen=True)
class IntersampleBound:
    """What :func:`intersample_bound` returns.

    eta_bar : (dof,) rad/s^2 -- add to ``delta`` (the proven enlargement).
    sup_eta : (dof,) -- ``max_p rho_p``, a proven bound of ``sup |eta|`` itself (for comparison).
    share_a : (dof,) -- the A part's share of ``sum_p rho_p``.
    eta_a : (dof,) -- eta_bar of the A part alone (B = 0: what an undisturbed, error-free run has).
    slope, flat : (P, dof) -- the proven per-period envelope |eta_i(t_p + s dt)| <= s slope + flat.
    mean : (P, dof) -- proven bound of int_0^1 |eta_i(t_p + s dt)| ds.
    iterations, contraction : the fixed point's iteration count and observed contraction factor.
    post_fixed : whether ``F(rho*) <= rho*`` was verified.
    seconds : wall time of the computation (the torus sums excluded, they are per robot).
    """

    eta_bar: np.ndarray
    sup_eta: np.ndarray
    share_a: np.ndarray
    eta_a: np.ndarray
    slope: np.ndarray
    flat: np.ndarray
    mean: np.ndarray
    iterations: int
    contraction: float
    post_fixed: bool
    seconds: float


def _ein(subscripts, *ops):
    """np.einsum: a greedy contraction order for three or more operands (two: the plain loop)."""
    return np.einsum(subscripts, *ops, optimize="greedy" if len(ops) > 2 else False)


def _prod_diff(coef0, coef_d, factors):
    """Bound of |prod(first) - prod(second)| for a term coef(q) * prod(factors): coef sup ``coef0``,
    its change ``coef_d``; factors as (mag, change) pairs (broadcast arrays)."""
    mags = [f[0] for f in factors]
    total = coef_d * np.prod(np.broadcast_arrays(*mags), axis=0) if mags else coef_d
    for i, (_, d) in enumerate(factors):
        other = [mags[j] for j in range(len(mags)) if j != i]
        total = total + coef0 * d * (np.prod(np.broadcast_arrays(*other), axis=0) if other else 1.0)
    return total


def intersample_bound(result, sums: TorusSums, *, iterations: int = 60, subpoints: int = 8) -> IntersampleBound:
    """Proven ``eta_bar`` (module docstring) for an accepted ``linf`` result at its rate and gains.

    ``subpoints``: where the linear interpolation of the sampled ``tau_d`` is loose (the
    library's acceleration jumps at knots), the inverse dynamics along the quintic is evaluated
    exactly at that many points of the period.
    """
    t0 = time.perf_counter()
    n = result.robot.dof
    dt = 1.0 / float(result.rate_hz)
    kp, kv = np.asarray(result.gains.kp, float), np.asarray(result.gains.kv, float)
    delta = np.broadcast_to(np.asarray(result.disturbance.bound, float), (n,)).copy()
    q, qd, qdd = result.q, result.qd, result.qdd
    P = q.shape[0] - 1
    if np.max(np.abs(np.diff(result.t) - dt)) > 1e-9 * dt:
        raise ValueError("the samples are not spaced by the control period")
    if getattr(result.disturbance.mode, "value", result.disturbance.mode) != "linf":
        raise ValueError("linf mode only")
    minv = sums.minv
    sub = int(subpoints)
    # --- reference: samples and per-period sups of the quintic's derivatives
    fv = fourier_values(sums, q, 0)
    tau = _inverse_dynamics(sums, fv, qd, qdd)
    Mi_all = np.linalg.inv(fv["M"])
    Mi = Mi_all[:-1]
    dtau = np.diff(tau, axis=0)
    lead = np.abs(dtau)
    ctrl = _quintic_ctrl(q, qd, qdd, dt)
    V, Aa, J, S = _derivative_sups(ctrl, dt)  # (P, n) each
    # --- T2 >= sup |tau_d''| per period (product rule, torus sums)
    F1 = lambda s1: np.einsum("...l,pl->p...", s1, V)  # noqa: E731  (bound of d/dt of a q-coefficient)
    F2 = lambda s1, s2: np.einsum("...lm,pl,pm->p...", s2, V, V, optimize=True) + np.einsum("...l,pl->p...", s1, Aa)  # noqa: E731
    ein = _ein
    T2 = ein("pjk,pk->pj", F2(sums.M1, sums.M2), Aa) + 2 * ein("pjk,pk->pj", F1(sums.M1), J) + ein("jk,pk->pj", sums.M0, S)
    T2 += (ein("pjkl,pk,pl->pj", F2(sums.G1, sums.G2), V, V)
           + 2 * ein("pjkl,pk,pl->pj", F1(sums.G1), Aa, V) + 2 * ein("pjkl,pk,pl->pj", F1(sums.G1), V, Aa)
           + ein("jkl,pk,pl->pj", sums.G0, J, V) + 2 * ein("jkl,pk,pl->pj", sums.G0, Aa, Aa) + ein("jkl,pk,pl->pj", sums.G0, V, J))
    T2 += F2(sums.g1, sums.g2) + sums.visc * J
    mdot = np.sqrt(np.sum(ein("ijl,pl->pij", sums.M1, V) ** 2, axis=(1, 2)))  # ||M'||_F bound
    # Elementwise bound N >= |M^-1(q_d(s))| on the period: with Mdb >= |M'| (torus d_l M times the
    # speed sups), |M^-1(s) - M^-1(s')| <= |s - s'| dt N Mdb N, so any N >= max_m |M^-1(q_m)| + h N Mdb N
    # (h: the largest distance to an evaluated point q_m) works (continuity); found by iteration, checked.
    sub_b = int(np.clip(np.ceil(float(V.max(initial=0.0)) * dt / 4e-3), 1, max(sub, 1)))
    sb = (np.arange(sub_b) + 0.5) / sub_b
    qb = ein("mk,pkj->pmj", bernstein_basis(5, sb), ctrl).reshape(-1, n)  # (P S_B, n)
    lv = fourier_values(sums, qb, (2, 1, 2))
    Mib = np.linalg.inv(lv["M"])
    Mdb = ein("ijl,pl->pij", sums.M1, V)
    base = np.abs(Mib).reshape(P, sub_b, n, n).max(axis=1)  # |M^-1| at the parts' midpoints
    hN = dt / (2 * sub_b)  # every point of the period is within hN of a midpoint
    N = base.copy()
    for _ in range(12):
        N = base + hN * N @ Mdb @ N
    N = N * (1 + 1e-6) + 1e-6 * N.max(axis=(1, 2), keepdims=True)
    okN = np.all(base + hN * N @ Mdb @ N <= N, axis=(1, 2))
    if not np.all(okN):
        raise ValueError(f"no elementwise bound of M^-1 over {int(np.sum(~okN))} periods (the period is too long for the speed)")
    Dm = N @ Mdb @ N  # |d/dt M^-1| <= Dm on the period
    mbar = N
    # --- A: slope envelope |A_i| <= s a_slope (linear interpolation of the sampled tau_d, signed
    #     leading term) and flat envelope |A_i| <= a_flat (for periods where A rises early).
    a_slope = (np.abs(ein("pij,pj->pi", Mi, dtau)) + dt * ein("pij,pj->pi", Dm, lead)
               + ein("pij,pj->pi", mbar, dt * dt * T2 / 2))
    a_flat = ein("pij,pj->pi", mbar, lead + dt * dt * T2 / 8)
    a_mean = a_slope / 2  # int_0^1 s a ds
    need = np.flatnonzero(np.any(dt * dt * T2 / 2 > 0.1 * np.maximum(lead, 1e-12), axis=1)) if sub > 1 else np.zeros(0, int)
    if need.size:
        sm = np.arange(1, sub) / sub
        cr = ctrl[need]
        qs = ein("mk,pkj->pmj", bernstein_basis(5, sm), cr).reshape(-1, n)
        qds = ein("mk,pkj->pmj", bernstein_basis(4, sm), derivative_control_points(cr, 1, dt)).reshape(-1, n)
        qdds = ein("mk,pkj->pmj", bernstein_basis(3, sm), derivative_control_points(cr, 2, dt)).reshape(-1, n)
        fs = fourier_values(sums, qs, 0)
        gs = _inverse_dynamics(sums, fs, qds, qdds).reshape(need.size, sub - 1, n) - tau[need, None, :]
        As = np.einsum("xij,xj->xi", np.linalg.inv(fs["M"]), gs.reshape(-1, n)).reshape(gs.shape)
        # append s = 1 (the next sample): g = Dtau, A = M^-1(q_{p+1}) Dtau
        gs = np.concatenate([gs, dtau[need, None, :]], axis=1)
        As = np.concatenate([As, np.einsum("pij,pj->pi", Mi_all[need + 1], dtau[need])[:, None, :]], axis=1)
        sp = np.arange(1, sub + 1) / sub
        # Between s_m and s_{m+1}: A = M^-1(s) [(1 - l) g_m + l g_{m+1} + r], |r| <= dt^2 T2 / (8 S^2), and
        # |M^-1(s) g_m| <= |A_m| + (dt / S) Dm |g_m|: X_m = |A_m| + (dt / S) Dm |g_m| at every point.
        X = np.abs(As) + (dt / sub) * np.einsum("pij,pmj->pmi", Dm[need], np.abs(gs))
        rem = np.einsum("pij,pj->pi", N[need], dt * dt * T2[need])
        flat = X.max(axis=1) + rem / (8 * sub * sub)
        # |A(s)| / s on [s_m, s_{m+1}] is below the linear-fractional ((1 - l) X_m + l X_{m+1}) / s, whose
        # maximum is at an end: max_m X_m / s_m (A(0) = 0 on the first part); plus the remainder / s <= dt^2 T2 / (2 S)
        slope = (X / sp[None, :, None]).max(axis=1) + rem / (2 * sub)
        # the unsigned variant (|M^-1| |g|, no M^-1 variation term) is sometimes smaller: keep the smaller
        ga = np.abs(gs)
        slope = np.minimum(slope, np.einsum("pij,pj->pi", N[need], (ga / sp[None, :, None]).max(axis=1) + dt * dt * T2[need] / (2 * sub)))
        flat = np.minimum(flat, np.einsum("pij,pj->pi", N[need], ga.max(axis=1) + dt * dt * T2[need] / (8 * sub * sub)))
        # mean over the period of the piecewise-linear bound ((X_j + X_{j+1}) / 2 per part, X_0 = 0) plus the remainder
        Xz = np.concatenate([np.zeros_like(X[:, :1]), X], axis=1)
        mean = 0.5 * (Xz[:, 1:] + Xz[:, :-1]).mean(axis=1) + rem / (8 * sub * sub)
        gz = np.concatenate([np.zeros_like(ga[:, :1]), ga], axis=1)
        mean = np.minimum(mean, np.einsum("pij,pj->pi", N[need], 0.5 * (gz[:, 1:] + gz[:, :-1]).mean(axis=1) + dt * dt * T2[need] / (8 * sub * sub)))
        a_slope[need] = np.minimum(a_slope[need], slope)
        a_flat[need] = np.minimum(a_flat[need], flat)
        a_mean[need] = np.minimum(np.minimum(a_mean[need], mean), a_slope[need] / 2)
    a_sup = np.minimum(a_slope, a_flat)  # sup |A_i| on the period
    # --- B: Psi = -M^-1 K = -sum_f h_f(q) prod(factors), h_f = M^-1 f for the coefficient
    #     functions f of K: d_l M_ij (factors v_l, D_j), d_l Gamma_ijk (qd_j, qd_k, v_l),
    #     d_l g_i (v_l), Gs_ijk = Gamma_ijk + Gamma_ikj (a_j, qd_k), visc_j (a_j).  h and its
    #     gradient h'_m = -M^-1 (d_m M) h + M^-1 d_m f are exact at the midpoints of S_B equal
    #     parts of every period; around them (reach r = V dt / (2 S_B) + E)
    #     |h - h(q_s)| <= |h'| r + H[r, r] / 2 with the crude (norm, torus) bound H of (M^-1 f)''.
    Gs0 = sums.G0 + sums.G0.transpose(0, 2, 1)
    Gs1 = sums.G1 + sums.G1.transpose(0, 2, 1, 3)
    Gs2 = sums.G2 + sums.G2.transpose(0, 2, 1, 3, 4)
    # (value f, gradient df [.., m], torus S0, S1 [.., m], S2 [.., m, k]) per coefficient; the
    # third angle derivatives of a degree-1 trig polynomial are bounded by its S2 (|alpha| <= 1).
    rep = lambda a: np.repeat(a[..., None], n, axis=-1)  # noqa: E731
    coefs = {
        "M": (lv["dM"], lv["d2M"], sums.M1, sums.M2, rep(sums.M2)),
        "G": (lv["dGam"], None, sums.G1, sums.G2, rep(sums.G2)),  # gradient by norms (a small term)
        "g": (lv["dg"], lv["d2g"], sums.g1, sums.g2, rep(sums.g2)),
        "Gs": (lv["Gam"] + lv["Gam"].transpose(0, 1, 3, 2), lv["dGam"] + lv["dGam"].transpose(0, 1, 3, 2, 4), Gs0, Gs1, Gs2),
        "v": (np.broadcast_to(np.diag(sums.visc), (qb.shape[0], n, n)), np.zeros((qb.shape[0], n, n, n)), np.diag(sums.visc), np.zeros((n, n, n)), np.zeros((n, n, n, n))),
    }
    aM = np.sqrt(np.sum(sums.M1**2, axis=(0, 1)))  # ||d_m M||_F, (n,)
    aMM = np.sqrt(np.sum(sums.M2**2, axis=(0, 1)))  # ||d_mk M||_F, (n, n)
    mloc_p = np.linalg.norm(N, ord=2, axis=(1, 2))  # ||M^-1|| on the period (N dominates it elementwise)
    hl = {}
    for key, (fb, dfb, S0, S1, S2) in coefs.items():
        h = ein("xab,xb...->xa...", Mib, fb)
        rs = lambda a: np.abs(a).reshape((P, sub_b) + a.shape[1:]).max(axis=1)  # noqa: E731  (max over the points)
        Fc, F1_, F2_ = (np.sqrt(np.sum(S**2, axis=0)) for S in (S0, S1, S2))
        if dfb is None:  # |h'_m| <= ||M^-1|| ||d_m f|| + ||M^-1||^2 ||d_m M|| ||f|| (column norms, torus)
            ml_ = mloc_p.reshape((P,) + (1,) * (Fc.ndim + 1))
            hpm = np.broadcast_to((ml_ * F1_[None] + ml_**2 * aM * Fc[None, ..., None])[:, None], (P, n) + F1_.shape)
        else:
            hpm = rs(-ein("xai,xijm,xj...->xa...m", Mib, lv["dM"], h) + ein("xai,xi...m->xa...m", Mib, dfb))
        # H = ml^3 X3 + ml^2 X2 + ml X1 bounds |d_m d_k (M^-1 f)| (norm over rows, so for every row)
        X3 = 2 * (aM[:, None] * aM[None, :]) * Fc[..., None, None]
        X2 = aMM * Fc[..., None, None] + aM[:, None] * F1_[..., None, :] + aM[None, :] * F1_[..., :, None]
        hl[key] = (rs(h), hpm, X3, X2, F2_)

    def coef(key, reach, E, mloc, rows):
        """(sup |h| over the reach, its change between the reference and the plant state): (R, i, rest)."""
        h, hp, X3, X2, X1 = hl[key]
        h, hp = h[rows], hp[rows]
        ml = mloc.reshape((-1,) + (1,) * (X1.ndim - 2))
        rr = lambda X: ein("...mk,pm,pk->p...", X, reach, reach)  # noqa: E731
        r1 = lambda X: ein("...mk,pk->p...m", X, reach)  # noqa: E731
        Hrr = ml**3 * rr(X3) + ml**2 * rr(X2) + ml * rr(X1)
        Hr = ml[..., None] ** 3 * r1(X3) + ml[..., None] ** 2 * r1(X2) + ml[..., None] * r1(X1)
        hsup = h + ein("p...m,pm->p...", hp, reach) + 0.5 * Hrr[:, None]
        hpsup = hp + Hr[:, None]
        return hsup, ein("p...m,m->p...", hpsup, E)

    cache = {"factor": 1.25}

    def coefs_at(E, hold):
        """The coefficient bounds of every key at an error cap >= E (monotone in E: valid for any
        smaller E); recomputed at 1.25 E when E exceeds the cap."""
        cap = cache.get(("cap", hold))
        if cap is None or np.any(E > cap):
            cap = cache["factor"] * E
            rows = slice(0, 1) if hold else slice(None)
            reach = (V[:1] if hold else V) * dt / (2 * sub_b) + cap  # the held pose q_0 is within V_0 dt / (2 S_B) of the first point
            mloc = (mloc_p[:1] if hold else mloc_p) + minv**2 * float(np.dot(aM, cap))
            cache[("cap", hold)] = cap
            cache[hold] = {key: coef(key, reach, cap, mloc, rows) for key in hl}
        return cache[hold]

    def beta(eta_eq, rho, hold=False):
        """(P, n) bound of sup_s |B_i| / s (dt included), or (1, n) at rest before the start."""
        eb = error_bounds(kp, kv, DisturbanceBound.linf(delta + eta_eq), rate_hz=result.rate_hz)
        E, ED, U = eb.e + dt * eb.ed, eb.ed, eb.u
        vref = np.zeros((1, n)) if hold else V
        aref = np.zeros((1, n)) if hold else Aa
        aa = np.zeros((1, n)) if hold else a_sup
        cf = coefs_at(E, hold)
        d_edd = U + delta + rho  # |edd| (the acceleration difference)
        d_D = aa + U + rho  # |D1 - D2|
        vmag = vref + ED
        amag = aref + U + delta + rho
        Dmag = aref + np.maximum(aa, U + rho)
        c0, cd = cf["M"]  # (P, i, j, l)
        b = _prod_diff(c0, cd, [(vmag[:, None, None, :], ED[None, None, None, :]), (Dmag[:, None, :, None], d_D[:, None, :, None])]).sum(axis=(2, 3))
        c0, cd = cf["G"]  # (P, i, j, k, l)
        b += _prod_diff(c0, cd, [(vmag[:, None, :, None, None], ED[None, None, :, None, None]), (vmag[:, None, None, :, None], ED[None, None, None, :, None]),
                                 (vmag[:, None, None, None, :], ED[None, None, None, None, :])]).sum(axis=(2, 3, 4))
        c0, cd = cf["g"]  # (P, i, l)
        b += _prod_diff(c0, cd, [(vmag[:, None, :], ED[None, None, :])]).sum(axis=2)
        c0, cd = cf["Gs"]  # (P, i, j, k): factor a_j, qd_k
        b += _prod_diff(c0, cd, [(amag[:, None, :, None], d_edd[:, None, :, None]), (vmag[:, None, None, :], ED[None, None, None, :])]).sum(axis=(2, 3))
        c0, cd = cf["v"]  # (P, i, j): factor a_j
        b += _prod_diff(c0, cd, [(amag[:, None, :], d_edd[:, None, :])]).sum(axis=2)
        return dt * b

    kern = [_kernel_weights(float(np.sqrt(kp[i]) * dt)) for i in range(n)]
    # per period and joint, the envelope (slope or flat) with the smaller total kernel weight
    # (a choice only: either one is a valid bound)
    w_u = np.array([[k[0][2].sum(), k[1][2].sum(), k[2][2].sum()] for k in kern])  # (n, 3): slope, flat, mean weights of u
    kind = np.argmin(np.stack([a_slope * w_u[:, 0], a_flat * w_u[:, 1], a_mean * w_u[:, 2]]), axis=0)  # (P, n)

    def envelope(bb):
        """(slope, flat, mean) sequences for the convolution and the pointwise sup bound, from the B bound bb (P, n)."""
        return (np.where(kind == 0, a_slope + bb, 0.0), np.where(kind == 1, a_flat + bb, 0.0), np.where(kind == 2, a_mean + bb / 2, 0.0),
                np.minimum(a_slope, a_flat) + bb)

    def equiv(env, hold):
        rs_, r1_, rm_, _ = env
        return np.array([_equivalent(rs_[:, i], r1_[:, i], rm_[:, i], hold[i], *kern[i]) for i in range(n)])

    env = envelope(np.zeros((P, n)))
    rho = env[3]
    rho_hold = np.zeros(n)
    eta_eq = equiv(env, rho_hold)
    eta_a = eta_eq.copy()  # the A part alone (what an undisturbed, error-free run has)
    changes = []
    diverged = False
    first = None
    for phase in (1.25, 1.0 + 1e-3):  # a loose error cap first (few coefficient evaluations), then a tight one
        if first is None and changes:
            first = list(changes)
        cache.clear()
        cache["factor"] = phase
        for it in range(iterations):
            env = envelope(beta(eta_eq, rho))
            new_rho = env[3]
            new_hold = beta(eta_eq, rho_hold[None, :], hold=True)[0]
            if not (np.all(np.isfinite(new_rho)) and float(new_rho.max()) < 1e6):
                diverged = True
                break
            new_eq = equiv(env, new_hold)
            ch = float(np.max(np.abs(new_eq - eta_eq)))
            changes.append(ch)
            rho, rho_hold, eta_eq = new_rho, new_hold, new_eq
            if ch <= 1e-9 * max(1e-3, float(np.max(eta_eq))):
                break
        if diverged:
            break
    c1 = first if first is not None else changes  # the observed contraction of the first phase
    contraction = max((c1[i + 1] / c1[i] for i in range(len(c1) - 1) if c1[i] > 0), default=0.0)
    # Post-fixed point: inflate and verify F(rho*) <= rho* (the envelopes' B parts and the holding bound).
    ok = False
    if not diverged:
        pad = 1e-6 * max(float(rho.max()), float(rho_hold.max()), 1e-12)
        b_s = (rho - np.minimum(a_slope, a_flat)) * (1 + 1e-6) + pad  # the B part of the envelope, inflated
        hold_s = rho_hold * (1 + 1e-6) + pad
        env_s = envelope(b_s)
        eq_s = equiv(env_s, hold_s)
        ok = bool(np.all(beta(eq_s, env_s[3]) <= b_s) and np.all(beta(eq_s, hold_s[None, :], hold=True)[0] <= hold_s))
    share = np.minimum(a_slope, a_flat).sum(axis=0) / np.maximum(rho.sum(axis=0), 1e-300)
    if ok:
        sl_ = np.where(kind == 0, a_slope + b_s, 0.0)
        fl_ = np.where(kind == 0, 0.0, a_flat + b_s)
        mn_ = np.minimum(a_mean + b_s / 2, (a_slope + b_s) / 2)
    else:
        sl_ = fl_ = mn_ = np.full((P, n), np.inf)
    return IntersampleBound(eta_bar=eq_s if ok else np.full(n, np.inf), sup_eta=(env_s[3] if ok else rho).max(axis=0), share_a=share, eta_a=eta_a,
                            slope=sl_, flat=fl_, mean=mn_,
                            iterations=it + 1, contraction=contraction, post_fixed=ok, seconds=time.perf_counter() - t0)
