"""The per-period terms of the intersample bound: the reference's sups, the envelopes of A and B,
and the sampled loop's kernel weights.  The derivation (sections 2-4) is the docstring of
:mod:`deformopt.feasibility.intersample`; every function here is one of its steps.

Shapes: ``P`` periods, ``n`` joints; per-period arrays are ``(P, n)`` unless stated.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..bernstein import bernstein_basis, control_point_bound, derivative_control_points
from .disturbance import DisturbanceBound, error_bounds, held_loop_rows
from .torus import TorusSums, fourier_values, inverse_dynamics


def _ein(subscripts, *ops):
    """np.einsum with a greedy contraction order for three or more operands."""
    return np.einsum(subscripts, *ops, optimize="greedy" if len(ops) > 2 else False)


# ------------------------------------------------------------------------ the sampled reference
@dataclass
class Reference:
    """The reference sampled at the controller's instants and its per-period sups (section 3).

    ``tau`` (P + 1, n) N m: inverse dynamics at the samples; ``Mi_all`` (P + 1, n, n): ``M^-1`` there;
    ``dtau`` (P, n): ``tau_{p+1} - tau_p``; ``ctrl`` (P, 6, n): the quintic's Bezier control points;
    ``V, Aa, J, S`` (P, n): sups of ``|q^(r)|``, r = 1..4 (rad/s^r); ``T2`` (P, n): ``>= sup |tau_d''|``
    (N m/s^2); ``N`` (P, n, n): ``>= |M^-1(q_d(s))|`` elementwise on the period, ``Dm >= |d/dt M^-1|``;
    ``qb`` (P S_B, n), ``lv`` (exact model values there), ``Mib``: the period parts' midpoints.
    """

    dt: float
    tau: np.ndarray
    Mi_all: np.ndarray
    dtau: np.ndarray
    ctrl: np.ndarray
    V: np.ndarray
    Aa: np.ndarray
    J: np.ndarray
    S: np.ndarray
    T2: np.ndarray = None
    N: np.ndarray = None
    Dm: np.ndarray = None
    sub_b: int = 1
    qb: np.ndarray = None
    lv: dict = None
    Mib: np.ndarray = None

    @property
    def lead(self) -> np.ndarray:
        return np.abs(self.dtau)


def _quintic_ctrl(q, qd, qdd, dt):
    """Bezier control points (P, 6, n) of the quintic Hermite through the samples on every period."""
    y0, y1 = q[:-1], q[1:]
    v0, v1 = qd[:-1] * dt, qd[1:] * dt
    a0, a1 = qdd[:-1] * dt * dt, qdd[1:] * dt * dt
    return np.stack([y0, y0 + v0 / 5, y0 + 2 * v0 / 5 + a0 / 20, y1 - 2 * v1 / 5 + a1 / 20, y1 - v1 / 5, y1], axis=1)


def sampled_reference(sums: TorusSums, q, qd, qdd, dt: float, sub: int) -> Reference:
    """The :class:`Reference` of joint samples ``q, qd, qdd`` (P + 1, n) spaced by ``dt`` (s)."""
    fv = fourier_values(sums, q, 0)
    tau = inverse_dynamics(sums, fv, qd, qdd)
    ctrl = _quintic_ctrl(q, qd, qdd, dt)
    V, Aa, J, S = (control_point_bound(ctrl, order=r, duration=dt, axis=True) for r in (1, 2, 3, 4))
    ref = Reference(dt, tau, np.linalg.inv(fv["M"]), np.diff(tau, axis=0), ctrl, V, Aa, J, S)
    ref.T2 = _tau_second_derivative(sums, ref)
    _minv_envelope(sums, ref, sub)
    return ref


def _tau_second_derivative(sums: TorusSums, ref: Reference) -> np.ndarray:
    """``T2 >= sup |tau_d''|`` per period: the product rule on ``M qdd + Gamma[qd, qd] + g + visc qd``."""
    V, Aa, J, S = ref.V, ref.Aa, ref.J, ref.S
    F1 = lambda s1: np.einsum("...l,pl->p...", s1, V)  # noqa: E731  (d/dt of a q-coefficient)
    F2 = lambda s1, s2: np.einsum("...lm,pl,pm->p...", s2, V, V, optimize=True) + np.einsum("...l,pl->p...", s1, Aa)  # noqa: E731
    T2 = _ein("pjk,pk->pj", F2(sums.M1, sums.M2), Aa) + 2 * _ein("pjk,pk->pj", F1(sums.M1), J) + _ein("jk,pk->pj", sums.M0, S)
    G1 = F1(sums.G1)
    T2 += (_ein("pjkl,pk,pl->pj", F2(sums.G1, sums.G2), V, V)
           + 2 * _ein("pjkl,pk,pl->pj", G1, Aa, V) + 2 * _ein("pjkl,pk,pl->pj", G1, V, Aa)
           + _ein("jkl,pk,pl->pj", sums.G0, J, V) + 2 * _ein("jkl,pk,pl->pj", sums.G0, Aa, Aa) + _ein("jkl,pk,pl->pj", sums.G0, V, J))
    return T2 + F2(sums.g1, sums.g2) + sums.visc * J


def _minv_envelope(sums: TorusSums, ref: Reference, sub: int) -> None:
    """``N >= |M^-1(q_d(s))|`` elementwise on every period (and ``Dm = N Mdb N >= |d/dt M^-1|``).

    With ``Mdb >= |M'|`` (torus ``d_l M`` times the speed sups), ``|M^-1(s) - M^-1(s')| <=
    |s - s'| dt N Mdb N``, so any ``N >= max_m |M^-1(q_m)| + h N Mdb N`` works (``h``: the largest
    distance to an evaluated midpoint ``q_m``); found by iteration and checked.

    Raises ValueError where no such ``N`` exists (a period too long for the speed).
    """
    dt, V, n = ref.dt, ref.V, ref.V.shape[1]
    P = V.shape[0]
    sub_b = int(np.clip(np.ceil(float(V.max(initial=0.0)) * dt / 4e-3), 1, max(sub, 1)))
    sb = (np.arange(sub_b) + 0.5) / sub_b
    qb = _ein("mk,pkj->pmj", bernstein_basis(5, sb), ref.ctrl).reshape(-1, n)  # (P S_B, n)
    lv = fourier_values(sums, qb, (2, 1, 2))
    Mib = np.linalg.inv(lv["M"])
    Mdb = _ein("ijl,pl->pij", sums.M1, V)
    base = np.abs(Mib).reshape(P, sub_b, n, n).max(axis=1)
    h = dt / (2 * sub_b)
    N = base.copy()
    for _ in range(12):
        N = base + h * N @ Mdb @ N
    N = N * (1 + 1e-6) + 1e-6 * N.max(axis=(1, 2), keepdims=True)
    ok = np.all(base + h * N @ Mdb @ N <= N, axis=(1, 2))
    if not np.all(ok):
        raise ValueError(f"no elementwise bound of M^-1 over {int(np.sum(~ok))} periods (the period is too long for the speed)")
    ref.N, ref.Dm, ref.sub_b, ref.qb, ref.lv, ref.Mib = N, N @ Mdb @ N, sub_b, qb, lv, Mib


# ------------------------------------------------------------------------ A: the reference's torque change
def a_envelopes(sums: TorusSums, ref: Reference, sub: int):
    """``(slope, flat, mean)`` (P, n) rad/s^2: ``|A_i(t_p + s dt)| <= s slope``, ``<= flat``,
    ``int_0^1 |A_i| ds <= mean`` (section 3); ``sub`` exact points where the remainder is not small."""
    dt, T2, N, lead = ref.dt, ref.T2, ref.N, ref.lead
    Mi = ref.Mi_all[:-1]
    slope = (np.abs(_ein("pij,pj->pi", Mi, ref.dtau)) + dt * _ein("pij,pj->pi", ref.Dm, lead) + _ein("pij,pj->pi", N, dt * dt * T2 / 2))
    flat = _ein("pij,pj->pi", N, lead + dt * dt * T2 / 8)
    mean = slope / 2  # int_0^1 s a ds
    need = np.flatnonzero(np.any(dt * dt * T2 / 2 > 0.1 * np.maximum(lead, 1e-12), axis=1)) if sub > 1 else np.zeros(0, int)
    if need.size:
        s_sl, s_fl, s_mn = _a_subpoints(sums, ref, need, sub)
        slope[need] = np.minimum(slope[need], s_sl)
        flat[need] = np.minimum(flat[need], s_fl)
        mean[need] = np.minimum(np.minimum(mean[need], s_mn), slope[need] / 2)
    return slope, flat, mean


def _a_subpoints(sums: TorusSums, ref: Reference, need: np.ndarray, sub: int):
    """A's envelopes on the periods ``need`` from exact values at ``s_m = m / sub`` (section 3, last item).

    Between ``s_m`` and ``s_{m+1}``: ``A = M^-1(s) [(1 - l) g_m + l g_{m+1} + r]``,
    ``|r| <= dt^2 T2 / (8 S^2)``, ``|M^-1(s) g_m| <= |A_m| + (dt / S) Dm |g_m| =: X_m``; ``|A| / s``
    is below a linear-fractional function on each part, maximal at an end.  The unsigned variant
    (``N |g_m|``) is sometimes smaller: the smaller is kept.
    """
    dt, n = ref.dt, ref.V.shape[1]
    sm = np.arange(1, sub) / sub
    cr = ref.ctrl[need]
    qs = _ein("mk,pkj->pmj", bernstein_basis(5, sm), cr).reshape(-1, n)
    qds = _ein("mk,pkj->pmj", bernstein_basis(4, sm), derivative_control_points(cr, 1, dt)).reshape(-1, n)
    qdds = _ein("mk,pkj->pmj", bernstein_basis(3, sm), derivative_control_points(cr, 2, dt)).reshape(-1, n)
    fs = fourier_values(sums, qs, 0)
    gs = inverse_dynamics(sums, fs, qds, qdds).reshape(need.size, sub - 1, n) - ref.tau[need, None, :]
    As = np.einsum("xij,xj->xi", np.linalg.inv(fs["M"]), gs.reshape(-1, n)).reshape(gs.shape)
    # s = 1 is the next sample: g = Dtau, A = M^-1(q_{p+1}) Dtau
    gs = np.concatenate([gs, ref.dtau[need, None, :]], axis=1)
    As = np.concatenate([As, np.einsum("pij,pj->pi", ref.Mi_all[need + 1], ref.dtau[need])[:, None, :]], axis=1)
    sp = np.arange(1, sub + 1) / sub
    N, T2 = ref.N[need], ref.T2[need]
    X = np.abs(As) + (dt / sub) * np.einsum("pij,pmj->pmi", ref.Dm[need], np.abs(gs))
    rem = np.einsum("pij,pj->pi", N, dt * dt * T2)
    ga = np.abs(gs)
    slope = np.minimum((X / sp[None, :, None]).max(axis=1) + rem / (2 * sub),
                       np.einsum("pij,pj->pi", N, (ga / sp[None, :, None]).max(axis=1) + dt * dt * T2 / (2 * sub)))
    flat = np.minimum(X.max(axis=1) + rem / (8 * sub * sub), np.einsum("pij,pj->pi", N, ga.max(axis=1) + dt * dt * T2 / (8 * sub * sub)))
    # the mean of the piecewise-linear bound ((X_j + X_{j+1}) / 2 per part, X_0 = 0) plus the remainder
    Xz = np.concatenate([np.zeros_like(X[:, :1]), X], axis=1)
    gz = np.concatenate([np.zeros_like(ga[:, :1]), ga], axis=1)
    mean = np.minimum(0.5 * (Xz[:, 1:] + Xz[:, :-1]).mean(axis=1) + rem / (8 * sub * sub),
                      np.einsum("pij,pj->pi", N, 0.5 * (gz[:, 1:] + gz[:, :-1]).mean(axis=1) + dt * dt * T2 / (8 * sub * sub)))
    return slope, flat, mean


# ------------------------------------------------------------------------ B: the plant's drift off the reference
def _prod_diff(coef0, coef_d, factors):
    """Bound of ``|prod(first) - prod(second)|`` for a term ``coef(q) prod(factors)`` (telescoping):
    coefficient sup ``coef0``, its change ``coef_d``; ``factors`` as (magnitude, change) pairs."""
    mags = [f[0] for f in factors]
    total = coef_d * np.prod(np.broadcast_arrays(*mags), axis=0) if mags else coef_d
    for i, (_, d) in enumerate(factors):
        other = [mags[j] for j in range(len(mags)) if j != i]
        total = total + coef0 * d * (np.prod(np.broadcast_arrays(*other), axis=0) if other else 1.0)
    return total


def _coefficient_tables(sums: TorusSums, ref: Reference) -> dict:
    """Per coefficient function ``f`` of ``K = (d_v M) D + d_v N`` and ``h_f = M^-1 f``: its sup over
    the period's midpoints, its gradient's sup, and the norm constants ``X3, X2, X1`` of the crude
    bound ``H = ml^3 X3 + ml^2 X2 + ml X1`` of ``|d_m d_k (M^-1 f)|`` (section 4)."""
    n, P, sub_b, lv, Mib = ref.V.shape[1], ref.V.shape[0], ref.sub_b, ref.lv, ref.Mib
    rep = lambda a: np.repeat(a[..., None], n, axis=-1)  # noqa: E731  (third derivatives <= S2: |alpha| <= 1)
    Gs = lambda a: a + np.swapaxes(a, 1, 2)  # noqa: E731  (Gamma_ijk + Gamma_ikj)
    nb = lv["M"].shape[0]
    coefs = {  # (value, gradient [.., m] or None, torus S0, S1 [.., m], S2 [.., m, k])
        "M": (lv["dM"], lv["d2M"], sums.M1, sums.M2, rep(sums.M2)),
        "G": (lv["dGam"], None, sums.G1, sums.G2, rep(sums.G2)),  # gradient by norms (a small term)
        "g": (lv["dg"], lv["d2g"], sums.g1, sums.g2, rep(sums.g2)),
        "Gs": (lv["Gam"] + lv["Gam"].transpose(0, 1, 3, 2), lv["dGam"] + lv["dGam"].transpose(0, 1, 3, 2, 4),
               Gs(sums.G0), Gs(sums.G1), Gs(sums.G2)),
        "v": (np.broadcast_to(np.diag(sums.visc), (nb, n, n)), np.zeros((nb, n, n, n)), np.diag(sums.visc), np.zeros((n, n, n)), np.zeros((n, n, n, n))),
    }
    aM = np.sqrt(np.sum(sums.M1**2, axis=(0, 1)))  # ||d_m M||_F, (n,)
    aMM = np.sqrt(np.sum(sums.M2**2, axis=(0, 1)))  # ||d_mk M||_F, (n, n)
    mloc = np.linalg.norm(ref.N, ord=2, axis=(1, 2))  # ||M^-1|| on the period (N dominates it elementwise)
    rs = lambda a: np.abs(a).reshape((P, sub_b) + a.shape[1:]).max(axis=1)  # noqa: E731  (max over the midpoints)
    out = {}
    for key, (fb, dfb, S0, S1, S2) in coefs.items():
        h = _ein("xab,xb...->xa...", Mib, fb)
        Fc, F1, F2 = (np.sqrt(np.sum(S**2, axis=0)) for S in (S0, S1, S2))
        if dfb is None:  # |h'_m| <= ||M^-1|| ||d_m f|| + ||M^-1||^2 ||d_m M|| ||f||
            ml = mloc.reshape((P,) + (1,) * (Fc.ndim + 1))
            hp = np.broadcast_to((ml * F1[None] + ml**2 * aM * Fc[None, ..., None])[:, None], (P, n) + F1.shape)
        else:  # h'_m = -M^-1 (d_m M) h + M^-1 d_m f, exact at the midpoints
            hp = rs(-_ein("xai,xijm,xj...->xa...m", Mib, lv["dM"], h) + _ein("xai,xi...m->xa...m", Mib, dfb))
        X3 = 2 * (aM[:, None] * aM[None, :]) * Fc[..., None, None]
        X2 = aMM * Fc[..., None, None] + aM[:, None] * F1[..., None, :] + aM[None, :] * F1[..., :, None]
        out[key] = (rs(h), hp, X3, X2, F2)
    return {"tables": out, "aM": aM, "mloc": mloc}


class BBound:
    """``beta`` (section 4): ``|B_i(t_p + s dt)| <= s beta_i[p]`` given the envelope ``rho`` of eta
    and the error bounds at ``delta + eta_eq``; monotone in both.  ``initial`` ``(e, ed, u)``
    (n,): sups of the response to an initial error, added to the forced bounds (section 6)."""

    def __init__(self, sums: TorusSums, ref: Reference, kp, kv, delta, rate_hz: float, a_sup, initial=None):
        self.sums, self.ref, self.kp, self.kv, self.delta, self.rate_hz, self.a_sup = sums, ref, kp, kv, delta, rate_hz, a_sup
        self.initial = initial
        self.c = _coefficient_tables(sums, ref)
        self.factor = 1.25
        self.cache = {}

    def reset(self, factor: float) -> None:
        """Forget the coefficient bounds; later ones at an error cap of ``factor`` times the errors."""
        self.cache, self.factor = {}, float(factor)

    def _coef(self, key, reach, E, mloc, rows):
        """(sup ``|h|`` over the reach, its change between the reference and the plant state)."""
        h, hp, X3, X2, X1 = self.c["tables"][key]
        h, hp = h[rows], hp[rows]
        ml = mloc.reshape((-1,) + (1,) * (X1.ndim - 2))
        Hrr = sum(ml**k * _ein("...mk,pm,pk->p...", X, reach, reach) for k, X in ((3, X3), (2, X2), (1, X1)))
        Hr = sum(ml[..., None] ** k * _ein("...mk,pk->p...m", X, reach) for k, X in ((3, X3), (2, X2), (1, X1)))
        hsup = h + _ein("p...m,pm->p...", hp, reach) + 0.5 * Hrr[:, None]
        return hsup, _ein("p...m,m->p...", hp + Hr[:, None], E)

    def _coefs_at(self, E, hold: bool) -> dict:
        """The coefficient bounds at an error cap >= E (valid for any smaller E); recomputed at
        ``factor`` E when E exceeds the cap."""
        cap = self.cache.get(("cap", hold))
        if cap is None or np.any(E > cap):
            cap = self.factor * E
            V, dt, sub_b = self.ref.V, self.ref.dt, self.ref.sub_b
            rows = slice(0, 1) if hold else slice(None)
            # the held pose q_0 is within V_0 dt / (2 S_B) of the first midpoint
            reach = (V[:1] if hold else V) * dt / (2 * sub_b) + cap
            mloc = (self.c["mloc"][:1] if hold else self.c["mloc"]) + self.sums.minv**2 * float(np.dot(self.c["aM"], cap))
            self.cache[("cap", hold)] = cap
            self.cache[hold] = {key: self._coef(key, reach, cap, mloc, rows) for key in self.c["tables"]}
        return self.cache[hold]

    def __call__(self, eta_eq, rho, hold: bool = False) -> np.ndarray:
        """(P, n) bound of ``sup_s |B_i| / s`` (rad/s^2), or (1, n) at rest before the start (``hold``)."""
        n = self.kp.size
        eb = error_bounds(self.kp, self.kv, DisturbanceBound.linf(self.delta + eta_eq), rate_hz=self.rate_hz)
        e, ed, u = eb.e, eb.ed, eb.u
        if self.initial is not None and not hold:
            e, ed, u = e + self.initial[0], ed + self.initial[1], u + self.initial[2]
        E, ED, U = e + self.ref.dt * ed, ed, u
        z = np.zeros((1, n))
        vref, aref, aa = (z, z, z) if hold else (self.ref.V, self.ref.Aa, self.a_sup)
        cf = self._coefs_at(E, hold)
        d_edd = U + self.delta + rho  # |edd|
        d_D = aa + U + rho  # |D1 - D2|
        vmag, amag, Dmag = vref + ED, aref + U + self.delta + rho, aref + np.maximum(aa, U + rho)
        na = np.newaxis
        c0, cd = cf["M"]  # (P, i, j, l): factors v_l, D_j
        b = _prod_diff(c0, cd, [(vmag[:, na, na, :], ED[na, na, na, :]), (Dmag[:, na, :, na], d_D[:, na, :, na])]).sum(axis=(2, 3))
        c0, cd = cf["G"]  # (P, i, j, k, l): qd_j, qd_k, v_l
        b += _prod_diff(c0, cd, [(vmag[:, na, :, na, na], ED[na, na, :, na, na]), (vmag[:, na, na, :, na], ED[na, na, na, :, na]),
                                 (vmag[:, na, na, na, :], ED[na, na, na, na, :])]).sum(axis=(2, 3, 4))
        c0, cd = cf["g"]  # (P, i, l): v_l
        b += _prod_diff(c0, cd, [(vmag[:, na, :], ED[na, na, :])]).sum(axis=2)
        c0, cd = cf["Gs"]  # (P, i, j, k): a_j, qd_k
        b += _prod_diff(c0, cd, [(amag[:, na, :, na], d_edd[:, na, :, na]), (vmag[:, na, na, :], ED[na, na, na, :])]).sum(axis=(2, 3))
        c0, cd = cf["v"]  # (P, i, j): a_j
        b += _prod_diff(c0, cd, [(amag[:, na, :], d_edd[:, na, :])]).sum(axis=2)
        return self.ref.dt * b


# ------------------------------------------------------------------------ the kernel weights (section 2)
def _abs_lin(alpha, beta, weight_s: bool):
    """``int_0^1 |alpha + beta s| (s if weight_s else 1) ds``, exact (elementwise)."""
    if weight_s:
        F = lambda s: alpha * s * s / 2 + beta * s**3 / 3  # noqa: E731
    else:
        F = lambda s: alpha * s + beta * s * s / 2  # noqa: E731
    with np.errstate(divide="ignore", invalid="ignore"):
        s0 = np.where(beta != 0, -alpha / np.where(beta != 0, beta, 1.0), -1.0)
    cross = (s0 > 0) & (s0 < 1)
    s0c = np.clip(s0, 0, 1)
    return np.where(cross, np.abs(F(s0c) - F(0.0)) + np.abs(F(1.0) - F(s0c)), np.abs(F(1.0) - F(0.0)))


def kernel_weights(x: float):
    """For the outputs ``c`` in (e, ed dt, u dt^2) at ``omega dt = x``: ``Ws, W1, Wi`` (3, Mt) =
    ``int |k_m| s ds``, ``int |k_m| ds``, ``max_s |k_m|``; ``L1`` (3,) = ``sum W1`` (the truncated
    L1 norm); ``tail`` (3,) bounding ``sum_{m >= Mt} int |k_m|`` (``Mt = 60 / x + 8`` terms)."""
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
        Ws[j] = _abs_lin(a + b, -a, True)  # k_m(s) = a (1 - s) + b = (a + b) - a s
        W1[j] = _abs_lin(a + b, -a, False)
        Wi[j] = np.maximum(np.abs(a + b), np.abs(b))
        L1[j] = float(np.sum(W1[j]))
        tail[j] = (abs(c[0]) + abs(c[1])) * (phi_inf + det) * geo
    return Ws, W1, Wi, L1, tail


class Equivalent:
    """``eta_bar`` (n,) rad/s^2 from per-period bounds: per joint, the largest over the outputs and
    samples of the kernel convolution of the bounds (``rho_s``: slope, ``rho_1``: flat, ``rho_m``:
    mean, each (P, n), zero where another kind is used; ``rho_hold`` (n,) flat before the start)
    over ``L1``.  Built once per motion from the joints' :func:`kernel_weights` and ``P``: the
    kernels' spectra are kept (only their first ``P`` taps reach the first ``P`` outputs), so a
    call costs three forward and three inverse real FFTs over all joints."""

    def __init__(self, kern, P: int):
        from scipy import fft  # imported on use: scipy.fft is slow to import

        self.P, self.fft = int(P), fft
        self.nfft = fft.next_fast_len(max(2 * self.P - 1, 1), real=True)
        # spec[j, kind, f, i]: output j (e, ed, u), kind (slope, flat, mean), joint i
        # (3, 3, P, n); a joint's series may be shorter than P (its taps beyond are zero: the tail)
        taps = np.zeros((3, 3, self.P, len(kern)))
        for i, (Ws, W1, Wi, _, _) in enumerate(kern):
            m = min(self.P, Ws.shape[1])
            taps[:, :, :m, i] = np.stack([Ws[:, :m], W1[:, :m], Wi[:, :m]], axis=1)
        self.spec = fft.rfft(taps, n=self.nfft, axis=2)
        self.L1 = np.stack([k[3] for k in kern], axis=-1)  # (3, n)
        self.tail = np.stack([k[4] for k in kern], axis=-1)
        # the holding periods before the start: lags m >= k, weight sum_{m >= k} W1_m
        cum = [np.concatenate([np.zeros((3, 1)), np.cumsum(k[1], axis=1)], axis=1) for k in kern]
        idx = np.arange(self.P + 1)
        self.hold_w = np.stack([c[:, -1:] - c[:, np.minimum(idx, c.shape[1] - 1)] for c in cum], axis=-1)  # (3, P + 1, n)

    def __call__(self, rho_s, rho_1, rho_m, rho_hold) -> np.ndarray:
        P, n = self.P, self.L1.shape[1]
        top = np.maximum(np.maximum(rho_s, rho_1).max(axis=0, initial=0.0), rho_m.max(axis=0, initial=0.0))
        top = np.maximum(top, rho_hold)
        zero = np.zeros((1, n))
        if P:
            src = self.fft.rfft(np.stack([rho_s, rho_1, rho_m]), n=self.nfft, axis=1)  # (kind, f, n)
            conv = self.fft.irfft(np.einsum("jkfi,kfi->jfi", self.spec, src), n=self.nfft, axis=1)[:, :P]
            conv = np.concatenate([np.broadcast_to(zero, (3, 1, n)), np.maximum(conv, 0.0)], axis=1)
        else:
            conv = np.zeros((3, 1, n))
        total = conv * (1 + 1e-9) + rho_hold * self.hold_w + self.tail[:, None, :] * top
        return (total.max(axis=1) / self.L1).max(axis=0)
