"""The robot model: a frozen description plus named casadi functions built once.

A :class:`Robot` holds parameters only.  The first call that needs dynamics builds the symbolic
graphs once (``Robot.functions``, a :class:`RobotFunctions` of named ``casadi.Function`` objects)
and every numpy method reuses them, vectorised over batches: each method takes one sample
``(dof,)`` or a batch ``(N, dof)`` and returns the matching shape.

The model is ``tau = (M(q') qdd + C(q', qd) qd + G(q') + F(qd)) / gain`` with ``q' = q + offset``
(method.md §1): ``M`` from the rigid body, the armature and a payload; ``C`` from the Christoffel
symbols of ``M``; ``G = dV/dq``; ``F`` the friction effects; ``offset`` and ``gain`` the
``joint_offset`` and ``torque_gain`` effects when present.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import logging
import pathlib
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from .._validate import as_batch
from ..errors import InputError, SingularityError
from .effects import EFFECTS, Effect, effect_dict, make_effect, replace_params
from .kinematics import PlanarChain

__all__ = ["Robot", "RobotFunctions", "TorqueLimits", "Limits", "Gains", "DisturbanceDefaults"]

log = logging.getLogger(__name__)

# Common-subexpression elimination shrinks the Christoffel-symbol graphs by ~40 %.
_OPTS = {"cse": True}

#: Rounding slack (rad) of the IK's joint-limit test.
IK_LIMIT_SLACK = 1e-12
#: ``|sin q2|`` below which :meth:`Robot.inverse_velocity` calls a pose singular.
MIN_SIN_Q2 = 1e-6


@dataclass(frozen=True, eq=False)
class TorqueLimits:
    """Joint torque limits, possibly speed dependent.

    ``type = "box"``: ``-max <= tau <= max``.
    ``type = "speed_dependent"`` (amplifier current and voltage limits, per joint):
    ``max(-peak, -stall - slope qd) <= tau <= min(peak, stall - slope qd)``.
    """

    type: str
    max: np.ndarray | None = None
    peak: np.ndarray | None = None
    stall: np.ndarray | None = None
    slope: np.ndarray | None = None

    @staticmethod
    def upper(peak, stall, slope, qd, fmin=np.minimum):
        """The upper torque limit ``min(peak, stall - slope qd)`` of a speed-dependent limit: the
        one definition of the formula, for numpy arrays (``fmin=np.minimum``) and casadi
        expressions (``fmin=casadi.fmin``) alike.  The lower limit is ``-upper(.., -qd)``, and the
        magnitude allowed at every joint speed up to ``|qd| <= s`` is ``upper(.., s)``."""
        return fmin(peak, stall - slope * qd)

    def symbolic(self, qd):
        if self.type == "box":
            hi = ca.DM(self.max)
            return -hi + 0 * qd, hi + 0 * qd
        peak, stall, slope = ca.DM(self.peak), ca.DM(self.stall), ca.DM(self.slope)
        return -self.upper(peak, stall, slope, -qd, ca.fmin), self.upper(peak, stall, slope, qd, ca.fmin)

    def numeric(self, qd: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if self.type == "box":
            hi = np.broadcast_to(self.max, qd.shape).copy()
            return -hi, hi
        return -self.upper(self.peak, self.stall, self.slope, -qd), self.upper(self.peak, self.stall, self.slope, qd)

    @property
    def magnitude(self) -> np.ndarray:
        """The largest torque magnitude each joint can ever apply (N m)."""
        return np.asarray(self.max if self.type == "box" else self.peak, dtype=float)

    def to_dict(self) -> dict:
        keys = ("max",) if self.type == "box" else ("peak", "stall", "slope")
        return {"type": self.type, **{k: [float(v) for v in getattr(self, k)] for k in keys}}


@dataclass(frozen=True, eq=False)
class Limits:
    """Joint position (rad), speed (rad/s) and torque limits."""

    q_min: np.ndarray
    q_max: np.ndarray
    qd_max: np.ndarray
    torque: TorqueLimits

    def to_dict(self) -> dict:
        return {
            "q_min": [float(v) for v in self.q_min],
            "q_max": [float(v) for v in self.q_max],
            "qd_max": [float(v) for v in self.qd_max],
            "torque": self.torque.to_dict(),
        }


@dataclass(frozen=True, eq=False)
class Gains:
    """Default computed-torque PD gains and the range the re-tuning may use (per joint)."""

    kp: np.ndarray
    kv: np.ndarray
    kp_min: np.ndarray
    kp_max: np.ndarray

    def to_dict(self) -> dict:
        return {k: [float(v) for v in getattr(self, k)] for k in ("kp", "kv", "kp_min", "kp_max")}


@dataclass(frozen=True, eq=False)
class DisturbanceDefaults:
    """Default disturbance bounds until measured: ``linf`` (rad/s^2 per joint) and ``paper`` (d)."""

    linf: np.ndarray
    paper: float

    def to_dict(self) -> dict:
        return {"linf": [float(v) for v in self.linf], "paper": float(self.paper)}


@dataclass(frozen=True)
class RobotFunctions:
    """Named casadi functions of one robot model (built once, called many times).

    ``fk(q)->x``, ``ik(x)->q`` (symbolic, no reachability check), ``jacobian(q)->J``,
    ``jdot_qd(q, qd)->jdqd``, ``M(q)->M``, ``C(q, qd)->C`` (matrix), ``coriolis(q, qd)->cqd``,
    ``G(q)->g``, ``F(qd)->f``, ``tau(q, qd, qdd)->tau``, ``qdd(q, qd, tau)->qdd``,
    ``torque_limits(qd)->(lo, hi)``, ``task_to_joint(x, xd, xdd)->(q, qd, qdd)`` and
    ``tau_task(x, xd, xdd)->tau`` (inverse dynamics of a task-space state, for optimisers).
    """

    fk: ca.Function
    ik: ca.Function
    jacobian: ca.Function
    jdot_qd: ca.Function
    M: ca.Function
    C: ca.Function
    coriolis: ca.Function
    G: ca.Function
    F: ca.Function
    tau: ca.Function
    qdd: ca.Function
    torque_limits: ca.Function
    task_to_joint: ca.Function
    tau_task: ca.Function
    smooth: bool


def _christoffel_cqd(M, q, qd):
    """``C(q, qd)`` from the Christoffel symbols of ``M`` (so ``Mdot - 2C`` is skew-symmetric)."""
    n = q.shape[0]
    dM = [ca.jacobian(M[:, j], q) for j in range(n)]  # dM[j][i, k] = dM_ij / dq_k
    C = ca.SX.zeros(n, n)
    for i in range(n):
        for j in range(n):
            cij = 0
            for k in range(n):
                cij = cij + 0.5 * (dM[j][i, k] + dM[k][i, j] - dM[j][k, i]) * qd[k]
            C[i, j] = cij
    return C


def _to_np_batch(out, n: int, rows: int, cols: int | None = None) -> np.ndarray:
    """casadi's mapped output (rows, n * cols) -> numpy (n, rows) for vectors, (n, rows, cols) for matrices."""
    arr = np.asarray(out, dtype=float)
    if cols is None:
        return arr.reshape(rows, n).T
    return arr.reshape(rows, n, cols).transpose(1, 0, 2)


