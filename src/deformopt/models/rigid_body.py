"""Rigid-body terms: the links' mass matrix and potential energy.

Two parametrisations exist:

``links``
    Per link: mass (kg), COM distance along the link (m) and inertia (kg m^2), about the COM
    (``inertia_about = "com"``, the default) or about the link's joint axis
    (``inertia_about = "joint"``, the form identified base parameters are published in, e.g. the
    DFKI double pendulum's).  With ``I_c = I_joint - m r^2`` (parallel axes) both are the same
    model: ``M = sum_i m_i Jv_i^T Jv_i + I_ci Jw_i^T Jw_i``, ``V = -sum_i m_i g . p_ci``.
    Identified joint-axis inertias need not be physically consistent per link (``I_c < 0`` is
    allowed): only the combinations entering ``M``, ``C`` and ``G`` are identifiable, and the
    description loader checks that ``M`` is positive definite over the joint range instead.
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
    """Links with mass, COM distance and inertia (all (dof,) arrays, SI units).

    Attributes
    ----------
    mass : (dof,) array, kg
    com : (dof,) array, m
        COM distance from the link's joint, along the link.
    inertia : (dof,) array, kg m^2
        About the COM or about the joint axis, as ``inertia_about`` says.
    inertia_about : {"com", "joint"}
    """

    mass: np.ndarray
    com: np.ndarray
    inertia: np.ndarray
    inertia_about: str = "com"
    type: ClassVar[str] = "links"
    fields: ClassVar[tuple] = ("mass", "com", "inertia")
    linear_names: ClassVar[tuple] = ()
    INERTIA_ABOUT: ClassVar[tuple] = ("com", "joint")

    @property
    def com_inertia(self) -> np.ndarray:
        """Inertia about each COM (kg m^2); negative for inconsistent identified base parameters."""
        if self.inertia_about == "joint":
            return self.inertia - self.mass * self.com**2  # parallel-axis theorem
        return self.inertia

    def mass_matrix(self, q, kin):
        th = kin.angles(q)
        inertia = self.com_inertia
        M = ca.SX.zeros(kin.dof, kin.dof)
        for i in range(kin.dof):
            base = kin.joint_position(q, i)
            pc = base + self.com[i] * ca.vertcat(ca.cos(th[i]), ca.sin(th[i]))
            jv = ca.jacobian(pc, q)
            jw = ca.jacobian(th[i], q)
            M = M + self.mass[i] * (jv.T @ jv) + inertia[i] * (jw.T @ jw)
        return M

    def potential(self, q, kin, gravity):
        th = kin.angles(q)
        V = 0
        for i in range(kin.dof):
            pc = kin.joint_position(q, i) + self.com[i] * ca.vertcat(ca.cos(th[i]), ca.sin(th[i]))
            V = V - self.mass[i] * (gravity[0] * pc[0] + gravity[1] * pc[1])
        return V

    def to_dict(self) -> dict:
        # The default "com" is left out, so descriptions (and library fingerprints) written before
        # inertia_about existed stay the same.
        extra = {"inertia_about": self.inertia_about} if self.inertia_about != "com" else {}
        return {"type": self.type, **{k: [float(v) for v in getattr(self, k)] for k in self.fields}, **extra}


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
