"""Proven robot constants over a task region: trig-polynomial Lipschitz margins, per-cell bounds
(:class:`RobotConstants`) and :func:`compute_constants`.
"""

from __future__ import annotations

import base64
import functools
import logging
import math
import time
from dataclasses import dataclass

import casadi as ca
import numpy as np

from .._validate import finite_array
from ..compiled import RowEvaluator
from ..errors import InputError, RobotDescriptionError
from ..models.effects import BoundRole, bound_part
from .interval_ik import interval_ik
from .linalg import _fro, _singular_extremes, _spectral_sym

logger = logging.getLogger(__name__)


# Table columns: -sigma (so that every column is a maximum), j, then per joint m_i, c_i, g_i,
# then the all-joint m, c, g.
def _columns(dof: int) -> dict:
    return {
        "negsig": 0,
        "j": 1,
        "m_row": slice(2, 2 + dof),
        "c_row": slice(2 + dof, 2 + 2 * dof),
        "g_row": slice(2 + 2 * dof, 2 + 3 * dof),
        "m": 2 + 3 * dof,
        "c": 3 + 3 * dof,
        "g": 4 + 3 * dof,
    }


def _entry_functions(robot):
    """casadi functions of the stacked entries (M, Gamma, G, J, H) and of their q-derivatives."""
    n = robot.dof
    q = ca.SX.sym("q", n)
    M = robot.functions.M(q)
    dM = [ca.jacobian(M[:, j], q) for j in range(n)]  # dM[j][i, k] = dM_ij / dq_k
    gam = [0.5 * (dM[j][i, k] + dM[k][i, j] - dM[j][k, i]) for i in range(n) for j in range(n) for k in range(n)]
    G = robot.functions.G(q)
    x = robot.functions.fk(q)
    # A planar chain rotated about its base joint has J(q + s e1) = diag(R(s), 1) J(q): the
    # singular values of J and ||Jd qd|| do not depend on q1.  Evaluating J and the Hessians at
    # q1 = 0 makes their Lipschitz constant along q1 zero, so wide q1 ranges cost nothing.
    at0 = lambda e: ca.substitute(e, q[0], ca.SX(0.0))  # noqa: E731
    J = at0(ca.jacobian(x, q))
    H = [at0(ca.hessian(x[a], q)[0]) for a in range(n)]
    # Row-major stacking so numpy reshapes match the math indices.
    entries = ca.vertcat(ca.vec(M.T), *gam, G, ca.vec(J.T), *[ca.vec(h.T) for h in H])
    opts = {"cse": True}
    f = ca.Function("entries", [q], [entries], opts)
    df = ca.Function("entries_dq", [q], [ca.jacobian(entries, q)], opts)
    return f, df


def _split(values: np.ndarray, n: int):
    """(N, n_entries) -> M (N,n,n), Gamma (N,n,n,n), G (N,n), J (N,n,n), H (N,n,n,n)."""
    o = 0
    out = []
    for shape in ((n, n), (n, n, n), (n,), (n, n), (n, n, n)):
        size = int(np.prod(shape))
        out.append(values[:, o : o + size].reshape((values.shape[0],) + shape))
        o += size
    return out


def _check_trig_degree(fun: ca.Function, dof: int, rng) -> None:
    """Harmonics >= 2 of every entry along random coordinate lines must vanish (see module doc)."""
    n_pts = 7
    base = rng.uniform(-np.pi, np.pi, (4, dof))
    ang = 2 * np.pi * np.arange(n_pts) / n_pts
    pts = []
    for j in range(dof):
        p = np.repeat(base, n_pts, axis=0)
        p[:, j] += np.tile(ang, base.shape[0])
        pts.append(p)
    vals = fun(np.concatenate(pts))  # (dof * 4 * n_pts, n_e)
    vals = vals.reshape(dof * base.shape[0], n_pts, -1)
    spec = np.abs(np.fft.rfft(vals, axis=1))
    scale = np.maximum(spec.max(axis=(0, 1)), 1e-12 * spec.max() + 1e-300)
    rel_high = (spec[:, 2:, :].max(axis=(0, 1)) / scale).max()
    if rel_high > 1e-8:
        raise RobotDescriptionError(
            "the robot model has terms that are not trigonometric polynomials of degree <= 1 per joint angle; "
            "the proven Lipschitz constants of compute_constants do not apply to it (relative harmonic-2+ "
            f"amplitude {rel_high:.2g}); use a planar-chain model"
        )


