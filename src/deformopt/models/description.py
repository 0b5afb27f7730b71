"""Reading and validating robot descriptions (TOML).

A description holds every number of a robot (method.md §2): kinematics, rigid body, limits,
default PD gains, default disturbance bounds and the list of effects.  :func:`load_robot`
accepts a shipped robot's name (``"planar3dof"``, ``"scara"``, ``"double_pendulum"``) or a path
to any description.  Every problem is reported as :class:`~deformopt.errors.RobotDescriptionError`
naming the file and the field, e.g. ``scara.toml: rigid_body.h11: missing``; an unknown key also
gets the closest valid one, e.g. ``scara.toml: control.kp_mx: unknown key; did you mean 'kp_max'?``.
"""

from __future__ import annotations

import pathlib
import sys

import casadi as ca
import numpy as np

from ..errors import RobotDescriptionError
from ._keys import reject_unknown_keys
from .effects import EFFECTS, make_effect
from .kinematics import PlanarChain
from .rigid_body import LinkChain, LumpedScara
from .robot import DisturbanceDefaults, Gains, Limits, Robot, TorqueLimits

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

__all__ = ["load_robot", "robot_from_dict", "shipped_robots", "robots_dir", "data_dir"]


def data_dir(kind: str) -> pathlib.Path:
    """The folder of shipped data (``"robots"`` or ``"precomputed"``).

    Looked up, in order: ``$DEFORMOPT_DATA/<kind>``, ``deformopt/_data/<kind>`` inside the
    installed package (wheels), the repository's top-level ``<kind>/`` (editable installs).
    """
    import os

    env = os.environ.get("DEFORMOPT_DATA")
    candidates = [pathlib.Path(env) / kind] if env else []
    here = pathlib.Path(__file__).resolve()
    candidates += [here.parents[1] / "_data" / kind, here.parents[3] / kind]
    for c in candidates:
        if c.is_dir():
            return c
    raise RobotDescriptionError(f"cannot find the shipped {kind!r} folder (looked in {[str(c) for c in candidates]}); set DEFORMOPT_DATA")


def robots_dir() -> pathlib.Path:
    return data_dir("robots")


def shipped_robots() -> list[str]:
    """Names of the robots shipped in ``robots/``."""
    return sorted(p.stem for p in robots_dir().glob("*.toml"))


def load_robot(name_or_path) -> Robot:
    """Load a robot model by shipped name or from a TOML file.

    Parameters
    ----------
    name_or_path : str or path-like
        A shipped robot's name (``"planar3dof"``, ``"scara"``, ``"double_pendulum"``; see
        :func:`shipped_robots`) or a path to a robot description.

    Raises
    ------
    RobotDescriptionError
        Unknown name, unreadable file, or an invalid field (the message names file and field).
    """
    if isinstance(name_or_path, Robot):
        return name_or_path
    text = str(name_or_path)
    path = pathlib.Path(text)
    if not (path.suffix == ".toml" or path.exists()):
        path = robots_dir() / f"{text}.toml"
        if not path.exists():
            raise RobotDescriptionError(f"unknown robot {text!r}; shipped robots: {', '.join(shipped_robots())}, or give a path to a .toml file")
    try:
        raw = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise RobotDescriptionError(f"{path}: no such file") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise RobotDescriptionError(f"{path}: not valid TOML ({exc})") from None
    return robot_from_dict(raw, source=str(path))


