"""Exact Fourier series of the rigid-body model over the joint torus (for :mod:`.intersample`).

Every entry of ``M(q)``, of the Christoffel symbols ``Gamma(q)`` and of ``g(q)`` of a deformopt
planar chain (and the SCARA's lumped model) is a trigonometric polynomial of degree <= 1 in each
joint angle (the same structure :func:`deformopt.feasibility.compute_constants` relies on).  Its
frequencies lie in ``{-1, 0, 1}^n``, so the discrete Fourier transform of the entries on the
``3^n`` grid ``q_l in {0, 2 pi / 3, 4 pi / 3}`` gives its coefficients ``c_alpha`` exactly (up to
rounding).  From them:

* **sup bounds over all configurations** (RIGOROUS given the structure):
  ``sup |d^beta f| <= sum_alpha |c_alpha| prod_l |alpha_l|^beta_l``; ``*0`` the value, ``*1[..., l]``
  the first and ``*2[..., l, m]`` the second angle derivatives (:class:`TorusSums`).  Since
  ``|alpha_l| <= 1``, the ``*2`` sums also bound every higher derivative.
* **exact values** of ``M``, ``Gamma``, ``g`` and their angle derivatives at any points
  (:func:`fourier_values`: two real matrix products per table, numpy only).

The structure is checked, not assumed: :func:`torus_sums` compares the series with the robot's
casadi functions at random points and the inverse dynamics with
``M qdd + Gamma[qd, qd] + g + visc qd`` (so Coulomb or any other friction, or a torque gain,
is refused with :class:`~deformopt.errors.InputError`).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from ..errors import InputError

__all__ = ["TorusSums", "torus_sums", "fourier_values", "inverse_dynamics"]

#: FFT index 0, 1, 2 of an axis of the 3-point grid is the frequency 0, +1, -1.
_FREQ = np.array([0.0, 1.0, -1.0])


@dataclass(frozen=True, eq=False)
class TorusSums:
    """Sup bounds over all configurations (exact Fourier sums) of ``M``, ``Gamma``, ``g``.

    Attributes
    ----------
    M0, M1, M2 : numpy.ndarray, shapes (n, n), (n, n, n), (n, n, n, n)
        Bounds of ``|M_ij|``, ``|d M_ij / d q_l|`` (index ``l`` last) and
        ``|d^2 M_ij / d q_l d q_m|`` (kg m^2 per rad^k).
    G0, G1, G2 : numpy.ndarray, shapes (n, n, n) + (n,) * k
        The same for the Christoffel symbols ``Gamma[i, j, k]``, with
        ``(C(q, qd) qd)_i = Gamma[i, j, k] qd_j qd_k``.
    g0, g1, g2 : numpy.ndarray, shapes (n,) + (n,) * k
        The same for the gravity torque ``g(q)`` (N m per rad^k).
    visc : numpy.ndarray, shape (n,)
        Viscous coefficients, ``F(qd) = visc * qd`` (N m s/rad).
    minv : float
        A proven ``sup_q ||M(q)^-1||_2`` (from :class:`~deformopt.feasibility.RobotConstants`).
    freqs : numpy.ndarray, shape (3^n, n)
        The integer frequencies ``alpha``.
    coef : numpy.ndarray, shape (3^n, n^2 + n^3 + n), complex
        Fourier coefficients of ``(M row-major, Gamma, g)``.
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
    freqs: np.ndarray
    coef: np.ndarray
    _tables: dict = field(default_factory=dict, repr=False, compare=False)


def _fourier_sums(values: np.ndarray, n: int):
    """``values`` of shape ``(3,) * n + shape`` on the grid: ``(S0, S1, S2, c)`` of every entry."""
    axes = tuple(range(n))
    c = np.fft.fftn(values, axes=axes) / 3**n  # coefficient of exp(i alpha q), alpha mod 3
    alpha = np.abs(_FREQ)
    mag = np.abs(c)
    grids = np.meshgrid(*([alpha] * n), indexing="ij")
    extra = (1,) * (values.ndim - n)
    wt = lambda g: g.reshape(g.shape + extra)  # noqa: E731
    s0 = mag.sum(axis=axes)
    s1 = np.stack([(mag * wt(grids[l])).sum(axis=axes) for l in range(n)], axis=-1)
    s2 = np.stack([np.stack([(mag * wt(grids[l] * grids[m])).sum(axis=axes) for m in range(n)], axis=-1) for l in range(n)], axis=-2)
    return s0, s1, s2, c