def _box_rows(f: ca.Function, lipschitz: np.ndarray, centre: np.ndarray, half: np.ndarray):
    """Table rows (N, n_columns) of joint boxes ``centre +- half`` (N, dof).

    Each column is its value at the centre plus ``lipschitz @ half`` (the column-wise
    Lipschitz constants of :func:`_lipschitz_columns`).
    """
    n = centre.shape[1]
    M, Gam, G, J, H = _split(f(centre), n)
    cols = _columns(n)
    out = np.empty((centre.shape[0], 5 + 3 * n))
    out[:, cols["negsig"]] = -_singular_extremes(J)[0]
    out[:, cols["j"]] = _fro(_spectral_sym(H), -1)
    out[:, cols["m_row"]] = _fro(M, -1)
    out[:, cols["c_row"]] = _spectral_sym(Gam)
    out[:, cols["g_row"]] = np.abs(G)
    out[:, cols["m"]] = _spectral_sym(M)
    out[:, cols["c"]] = _fro(out[:, cols["c_row"]], -1)
    out[:, cols["g"]] = _fro(out[:, cols["g_row"]], -1)
    out += half @ lipschitz.T
    return out


def _lipschitz_columns(d_all: np.ndarray, n: int, factor: float) -> np.ndarray:
    """Column-wise Lipschitz constants (n_columns, dof) from torus samples of the entry derivatives.

    ``d_all`` (N, n_entries, dof) holds ``d entry / d q_j``.  For every column the constant
    along ``q_j`` bounds ``sup ||d A / d q_j||`` in the column's norm (spectral for matrices,
    Euclidean for rows, absolute value for scalars), from the samples times the Bernstein
    factor; derived columns (``j``, ``c``, ``g``) combine them by Minkowski's inequality.
    """
    blocks = _split(np.moveaxis(d_all, -1, 1).reshape(-1, d_all.shape[1]), n)
    N = d_all.shape[0]
    dM, dGam, dG, dJ, dH = (b.reshape((N, n) + b.shape[1:]) for b in blocks)  # axis 1 = q_j
    cols = _columns(n)
    lip = np.zeros((5 + 3 * n, n))
    lip[cols["negsig"]] = _singular_extremes(dJ)[1].max(axis=0)
    lam_h = _spectral_sym(dH).max(axis=0).T  # (a, j)
    lip[cols["j"]] = _fro(lam_h, 0)
    lip[cols["m_row"]] = _fro(dM, -1).max(axis=0).T
    lip[cols["c_row"]] = _spectral_sym(dGam).max(axis=0).T
    lip[cols["g_row"]] = np.abs(dG).max(axis=0).T
    lip[cols["m"]] = _spectral_sym(dM).max(axis=0)
    lip[cols["c"]] = _fro(lip[cols["c_row"]], 0)
    lip[cols["g"]] = _fro(lip[cols["g_row"]], 0)
    return lip * factor