class _Reader:
    """Field access with errors that name the file and the dotted field."""

    def __init__(self, where: str):
        self.where = where

    def err(self, field: str, msg: str):
        return RobotDescriptionError(f"{self.where}: {field}: {msg}")

    def table(self, d: dict, key: str, field: str) -> dict:
        if key not in d:
            raise self.err(field, "missing table")
        if not isinstance(d[key], dict):
            raise self.err(field, "must be a table")
        return d[key]

    def get(self, d: dict, key: str, field: str, default=...):
        if key not in d:
            if default is ...:
                raise self.err(field, "missing")
            return default
        return d[key]

    def number(self, d, key, field, *, positive=False, nonnegative=False, default=...) -> float:
        v = self.get(d, key, field, default)
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise self.err(field, f"must be a number, got {v!r}")
        v = float(v)
        if not np.isfinite(v):
            raise self.err(field, f"must be finite, got {v}")
        if positive and v <= 0:
            raise self.err(field, f"must be > 0, got {v}")
        if nonnegative and v < 0:
            raise self.err(field, f"must be >= 0, got {v}")
        return v

    def vector(self, d, key, field, n, *, positive=False, nonnegative=False, default=...) -> np.ndarray:
        v = self.get(d, key, field, default)
        if not isinstance(v, (list, tuple)) or any(isinstance(e, bool) or not isinstance(e, (int, float)) for e in v):
            raise self.err(field, f"must be a list of {n} numbers, got {v!r}")
        if len(v) != n:
            raise self.err(field, f"must have {n} values (one per joint), got {len(v)}")
        arr = np.asarray(v, dtype=float)
        if not np.all(np.isfinite(arr)):
            raise self.err(field, f"must be finite, got {v!r}")
        if positive and np.any(arr <= 0):
            raise self.err(field, f"must be > 0, got {v!r}")
        if nonnegative and np.any(arr < 0):
            raise self.err(field, f"must be >= 0, got {v!r}")
        arr.setflags(write=False)
        return arr


#: Keys of each table of a description (``rigid_body`` and ``limits.torque`` depend on their type).
_TOP_KEYS = ("name", "description", "dof", "gravity", "home", "kinematics", "rigid_body", "limits", "control", "disturbance", "effects")
_KINEMATICS_KEYS = ("type", "link_lengths", "task", "task_units", "elbow")
_RIGID_BODY_KEYS = {"links": ("type", "mass", "com", "inertia", "inertia_about"), "lumped_scara": ("type",) + LumpedScara.fields}
_LIMITS_KEYS = ("q_min", "q_max", "qd_max", "torque")
_TORQUE_KEYS = {"box": ("type", "max"), "speed_dependent": ("type", "peak", "stall", "slope")}
_CONTROL_KEYS = ("kp", "kv", "kp_min", "kp_max")
_DISTURBANCE_KEYS = ("linf", "paper")

#: Samples per joint of the grid over which ``M`` must be positive definite (joints 2.. only:
#: a planar chain's ``M`` does not depend on ``q1``).
_PD_GRID = {2: 721, 3: 61}
#: Fingerprints of the models whose ``M`` passed (the check costs tens of ms; the fingerprint
#: covers every number it depends on, so loading the same description again skips it).
_PD_PASSED: set[str] = set()


