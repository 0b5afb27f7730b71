"""Prototype (issue 20): a proven, tight bound of a sampled controller's intersample effect.

Not library code: numpy on top of the public API (``RetargetResult``, ``Robot``'s casadi
functions, ``deformopt.feasibility.error_bounds`` / ``held_loop_rows``, ``deformopt.bernstein``).
``linf`` mode only; the controller's model equal to the plant's; no Coulomb (or any non-smooth)
friction (refused); the robot held at the start by the result's own gains (``initial_error =
"held"`` with unchanged gains) or started with zero error.

Model and the one identity everything rests on
----------------------------------------------
Plant ``qdd = D(x, tau) + w``, ``x = (q, qd)``, ``D = M(q)^-1 (tau - N(x))``, ``|w_i| <= delta_i``.
The controller samples at ``t_k`` and holds ``tau_k = M(q_k)(a_k + u_k) + N(x_k)`` on
``[t_k, t_k + dt)``, ``a_k = qdd_d(t_k)``, ``u_k = kp e_k + kv ed_k``, ``e = q_d - q``.  Between
samples the reference is the C2 quintic Hermite through the samples ``(q, qd, qdd)(t_k)``
(what :func:`deformopt.simulate.simulate` runs; any C1 interpolant through the samples whose
``qdd(t_k+) = a_k`` gives a valid proof, and only the sampled state enters the torque).  Since
``D(x_k, tau_k) = a_k + u_k``, on the period

    edd(s) = -u_k - w(s) + eta(s),
    eta(s) = [qdd_d(s) - a_k] - [D(x(s), tau_k) - D(x_k, tau_k)].                       (1)

With ``tau_d = ID(x_d, qdd_d)`` along the interpolant and ``D`` affine in ``tau``,
``D(x_d(s), tau_d(t_k)) = qdd_d(s) - M(q_d(s))^-1 (tau_d(s) - tau_d(t_k))`` exactly, so

    eta = A + B,  A(s) = M(q_d(s))^-1 (tau_d(s) - tau_d(t_k)),                              (2)
    B(s) = int_{t_k}^s [Psi(P1(r)) - Psi(P2(r))] dr,   Psi = dD/dx . xdot = -M^-1 [(d_v M) D + d_v N],

``P1 = (x_d, xdot_d, D1 = D(x_d, tau_d(t_k)))``, ``P2 = (x, xdot, D2 = D(x, tau_k))``.  (RIGOROUS,
exact algebra; ``D1 = qdd_d - A``, ``D2 = qdd_d + u_k - eta``.)

How eta enters the error bounds (RIGOROUS)
------------------------------------------
Per joint, ``z = (e, ed dt)`` obeys ``z_{k+1} = Phi z_k - dt^2 int_0^1 (1 - s, 1)(w - eta) ds``, so
an output ``c^T z_k`` (``c`` = ``(1, 0)``: e, ``(0, 1)``: ed dt, ``(x^2, 2x)``: u dt^2) is a sum of
``int_0^1 k_m(s) (w - eta)(t_{k-1-m} + s dt) ds`` with ``k_m(s) = c^T Phi^m (1 - s, 1)``
(:func:`deformopt.feasibility.held_loop_rows`).  With the *envelope* ``|eta_i(t_p + s dt)| <= s
rho_{p,i}`` (both A and B vanish at ``s = 0`` and are bounded linearly in ``s`` below):

    |c^T z_k| <= L1(c) delta + sum_m W_m(c) rho_{k-1-m},   W_m(c) = int_0^1 |k_m(s)| s ds     (3)

(periods before the start: the holding phase's ``rho_hold``; beyond the series' truncation at
``60 / x`` terms, its tail bound, the one of ``disturbance._sampled_norms``).  The checker's bounds
are ``L1_chk(c) (delta + eta_bar)`` with ``L1_chk >= L1 >= L1_trunc`` (the truncated sum), so

    eta_bar_i = max over c in {e, ed, u} and k of [sum_m W_m(c) rho_{k-1-m}] / L1_trunc(c)        (4)

makes the checker's error bounds, computed with ``delta + eta_bar``, cover the sampled loop with
``eta``: the verdict stays a proof with ``delta`` replaced by ``delta + eta_bar``.  The ``s``
weight is worth 2x on smooth stretches (an eta that ramps up within each period acts like half
its peak); the convolution makes an isolated jump (the library's acceleration jumps at knots,
the start from rest) cost what one period's kernel weighs, not ``L1 x peak``.

Bounding A (RIGOROUS given the constants below)
----------------------------------------------
Write ``tau_d(s) - tau_d(t_p) = s Dtau_p + r(s)``, ``Dtau_p = tau_d(t_{p+1}) - tau_d(t_p)`` from the
inverse dynamics *at the samples* (exact), ``|r_j(s)| <= s (1 - s) dt^2 T2_{p,j} / 2`` (the linear
interpolation remainder, ``T2 >= sup |d^2 tau_d / dt^2|`` over the period), and
``|M^-1_ij(q_d(s)) - M^-1_ij(q_p)| <= dt minv^2 ||M'||_F``.  Then

    |A_i(s)| <= s [ |(M^-1(q_p) Dtau_p)_i| + dt minv^2 ||M'||_F ||Dtau_p||_1 + minv dt^2 ||T2_p||_2 / 2 ].

``T2`` comes from the product rule on ``tau = M(q) qdd + Gamma(q)[qd, qd] + g(q) + f qd`` with the
per-period sups of the quintic's derivatives 1..4 (Bezier control-point bounds, exact hulls) and
torus sups of ``M``, the Christoffel symbols ``Gamma`` and ``g`` and of their first and second
angle derivatives.  Those are *exact*: every entry is a trigonometric polynomial of degree <= 1
in each joint angle (checked here on random points, as ``feasibility.constants`` checks it), so
its Fourier coefficients ``c_alpha``, ``alpha in {-1, 0, 1}^n``, are the DFT of a 3^n grid and
``sup |d^beta f| <= sum_alpha |c_alpha| prod |alpha_l|^beta_l``.  ``minv`` is
``RobotConstants.minv`` (proven ``sup ||M^-1||_2``).  The leading term is the exact sampled value;
the remainders are ``O(dt^2)`` with crude (torus-wide) constants.

Bounding B (RIGOROUS, crude constants, O(dt x tracking error))
-------------------------------------------------------------
``|B_i(s)| <= ||B(s)||_2 <= s dt sup_r ||Psi(P1) - Psi(P2)||_2`` and
``Psi1 - Psi2 = -M1^-1 (K1 - K2) - (M1^-1 - M2^-1) K2`` with ``K = (d_v M) D + d_v N`` multilinear in
``(f(q), qd, v_q = qd, v_qd = qdd, D)``: each product's difference is bounded by telescoping
(sum over factors of its change times the other factors' magnitudes; a ``q``-coefficient changes by
at most its torus derivative sum times ``|e|``).  Changes: ``|e| <= E + dt ED`` (within the period),
``|ed| <= ED`` (the sampled loop's velocity error peaks at the samples, method.md 6.1), the
acceleration difference ``|edd| <= U + delta + eta``, ``|D1 - D2| <= |A| + U + eta``; magnitudes:
the reference's per-period sups plus these.  ``(E, ED, U)`` are the checker's sampled-loop bounds
(:func:`deformopt.feasibility.error_bounds`) at ``delta + eta_bar`` -- hence a fixed point.

The fixed point (RIGOROUS by a bootstrap)
-----------------------------------------
``rho = F(rho)`` with ``F`` monotone and affine-like with slope ``O(dt x gradients)``; iterate from
``rho = A``-part; it converges geometrically (the printed contraction is the largest observed
ratio of successive changes).  Soundness needs a post-fixed point ``F(rho*) <= rho*``: the result is
inflated by ``1e-6`` relative and that inequality is checked.  Then, as long as ``|eta| <= s rho*``
has held on all earlier periods, the errors obey the checker's bounds at ``delta + eta_bar``, so
``|eta| <= s F(rho*) <= s rho*`` on the next one (induction over periods: every quantity on a period
depends on the state at its start and the disturbance, whose bounds are the induction hypothesis).

Not rigorous / not covered
--------------------------
* Floating-point rounding is not tracked (relative 1e-9 margins would cover it; not added).
* ``paper`` mode; a controller model other than the plant's; a gain switch at the start (the
  holding phase uses the result's gains); Coulomb friction (a held compensation misses a sign
  change: a jump term, bounded as the old prototype did, not done here).
* The intersample velocity-error bound ``ED`` relies on method.md 6.1's convexity argument.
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
    Ws, W1, L1, tail = np.empty((3, mt)), np.empty((3, mt)), np.empty(3), np.empty(3)
    for j, c in enumerate(((1.0, 0.0), (0.0, 1.0), (x * x, 2.0 * x))):
        a, b = held_loop_rows(np.array(c), np.float64(x), m)
        # k_m(s) = a (1 - s) + b = (a + b) - a s
        Ws[j] = _abs_lin(a + b, -a, True)
        W1[j] = _abs_lin(a + b, -a, False)
        L1[j] = float(np.sum(W1[j]))
        tail[j] = (abs(c[0]) + abs(c[1])) * (phi_inf + det) * geo
    return Ws, W1, L1, tail


def _equivalent(rho_s, rho_1, rho_hold, Ws, W1, L1, tail):
    """eta_bar of one joint.  Period p has the envelope |eta(t_p + s dt)| <= s rho_s[p] + rho_1[p]
    (one of the two is zero: a slope or a flat bound); before the start rho_hold (flat).
    Returns max over outputs c and samples k of the bound (3) over L1_trunc(c)."""
    P = rho_s.size
    best = 0.0
    top = max(float(np.max(rho_s + rho_1, initial=0.0)), rho_hold)
    k = np.arange(P + 1)
    for j in range(3):
        conv = (fftconvolve(rho_s, Ws[j])[:P] + fftconvolve(rho_1, W1[j])[:P]) if P else np.zeros(0)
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
    iterations: int
    contraction: float
    post_fixed: bool
    seconds: float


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
    ein = lambda sub, *ops: np.einsum(sub, *ops, optimize=True)  # noqa: E731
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
        a_slope[need] = np.minimum(a_slope[need], slope)
        a_flat[need] = np.minimum(a_flat[need], flat)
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

    def beta(eta_eq, rho, hold=False):
        """(P, n) bound of sup_s |B_i| / s (dt included), or (1, n) at rest before the start."""
        eb = error_bounds(kp, kv, DisturbanceBound.linf(delta + eta_eq), rate_hz=result.rate_hz)
        E, ED, U = eb.e + dt * eb.ed, eb.ed, eb.u
        rows = slice(0, 1) if hold else slice(None)
        vref = np.zeros((1, n)) if hold else V
        aref = np.zeros((1, n)) if hold else Aa
        aa = np.zeros((1, n)) if hold else a_sup
        reach = (np.zeros((1, n)) if hold else V * dt / (2 * sub_b)) + E
        mloc = (mloc_p[:1] if hold else mloc_p) + minv**2 * float(np.dot(aM, E))
        d_edd = U + delta + rho  # |edd| (the acceleration difference)
        d_D = aa + U + rho  # |D1 - D2|
        vmag = vref + ED
        amag = aref + U + delta + rho
        Dmag = aref + np.maximum(aa, U + rho)
        c0, cd = coef("M", reach, E, mloc, rows)  # (P, i, j, l)
        b = _prod_diff(c0, cd, [(vmag[:, None, None, :], ED[None, None, None, :]), (Dmag[:, None, :, None], d_D[:, None, :, None])]).sum(axis=(2, 3))
        c0, cd = coef("G", reach, E, mloc, rows)  # (P, i, j, k, l)
        b += _prod_diff(c0, cd, [(vmag[:, None, :, None, None], ED[None, None, :, None, None]), (vmag[:, None, None, :, None], ED[None, None, None, :, None]),
                                 (vmag[:, None, None, None, :], ED[None, None, None, None, :])]).sum(axis=(2, 3, 4))
        c0, cd = coef("g", reach, E, mloc, rows)  # (P, i, l)
        b += _prod_diff(c0, cd, [(vmag[:, None, :], ED[None, None, :])]).sum(axis=2)
        c0, cd = coef("Gs", reach, E, mloc, rows)  # (P, i, j, k): factor a_j, qd_k
        b += _prod_diff(c0, cd, [(amag[:, None, :, None], d_edd[:, None, :, None]), (vmag[:, None, None, :], ED[None, None, None, :])]).sum(axis=(2, 3))
        c0, cd = coef("v", reach, E, mloc, rows)  # (P, i, j): factor a_j
        b += _prod_diff(c0, cd, [(amag[:, None, :], d_edd[:, None, :])]).sum(axis=2)
        return dt * b

    kern = [_kernel_weights(float(np.sqrt(kp[i]) * dt)) for i in range(n)]
    # per period and joint, the envelope (slope or flat) with the smaller total kernel weight
    # (a choice only: either one is a valid bound)
    kappa = np.array([min(k[0][j].sum() / k[1][j].sum() for j in range(3)) for k in kern])
    use_flat = a_flat < kappa * a_slope

    def envelope(bb):
        """(slope part, flat part, sup) per period and joint from the B bound bb (P, n)."""
        rs_ = np.where(use_flat, 0.0, a_slope + bb)
        r1_ = np.where(use_flat, a_flat + bb, 0.0)
        return rs_, r1_, np.where(use_flat, r1_, rs_)

    def equiv(rs_, r1_, hold):
        return np.array([_equivalent(rs_[:, i], r1_[:, i], hold[i], *kern[i]) for i in range(n)])

    rs_, r1_, rho = envelope(np.zeros((P, n)))
    rho_hold = np.zeros(n)
    eta_eq = equiv(rs_, r1_, rho_hold)
    eta_a = eta_eq.copy()  # the A part alone (what an undisturbed, error-free run has)
    changes = []
    diverged = False
    for it in range(iterations):
        rs_, r1_, new_rho = envelope(beta(eta_eq, rho))
        new_hold = beta(eta_eq, rho_hold[None, :], hold=True)[0]
        if not (np.all(np.isfinite(new_rho)) and float(new_rho.max()) < 1e6):
            diverged = True
            break
        new_eq = equiv(rs_, r1_, new_hold)
        ch = float(np.max(np.abs(new_eq - eta_eq)))
        changes.append(ch)
        rho, rho_hold, eta_eq = new_rho, new_hold, new_eq
        if ch <= 1e-9 * max(1e-3, float(np.max(eta_eq))):
            break
    contraction = max((changes[i + 1] / changes[i] for i in range(len(changes) - 1) if changes[i] > 0), default=0.0)
    # Post-fixed point: inflate and verify F(rho*) <= rho* (the envelopes' B parts and the holding bound).
    ok = False
    if not diverged:
        pad = 1e-6 * max(float(rho.max()), float(rho_hold.max()), 1e-12)
        b_s = (rho - np.where(use_flat, a_flat, a_slope)) * (1 + 1e-6) + pad  # the B part of the envelope, inflated
        hold_s = rho_hold * (1 + 1e-6) + pad
        rs_, r1_, rho_s = envelope(b_s)
        eq_s = equiv(rs_, r1_, hold_s)
        ok = bool(np.all(beta(eq_s, rho_s) <= b_s) and np.all(beta(eq_s, hold_s[None, :], hold=True)[0] <= hold_s))
    share = np.where(use_flat, a_flat, a_slope).sum(axis=0) / np.maximum(rho.sum(axis=0), 1e-300)
    if ok:
        sl_, fl_, _ = envelope(b_s)
    else:
        sl_, fl_ = np.full((P, n), np.inf), np.full((P, n), np.inf)
    return IntersampleBound(eta_bar=eq_s if ok else np.full(n, np.inf), sup_eta=(rho_s if ok else rho).max(axis=0), share_a=share, eta_a=eta_a,
                            slope=sl_, flat=fl_,
                            iterations=it + 1, contraction=contraction, post_fixed=ok, seconds=time.perf_counter() - t0)