def _entries_function(robot):
    """casadi ``q -> (vec(M) column-major, Gamma, g)`` and ``q -> Gamma``."""
    n = robot.dof
    q = ca.SX.sym("q", n)
    M = robot.functions.M(q)
    dM = [ca.jacobian(M[:, j], q) for j in range(n)]  # dM[j][i, k] = dM_ij / dq_k
    gam = ca.vertcat(*[0.5 * (dM[j][i, k] + dM[k][i, j] - dM[j][k, i]) for i in range(n) for j in range(n) for k in range(n)])
    return ca.Function("entries", [q], [ca.vertcat(ca.vec(M), gam, robot.functions.G(q))]), ca.Function("gamma", [q], [gam])


def _check_degree(fun, coef, n: int, rng, name: str) -> None:
    """The series from the ``3^n`` grid must reproduce the entries at random points."""
    qr = rng.uniform(-np.pi, np.pi, (16, n))
    recon = np.zeros((16, coef.shape[-1]), complex)
    for idx in itertools.product(range(3), repeat=n):
        recon += np.exp(1j * (qr @ _FREQ[list(idx)]))[:, None] * coef[idx][None, :]
    truth = np.asarray(fun.map(16)(qr.T)).T
    if np.max(np.abs(recon.real - truth)) > 1e-9 * max(1.0, float(np.max(np.abs(truth)))):
        raise InputError(
            f"robot {name!r}: an entry of M, Gamma or g is not a trigonometric polynomial of degree <= 1 per "
            "joint angle; the intersample bound covers revolute chains of that structure only"
        )


def _viscous(robot, gam_fun, rng) -> np.ndarray:
    """``visc`` such that the inverse dynamics is ``M qdd + Gamma[qd, qd] + g + visc qd``, or InputError."""
    n = robot.dof
    x, v, a = (rng.uniform(lo, hi, (8, n)) for lo, hi in ((-np.pi, np.pi), (-2, 2), (-2, 2)))
    tau = robot.inverse_dynamics(x, v, a)
    gam = np.asarray(gam_fun.map(8)(x.T)).T.reshape(8, n, n, n)
    base = np.einsum("pij,pj->pi", robot.mass_matrix(x), a) + np.einsum("pijk,pj,pk->pi", gam, v, v) + robot.gravity_torque(x)
    rest = tau - base  # = F(qd): must be visc * qd
    visc = np.median(rest / v, axis=0)
    if np.max(np.abs(rest - visc * v)) > 1e-8 * max(1.0, float(np.max(np.abs(tau)))):
        raise InputError(
            f"robot {robot.name!r}: the inverse dynamics is not M qdd + C qd + g + viscous friction (Coulomb or other "
            "friction, or a torque gain); the intersample bound does not cover it: remove that effect from the "
            "description or leave the motion to the continuous-time check"
        )
    return np.abs(visc)


