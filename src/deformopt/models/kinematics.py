"""Planar serial-chain kinematics: symbolic forward kinematics and closed-form inverse kinematics.

Both shipped robots are planar serial chains of revolute joints whose task space is the tool
position ``(x, y)`` and, for three joints, the tool orientation ``phi = q1 + q2 + q3``.  The
task dimension equals the number of joints, so the Jacobian is square and the inverse
kinematics is closed-form on a fixed elbow branch (the sign of ``q2``).
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from ..errors import UnreachableError

__all__ = ["PlanarChain"]


@dataclass(frozen=True, eq=False)
class PlanarChain:
    """A planar chain of revolute joints.

    Attributes
    ----------
    link_lengths : (dof,) array, m
    task : tuple of str
        ``("x", "y")`` for two joints, ``("x", "y", "phi")`` for three.
    elbow : int
        ``+1`` for the branch ``q2 > 0``, ``-1`` for ``q2 < 0``.
    """

    link_lengths: np.ndarray
    task: tuple
    task_units: tuple
    elbow: int

    @property
    def dof(self) -> int:
        return len(self.link_lengths)

    # ---- symbolic ------------------------------------------------------------------------------
    def angles(self, q):
        """Absolute link angles ``theta_i = q_1 + ... + q_i``."""
        return ca.cumsum(q)

    def joint_position(self, q, i: int):
        """Position of joint ``i`` (0-based; joint 0 is the base at the origin)."""
        th = self.angles(q)
        x = ca.SX(0) if isinstance(q, ca.SX) else 0
        y = ca.SX(0) if isinstance(q, ca.SX) else 0
        for k in range(i):
            x = x + self.link_lengths[k] * ca.cos(th[k])
            y = y + self.link_lengths[k] * ca.sin(th[k])
        return ca.vertcat(x, y)

    def point(self, q, offset):
        """A point fixed to the last link at ``offset`` (m, x along the link) from the tool flange."""
        th = self.angles(q)[self.dof - 1]
        tip = self.joint_position(q, self.dof)
        c, s = ca.cos(th), ca.sin(th)
        return tip + ca.vertcat(c * offset[0] - s * offset[1], s * offset[0] + c * offset[1])

    def forward(self, q):
        """Task pose (dof,) as a casadi expression."""
        tip = self.joint_position(q, self.dof)
        if len(self.task) == 3:
            return ca.vertcat(tip, ca.sum1(q))
        return tip

    def inverse_symbolic(self, x, *, wrap: bool = False):
        """Closed-form IK as a casadi expression (for optimisers; no reachability check; NaN
        outside the workspace).  ``wrap=True`` puts q1 into [-pi, pi) as :meth:`inverse` does
        (for the online checks; the optimisers' graphs keep the smooth, unwrapped angle)."""
        l = self.link_lengths
        if len(self.task) == 3:
            wx = x[0] - l[2] * ca.cos(x[2])
            wy = x[1] - l[2] * ca.sin(x[2])
        else:
            wx, wy = x[0], x[1]
        c2 = (wx**2 + wy**2 - l[0] ** 2 - l[1] ** 2) / (2 * l[0] * l[1])
        q2 = self.elbow * ca.acos(c2)
        q1 = ca.atan2(wy, wx) - ca.atan2(l[1] * ca.sin(q2), l[0] + l[1] * ca.cos(q2))
        if wrap:
            q1 = q1 + ca.pi
            q1 = q1 - 2 * ca.pi * ca.floor(q1 / (2 * ca.pi)) - ca.pi
        if len(self.task) == 3:
            return ca.vertcat(q1, q2, x[2] - q1 - q2)
        return ca.vertcat(q1, q2)

    # ---- numeric (closed form, vectorised; no casadi call overhead on the online path) ---------
    def forward_np(self, q: np.ndarray) -> np.ndarray:
        """Task poses of ``(N, dof)`` joint angles, ``(N, dof)``."""
        th = np.cumsum(q, axis=1)
        x = np.column_stack([(self.link_lengths * np.cos(th)).sum(1), (self.link_lengths * np.sin(th)).sum(1)])
        return np.column_stack([x, th[:, -1]]) if len(self.task) == 3 else x

    def jacobian_np(self, q: np.ndarray) -> np.ndarray:
        """Task Jacobians ``(N, dof, dof)``: column j sums the links from joint j outward."""
        th = np.cumsum(q, axis=1)
        lc, ls = self.link_lengths * np.cos(th), self.link_lengths * np.sin(th)
        # reverse cumulative sums: sum over links k >= j
        sx = np.cumsum(ls[:, ::-1], axis=1)[:, ::-1]
        sy = np.cumsum(lc[:, ::-1], axis=1)[:, ::-1]
        rows = [-sx, sy] + ([np.ones_like(sx)] if len(self.task) == 3 else [])
        return np.stack(rows, axis=1)

    def jdot_qd_np(self, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        """``Jdot qd`` ``(N, dof)``: the centripetal part of the tool acceleration."""
        th = np.cumsum(q, axis=1)
        w2 = np.cumsum(qd, axis=1) ** 2
        ax = -(self.link_lengths * np.cos(th) * w2).sum(1)
        ay = -(self.link_lengths * np.sin(th) * w2).sum(1)
        out = [ax, ay] + ([np.zeros_like(ax)] if len(self.task) == 3 else [])
        return np.column_stack(out)

    def reach(self) -> tuple[float, float]:
        """Inner and outer radius (m) of the annulus the wrist (2R part) can reach."""
        l1, l2 = self.link_lengths[:2]
        return abs(l1 - l2), l1 + l2

    def inverse(self, x: np.ndarray, *, margin: float = 0.0) -> np.ndarray:
        """Closed-form IK on the configured elbow branch, vectorised over ``(N, dof)`` poses.

        Raises
        ------
        UnreachableError
            When a pose's wrist lies outside the reachable annulus; ``distance`` is how far (m).
        """
        x = np.asarray(x, dtype=float)
        l = self.link_lengths
        if len(self.task) == 3:
            wx = x[:, 0] - l[2] * np.cos(x[:, 2])
            wy = x[:, 1] - l[2] * np.sin(x[:, 2])
        else:
            wx, wy = x[:, 0], x[:, 1]
        r = np.hypot(wx, wy)
        r_in, r_out = self.reach()
        dist = np.maximum(r - r_out, r_in - r)
        bad = dist > -margin
        if bad.any():
            i = int(np.argmax(dist))
            what = "wrist point" if len(self.task) == 3 else "tool point"
            raise UnreachableError(
                f"pose {np.array2string(x[i], precision=4)} (sample {i}) is outside the workspace: its {what} lies at "
                f"r = {r[i]:.4f} m from the base, the arm reaches {r_in:.4f} m < r < {r_out:.4f} m "
                f"({max(dist[i], 0.0):.4f} m outside); move the goal inward",
                distance=max(float(dist[i]), 0.0),
            )
        c2 = np.minimum(np.maximum((r**2 - l[0] ** 2 - l[1] ** 2) / (2 * l[0] * l[1]), -1.0), 1.0)  # rounding only
        q2 = self.elbow * np.arccos(c2)
        q1 = np.arctan2(wy, wx) - np.arctan2(l[1] * np.sin(q2), l[0] + l[1] * np.cos(q2))
        q1 = (q1 + np.pi) % (2 * np.pi) - np.pi
        if len(self.task) == 3:
            return np.column_stack([q1, q2, x[:, 2] - q1 - q2])
        return np.column_stack([q1, q2])