def _friction_params(robot) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(viscous v, speed-independent friction k, torque gain) per joint, from the parts in the
    torque bound that the model's effects declare (:func:`deformopt.models.effects.bound_part`,
    which refuses an effect that declares none or one the proof does not cover)."""
    n = robot.dof
    v, k, gain = np.zeros(n), np.zeros(n), np.ones(n)
    for e in robot.effects:
        part = bound_part(e)
        if part.role is BoundRole.FRICTION:
            v = v + (np.asarray(getattr(e, part.viscous), float) if part.viscous else 0.0)
            k = k + (np.asarray(getattr(e, part.coulomb), float) if part.coulomb else 0.0)
        elif part.role is BoundRole.GAIN:
            gain = gain * np.asarray(getattr(e, part.gain), float)
    return v, k, gain


def _round_up32(a: np.ndarray) -> np.ndarray:
    """float32 copy rounded toward +inf (keeps upper bounds upper bounds)."""
    b = a.astype(np.float32)
    low = np.isfinite(a) & (b.astype(float) < a)
    b[low] = np.nextafter(b[low], np.float32(np.inf))
    return b


@dataclass(frozen=True, eq=False)
class RobotConstants:
    """Proven upper bounds of the robot's matrices over a task region, globally and per cell.

    Build with :func:`compute_constants`; store with :meth:`to_dict` (JSON-serialisable) and
    restore with :meth:`from_dict`.

    Attributes
    ----------
    robot_name, fingerprint : str
        The robot the constants belong to (``Robot.fingerprint()``).
    task_box : numpy.ndarray, shape (dim, 2)
        The region (task units).
    cells : tuple of int
        Cells per task coordinate.
    table : numpy.ndarray, shape (*cells, n_columns)
        Per-cell bounds: ``-sigma_min``, ``j``, ``m_i``, ``c_i``, ``g_i`` (dof each), ``m``,
        ``c``, ``g``; NaN where no pose is reachable.
    lipschitz : numpy.ndarray, shape (n_columns, dof)
        Proven Lipschitz constant of every table column along every joint angle, over all
        configurations (rad^-1 times the column's unit; zero along ``q1`` for the kinematic
        columns, see the module docstring).
    minv : float
        Upper bound of ``||M(q)^-1||_2`` over all configurations.
    viscous, coulomb, gain : numpy.ndarray, shape (dof,)
        Friction bound ``|F_i| <= viscous_i |qd_i| + coulomb_i`` (Coulomb plus Stribeck
        amplitude, N m s/rad and N m) and the ``torque_gain`` (applied / commanded).
    """

    robot_name: str
    fingerprint: str
    dof: int
    task_box: np.ndarray
    cells: tuple
    table: np.ndarray
    lipschitz: np.ndarray
    minv: float
    viscous: np.ndarray
    coulomb: np.ndarray
    gain: np.ndarray
    method: str = "centre sample + proven trig-polynomial Lipschitz margin over interval-IK cell boxes"

    # ---- global constants --------------------------------------------------------------------
    @functools.cached_property
    def region_row(self) -> np.ndarray:
        """Column-wise maximum over all reachable cells, shape (n_columns,)."""
        flat = self.table.reshape(-1, self.table.shape[-1])
        return np.nanmax(flat, axis=0)

    def _col(self, name):
        return self.region_row[_columns(self.dof)[name]]

    @property
    def sigma_min(self) -> float:
        """Lower bound of the smallest singular value of ``J`` over the region (may be <= 0)."""
        return float(-self._col("negsig"))

    @property
    def j_max(self) -> float:
        """Upper bound of ``sqrt(sum_a ||H_a||^2)`` so that ``||Jd qd|| <= j_max ||qd||^2``."""
        return float(self._col("j"))

    @property
    def m(self) -> float:
        """Upper bound of ``||M||_2`` (kg m^2)."""
        return float(self._col("m"))

    @property
    def c(self) -> float:
        """``||C(q, qd) qd|| <= c ||qd||^2``."""
        return float(self._col("c"))

    @property
    def g(self) -> float:
        """Upper bound of ``||G||_2`` (N m)."""
        return float(self._col("g"))

    @property
    def m_row(self) -> np.ndarray:
        """Upper bounds of the row norms ``||M_i.||_2``, shape (dof,)."""
        return self._col("m_row")

    @property
    def c_row(self) -> np.ndarray:
        """Upper bounds of ``||Gamma_i||_2``, shape (dof,)."""
        return self._col("c_row")

    @property
    def g_row(self) -> np.ndarray:
        """Upper bounds of ``|G_i|``, shape (dof,) (N m)."""
        return self._col("g_row")

    # ---- inflation by a joint-position error ---------------------------------------------------
    def inflation(self, e: np.ndarray) -> np.ndarray:
        """Increase of each table column when ``q`` may differ by ``|dq_j| <= e_j`` (rad).

        Parameters
        ----------
        e : numpy.ndarray, shape (..., dof)

        Returns
        -------
        numpy.ndarray, shape (..., n_columns)
            Zero for the kinematic columns (they concern the desired motion).
        """
        out = e @ self.lipschitz.T
        cols = _columns(self.dof)
        out[..., cols["negsig"]] = 0.0
        out[..., cols["j"]] = 0.0
        return out

    # ---- lookup ----------------------------------------------------------------------------------
    @functools.cached_property
    def _pyramid(self):
        """Stacked max-pyramid levels (n_levels * n_cells, n_columns) and the span -> level map."""
        base = np.where(np.isnan(self.table), -np.inf, self.table)
        dims = self.table.shape[:-1]
        levels = []
        cur = base
        n_levels = max(1, int(math.ceil(math.log2(max(max(dims) - 1, 1)))) + 1)
        for level in range(n_levels):
            # level 0 = max over c..c+1 of the cells; level L = max of level L-1 at c and c + 2^(L-1).
            shift = 1 if level == 0 else 2 ** (level - 1)
            nxt = cur.copy()
            for ax in range(len(dims)):
                s = min(shift, dims[ax] - 1)
                if s <= 0:
                    continue
                sl_a = [slice(None)] * nxt.ndim
                sl_b = [slice(None)] * nxt.ndim
                sl_a[ax] = slice(0, dims[ax] - s)
                sl_b[ax] = slice(s, dims[ax])
                nxt[tuple(sl_a)] = np.maximum(nxt[tuple(sl_a)], nxt[tuple(sl_b)])
            levels.append(nxt)
            cur = nxt
        # Level L covers cells c .. c + 2^L per axis; level_of_span[s] = smallest such L >= 0.
        spans = np.arange(max(dims) + 1)
        level_of_span = np.zeros(spans.size, dtype=np.intp)
        level_of_span[2:] = np.ceil(np.log2(spans[2:])).astype(np.intp)
        level_of_span = np.minimum(level_of_span, n_levels - 1)
        ncell = int(np.prod(dims))
        strides = np.array([int(np.prod(dims[a + 1 :])) for a in range(len(dims))], dtype=np.intp)
        stacked = np.concatenate([lv.reshape(ncell, -1) for lv in levels], axis=0)
        return stacked, level_of_span * ncell, strides, np.asarray(dims)

    def lookup(self, x_range: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per-interval constants from task ranges.

        Parameters
        ----------
        x_range : numpy.ndarray, shape (K, dim, 2)
            Lower/upper bound of every task coordinate on each interval.

        Returns
        -------
        rows : numpy.ndarray, shape (K, n_columns)
            Maxima over the cells the ranges touch (``-inf`` if all are unreachable).
        outside : numpy.ndarray of bool, shape (K,)
            Ranges leaving the region.
        """
        stacked, level_offset, strides, dims = self._pyramid
        lo_box = self.task_box[:, 0]
        inv_w = dims / (self.task_box[:, 1] - lo_box)
        lo = (x_range[:, :, 0] - lo_box) * inv_w
        hi = (x_range[:, :, 1] - lo_box) * inv_w
        outside = ((lo < -1e-9) | (hi > dims + 1e-9)).any(axis=1)
        top = dims - 1
        i_lo = np.clip(lo.astype(np.intp), 0, top)
        i_hi = np.clip(hi.astype(np.intp), 0, top)
        span = (i_hi - i_lo).max(axis=1)
        return stacked[level_offset[span] + i_lo @ strides], outside

    # ---- storage ---------------------------------------------------------------------------------
    def to_dict(self) -> dict:
        """JSON-serialisable dict (the table as base64 float32, rounded toward +inf)."""
        tab = _round_up32(self.table)
        return {
            "format": "deformopt.robot_constants/1",
            "robot_name": self.robot_name,
            "fingerprint": self.fingerprint,
            "dof": self.dof,
            "task_box": self.task_box.tolist(),
            "cells": list(self.cells),
            "table_shape": list(self.table.shape),
            "table_float32_b64": base64.b64encode(np.ascontiguousarray(tab).tobytes()).decode("ascii"),
            "lipschitz": self.lipschitz.tolist(),
            "minv": float(self.minv),
            "viscous": self.viscous.tolist(),
            "coulomb": self.coulomb.tolist(),
            "gain": self.gain.tolist(),
            "method": self.method,
        }

    @classmethod
    def from_dict(cls, data: dict) -> "RobotConstants":
        """Inverse of :meth:`to_dict` (:class:`InputError` on a malformed dict)."""
        try:
            if data.get("format") != "deformopt.robot_constants/1":
                raise InputError(f"not a deformopt robot-constants record (format {data.get('format')!r})")
            shape = tuple(int(s) for s in data["table_shape"])
            raw = base64.b64decode(data["table_float32_b64"])
            table = np.frombuffer(raw, dtype=np.float32).astype(float).reshape(shape)
            return cls(
                robot_name=str(data["robot_name"]),
                fingerprint=str(data["fingerprint"]),
                dof=int(data["dof"]),
                task_box=np.asarray(data["task_box"], float),
                cells=tuple(int(c) for c in data["cells"]),
                table=table,
                lipschitz=np.asarray(data["lipschitz"], float),
                minv=float(data["minv"]),
                viscous=np.asarray(data["viscous"], float),
                coulomb=np.asarray(data["coulomb"], float),
                gain=np.asarray(data["gain"], float),
                method=str(data.get("method", "")),
            )
        except (KeyError, TypeError, ValueError) as exc:
            if isinstance(exc, InputError):
                raise
            raise InputError(f"malformed robot-constants record: {exc}") from exc


