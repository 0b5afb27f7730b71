"""The rigid body's inertial parameters as a regressor: the ``inertial_parameters`` candidate.

A model from CAD (or from another build) is often wrong in its masses and inertias; a friction
or gain patch then only hides it.  For a planar serial chain the rigid-body torque is linear in
three parameters per link ``i`` (SI units):

* ``m_i`` (kg), the mass;
* ``h_i = m_i c_i`` (kg m), the first moment along the link (``c_i`` the COM distance);
* ``J_i = I_i + m_i c_i^2`` (kg m^2), the inertia about the joint axis.

With ``o_i`` the joint's position and ``theta_i`` the link's absolute angle, a point ``(x, 0)``
of the link moves with ``o_i' + theta_i' R'(theta_i) (x, 0)``, so the link's kinetic energy is
``T_i = m_i |o_i'|^2 / 2 + theta_i' h_i o_i' . R'(theta_i) e_x + J_i theta_i'^2 / 2`` and its
potential ``V_i = -g . (m_i o_i + h_i R(theta_i) e_x)``; the torque follows from Lagrange's
equations, ``tau = d/dt (dT/dqd) - dT/dq + dV/dq``.  Its Jacobian in the ``3 n`` parameters is
the regressor (with the model's joint offset and torque gain applied, as for every effect).

Not every parameter is identifiable (e.g. the first link's mass never moves a torque; ``m_2``
and ``J_1`` enter only in combinations): the diagnosis fits the *base parameters*, the columns
that a pivoted QR decomposition of the weighted regressor finds independent, and holds the others
at their nominal values (their effect is carried by the independent ones).  The candidate reports
the *changes* ``mass_change``, ``first_moment_change``, ``inertia_change`` (per link; zero for
the dependent columns) — a description of the rigid body in these terms works for any nominal
parametrisation (links or lumped).
"""

from __future__ import annotations

import functools

import casadi as ca
import numpy as np
from scipy.linalg import qr

from ..errors import InputError
from ..models.description import robot_from_dict
from ..models.robot import Robot

__all__ = ["INERTIAL", "PARAMETER_NAMES", "base_columns", "inertial_regressor", "with_inertial"]

INERTIAL = "inertial_parameters"
"""The candidate's name (not an effect of the model vocabulary: it changes the rigid body)."""

PARAMETER_NAMES = ("mass_change", "first_moment_change", "inertia_change")
"""Keys of the candidate's parameters, each a (dof,) array: kg, kg m, kg m^2 (about the joint)."""


@functools.lru_cache(maxsize=8)
def _regressor_function(kin, gravity: tuple, dof: int) -> ca.Function:
    q, qd, qdd = (ca.SX.sym(k, dof) for k in ("q", "qd", "qdd"))
    m, h, J = (ca.SX.sym(k, dof) for k in ("m", "h", "J"))
    th = kin.angles(q)
    g = ca.DM(list(gravity))
    T = 0
    V = 0
    for i in range(dof):
        o = kin.joint_position(q, i)
        od = ca.jacobian(o, q) @ qd
        w = ca.jacobian(th[i], q) @ qd
        dR = ca.vertcat(-ca.sin(th[i]), ca.cos(th[i]))  # R'(theta) e_x
        T = T + 0.5 * m[i] * ca.dot(od, od) + w * h[i] * ca.dot(od, dR) + 0.5 * J[i] * w * w
        V = V - ca.dot(g, m[i] * o + h[i] * ca.vertcat(ca.cos(th[i]), ca.sin(th[i])))
    p = ca.gradient(T, qd)  # M qd
    tau = ca.jacobian(p, q) @ qd + ca.jacobian(p, qd) @ qdd - ca.gradient(T, q) + ca.gradient(V, q)
    theta = ca.vertcat(m, h, J)
    return ca.Function("Y_inertial", [q, qd, qdd], [ca.jacobian(tau, theta)], ["q", "qd", "qdd"], ["Y"])


def inertial_regressor(robot: Robot, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray) -> np.ndarray:
    """``Y`` (N, dof, 3 dof): rigid-body torque per unit change of ``(m, h, J)`` (module docstring).

    Columns are ordered ``m_1..m_n, h_1..h_n, J_1..J_n``.  The joint offset and torque gain of
    ``robot`` are applied.
    """
    n = robot.dof
    fn = _regressor_function(robot.kinematics, tuple(float(v) for v in robot.gravity), n)
    qt = np.asarray(q, float)
    if robot.has_effect("joint_offset"):
        qt = qt + np.asarray(robot.effect("joint_offset").offset, float)
    N = qt.shape[0]
    # The mapped function concatenates the (n, 3n) blocks of the samples horizontally.
    Y = np.asarray(fn.map(N)(qt.T, np.asarray(qd, float).T, np.asarray(qdd, float).T)).reshape(n, N, 3 * n).transpose(1, 0, 2)
    gain = np.asarray(robot.effect("torque_gain").gain, float) if robot.has_effect("torque_gain") else np.ones(n)
    return Y / gain[None, :, None]


def base_columns(A: np.ndarray, tol: float = 1e-6) -> np.ndarray:
    """Indices of a maximal set of independent columns of ``A`` (pivoted QR, relative tolerance)."""
    scale = np.linalg.norm(A, axis=0)
    ok = scale > 1e-10 * max(float(scale.max()), 1e-300)
    idx = np.flatnonzero(ok)
    if idx.size == 0:
        return idx
    _, R, piv = qr(A[:, idx] / scale[idx], mode="economic", pivoting=True)
    d = np.abs(np.diag(R))
    rank = int(np.sum(d > tol * d[0]))
    return np.sort(idx[piv[:rank]])


def with_inertial(robot: Robot, changes: dict) -> Robot:
    """``robot`` with its links' inertial parameters changed by ``changes`` (:data:`PARAMETER_NAMES`).

    The result is written with ``inertia_about = "joint"`` (``J = I + m c^2``), the form base
    parameters are published in; ``com = h / m``.

    Raises
    ------
    InputError
        The rigid body is not a ``links`` chain, or a refitted mass is not positive (the log does
        not identify it: fix the description or excite the link).
    """
    rb = robot.rigid_body
    if rb.type != "links":
        raise InputError(f"inertial_parameters can be fitted into a 'links' rigid body; robot {robot.name!r} has {rb.type!r}")
    dm, dh, dJ = (np.asarray(changes[k], float) for k in PARAMETER_NAMES)
    m0, c0 = np.asarray(rb.mass, float), np.asarray(rb.com, float)
    J0 = np.asarray(rb.inertia, float) + (0.0 if rb.inertia_about == "joint" else m0 * c0**2)
    m, h, J = m0 + dm, m0 * c0 + dh, J0 + dJ
    if np.any(m <= 0):
        raise InputError(f"refitted link masses {m.tolist()} kg are not all positive: the log does not identify them; excite the links or fix the description")
    raw = robot.to_dict()
    raw["rigid_body"] = {"type": "links", "mass": m.tolist(), "com": (h / m).tolist(), "inertia": J.tolist(), "inertia_about": "joint"}
    return robot_from_dict(raw, source="<fitted inertial parameters>")