def robot_from_dict(raw: dict, *, source: str = "<dict>") -> Robot:
    """Build and validate a :class:`Robot` from a parsed description.

    Every table is checked for unknown keys (an error suggesting the closest valid key), every
    value for its type, length, sign and finiteness, and the complete mass matrix (rigid body
    plus effects) for positive definiteness over the joint range.
    """
    where = pathlib.Path(source).name if source not in ("", "<dict>") else source
    r = _Reader(where)
    reject_unknown_keys(raw, _TOP_KEYS, f"{where}:", "top-level key")
    name = r.get(raw, "name", "name")
    if not isinstance(name, str) or not name:
        raise r.err("name", f"must be a non-empty string, got {name!r}")
    dof = r.get(raw, "dof", "dof")
    if isinstance(dof, bool) or not isinstance(dof, int) or dof not in (2, 3):
        raise r.err("dof", f"must be 2 or 3 (planar serial chains), got {dof!r}")
    gravity = r.vector(raw, "gravity", "gravity", 2)

    kin_t = r.table(raw, "kinematics", "kinematics")
    reject_unknown_keys(kin_t, _KINEMATICS_KEYS, f"{where}: kinematics")
    if r.get(kin_t, "type", "kinematics.type") != "planar_serial":
        raise r.err("kinematics.type", f"only 'planar_serial' is supported, got {kin_t.get('type')!r}")
    lengths = r.vector(kin_t, "link_lengths", "kinematics.link_lengths", dof, positive=True)
    task = tuple(r.get(kin_t, "task", "kinematics.task"))
    want = ("x", "y", "phi")[:dof]
    if task != want:
        raise r.err("kinematics.task", f"must be {list(want)} for a {dof}-joint planar arm, got {list(task)}")
    units = tuple(r.get(kin_t, "task_units", "kinematics.task_units", default=list(("m", "m", "rad")[:dof])))
    if len(units) != dof:
        raise r.err("kinematics.task_units", f"must have {dof} entries, got {len(units)}")
    elbow_s = r.get(kin_t, "elbow", "kinematics.elbow")
    if elbow_s not in ("positive", "negative"):
        raise r.err("kinematics.elbow", f"must be 'positive' (q2 > 0) or 'negative' (q2 < 0), got {elbow_s!r}")
    kin = PlanarChain(lengths, task, units, 1 if elbow_s == "positive" else -1)

    rb_t = r.table(raw, "rigid_body", "rigid_body")
    rb_type = r.get(rb_t, "type", "rigid_body.type")
    if rb_type not in _RIGID_BODY_KEYS:
        raise r.err("rigid_body.type", f"must be 'links' or 'lumped_scara', got {rb_type!r}")
    reject_unknown_keys(rb_t, _RIGID_BODY_KEYS[rb_type], f"{where}: rigid_body")
    if rb_type == "links":
        about = r.get(rb_t, "inertia_about", "rigid_body.inertia_about", default="com")
        if about not in LinkChain.INERTIA_ABOUT:
            raise r.err("rigid_body.inertia_about", f"must be 'com' (inertia about each link's COM) or 'joint' (about its joint axis), got {about!r}")
        rigid = LinkChain(
            mass=r.vector(rb_t, "mass", "rigid_body.mass", dof, positive=True),
            com=r.vector(rb_t, "com", "rigid_body.com", dof, nonnegative=True),
            # A joint-axis inertia may be below m r^2 for identified base parameters; the
            # positive-definiteness check of M below is what guards such a description.
            inertia=r.vector(rb_t, "inertia", "rigid_body.inertia", dof, nonnegative=about == "com", positive=about == "joint"),
            inertia_about=about,
        )
    else:
        if dof != 2:
            raise r.err("rigid_body.type", "'lumped_scara' needs dof = 2")
        vals = {k: r.number(rb_t, k, f"rigid_body.{k}") for k in LumpedScara.fields}
        for k in ("h11", "h22"):
            if vals[k] <= 0:
                raise r.err(f"rigid_body.{k}", f"must be > 0 (a diagonal inertia), got {vals[k]}")
        rigid = LumpedScara(**vals)

    lim_t = r.table(raw, "limits", "limits")
    reject_unknown_keys(lim_t, _LIMITS_KEYS, f"{where}: limits")
    q_min = r.vector(lim_t, "q_min", "limits.q_min", dof)
    q_max = r.vector(lim_t, "q_max", "limits.q_max", dof)
    if np.any(q_min >= q_max):
        raise r.err("limits.q_min", f"must be below limits.q_max, got {q_min.tolist()} vs {q_max.tolist()}")
    qd_max = r.vector(lim_t, "qd_max", "limits.qd_max", dof, positive=True)
    tq_t = r.table(lim_t, "torque", "limits.torque")
    tq_type = r.get(tq_t, "type", "limits.torque.type")
    if tq_type not in _TORQUE_KEYS:
        raise r.err("limits.torque.type", f"must be 'box' or 'speed_dependent', got {tq_type!r}")
    reject_unknown_keys(tq_t, _TORQUE_KEYS[tq_type], f"{where}: limits.torque")
    if tq_type == "box":
        torque = TorqueLimits("box", max=r.vector(tq_t, "max", "limits.torque.max", dof, positive=True))
    else:
        torque = TorqueLimits(
            "speed_dependent",
            peak=r.vector(tq_t, "peak", "limits.torque.peak", dof, positive=True),
            stall=r.vector(tq_t, "stall", "limits.torque.stall", dof, positive=True),
            slope=r.vector(tq_t, "slope", "limits.torque.slope", dof, nonnegative=True),
        )
    limits = Limits(q_min, q_max, qd_max, torque)

    c_t = r.table(raw, "control", "control")
    reject_unknown_keys(c_t, _CONTROL_KEYS, f"{where}: control")
    kp = r.vector(c_t, "kp", "control.kp", dof, positive=True)
    kv = r.vector(c_t, "kv", "control.kv", dof, positive=True)
    kp_min = r.vector(c_t, "kp_min", "control.kp_min", dof, positive=True, default=list(kp / 10))
    kp_max = r.vector(c_t, "kp_max", "control.kp_max", dof, positive=True, default=list(kp * 10))
    if np.any(kp_min > kp_max):
        raise r.err("control.kp_min", "must be <= control.kp_max")
    gains = Gains(kp, kv, kp_min, kp_max)

    d_t = r.table(raw, "disturbance", "disturbance")
    reject_unknown_keys(d_t, _DISTURBANCE_KEYS, f"{where}: disturbance")
    disturbance = DisturbanceDefaults(
        linf=r.vector(d_t, "linf", "disturbance.linf", dof, nonnegative=True),
        paper=r.number(d_t, "paper", "disturbance.paper", nonnegative=True),
    )

    eff_t = raw.get("effects", {})
    if not isinstance(eff_t, dict):
        raise r.err("effects", "must be a table of effect tables")
    reject_unknown_keys(eff_t, EFFECTS, f"{where}: effects", "effect")
    effects = []
    for ename, params in eff_t.items():
        if not isinstance(params, dict):
            raise r.err(f"effects.{ename}", "must be a table of parameters")
        effects.append(make_effect(ename, dof, params, where=f"{where}: effects.{ename}"))

    home = r.vector(raw, "home", "home", dof, default=None) if "home" in raw else None

    robot = Robot(
        name=name,
        dof=dof,
        description=str(raw.get("description", "")),
        kinematics=kin,
        rigid_body=rigid,
        effects=tuple(effects),
        gravity=gravity,
        limits=limits,
        gains=gains,
        disturbance=disturbance,
        home=home,
        source=source,
    )
    _check_positive_definite(robot, r)
    return robot


