"""The step-by-step route of the check: per-interval constants and kinematic bounds, the bound
arithmetic vectorised over gain candidates (what the tuner minimises), and the reject's report.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..errors import InputError
from .bound import _compiled, _core_function, _entries_for
from .constants import _box_rows
from .disturbance import _forced
from .interval_ik import interval_ik
from .report import FeasibilityReport, FeasibilityStatus, _ACCEPTED, _torque_reason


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
    #: Bound of ``|(M(q) qdd)_i|`` per interval (K, dof), N m, through the signed acceleration
    #: (the fused kernel's ``inert``; None on the paths without it).
    inert: np.ndarray | None = None
    #: Gain-independent products the bound arithmetic reuses across gain candidates.
    derived: dict = field(default_factory=dict, repr=False, compare=False)


class _StepByStep:
    """Methods of :class:`~deformopt.feasibility.FeasibilityChecker` (numeric.py)."""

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
        # Without the kernel (the cells and region scopes) there are no refined kinematic bounds.
        flat = x_range.reshape((kk * ns,) + x_range.shape[2:])
        rows, outside = self._piece_rows(flat)
        kin = None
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
               out[:, lay["m_abs"]].reshape(kk, n, n).copy(), out[:, lay["inert"]].copy(), q_range)
        return out[:, lay["rows"]].copy(), out[:, 0] > 0, kin

    def _piece_rows(self, x_range):
        """Constants rows (N, n_columns) and the outside mask (N,) of task ranges (N, dim, 2)
        without the kernel: the cells' or the region's constants, or (``scope="segment"``
        without control points) interval IK of each range and its box's centre sample plus the
        Lipschitz margin."""
        c = self.constants
        if self.scope == "cells":
            return c.lookup(x_range)
        if self.scope == "region":
            rows, outside = c.lookup(x_range)
            return np.broadcast_to(c.region_row, rows.shape), outside
        lo_box, hi_box = c.task_box[:, 0], c.task_box[:, 1]
        outside = ((x_range[:, :, 0] < lo_box - 1e-9) | (x_range[:, :, 1] > hi_box + 1e-9)).any(axis=1)
        q_box, reach = interval_ik(self.robot, x_range)
        rows = np.full((x_range.shape[0], 5 + 3 * self.robot.dof), -np.inf)
        idx = np.flatnonzero(reach)
        if idx.size:
            qb = q_box[idx]
            rows[idx] = _box_rows(_entries_for(self.robot), c.lipschitz, qb.mean(axis=-1), 0.5 * (qb[..., 1] - qb[..., 0]))
        return rows, outside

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
            m_abs = inert = None
        else:
            qd_b, qd_joint, qdd_b, qdd_joint, m_abs, inert, q_range = kin
            bad = singular | outside
            if bad.any():
                qd_b = np.where(bad, np.nan, qd_b)
                qdd_b = np.where(bad, np.nan, qdd_b)
                qd_joint = np.where(bad[:, None], np.nan, qd_joint)
                qdd_joint = np.where(bad[:, None], np.nan, qdd_joint)
                m_abs = np.where(bad[:, None, None], np.nan, m_abs)
                inert = np.where(bad[:, None], np.nan, inert)
        return _Prepared(
            t_grid=t_grid, rows=rows, outside=outside, singular=singular, qd=qd_b, qd_joint=qd_joint, qdd=qdd_b,
            qdd_joint=qdd_joint, m_abs=m_abs, x1=x1, x2=x2, q_range=q_range, inert=inert,
        )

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
        """The bound of :func:`~deformopt.feasibility.bound._core_function` (the compiled check's
        own graph) on every interval of ``prep``, for a batch of gains ``kp`` (B, dof).

        Returns terms (5, B, K, dof) (None without ``with_terms``), bound, limit and the joint
        speed bound (B, K, dof).  ``own``: ``kp`` is ``self.kp[None]`` (its error bounds are
        reused).
        """
        e, ed, u, infl = self._gain_inputs(prep, kp, own)
        rows = self._core_rows(prep)
        b, (kk, width), n = kp.shape[0], rows.shape, self.robot.dof
        parts = [(slice(0, width), rows[None])] + [
            (slice(width + o, width + o + a.shape[-1]), a) for o, a in zip((0, n, 2 * n, 3 * n), (e, ed, u, infl))
        ]

        def fill(z):
            for cols, a in parts:
                z[:, cols] = np.broadcast_to(a, (b, kk, a.shape[-1])).reshape(b * kk, -1)

        out = self._core_evaluator().rows(b * kk, fill).reshape(b, kk, 8 * n)
        terms = out[..., : 5 * n].reshape(b, kk, 5, n).transpose(2, 0, 1, 3).copy() if with_terms else None
        bound, limit, speed = (out[..., k * n : (k + 1) * n].copy() for k in (5, 6, 7))
        return terms, bound, limit, speed

    def _gain_inputs(self, prep: "_Prepared", kp, own: bool):
        """The gain-dependent inputs of the bound for gains ``kp`` (B, dof): the error bounds
        ``e``, ``ed``, ``u`` (B, 1 or K, dof; ``u`` is the paper's ``kp e + kv ed`` in the paper
        form) and the constants' inflation (B, 1 or K, n_columns)."""
        c = self.constants
        if own:
            eb = self.errors
            e, ed, u = eb.e[None, None], eb.ed[None, None], eb.u[None, None]
            box = self._e0
        else:
            e, ed, u, _ = _forced(kp, self.disturbance.mode, self._delta, c.minv, self._dt)  # (B, dof)
            e, ed, u = e[:, None, :], ed[:, None, :], u[:, None, :]
            box = self._initial_box(kp)
        if box is not None:
            e0, ed0 = (np.broadcast_to(a, kp.shape)[:, None, :] for a in box)
            eh, edh, uh = self._homogeneous(prep.t_grid, kp[:, None, :], e0, ed0)  # broadcast (B, K, dof)
            e, ed, u = e + eh, ed + edh, u + uh
            infl = c.inflation(e)  # per interval: the initial error decays
        elif own:
            infl = self._infl[None, None, :]
        else:
            infl = c.inflation(e[:, 0, :])[:, None, :]
        if self.form == "paper":
            u = kp[:, None, :] * e + 2.0 * np.sqrt(kp)[:, None, :] * ed
        return e, ed, u, infl

    def _core_rows(self, prep: "_Prepared") -> np.ndarray:
        """``prep`` as the kernel's rows (K, layout size), the input of the bound's graph (once per
        prepared motion).  Without the entry bounds ``|M_ij|`` their columns hold inf, so the
        graph's ``fmin`` (which drops a NaN ``inf * 0``) takes the norm form, as the kernel would."""
        d = prep.derived
        rows = d.get("core_rows")
        if rows is None:
            lay = self._layout
            kk = prep.rows.shape[0]
            rows = np.zeros((kk, lay["size"]))
            rows[:, lay["rows"]] = prep.rows
            rows[:, lay["qd"]] = prep.qd
            rows[:, lay["qd_joint"]] = prep.qd_joint
            rows[:, lay["qdd"]] = prep.qdd
            rows[:, lay["qdd_joint"]] = prep.qdd_joint
            rows[:, lay["m_abs"]] = np.inf if prep.m_abs is None else prep.m_abs.reshape(kk, -1)
            rows[:, lay["inert"]] = np.inf if prep.inert is None else prep.inert
            d["core_rows"] = rows
        return rows

    def _core_evaluator(self):
        """The compiled bound graph of this checker's form with its gain-independent inputs fixed
        (friction, torque gain, limit parameters): built by the constructor, shared by
        :meth:`with_gains` copies."""
        ev = self._core_ev
        if ev is None:
            key = ("core", self.form, self.robot.fingerprint())
            ev = _compiled(key, f"torque bound ({self.form})", self.robot, lambda: _core_function(self.robot, self.form))
            ev = ev.with_fixed(np.concatenate([self._v, self._k, self._gain] + list(self._limit_params())))
            self._core_ev = ev  # idempotent: two threads build the same evaluator
        return ev