@dataclass(frozen=True, eq=False)
class Robot:
    """A robot model: kinematics, rigid body, effects, limits, default gains and disturbance.

    Build one with :func:`deformopt.load_robot`.  Instances are immutable; :meth:`with_effect`
    and :meth:`without_effect` return new models.

    Attributes
    ----------
    name : str
    dof : int
        Number of joints (= task-space dimension for every shipped robot).
    kinematics : PlanarChain
    rigid_body : LinkChain or LumpedScara
    effects : tuple of Effect
        In the order of the description.
    gravity : (2,) array, m/s^2
        Gravity in the plane of motion.
    limits : Limits
    gains : Gains
    disturbance : DisturbanceDefaults
    home : (dof,) array or None
        A task pose the robot rests at between motions (default start of ``deformopt retarget``).
    source : str
        The file the model was loaded from ("" if built in memory).
    """

    name: str
    dof: int
    description: str
    kinematics: PlanarChain
    rigid_body: object
    effects: tuple
    gravity: np.ndarray
    limits: Limits
    gains: Gains
    disturbance: DisturbanceDefaults
    home: np.ndarray | None = None
    source: str = field(default="", compare=False)

    # ---- effects -------------------------------------------------------------------------------
    @property
    def effect_names(self) -> tuple[str, ...]:
        return tuple(e.name for e in self.effects)

    @property
    def task_names(self) -> tuple[str, ...]:
        return tuple(self.kinematics.task)

    @property
    def task_dim(self) -> int:
        return len(self.kinematics.task)

    def effect(self, name: str) -> Effect:
        """The effect called ``name``; :class:`InputError` if the model does not include it."""
        for e in self.effects:
            if e.name == name:
                return e
        raise InputError(f"robot {self.name!r} has no effect {name!r}; it has {list(self.effect_names) or 'none'}")

    def has_effect(self, name: str) -> bool:
        return name in self.effect_names

    def with_effect(self, name: str, **params) -> "Robot":
        """A new model with effect ``name`` added (or its parameters changed if present).

        Parameters are keyed as in robot descriptions (e.g. ``coefficient=[0.5, 0.2]``,
        ``mass=1.0`` for ``payload``); a scalar is broadcast to every joint.
        """
        if name not in EFFECTS:
            raise InputError(f"unknown effect {name!r}; known effects: {', '.join(sorted(EFFECTS))}")
        if self.has_effect(name):
            new = replace_params(self.effect(name), self.dof, **params)
            effects = tuple(new if e.name == name else e for e in self.effects)
        else:
            effects = self.effects + (make_effect(name, self.dof, params),)
        return dataclasses.replace(self, effects=effects, source="")

    def without_effect(self, name: str) -> "Robot":
        """A new model without effect ``name`` (:class:`InputError` if it is absent)."""
        self.effect(name)
        return dataclasses.replace(self, effects=tuple(e for e in self.effects if e.name != name), source="")

    # ---- description ---------------------------------------------------------------------------
    def to_dict(self) -> dict:
        """The robot description as a TOML-ready dict (round-trips through :func:`load_robot`)."""
        return {
            "name": self.name,
            "description": self.description,
            "dof": self.dof,
            "gravity": [float(v) for v in self.gravity],
            "kinematics": {
                "type": "planar_serial",
                "link_lengths": [float(v) for v in self.kinematics.link_lengths],
                "task": list(self.kinematics.task),
                "task_units": list(self.kinematics.task_units),
                "elbow": "positive" if self.kinematics.elbow > 0 else "negative",
            },
            "rigid_body": self.rigid_body.to_dict(),
            "limits": self.limits.to_dict(),
            "control": self.gains.to_dict(),
            "disturbance": self.disturbance.to_dict(),
            "effects": {e.name: effect_dict(e) for e in self.effects},
            **({"home": [float(v) for v in self.home]} if self.home is not None else {}),
        }

    def fingerprint(self) -> str:
        """SHA-256 of everything that shapes the robot's motions.

        Libraries record it to detect a changed robot.  It covers the name, kinematics, rigid
        body, gravity, effects and limits; the default PD gains, disturbance defaults and home
        pose are left out because they change no optimal trajectory.
        """
        d = self.to_dict()
        for key in ("control", "disturbance", "home", "description"):
            d.pop(key, None)
        payload = json.dumps(d, sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(payload.encode()).hexdigest()

    def save(self, path) -> pathlib.Path:
        """Write the model as a robot description (TOML) that :func:`load_robot` reads back."""
        import tomli_w

        path = pathlib.Path(path)
        text = f"# robot description written by deformopt (model {self.name!r})\n" + tomli_w.dumps(self.to_dict())
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(text, encoding="utf-8")
        tmp.replace(path)
        return path

    # ---- symbolic graphs (built once per model) --------------------------------------------------
    @functools.cached_property
    def functions(self) -> RobotFunctions:
        """Named casadi functions with exact ``sign(qd)`` Coulomb friction."""
        return self._build(smooth=False)

    @functools.cached_property
    def smooth_functions(self) -> RobotFunctions:
        """The same functions with tanh-smoothed Coulomb friction, for gradient-based optimisers."""
        return self._build(smooth=True)

    def _parts(self, q, qd, *, smooth: bool, only: Effect | None = None, params: dict | None = None, rigid: bool = True):
        """M, C qd, G and F of the model (or of the single effect ``only``), symbolic in q, qd."""
        kin = self.kinematics
        g = self.gravity
        qt = q + ca.DM(self.effect("joint_offset").offset) if self.has_effect("joint_offset") else q
        s = ca.SX.sym("s", self.dof)  # differentiate w.r.t. a plain symbol, then substitute q'
        M = ca.SX.zeros(self.dof, self.dof)
        V = ca.SX(0)
        F = ca.SX.zeros(self.dof)
        effects = self.effects if only is None else (only,)
        if rigid and only is None:
            M = M + self.rigid_body.mass_matrix(s, kin)
            V = V + self.rigid_body.potential(s, kin, g)
        for e in effects:
            p = params if (only is not None and params is not None) else e.values()
            m = e.mass(p, s, kin)
            if m is not None:
                M = M + m
            v = e.potential(p, s, kin, g)
            if v is not None:
                V = V + v
            f = e.friction(p, qd, smooth)
            if f is not None:
                F = F + f
        cqd = _christoffel_cqd(M, s, qd) @ qd
        G = ca.gradient(V, s) if ca.depends_on(V, s) else ca.SX.zeros(self.dof)
        sub = lambda expr: ca.substitute(expr, s, qt)  # noqa: E731
        return sub(M), sub(cqd), sub(G), F, sub(_christoffel_cqd(M, s, qd))

    def _gain(self):
        return ca.DM(self.effect("torque_gain").gain) if self.has_effect("torque_gain") else ca.DM.ones(self.dof)

    def _build(self, smooth: bool) -> RobotFunctions:
        n = self.dof
        q, qd, qdd, tau = (ca.SX.sym(k, n) for k in ("q", "qd", "qdd", "tau"))
        x, xd, xdd = (ca.SX.sym(k, n) for k in ("x", "xd", "xdd"))
        kin = self.kinematics
        M, cqd, G, F, C = self._parts(q, qd, smooth=smooth)
        gain = self._gain()
        tau_expr = (M @ qdd + cqd + G + F) / gain
        qdd_expr = ca.solve(M, gain * tau - cqd - G - F)
        J = ca.jacobian(kin.forward(q), q)
        jdqd = ca.jacobian(J @ qd, q) @ qd
        lo, hi = self.limits.torque.symbolic(qd)
        fk = ca.Function("fk", [q], [kin.forward(q)], ["q"], ["x"], _OPTS)
        ik = ca.Function("ik", [x], [kin.inverse_symbolic(x)], ["x"], ["q"], _OPTS)
        jac = ca.Function("jacobian", [q], [J], ["q"], ["J"], _OPTS)
        jd = ca.Function("jdot_qd", [q, qd], [jdqd], ["q", "qd"], ["jdot_qd"], _OPTS)
        tau_f = ca.Function("tau", [q, qd, qdd], [tau_expr], ["q", "qd", "qdd"], ["tau"], _OPTS)
        # Task-space state -> joint state through the closed-form IK (for collocation in task space).
        qx = kin.inverse_symbolic(x)
        Jx = ca.substitute(J, q, qx)
        qdx = ca.solve(Jx, xd)
        qddx = ca.solve(Jx, xdd - ca.substitute(ca.substitute(jdqd, q, qx), qd, qdx))
        t2j = ca.Function("task_to_joint", [x, xd, xdd], [qx, qdx, qddx], ["x", "xd", "xdd"], ["q", "qd", "qdd"], _OPTS)
        tau_task = ca.Function("tau_task", [x, xd, xdd], [tau_f(qx, qdx, qddx)], ["x", "xd", "xdd"], ["tau"], _OPTS)
        return RobotFunctions(
            fk=fk,
            ik=ik,
            jacobian=jac,
            jdot_qd=jd,
            M=ca.Function("M", [q], [M], ["q"], ["M"], _OPTS),
            C=ca.Function("C", [q, qd], [C], ["q", "qd"], ["C"], _OPTS),
            coriolis=ca.Function("coriolis", [q, qd], [cqd], ["q", "qd"], ["cqd"], _OPTS),
            G=ca.Function("G", [q], [G], ["q"], ["g"], _OPTS),
            F=ca.Function("F", [qd], [F], ["qd"], ["f"], _OPTS),
            tau=tau_f,
            qdd=ca.Function("qdd", [q, qd, tau], [qdd_expr], ["q", "qd", "tau"], ["qdd"], _OPTS),
            torque_limits=ca.Function("torque_limits", [qd], [lo, hi], ["qd"], ["lo", "hi"], _OPTS),
            task_to_joint=t2j,
            tau_task=tau_task,
            smooth=smooth,
        )

    @functools.cached_property
    def _regressor_functions(self) -> dict:
        """Per effect: ``torque(q, qd, qdd)`` and, when linear, ``regressor(q, qd, qdd)``."""
        n = self.dof
        q, qd, qdd = (ca.SX.sym(k, n) for k in ("q", "qd", "qdd"))
        gain = self._gain()
        out = {}
        Mr, cr, Gr, Fr, _ = self._parts_rigid(q, qd)
        out["rigid_body"] = (ca.Function("tau_rigid_body", [q, qd, qdd], [(Mr @ qdd + cr + Gr) / gain]), None)
        for e in self.effects:
            if e.name in ("joint_offset", "torque_gain", "actuator_delay"):
                continue
            Me, ce, Ge, Fe, _ = self._parts(q, qd, smooth=False, only=e)
            tau_e = ca.Function(f"tau_{e.name}", [q, qd, qdd], [(Me @ qdd + ce + Ge + Fe) / gain])
            reg = None
            if e.linear_params:
                p, theta = e.symbolic(n)
                numeric = e.values()
                p = {k: (p[k] if k in e.linear_params else numeric[k]) for k in p}
                Ms, cs, Gs, Fs, _ = self._parts(q, qd, smooth=False, only=e, params=p)
                Y = ca.jacobian((Ms @ qdd + cs + Gs + Fs) / gain, theta)
                reg = ca.Function(f"Y_{e.name}", [q, qd, qdd], [Y], ["q", "qd", "qdd"], ["Y"])
            out[e.name] = (tau_e, reg)
        return out

    def _parts_rigid(self, q, qd):
        kin = self.kinematics
        s = ca.SX.sym("s", self.dof)
        M = self.rigid_body.mass_matrix(s, kin)
        V = self.rigid_body.potential(s, kin, self.gravity)
        V = ca.SX(V) if not isinstance(V, ca.SX) else V
        G = ca.gradient(V, s) if ca.depends_on(V, s) else ca.SX.zeros(self.dof)
        cqd = _christoffel_cqd(M, s, qd) @ qd
        qt = q + ca.DM(self.effect("joint_offset").offset) if self.has_effect("joint_offset") else q
        sub = lambda expr: ca.substitute(expr, s, qt)  # noqa: E731
        return sub(M), sub(cqd), sub(G), None, None

    # ---- numpy API -------------------------------------------------------------------------------
    def _eval(self, fun: ca.Function, args, out_rows, out_cols=None, names=None):
        names = names or [f"arg{i}" for i in range(len(args))]
        batches, single = [], None
        for nm, a in zip(names, args):
            b, s = as_batch(nm, a, self.dof)
            batches.append(b)
            single = s if single is None else (single and s)
        n = max(b.shape[0] for b in batches)
        for nm, b in zip(names, batches):
            if b.shape[0] not in (1, n):
                raise InputError(f"{nm} has {b.shape[0]} samples, the other arguments {n}")
        cols = [np.broadcast_to(b, (n, self.dof)).T for b in batches]
        res = fun(*cols)
        res = res if isinstance(res, (list, tuple)) else [res]
        outs = [_to_np_batch(r, n, out_rows, out_cols) for r in res]
        if single:
            outs = [o[0] for o in outs]
        return outs if len(outs) > 1 else outs[0]

    def forward_kinematics(self, q):
        """Task pose ``x`` (same shape as ``q``): ``(x, y[, phi])`` in m[, rad]."""
        qb, single = as_batch("q", q, self.dof)
        x = self.kinematics.forward_np(qb)
        return x[0] if single else x

    def inverse_kinematics(self, x, *, check_limits: bool = True):
        """Joint angles (rad) for task poses ``x`` on the configured elbow branch.

        Parameters
        ----------
        x : (dof,) or (N, dof) array
            Task poses.
        check_limits : bool
            Also require the joint position limits (:class:`UnreachableError` names the joint).

        Raises
        ------
        UnreachableError
            Outside the workspace (``distance`` in m) or outside the joint limits.
        """
        from ..errors import UnreachableError

        xb, single = as_batch("x", x, self.dof)
        q = self.kinematics.inverse(xb)
        if check_limits:
            lo, hi = self.limits.q_min, self.limits.q_max
            bad = (q < lo - IK_LIMIT_SLACK) | (q > hi + IK_LIMIT_SLACK)
            if bad.any():
                i, j = np.argwhere(bad)[0]
                raise UnreachableError(
                    f"pose {np.array2string(xb[i], precision=4)} needs q{j + 1} = {q[i, j]:.4f} rad on the "
                    f"{'q2 > 0' if self.kinematics.elbow > 0 else 'q2 < 0'} elbow branch, outside the joint limit "
                    f"[{lo[j]:.3f}, {hi[j]:.3f}] rad; choose another pose",
                    distance=0.0,
                )
        return q[0] if single else q

    def jacobian(self, q):
        """Task Jacobian ``J = dx/dq``: ``(dof, dof)`` or ``(N, dof, dof)``.

        Evaluated in closed form with numpy (the same expression as ``functions.jacobian``,
        without casadi's per-call overhead, since the online check calls it).
        """
        qb, single = as_batch("q", q, self.dof)
        J = self.kinematics.jacobian_np(qb)
        return J[0] if single else J

    def jdot_qd(self, q, qd):
        """``Jdot(q, qd) @ qd`` (task units / s^2), closed form."""
        qb, s1 = as_batch("q", q, self.dof)
        qdb, s2 = as_batch("qd", qd, self.dof)
        if qb.shape[0] != qdb.shape[0] and 1 not in (qb.shape[0], qdb.shape[0]):
            raise InputError(f"q has {qb.shape[0]} samples, qd {qdb.shape[0]}")
        out = self.kinematics.jdot_qd_np(*np.broadcast_arrays(qb, qdb))
        return out[0] if s1 and s2 else out

    def inverse_velocity(self, q, xd, *, min_sin_q2: float = MIN_SIN_Q2):
        """Joint velocity ``qd = J^-1 xd`` (rad/s).

        Raises
        ------
        SingularityError
            Where ``|sin q2| < min_sin_q2``: the arm is stretched or folded (det J = l1 l2 sin q2).
        """
        qb, s1 = as_batch("q", q, self.dof)
        xdb, s2 = as_batch("xd", xd, self.dof)
        n = max(qb.shape[0], xdb.shape[0])
        s = np.abs(np.sin(qb[:, 1]))
        if (s < min_sin_q2).any():
            i = int(np.argmin(s))
            raise SingularityError(f"configuration {i} (q2 = {qb[i, 1]:.3g} rad) is singular; move away from q2 = 0 or pi")
        J = np.broadcast_to(self.kinematics.jacobian_np(qb), (n, self.dof, self.dof))
        qd = np.linalg.solve(J, np.broadcast_to(xdb, (n, self.dof))[..., None])[..., 0]
        return qd[0] if s1 and s2 else qd

    def inverse_acceleration(self, q, qd, xdd):
        """Joint acceleration ``qdd = J^-1 (xdd - Jdot qd)`` (rad/s^2)."""
        rhs = np.asarray(xdd, dtype=float) - self.jdot_qd(q, qd)
        return self.inverse_velocity(q, rhs)

    def task_to_joint(self, x, xd, xdd, *, check_limits: bool = True):
        """``(q, qd, qdd)`` of task-space samples (IK, inverse velocity and acceleration).

        ``check_limits=False`` skips the joint-limit check of the IK (for trajectories whose
        limits were already verified with a tolerance, e.g. accepted retargets).
        """
        q = self.inverse_kinematics(x, check_limits=check_limits)
        qd = self.inverse_velocity(q, xd)
        return q, qd, self.inverse_acceleration(q, qd, xdd)

    def joint_to_task(self, q, qd, qdd):
        """``(x, xd, xdd)`` of joint-space samples."""
        x = self.forward_kinematics(q)
        J = self.jacobian(q)
        xd = np.einsum("...ij,...j->...i", J, np.asarray(qd, float))
        xdd = np.einsum("...ij,...j->...i", J, np.asarray(qdd, float)) + self.jdot_qd(q, qd)
        return x, xd, xdd

    def mass_matrix(self, q):
        """``M(q)`` (kg m^2): ``(dof, dof)`` or ``(N, dof, dof)``."""
        return self._eval(self.functions.M, [q], self.dof, self.dof, names=["q"])

    def coriolis_matrix(self, q, qd):
        """``C(q, qd)`` from the Christoffel symbols (``Mdot - 2C`` skew-symmetric)."""
        return self._eval(self.functions.C, [q, qd], self.dof, self.dof, names=["q", "qd"])

    def coriolis(self, q, qd):
        """``C(q, qd) @ qd`` (N m)."""
        return self._eval(self.functions.coriolis, [q, qd], self.dof, names=["q", "qd"])

    def gravity_torque(self, q):
        """``G(q)`` (N m)."""
        return self._eval(self.functions.G, [q], self.dof, names=["q"])

    def friction(self, qd):
        """``F(qd)`` (N m), exact ``sign`` for Coulomb friction."""
        return self._eval(self.functions.F, [qd], self.dof, names=["qd"])

    def inverse_dynamics(self, q, qd, qdd):
        """Joint torque ``tau(q, qd, qdd)`` (N m) the drives must be commanded."""
        return self._eval(self.functions.tau, [q, qd, qdd], self.dof, names=["q", "qd", "qdd"])

    def forward_dynamics(self, q, qd, tau):
        """Joint acceleration ``qdd(q, qd, tau)`` (rad/s^2) under commanded torque ``tau``."""
        return self._eval(self.functions.qdd, [q, qd, tau], self.dof, names=["q", "qd", "tau"])

    def torque_limits(self, qd):
        """``(lo, hi)`` torque limits (N m) at joint speed ``qd``, each shaped like ``qd``."""
        qdb, single = as_batch("qd", qd, self.dof)
        lo, hi = self.limits.torque.numeric(qdb)
        return (lo[0], hi[0]) if single else (lo, hi)

    def effect_torque(self, name: str, q, qd, qdd):
        """The torque of one effect alone (``"rigid_body"`` for the links), commanded-torque units."""
        fns = self._regressor_functions
        if name not in fns:
            raise InputError(f"robot {self.name!r} has no algebraic effect {name!r}; it has {list(fns)}")
        return self._eval(fns[name][0], [q, qd, qdd], self.dof, names=["q", "qd", "qdd"])

    def regressor(self, name: str, q, qd, qdd):
        """Regressor ``Y`` of a linear effect: ``effect_torque = Y @ theta``.

        Returns ``(dof, p)`` or ``(N, dof, p)`` with ``theta = robot.effect(name).linear_values()``
        (names: ``robot.effect(name).theta_names()``).  Nonlinear parameters (Stribeck velocity,
        payload offset) are held at their current values.
        """
        fns = self._regressor_functions
        if name not in fns or fns[name][1] is None:
            linear = [k for k, v in fns.items() if v[1] is not None]
            raise InputError(f"effect {name!r} has no regressor on robot {self.name!r}; linear effects here: {linear}")
        reg = fns[name][1]
        return self._eval(reg, [q, qd, qdd], self.dof, reg.size2_out(0), names=["q", "qd", "qdd"])

    def energy(self, q, qd):
        """Kinetic plus potential energy (J) of the rigid body, armature and payload."""
        qb, single = as_batch("q", q, self.dof)
        qdb, _ = as_batch("qd", qd, self.dof)
        fn = self._energy_function
        e = np.asarray(fn(qb.T, qdb.T), dtype=float).ravel()
        return float(e[0]) if single else e

    def inertia_terms(self, q):
        """Mass matrix ``M(q')`` and potential energy ``V(q')`` of the rigid body, armature and
        payload as casadi expressions of the measured angles ``q`` (``q' = q + offset``).

        Cheaper than :attr:`functions` (no Christoffel symbols): the description loader checks
        ``M`` with it and :meth:`energy` is built from it.
        """
        kin = self.kinematics
        s = ca.SX.sym("s", self.dof)  # the terms differentiate w.r.t. a plain symbol; q' goes in after
        M = self.rigid_body.mass_matrix(s, kin)
        V = self.rigid_body.potential(s, kin, self.gravity)
        for e in self.effects:
            m = e.mass(e.values(), s, kin)
            M = M + m if m is not None else M
            v = e.potential(e.values(), s, kin, self.gravity)
            V = V + v if v is not None else V
        qt = q + ca.DM(self.effect("joint_offset").offset) if self.has_effect("joint_offset") else q
        return ca.substitute(M, s, qt), ca.substitute(ca.SX(V), s, qt)

    @functools.cached_property
    def _energy_function(self) -> ca.Function:
        q, qd = ca.SX.sym("q", self.dof), ca.SX.sym("qd", self.dof)
        M, V = self.inertia_terms(q)
        return ca.Function("energy", [q, qd], [0.5 * ca.dot(qd, M @ qd) + V], ["q", "qd"], ["E"])

    def link_points(self, q) -> np.ndarray:
        """Base, joint and tool positions (m): ``(dof + 1, 2)`` or ``(N, dof + 1, 2)`` (for drawing)."""
        qb, single = as_batch("q", q, self.dof)
        th = np.cumsum(qb, axis=1)
        steps = self.kinematics.link_lengths * np.stack([np.cos(th), np.sin(th)], axis=-1).transpose(2, 0, 1)
        pts = np.concatenate([np.zeros((qb.shape[0], 1, 2)), np.cumsum(steps.transpose(1, 2, 0), axis=1)], axis=1)
        return pts[0] if single else pts

    def summary(self) -> str:
        """A human-readable description (what ``deformopt info`` prints)."""
        lines = [f"{self.name}: {self.description}", f"  dof: {self.dof}, task space: ({', '.join(self.task_names)})"]
        lines.append(f"  links: {self.kinematics.link_lengths.tolist()} m, elbow branch q2 {'> 0' if self.kinematics.elbow > 0 else '< 0'}")
        rb = self.rigid_body.to_dict()
        lines.append("  rigid body (" + rb.pop("type") + "): " + ", ".join(f"{k}={v}" for k, v in rb.items()))
        lines.append(f"  gravity: {self.gravity.tolist()} m/s^2")
        lines.append("  effects:" + ("" if self.effects else " none"))
        for e in self.effects:
            params = ", ".join(f"{k}={v}" for k, v in effect_dict(e).items())
            lines.append(f"    {e.name}: {params}")
        lim = self.limits
        lines.append(f"  joint limits: q in [{lim.q_min.tolist()}, {lim.q_max.tolist()}] rad, |qd| <= {lim.qd_max.tolist()} rad/s")
        t = lim.torque
        if t.type == "box":
            lines.append(f"  torque limits: |tau| <= {t.max.tolist()} N m")
        else:
            lines.append(
                f"  torque limits (speed dependent): max(-{t.peak.tolist()}, -{t.stall.tolist()} - {t.slope.tolist()} qd) <= tau <= "
                f"min({t.peak.tolist()}, {t.stall.tolist()} - {t.slope.tolist()} qd) N m"
            )
        lines.append(f"  PD gains: kp = {self.gains.kp.tolist()}, kv = {self.gains.kv.tolist()} (re-tuning range kp in [{self.gains.kp_min.tolist()}, {self.gains.kp_max.tolist()}])")
        lines.append(f"  disturbance defaults: linf = {self.disturbance.linf.tolist()} rad/s^2, paper d = {self.disturbance.paper}")
        if self.source:
            lines.append(f"  source: {self.source}")
        return "\n".join(lines)