def torus_sums(robot, minv: float, *, seed: int = 0) -> TorusSums:
    """The :class:`TorusSums` of ``robot``.

    Parameters
    ----------
    robot : deformopt.models.Robot
    minv : float
        A proven ``sup ||M^-1||_2`` (``RobotConstants.minv``), kg^-1 m^-2.
    seed : int
        Seed of the random points of the structure checks.

    Raises
    ------
    InputError
        An entry is not of degree <= 1 per angle, or the inverse dynamics is not
        ``M qdd + Gamma[qd, qd] + g + visc qd`` (e.g. Coulomb friction).
    """
    n = robot.dof
    fun, gam_fun = _entries_function(robot)
    axis = 2.0 * np.pi * np.arange(3) / 3.0
    pts = np.array(list(itertools.product(axis, repeat=n)))
    vals = np.asarray(fun.map(pts.shape[0])(pts.T)).T  # (3^n, entries)
    s0, s1, s2, coef = _fourier_sums(vals.reshape((3,) * n + (vals.shape[1],)), n)
    rng = np.random.default_rng(seed)
    _check_degree(fun, coef, n, rng, robot.name)
    visc = _viscous(robot, gam_fun, rng)
    nm, ng = n * n, n**3
    split = lambda s, lo, hi, shape: s[lo:hi].reshape(shape + s.shape[1:])  # noqa: E731
    # ca.vec is column-major: entry (i, j) of M at j * n + i.
    M0 = split(s0, 0, nm, (n, n)).transpose(1, 0)
    M1 = split(s1, 0, nm, (n, n)).transpose(1, 0, 2)
    M2 = split(s2, 0, nm, (n, n)).transpose(1, 0, 2, 3)
    G0, G1, G2 = (split(s, nm, nm + ng, (n, n, n)) for s in (s0, s1, s2))
    g0, g1, g2 = (s[nm + ng:] for s in (s0, s1, s2))
    idx = list(itertools.product(range(3), repeat=n))
    freqs = np.array([[_FREQ[i] for i in ix] for ix in idx])
    cflat = np.array([coef[ix] for ix in idx])  # (3^n, entries) in the order of `fun`
    perm = np.concatenate([np.array([j * n + i for i in range(n) for j in range(n)]), np.arange(nm, cflat.shape[1])])
    return TorusSums(M0, M1, M2, G0, G1, G2, g0, g1, g2, visc, float(minv), freqs, cflat[:, perm])


def _fourier_tables(sums: TorusSums, order) -> dict:
    """Real coefficient tables (cos part, sin part, shape) per block and derivative order, cached on ``sums``."""
    key = order if isinstance(order, tuple) else (order,) * 3
    if key in sums._tables:
        return sums._tables[key]
    n = sums.freqs.shape[1]
    nm, ng = n * n, n**3
    ia = 1j * sums.freqs
    out = {}
    blocks = {"M": (0, nm, (n, n)), "Gam": (nm, nm + ng, (n, n, n)), "g": (nm + ng, nm + ng + n, (n,))}
    for (name, (lo, hi, sh)), o in zip(blocks.items(), key):
        cc = sums.coef[:, lo:hi]
        tabs = [("", cc, sh)]
        if o >= 1:
            tabs.append(("d", np.einsum("fe,fl->fel", cc, ia).reshape(cc.shape[0], -1), sh + (n,)))
        if o >= 2:
            tabs.append(("d2", np.einsum("fe,fl,fm->felm", cc, ia, ia).reshape(cc.shape[0], -1), sh + (n, n)))
        for pre, c, shape in tabs:
            out[pre + name] = (np.ascontiguousarray(c.real), np.ascontiguousarray(c.imag), shape)
    sums._tables[key] = out
    return out


def fourier_values(sums: TorusSums, q: np.ndarray, order=2) -> dict:
    """Exact ``M``, ``Gamma``, ``g`` and their angle derivatives at the points ``q``.

    Parameters
    ----------
    sums : TorusSums
    q : numpy.ndarray, shape (P, n)
        Joint angles, rad.
    order : int or tuple of int
        Highest derivative order: one for all blocks, or per block ``(M, Gamma, g)``.

    Returns
    -------
    dict
        Keys ``M``, ``dM``, ``d2M``, ``Gam``, ``dGam``, ``d2Gam``, ``g``, ``dg``, ``d2g`` (those
        up to ``order``), each of shape ``(P,) + entry shape + (n,) * derivative order``
        (derivative indices last).  ``Re(c e^{i theta}) = Re c cos theta - Im c sin theta``.
    """
    P = q.shape[0]
    th = q @ sums.freqs.T  # (P, F)
    co, si = np.cos(th), np.sin(th)
    return {k: (co @ re - si @ im).reshape((P,) + sh) for k, (re, im, sh) in _fourier_tables(sums, order).items()}


def inverse_dynamics(sums: TorusSums, fv: dict, qd: np.ndarray, qdd: np.ndarray) -> np.ndarray:
    """``tau = M qdd + Gamma[qd, qd] + g + visc qd`` (P, n), N m, from :func:`fourier_values` at the
    same points (the structure :func:`torus_sums` verified against the robot's inverse dynamics)."""
    return np.einsum("pij,pj->pi", fv["M"], qdd) + np.einsum("pijk,pj,pk->pi", fv["Gam"], qd, qd) + fv["g"] + sums.visc * qd