#: Margin (m, rad) added around a library's region: deformations move goals beyond the entries.
LIBRARY_REGION_MARGIN = 0.1


def _region_box(robot, region, margin) -> np.ndarray:
    n = robot.dof
    if region is None:
        r = float(np.sum(robot.kinematics.link_lengths))
        rows = [[-r, r], [-r, r]] + ([[-np.pi, np.pi]] if n == 3 else [])
        return np.asarray(rows, float)
    default_margin = 0.0
    if hasattr(region, "x_min") and hasattr(region, "x_max"):  # deformopt.library.LibraryRegion
        region = np.stack([np.asarray(region.x_min, float), np.asarray(region.x_max, float)], axis=-1)
        default_margin = LIBRARY_REGION_MARGIN
    elif hasattr(region, "task"):
        region = region.task
    elif isinstance(region, dict) and "task" in region:
        region = region["task"]
    box = finite_array("region", region)
    if box.shape != (n, 2):
        raise InputError(f"region must be a task box of shape ({n}, 2) (lower, upper per coordinate), got shape {box.shape}")
    pad = default_margin if margin is None else float(margin)
    if not (np.isfinite(pad) and pad >= 0):
        raise InputError(f"margin must be >= 0, got {margin!r}")
    box = box + np.array([-pad, pad])
    if np.any(box[:, 1] <= box[:, 0]):
        raise InputError(f"region must have lower < upper on every coordinate, got {box.tolist()}; give a margin")
    return box


