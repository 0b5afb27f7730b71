"""The torque bound as casadi graphs: the per-piece kernel (constants row and refined kinematic
bounds), the torque terms and limit (:func:`_core_terms`), and the whole check of one piece, of
one interval and of the first-pass screen; plus the compiled evaluators' cache.
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np

from ..compiled import RowEvaluator
from ..models.robot import TorqueLimits
from .cache import _compiled
from .constants import _columns, _entry_functions
from .interval_ik import _sx_interval_ik
from .linalg import _sx_fmax, _sx_fmin, _sx_inv, _sx_norm, _sx_singular_extremes, _sx_spectral_sym



#: Names of the torque-bound terms, in the order of :attr:`FeasibilityReport.terms`.
TERMS = ("inertial", "feedback", "coriolis", "gravity", "friction")


def _quartic_product_weights() -> np.ndarray:
    """``W[i, k, m]``: control point ``m`` of the product of two quadratic Beziers (indices i, k)."""
    w = np.zeros((3, 3, 5))
    for i in range(3):
        for k in range(3):
            w[i, k, i + k] = math.comb(2, i) * math.comb(2, k) / math.comb(4, i + k)
    return w


_QUARTIC_W = _quartic_product_weights()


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
    o["inert"] = slice(end + 2 * n, end + 3 * n)
    o["size"] = end + 3 * n
    return o


def fused_layout(n: int) -> dict:
    """Column layout of the check graphs' output (:func:`_fused_function` and
    :func:`_screen_function`) for ``n`` joints: ``fail``, then the terms (5, n) row-major, the bound,
    the limit, the joint-speed bound and the joint range as ``(-q_lo, q_hi)``; every entry but
    ``fail`` and ``size`` is a slice.  The compiled first pass's C reads these columns from the
    offsets ``deformopt._native`` generates from this function."""
    o = 1 + 5 * n
    return {"fail": 0, "terms": slice(1, o), "bound": slice(o, o + n), "limit": slice(o + n, o + 2 * n),
            "speed": slice(o + 2 * n, o + 3 * n), "neg_q_lo": slice(o + 3 * n, o + 4 * n), "q_hi": slice(o + 4 * n, o + 5 * n),
            "size": o + 5 * n}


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
    ent = _sx_entries(robot, centre)
    row, extra = _sx_constants_row(n, ent, r, lip)
    m_row = _columns(n)["m_row"].start
    d_m = [_dot(r, lip[m_row + i]) for i in range(n)]  # row i's entry change over the joint box
    ok, kin, inert = _sx_kinematics(n, ctrl, h, centre, r, lip, ent, row, extra, tol, d_m)
    m_abs = [ca.fabs(ent["M"][i][j]) + d_m[i] for i in range(n) for j in range(n)]
    nan = float("nan")
    kin_out = [ca.if_else(reach, ca.if_else(ok, v, nan), nan) for v in [*kin, *m_abs]]
    inert_out = [ca.if_else(reach, ca.if_else(ok, v, nan), nan) for v in inert]
    row_out = [ca.if_else(reach, v, nan) for v in row]
    lim = robot.limits
    q_out_lo, q_out_hi = [], []
    for j in range(n):
        mid = 0.5 * (float(lim.q_min[j]) + float(lim.q_max[j]))
        shift = 2.0 * np.pi * ca.floor((mid - centre[j]) / (2.0 * np.pi) + 0.5)
        q_out_lo.append(ca.if_else(reach, -(q_lo[j] + shift), nan))
        q_out_hi.append(ca.if_else(reach, q_hi[j] + shift, nan))
    out = ca.vertcat(ca.logic_or(outside, ca.logic_not(reach)), *row_out, *kin_out, *q_out_lo, *q_out_hi, *inert_out)
    assert out.numel() == _piece_layout(n)["size"]
    return ca.Function("piece_bounds", [z], [out], {"cse": True})


def _dot(a, b):
    return sum(x * y for x, y in zip(a, b))


def _sx_entries(robot, centre) -> dict:
    """The model's entries at the joint-box centre (SX): ``M`` (n, n), ``Gam`` (n, n, n), ``G``
    (n,), ``J0`` and the Hessians ``H0`` at ``q1 = 0`` (nested lists, row-major)."""
    n = robot.dof
    ent = _entry_functions(robot)[0](ca.vertcat(*centre))
    out, k = {}, 0
    for name, shape in (("M", (n, n)), ("Gam", (n, n, n)), ("G", (n,)), ("J0", (n, n)), ("H0", (n, n, n))):
        size = int(np.prod(shape))
        vals = [ent[k + s] for s in range(size)]
        k += size
        for dim in reversed(shape[1:]):  # row-major nesting
            vals = [vals[s : s + dim] for s in range(0, len(vals), dim)]
        out[name] = vals
    return out


def _sx_constants_row(n: int, ent: dict, r, lip):
    """The constants row of the box (:func:`_columns`): its value at the centre plus the
    Lipschitz margin ``lip @ r`` (the SX form of :func:`~deformopt.feasibility.constants._box_rows`);
    and ``(sigma(J0), sigma_max(J0), j)`` at the centre for the kinematic bounds."""
    cols = _columns(n)
    M, Gam, G, J0, H0 = ent["M"], ent["Gam"], ent["G"], ent["J0"], ent["H0"]
    row = [None] * (5 + 3 * n)
    sig_p, sv_max = _sx_singular_extremes(J0)
    row[cols["negsig"]] = -sig_p
    j_p = _sx_norm([_sx_spectral_sym(H0[a]) for a in range(n)])
    row[cols["j"]] = j_p
    m_row, c_row, g_row = cols["m_row"].start, cols["c_row"].start, cols["g_row"].start
    for i in range(n):
        row[m_row + i] = _sx_norm(M[i])
        row[c_row + i] = _sx_spectral_sym(Gam[i])
        row[g_row + i] = ca.fabs(G[i])
    row[cols["m"]] = _sx_spectral_sym(M)
    row[cols["c"]] = _sx_norm(row[c_row : c_row + n])
    row[cols["g"]] = _sx_norm(row[g_row : g_row + n])
    return [row[c] + _dot(r, lip[c]) for c in range(len(row))], (sig_p, sv_max, j_p)


def _sx_kinematics(n: int, ctrl, h, centre, r, lip, ent: dict, row, extra, tol, d_m):
    """Refined bounds of ``||qd||``, ``|qd_i|``, ``||qdd||``, ``|qdd_i|`` on the piece (module
    docstring, "Torque bound"): the control points mapped by ``J^-1`` at the centre plus the
    perturbation; ``ok`` is False where the piece may be singular.  Also ``|(M(q) qdd)_i|``
    bounded through the signed ``qdd`` (``inert``, n values; ``d_m[i]`` bounds the change of
    row ``i``'s entries of ``M`` over the joint box)."""
    cols = _columns(n)
    J0, H0 = ent["J0"], ent["H0"]
    sig_p, sv_max, j_p = extra
    lip_j, lip_h = lip[cols["negsig"]], lip[cols["j"]]
    c1, s1 = ca.cos(centre[0]), ca.sin(centre[0])
    jp = [list(rw) for rw in J0]
    jp[0] = [c1 * J0[0][j] - s1 * J0[1][j] for j in range(n)]
    jp[1] = [s1 * J0[0][j] + c1 * J0[1][j] for j in range(n)]
    sig_lo = -row[cols["negsig"]]
    ok = sig_lo > tol
    dj = _dot(r, lip_j) + r[0] * sv_max
    jinv = _sx_inv(jp)
    delta = dj / (sig_lo * sig_p)
    d1 = [[3.0 * (ctrl[m + 1][d] - ctrl[m][d]) / h for d in range(n)] for m in range(3)]
    d2 = [[2.0 * (d1[m + 1][d] - d1[m][d]) / h for d in range(n)] for m in range(2)]
    v1 = [[_dot(jinv[i], d1[m]) for i in range(n)] for m in range(3)]
    v2 = [[_dot(jinv[i], d2[m]) for i in range(n)] for m in range(2)]
    x1 = _sx_fmax([_sx_norm(d) for d in d1])
    x2 = _sx_fmax([_sx_norm(d) for d in d2])
    y_max = _sx_fmax([_sx_norm(v) for v in v1])
    qd_n = y_max + delta * x1
    qd_i = [_sx_fmax([ca.fabs(v1[m][i]) for m in range(3)]) + delta * x1 for i in range(n)]
    jq = _sx_centripetal(n, J0, H0, v1)
    main = _sx_fmax([_sx_norm([jq[i][m] for i in range(n)]) for m in range(5)])
    delta0 = _dot(r, lip_j) / (sig_lo * sig_p)
    v_sq = qd_n * qd_n
    j_row = row[cols["j"]]
    inv_p = 1.0 / sig_p
    cent = main + delta0 * j_row * v_sq + inv_p * (_dot(r, lip_h) * v_sq + j_p * (qd_n + y_max) * delta * x1)
    cent_alt = j_row * v_sq / sig_lo
    rest = cent - main
    # qdd = J^-1 xdd - J^-1 w: on fast motions the two parts largely cancel (the arm's
    # acceleration mostly turns its velocity), so their signed sum is bounded as one quartic
    # Bezier (the linear xdd part degree-elevated) as well as term by term; the smaller holds.
    sig = [[v2[0][i] * (1.0 - m / 4.0) + v2[1][i] * (m / 4.0) - jq[i][m] for i in range(n)] for m in range(5)]
    qdd_n = delta * x2 + ca.fmin(_sx_fmax([_sx_norm(v) for v in v2]) + ca.fmin(cent, cent_alt), _sx_fmax([_sx_norm(v) for v in sig]) + rest)
    qdd_i = [
        delta * x2 + ca.fmin(
            _sx_fmax([ca.fabs(v2[m][i]) for m in range(2)]) + ca.fmin(_sx_fmax([ca.fabs(jq[i][m]) for m in range(5)]) + rest, cent_alt),
            _sx_fmax([ca.fabs(sig[m][i]) for m in range(5)]) + rest,
        )
        for i in range(n)
    ]
    # |(M(q) qdd)_i| <= max_m |(M(p) sig_m)_i| + sum_j |M_ij(p)| eps + dM_i sum_j |qdd_j|: the
    # signed product, where the row-wise sums of absolute values miss that the joints' inertial
    # torques cancel (eps: qdd's distance from the hull of sig; dM_i: row i's entry change on the box).
    eps = delta * x2 + rest
    m_p = ent["M"]
    inert = [
        _sx_fmax([ca.fabs(_dot(m_p[i], sig[m])) for m in range(5)]) + sum(ca.fabs(a) for a in m_p[i]) * eps + d_m[i] * sum(qdd_i)
        for i in range(n)
    ]
    return ok, [qd_n, *qd_i, qdd_n, *qdd_i], inert


def _sx_centripetal(n: int, J0, H0, v1):
    """Control points (n, 5) of the quartic Bezier ``J0(p)^-1 w0(p, y(t))``, ``w0_a = y^T H0_a y``
    with ``y`` the quadratic Bezier of the mapped velocity control points ``v1``."""
    quart = [[0] * 5 for _ in range(n)]
    for a in range(n):
        for c in range(3):
            hy = [_dot(H0[a][row_], v1[c]) for row_ in range(n)]  # H_a y_c
            for d in range(3):
                w = _QUARTIC_W[c, d]
                yhy = _dot(v1[d], hy)  # y_d^T H_a y_c (H_a symmetric)
                for m in range(5):
                    if w[m]:
                        quart[a][m] = quart[a][m] + float(w[m]) * yhy
    j0inv = _sx_inv(J0)
    return [[_dot(j0inv[i], [quart[a][m] for a in range(n)]) for m in range(5)] for i in range(n)]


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


def _core_inputs(robot, row, fixed):
    """A kernel row and the gain-dependent inputs by name (SX scalars): the constants row, the
    layout, and the parts of :data:`_CORE_FIXED`."""
    n = robot.dof
    lay = _piece_layout(n)
    r0 = lay["rows"].start
    return row[r0 : r0 + 5 + 3 * n], lay, _core_fixed_parts(fixed, n)


def _limits_at(robot, f: dict, speed) -> list:
    """The torque limit of every joint at its joint-speed bound (SX)."""
    if robot.limits.torque.type == "box":
        return list(f["la"])
    return [TorqueLimits.upper(f["la"][i], f["lb"][i], f["lc"][i], sp, ca.fmin) for i, sp in enumerate(speed)]


def _core_terms(robot, row, fixed):
    """Torque bounds of one piece from its kernel row (SX scalars; see :func:`_fused_function`)."""
    n = robot.dof
    cols = _columns(n)
    rows, lay, f = _core_inputs(robot, row, fixed)
    ed, u, infl = f["ed"], f["u"], f["infl"]
    visc, coul, gain = f["visc"], f["coul"], f["gain"]
    qd = row[lay["qd"]]
    qdj = [row[lay["qd_joint"].start + i] for i in range(n)]
    qdd = row[lay["qdd"]]
    qddj = [row[lay["qdd_joint"].start + i] for i in range(n)]
    m_abs = [[row[lay["m_abs"].start + i * n + j] for j in range(n)] for i in range(n)]
    inert = [row[lay["inert"].start + i] for i in range(n)]
    ed_norm, u_norm = _sx_norm(ed), _sx_norm(u)
    vq = qd + ed_norm
    qdd_sum, u_sum = sum(qddj), sum(u)
    terms = [[None] * n for _ in range(5)]
    bound, speed = [], []
    m0, c0, g0 = cols["m_row"].start, cols["c_row"].start, cols["g_row"].start
    for i in range(n):
        m_i = rows[m0 + i] + infl[m0 + i]
        inertial = ca.fmin(m_i * qdd, ca.fmin(sum(m_abs[i][j] * qddj[j] for j in range(n)), inert[i]) + infl[m0 + i] * qdd_sum)
        feedback = ca.fmin(m_i * u_norm, sum(m_abs[i][j] * u[j] for j in range(n)) + infl[m0 + i] * u_sum)
        coriolis = (rows[c0 + i] + infl[c0 + i]) * vq * vq
        gravity = rows[g0 + i] + infl[g0 + i]
        sp = qdj[i] + ed[i]
        friction = visc[i] * sp + coul[i]
        for slot, a in zip(terms, (inertial, feedback, coriolis, gravity, friction)):
            slot[i] = a
        bound.append((inertial + feedback + coriolis + gravity + friction) / gain[i])
        speed.append(sp)
    return terms, bound, _limits_at(robot, f, speed), speed


def _core_terms_paper(robot, row, fixed):
    """The theorem's all-joint form of :func:`_core_terms` (``form="paper"``): one scalar bound per
    interval with ``||M||``, ``c``, ``||G||``, the largest viscous coefficient, ``||k||`` and the
    smallest torque gain, compared with every joint's limit; ``u`` is then the paper's feedback
    bound ``kp |e| + kv |ed|`` (the caller passes it)."""
    n = robot.dof
    cols = _columns(n)
    rows, lay, f = _core_inputs(robot, row, fixed)
    ed, u, infl = f["ed"], f["u"], f["infl"]
    qdj = [row[lay["qd_joint"].start + i] for i in range(n)]
    vq = row[lay["qd"]] + _sx_norm(ed)
    m = rows[cols["m"]] + infl[cols["m"]]
    inertial = m * row[lay["qdd"]]
    feedback = m * _sx_norm(u)
    coriolis = (rows[cols["c"]] + infl[cols["c"]]) * vq * vq
    gravity = rows[cols["g"]] + infl[cols["g"]]
    friction = _sx_fmax(f["visc"]) * vq + _sx_norm(f["coul"])
    total = (inertial + feedback + coriolis + gravity + friction) / _sx_fmin(f["gain"])
    terms = [[a] * n for a in (inertial, feedback, coriolis, gravity, friction)]
    speed = [qdj[i] + ed[i] for i in range(n)]
    return terms, [total] * n, _limits_at(robot, f, speed), speed


def _core_function(robot, form: str) -> ca.Function:
    """The torque bound of one interval from its kernel row (:func:`_piece_layout`) and the
    gain-dependent inputs (:data:`_CORE_FIXED`): the terms (5, dof), the bound, the limit and the
    joint-speed bound (dof each), of ``form`` ``"per_joint"`` (:func:`_core_terms`, the compiled
    check's own arithmetic) or ``"paper"`` (:func:`_core_terms_paper`).  The step-by-step route
    evaluates it on its rows, so every route computes the bound with this one definition."""
    n = robot.dof
    size = _piece_layout(n)["size"]
    nf = _core_fixed_size(n)
    z = ca.SX.sym("z", size + nf)
    row = [z[i] for i in range(size)]
    fixed = [z[size + i] for i in range(nf)]
    terms, bound, limit, speed = (_core_terms if form == "per_joint" else _core_terms_paper)(robot, row, fixed)
    out = ca.vertcat(*[t for tt in terms for t in tt], *bound, *limit, *speed)
    return ca.Function(f"core_{form}", [z], [out], {"cse": True})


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
    interval's pieces is the interval's verdict, bound and range.  The torque arithmetic is
    :func:`_core_terms`, the same that the step-by-step route evaluates (:func:`_core_function`).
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
    assert out.numel() == fused_layout(n)["size"]
    return ca.Function("piece_check", [z], [out], {"cse": True})


def _screen_function(robot) -> ca.Function:
    """:func:`_fused_function` on a whole interval (one piece), with ``fail`` also set where
    the joint range is not inside the joint limits.

    The compiled check's first pass: an interval that passes it is proven feasible with its
    one-piece bound, and its joint range already clears the limits, so the 2-piece bounds (and
    ranges) that :attr:`FeasibilityChecker.subdivide` asks for are computed only for the
    intervals it flags (``check.c`` refines them from there, reducing their pieces to the
    interval's row as :func:`_fused_function` documents).  The input is that of
    :func:`_fused_function`.
    """
    n = robot.dof
    piece = _fused_function(robot)
    z = ca.SX.sym("z", int(piece.size1_in(0)))
    out = piece(z)
    lay = fused_layout(n)
    flag = out[lay["fail"]]
    for j in range(n):
        flag = ca.fmax(flag, ca.logic_not(out[lay["neg_q_lo"].start + j] <= -float(robot.limits.q_min[j])))
        flag = ca.fmax(flag, ca.logic_not(out[lay["q_hi"].start + j] <= float(robot.limits.q_max[j])))
    return ca.Function("screen_check", [z], [ca.vertcat(flag, out[1:])], {"cse": True})


def _kernel_for(robot) -> RowEvaluator:
    """The fused per-piece kernel of the robot (:func:`_piece_function`), cached, JIT-compiled when possible."""
    return _compiled(("kernel", robot.fingerprint()), "fused feasibility kernel", robot, lambda: _piece_function(robot))


def _entries_for(robot) -> RowEvaluator:
    """The robot's entry function as a cached (JIT-compiled when possible) batch evaluator."""
    return _compiled(("entries", robot.fingerprint()), "entry function", robot, lambda: _entry_functions(robot)[0])
