"""Rigid-body terms: the links' mass matrix and potential energy.

Two parametrisations exist:

``links``
    Per link: mass (kg), COM distance along the link (m) and inertia about the COM (kg m^2).
    ``M = sum_i m_i Jv_i^T Jv_i + I_i Jw_i^T Jw_i``, ``V = -sum_i m_i g . p_ci``.
``lumped_scara``
    The SCARA's lumped Table 2.1 parameters (N m s^2/rad):
    ``M11 = h11 + g11 cos q2 + h1 sin q2``, ``M12 = h12 + g12 cos q2 + g2 sin q2``,
    ``M22 = h22``; no potential (horizontal arm).

Coriolis and gravity terms are derived from ``M`` and ``V`` in :mod:`deformopt.models.robot`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import casadi as ca
import numpy as np

__all__ = ["LinkChain", "LumpedScara", "RIGID_BODIES"]


@dataclass(frozen=True, eq=False)
class LinkChain:
    """Links with mass, COM distance and COM inertia (all (dof,) arrays, SI units)."""

    mass: np.ndarray
    com: np.ndarray
    inertia: np.ndarray
    type: ClassVar[str] = "links"
    fields: ClassVar[tuple] = ("mass", "com", "inertia")
    linear_names: ClassVar[tuple] = ()

    def mass_matrix(self, q, kin):
        th = kin.angles(q)
        M = ca.SX.zeros(kin.dof, kin.dof)
        for i in range(kin.dof):
            base = kin.joint_position(q, i)
            pc = base + self.com[i] * ca.vertcat(ca.cos(th[i]), ca.sin(th[i]))
            jv = ca.jacobian(pc, q)
            jw = ca.jacobian(th[i], q)
            M = M + self.mass[i] * (jv.T @ jv) + self.inertia[i] * (jw.T @ jw)
        return M

    def potential(self, q, kin, gravity):
        th = kin.angles(q)
        V = 0
        for i in range(kin.dof):
            pc = kin.joint_position(q, i) + self.com[i] * ca.vertcat(ca.cos(th[i]), ca.sin(th[i]))
            V = V - self.mass[i] * (gravity[0] * pc[0] + gravity[1] * pc[1])
        return V

    def to_dict(self) -> dict:
        return {"type": self.type, **{k: [float(v) for v in getattr(self, k)] for k in self.fields}}


@dataclass(frozen=True, eq=False)
class LumpedScara:
    """The 2-link SCARA's lumped inertia parameters of the thesis's Table 2.1 (N m s^2/rad)."""

    h11: float
    g11: float
    h1: float
    h12: float
    g12: float
    g2: float
    h22: float
    type: ClassVar[str] = "lumped_scara"
    fields: ClassVar[tuple] = ("h11", "g11", "h1", "h12", "g12", "g2", "h22")

    def mass_matrix(self, q, kin):
        c2, s2 = ca.cos(q[1]), ca.sin(q[1])
        m11 = self.h11 + self.g11 * c2 + self.h1 * s2
        m12 = self.h12 + self.g12 * c2 + self.g2 * s2
        return ca.vertcat(ca.horzcat(m11, m12), ca.horzcat(m12, self.h22))

    def potential(self, q, kin, gravity):
        return 0

    def to_dict(self) -> dict:
        return {"type": self.type, **{k: float(getattr(self, k)) for k in self.fields}}


RIGID_BODIES = {cls.type: cls for cls in (LinkChain, LumpedScara)}