def _default_cells(robot) -> tuple:
    return (32, 32, 24) if robot.dof == 3 else (64, 64)


def _minv_bound(robot, lip_m: np.ndarray, budget: int = 60000) -> float:
    """Upper bound of ``||M^-1||`` over all configurations: ``1 / (min lambda_min - margin)``.

    ``M`` is sampled on a torus grid that is fine along the joints it depends on (non-zero
    Lipschitz constant ``lip_m[j] >= sup ||dM/dq_j||``; a planar chain's ``M`` never depends
    on ``q1``) and a single point along the others; Weyl's inequality turns the distance to
    the nearest sample into an eigenvalue margin.
    """
    n = robot.dof
    dep = np.flatnonzero(lip_m > 0)
    pts = max(8, int(budget ** (1.0 / max(dep.size, 1))))
    axes = [2 * np.pi * np.arange(pts) / pts if j in dep else np.zeros(1) for j in range(n)]
    q = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, n)
    M = RowEvaluator(robot.functions.M)(q).reshape(-1, n, n)
    lam_lo = np.linalg.eigvalsh(M)[:, 0].min() - float(np.sum(lip_m[dep])) * np.pi / pts
    if lam_lo <= 0:
        raise RobotDescriptionError(
            f"could not bound the mass matrix away from singular (eigenvalue lower bound {lam_lo:.3g}); "
            "the model needs positive inertia on every joint"
        )
    return float(1.0 / lam_lo)


def _proven_lipschitz(df, n_entries: int, n: int, tp: int) -> np.ndarray:
    """Proven Lipschitz constants (n_columns, dof) of every table column: the entries'
    derivatives ``df`` on a torus grid of ``tp`` points per joint, times the Bernstein factor."""
    grid1 = 2 * np.pi * np.arange(tp) / tp
    qt = np.stack(np.meshgrid(*([grid1] * n), indexing="ij"), axis=-1).reshape(-1, n)
    factor = 1.0 / (1.0 - n * np.pi / tp)  # sum_j h_j / 2 with h = 2 pi / tp
    return _lipschitz_columns(df(qt).reshape(qt.shape[0], n_entries, n), n, factor)


