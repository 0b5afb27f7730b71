"""Small dense linear algebra on stacks of matrices (numpy, for the offline constants) and on SX
scalars (closed forms, for the compiled graphs): symmetric eigenvalues, spectral norms, singular
extremes, inverses.
"""

from __future__ import annotations

import casadi as ca
import numpy as np


def _sym_eigvals(a: np.ndarray) -> np.ndarray:
    """Eigenvalues (ascending) of symmetric matrices (..., n, n).

    LAPACK (numpy): only the offline constants and the kernel-less routes use the numpy side; the
    compiled graphs have the closed forms of :func:`_sx_sym_eigvals`.  A matrix with a NaN
    entry has NaN eigenvalues (LAPACK would fail on it).
    """
    ok = np.isfinite(a).all(axis=(-2, -1))
    if ok.all():
        return np.linalg.eigvalsh(a)
    out = np.full(a.shape[:-1], np.nan)
    out[ok] = np.linalg.eigvalsh(a[ok])
    return out


# Relative allowance for rounding in the closed forms (kept on the safe side of every bound; the
# numpy side applies it too, so both sides' bounds are the same to rounding).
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


def _fro(a: np.ndarray, axes) -> np.ndarray:
    return np.sqrt(np.sum(a * a, axis=axes))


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