def _check_positive_definite(robot: Robot, r: _Reader) -> None:
    """Raise unless the complete ``M(q)`` is positive definite on a grid over the joint range.

    ``M`` of a planar chain depends on the relative angles ``q2..`` only, so ``q1`` is held at 0.
    The grid has :data:`_PD_GRID` samples per joint (about 0.5° steps for two joints, 61 x 61
    for three, to keep loading fast); ``M`` is smooth in ``q``, so a model that passes has no
    region of indefinite ``M`` wider than a grid step inside the limits.
    """
    key = robot.fingerprint()
    if key in _PD_PASSED:
        return
    n = robot.dof
    axes = [np.zeros(1)] + [np.linspace(lo, hi, _PD_GRID[n]) for lo, hi in zip(robot.limits.q_min[1:], robot.limits.q_max[1:])]
    grid = np.stack([a.ravel() for a in np.meshgrid(*axes, indexing="ij")], axis=1)  # (K, dof)
    q = ca.SX.sym("q", n)
    M, _ = robot.inertia_terms(q)
    fn = ca.Function("M", [q], [M]).map(grid.shape[0])
    Ms = np.asarray(fn(grid.T), dtype=float).reshape(n, grid.shape[0], n).transpose(1, 0, 2)
    eig = np.linalg.eigvalsh(Ms)[:, 0]
    k = int(np.argmin(eig))
    if eig[k] <= 0:
        hint = (
            "; with inertia_about = 'joint' each inertia is about the joint axis (a COM inertia plus m r^2), so check you did not give COM inertias"
            if getattr(robot.rigid_body, "inertia_about", "com") == "joint"
            else ""
        )
        raise r.err(
            "rigid_body",
            f"the mass matrix (rigid body plus effects) is not positive definite at q = {np.array2string(grid[k], precision=3)} rad "
            f"(smallest eigenvalue {eig[k]:.3g} kg m^2); change the inertia parameters{hint}",
        )
    _PD_PASSED.add(key)