def _cell_table(robot, f, lip: np.ndarray, box: np.ndarray, cells: tuple) -> np.ndarray:
    """Per-cell rows (n_cells, n_columns): interval IK of each task cell, then the centre sample
    of its joint box plus the Lipschitz margin; NaN for cells the arm cannot reach."""
    n = robot.dof
    edges = [np.linspace(box[a, 0], box[a, 1], cells[a] + 1) for a in range(n)]
    lo_idx = np.stack(np.meshgrid(*[np.arange(c) for c in cells], indexing="ij"), axis=-1).reshape(-1, n)
    cbox = np.stack([np.stack([edges[a][lo_idx[:, a]], edges[a][lo_idx[:, a] + 1]], axis=-1) for a in range(n)], axis=1)
    # Pad the cells so that rounding in the online index computation never misses a cell.
    pad = 1e-9 * (box[:, 1] - box[:, 0])
    cbox = cbox + np.stack([-pad, pad], axis=-1)[None]
    q_box, reach = interval_ik(robot, cbox)
    table = np.full((cbox.shape[0], 5 + 3 * n), np.nan)
    idx = np.flatnonzero(reach)
    if idx.size:
        qb = q_box[idx]
        table[idx] = _box_rows(f, lip, qb.mean(axis=-1), 0.5 * (qb[..., 1] - qb[..., 0]))
    return table


def compute_constants(
    robot, region=None, *, margin: float | None = None, cells=None, torus_points: int | None = None, seed: int = 0
) -> RobotConstants:
    """Proven robot constants over a task region, per cell and globally (offline, seconds).

    Parameters
    ----------
    robot : Robot
        A deformopt planar-chain model.
    region : array_like (dim, 2), LibraryRegion, object with ``.task``, dict with ``"task"``, or None
        Task box (m, m[, rad]), lower and upper bound per coordinate.  A
        :class:`deformopt.library.LibraryRegion` contributes its ``x_min``/``x_max`` box.
        ``None``: the square of the arm's reach (and ``phi in [-pi, pi]``).  Deformed motions
        that leave the box are rejected (``OUTSIDE_REGION``).
    margin : float, optional
        Added on both sides of every coordinate (task units).  Default 0, or
        :data:`LIBRARY_REGION_MARGIN` (0.1) for a library region, whose box only spans the
        stored entries.
    cells : sequence of int, optional
        Cells per task coordinate (default (32, 32, 24) for 3 joints, (64, 64) for 2).
    torus_points : int, optional
        Grid points per joint angle on the torus for the Lipschitz constants (default 20 for
        3 joints, 48 for 2); the Bernstein factor ``1 / (1 - dof pi / torus_points)`` makes any
        value sound, larger ones tighter.
    seed : int
        Seed of the structural check's random lines.

    Returns
    -------
    RobotConstants

    Raises
    ------
    RobotDescriptionError
        The model's terms are not trigonometric polynomials of degree <= 1 per joint.
    InputError
        A malformed region or cell count, or an effect of the model whose part in the torque
        bound is undeclared or not covered by the proof (e.g. ``actuator_delay``; see
        :class:`deformopt.models.effects.BoundRole`).
    """
    n = robot.dof
    v, k, gain = _friction_params(robot)  # refuses an uncovered effect before seconds of work
    if robot.task_dim != n:
        raise InputError(f"constants need a square Jacobian; robot {robot.name!r} has dof {n}, task dim {robot.task_dim}")
    box = _region_box(robot, region, margin)
    cells = tuple(_default_cells(robot) if cells is None else (int(c) for c in cells))
    if len(cells) != n or min(cells) < 1:
        raise InputError(f"cells must be {n} positive integers, got {cells}")
    tp = int(torus_points or (20 if n == 3 else 48))
    if n * np.pi / tp >= 0.9:
        raise InputError(f"torus_points = {tp} is too coarse for {n} joints; use more than {int(n * np.pi / 0.9) + 1}")
    t0 = time.perf_counter()
    f_sym, df_sym = _entry_functions(robot)
    f, df = RowEvaluator(f_sym), RowEvaluator(df_sym)
    _check_trig_degree(f, n, np.random.default_rng(seed))

    lip = _proven_lipschitz(df, int(f_sym.size1_out(0)), n, tp)
    minv = _minv_bound(robot, lip[_columns(n)["m"]])
    table = _cell_table(robot, f, lip, box, cells)
    ncell, idx = table.shape[0], np.flatnonzero(np.isfinite(table[:, 0]))
    out = RobotConstants(
        robot_name=robot.name,
        fingerprint=robot.fingerprint(),
        dof=n,
        task_box=box,
        cells=cells,
        table=table.reshape(cells + (5 + 3 * n,)),
        lipschitz=lip,
        minv=float(minv),
        viscous=v,
        coulomb=k,
        gain=gain,
    )
    logger.info(
        "robot constants for %s: %d cells (%d reachable), %.2f s", robot.name, ncell, idx.size, time.perf_counter() - t0
    )
    return out
