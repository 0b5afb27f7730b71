"""Online deformation: Laplacian trajectory editing (LTE) and the Bernstein-spline deformation.

Three ways to move the boundary of a stored optimal trajectory (method.md section 4):

:class:`LaplacianEditor`
    Discrete LTE.  A sampled trajectory ``P`` (N, dim) on its time grid is replaced by
    ``P' = P + D`` where ``D`` minimises the time-weighted sum of squared discrete second
    derivatives (the change of the acceleration profile) subject to new boundary
    positions and velocities and optional interior via points, each hard or soft
    (weighted).  The constraint operator is factorised once per (grid, constraint
    pattern) and turned into a dense solution operator ``G`` (N, n_constraints), cached,
    so a call is one matrix product ``D = G r``.
:class:`ConstrainedLTE`
    The same objective with workspace boxes, half-plane obstacles and velocity boxes, as
    a QP solved by OSQP.  The problem is set up once per trajectory; a call only updates
    the bounds (``update(l=..., u=...)``) and warm-starts from the previous solution.
    OSQP solves for the correction to the closed-form (equality-only) LTE solution, so
    inactive limits leave that solution exact and the equalities are met to rounding
    error.  An infeasible problem gives :attr:`LTEStatus.INFEASIBLE`, never an exception.
:func:`spline_deformation` / :class:`SplineDeformer`
    The closed form of the continuous limit: translation of the optimal trajectory plus a
    cubic Bernstein spline ``D`` built from the boundary changes of position and velocity,
    on one segment or on ``m`` equal segments (C2 clamped cubic spline through optional
    via points at the interior knots), with per-interval bounds (P20) of the deformed
    trajectory on the superimposed grid, returned as a :class:`DeformedTrajectory`.

Time convention of the spline deformation
-----------------------------------------
The deformation is computed on the optimal trajectory's own time span
``[t_opt[0], t_opt[-1]]`` ("motion time is reduced to fit the time of the optimal
trajectory"; the minimum acceleration deviation is taken on the original, unscaled
grid).  An optional ``duration`` then rescales time uniformly about ``t_opt[0]`` by
``sigma = duration / (t_opt[-1] - t_opt[0])``: ``t_out = t_opt[0] + sigma (t - t_opt[0])``,
positions unchanged, velocities and their bounds divided by ``sigma``, accelerations by
``sigma**2``.  Boundary velocities passed in are in the output time; ``None`` keeps the
optimal trajectory's boundary velocity in that (scaled) time, ``xd_opt[0] / sigma``,
so a motion from rest stays a motion from rest.

Discretisation of the discrete LTE
----------------------------------
The second derivative at interior sample ``i`` is the non-uniform three-point formula;
rows are weighted by the quadrature weight ``(h_{i-1} + h_i) / 2``, so the objective
approximates ``int ||D''||^2 dt``.  Boundary velocities are the one-sided differences
``(P'_1 - P'_0) / h_0`` and ``(P'_{N-1} - P'_{N-2}) / h_{N-2}``; those are the quantities
met exactly.  On a uniform grid with only boundary constraints the discrete minimiser is
exactly a cubic polynomial in time (fourth differences vanish), the one through the
constrained samples 0, 1, N-2, N-1; so it converges to the continuous spline deformation
at first order, ``max |D_discrete - D_spline| = O(1/N)``: observed 9.3e-3, 4.6e-3, 2.3e-3,
1.1e-3, 5.6e-4 for N = 49, 97, 193, 385, 769 (log2 ratios 1.03, 1.01, 1.007, 1.004) for
boundary changes of size ~0.5; with via points at the knots of a 3-segment spline the
same order (ratios 1.07 ... 1.01).  The one-sided velocity difference is the O(h) term
(a second-order one-sided difference does not improve the order).
"""

from __future__ import annotations

import enum
import functools
import logging
import math
from dataclasses import dataclass, field

import numpy as np
import osqp
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from . import _native
from ._validate import finite_array, increasing_grid
from .bernstein import (
    derivative_control_points,
    hermite_to_bezier,
    quadratic_abs_max,
    restriction_matrices,
    superimposed_grid,
)
from .errors import InputError

__all__ = [
    "LTEStatus",
    "LTESettings",
    "ViaPoint",
    "LTEResult",
    "LaplacianEditor",
    "QPSettings",
    "QPConstraints",
    "ConstrainedLTE",
    "cubic_deformation_control_points",
    "SplineDeformer",
    "spline_deformation",
    "DeformedTrajectory",
    "RetimedTrajectory",
    "retime",
    "retimed_durations",
]

logger = logging.getLogger(__name__)


# ----------------------------------------------------------------------------- results


class LTEStatus(enum.Enum):
    """Outcome of a deformation."""

    SOLVED = "solved"
    #: OSQP stopped at its tolerances but polishing failed: constraints hold to ``eps_abs`` only.
    SOLVED_INACCURATE = "solved_inaccurate"
    INFEASIBLE = "infeasible"
    MAX_ITERATIONS = "max_iterations"
    FAILED = "failed"


@dataclass(frozen=True)
class LTESettings:
    """Settings of the discrete LTE.

    Attributes
    ----------
    boundary_weight : float or None
        ``None`` makes the boundary positions and velocities hard constraints; a positive
        number makes them soft, penalised by ``weight * ||residual||^2`` relative to the
        acceleration objective (see :class:`ViaPoint` for the scale; a velocity residual
        is measured in position change per mean sample spacing).
    """

    boundary_weight: float | None = None

    def __post_init__(self):
        if self.boundary_weight is not None and not self.boundary_weight > 0:
            raise InputError(f"boundary_weight must be positive or None (hard), got {self.boundary_weight}")


@dataclass(frozen=True, eq=False)
class ViaPoint:
    """An interior anchor: the deformed trajectory passes through ``position`` at sample ``index``.

    Attributes
    ----------
    index : int
        Sample index, ``2 <= index <= N - 3`` (samples 0, 1, N-2, N-1 carry the boundary
        position and velocity constraints).
    position : numpy.ndarray, shape (dim,)
        Target position (task units, m / rad).
    weight : float or None
        ``None``: hard constraint.  Otherwise the penalty on the squared distance, added to
        the objective ``sum_i ||second difference of D at sample i||^2`` in grid units (the
        mean sample spacing scaled to 1; see ``_laplacian``), so the weight is
        dimensionless: 1 pulls the trajectory part way, 1e6 makes it nearly hard.
    """

    index: int
    position: np.ndarray
    weight: float | None = None


@dataclass(frozen=True, eq=False)
class LTEResult:
    """A deformed sampled trajectory.

    Attributes
    ----------
    status : LTEStatus
    positions : numpy.ndarray or None, shape (N, dim)
        ``P' = P + D``; ``None`` unless the status is SOLVED or SOLVED_INACCURATE.
    deformation : numpy.ndarray or None, shape (N, dim)
        ``D = P' - P``.
    max_violation : float
        Largest violation of any hard constraint (task units; velocities in units/s),
        ``nan`` when there is no solution.
    iterations : int
        Solver iterations (0 for the closed-form discrete LTE).
    """

    status: LTEStatus
    positions: np.ndarray | None
    deformation: np.ndarray | None
    max_violation: float
    iterations: int = 0

    @property
    def ok(self) -> bool:
        """True when a deformation is available."""
        return self.status in (LTEStatus.SOLVED, LTEStatus.SOLVED_INACCURATE)


# ------------------------------------------------------------------- discrete operator


def _laplacian(t: np.ndarray) -> tuple[sp.csr_matrix, float]:
    """Weighted non-uniform second-difference operator, scaled to O(1) entries.

    Returns ``(L, h_ref)`` with ``L`` (N-2, N) and ``h_ref = T / (N - 1)`` such that
    ``||L D||^2 = sum_i (w_i / h_ref) ||h_ref^2 D''_i||^2``, with quadrature weights
    ``w_i = (h_{i-1} + h_i) / 2`` and the three-point ``D''_i``: the squared second
    differences in grid units, which approximates ``h_ref^3 int ||D''||^2 dt``.  The
    scale keeps the KKT system well conditioned for any N and does not change a
    hard-constrained minimiser; soft weights are relative to it.
    """
    h = np.diff(t)
    n = t.size
    h_ref = (t[-1] - t[0]) / (n - 1)
    hl, hr = h[:-1], h[1:]
    quad = 0.5 * (hl + hr)
    # Three-point second derivative on a non-uniform grid.
    cl = 2.0 / (hl * (hl + hr))
    cr = 2.0 / (hr * (hl + hr))
    cc = -(cl + cr)
    row_scale = h_ref**2 * np.sqrt(quad / h_ref)
    rows = np.repeat(np.arange(n - 2), 3)
    cols = (np.arange(n - 2)[:, None] + np.arange(3)).ravel()
    vals = (np.stack([cl, cc, cr], axis=1) * row_scale[:, None]).ravel()
    return sp.csr_matrix((vals, (rows, cols)), shape=(n - 2, n)), h_ref


@dataclass(frozen=True, eq=False)
class _Rows:
    """Constraint rows, each ``c0 * D[i0] + c1 * D[i1] = r`` (two-term stencils)."""

    i0: np.ndarray
    c0: np.ndarray
    i1: np.ndarray
    c1: np.ndarray

    def apply(self, p: np.ndarray) -> np.ndarray:
        return self.c0[:, None] * p[self.i0] + self.c1[:, None] * p[self.i1]

    def matrix(self, n: int) -> sp.csr_matrix:
        k = self.i0.size
        rows = np.concatenate([np.arange(k), np.arange(k)])
        return sp.csr_matrix(
            (np.concatenate([self.c0, self.c1]), (rows, np.concatenate([self.i0, self.i1]))), shape=(k, n)
        )


def _boundary_rows(t: np.ndarray, via_index: np.ndarray) -> _Rows:
    """Rows in the order start position, start velocity, goal position, goal velocity, via..."""
    n = t.size
    h0, h1 = t[1] - t[0], t[-1] - t[-2]
    k = via_index.size
    i0 = np.concatenate([[0, 0, n - 1, n - 2], via_index])
    c0 = np.concatenate([[1.0, -1.0 / h0, 1.0, -1.0 / h1], np.ones(k)])
    i1 = np.concatenate([[0, 1, n - 1, n - 1], via_index])
    c1 = np.concatenate([[0.0, 1.0 / h0, 0.0, 1.0 / h1], np.zeros(k)])
    return _Rows(i0=i0.astype(int), c0=c0, i1=i1.astype(int), c1=c1)


_NO_VIA = np.zeros(0, dtype=int)


def _check_via(via_index: np.ndarray, n: int) -> None:
    if via_index.size and (via_index.min() < 2 or via_index.max() > n - 3):
        raise InputError(
            f"via point indices must lie in [2, {n - 3}] (samples 0, 1, N-2, N-1 hold the boundary "
            f"constraints), got {via_index.tolist()}"
        )
    if np.unique(via_index).size != via_index.size:
        raise InputError(f"via point indices must be distinct, got {via_index.tolist()}")


def _vector(name: str, value, dim: int) -> np.ndarray:
    """A finite (dim,) vector; the cheap checks first because this sits on the hot path."""
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        return finite_array(name, value, shape=(dim,))  # raises "must be numeric"
    # One scalar check: any NaN/inf entry makes the sum non-finite.
    if arr.shape != (dim,) or not math.isfinite(arr.sum()):
        return finite_array(name, value, shape=(dim,))  # raises with the full message
    return arr


def _vector_pair(start, goal, dim: int) -> np.ndarray:
    """``start`` and ``goal`` as one finite (2, dim) array (one conversion, one check)."""
    try:
        ends = np.array((start, goal), dtype=float)
    except (TypeError, ValueError):
        ends = None
    if ends is None or ends.shape != (2, dim) or not math.isfinite(ends.sum()):
        _vector("start", start, dim)
        _vector("goal", goal, dim)
        raise InputError(f"start and goal must be finite vectors of shape ({dim},)")
    return ends


def _target_rows(t, p, start, goal, start_vel, goal_vel, via_index, via_pos) -> np.ndarray:
    """Right-hand sides ``r - C P`` (n_c, dim) of the deformation's constraints.

    Row order as in :func:`_boundary_rows`; a ``None`` velocity or via position keeps the
    value of ``P`` (zero change).  Written for few numpy calls: it sits on the hot path.
    """
    dim = p.shape[1]
    ends = _vector_pair(start, goal, dim)
    r = np.zeros((4 + via_index.size, dim))
    r[0:3:2] = ends - p[0 :: p.shape[0] - 1]
    if start_vel is not None:
        r[1] = _vector("start_vel", start_vel, dim) - (p[1] - p[0]) / (t[1] - t[0])
    if goal_vel is not None:
        r[3] = _vector("goal_vel", goal_vel, dim) - (p[-1] - p[-2]) / (t[-1] - t[-2])
    if via_pos is not None and via_index.size:
        r[4:] = via_pos - p[via_index]
    return r


def _validate_path(t: np.ndarray, p, name: str = "P") -> np.ndarray:
    arr = np.asarray(p, dtype=float)
    if arr.ndim == 2 and arr.shape[0] == t.size and math.isfinite(arr.sum()):
        return arr
    p = finite_array(name, p)
    if p.ndim != 2 or p.shape[0] != t.size:
        raise InputError(f"{name} must have shape ({t.size}, dim) to match the time grid, got {p.shape}")
    return p


class LaplacianEditor:
    """Discrete Laplacian trajectory editing on a fixed time grid.

    Parameters
    ----------
    t : array_like, shape (N,)
        Strictly increasing sample times in s, ``N >= 4``.
    settings : LTESettings

    Notes
    -----
    For each constraint pattern (via indices and weights) the KKT system of
    ``min ||L D||^2 (+ soft penalties)  s.t.  C_hard D = r_hard`` is factorised once
    (sparse LU) and solved for the unit right-hand sides, giving the solution operator
    ``G`` (N, n_c) with ``D = G r``; it is cached on the editor.  See the module docstring
    for the discretisation and the observed O(1/N) convergence to the spline deformation.

    Examples
    --------
    >>> import numpy as np
    >>> t = np.linspace(0.0, 1.0, 50)
    >>> P = np.stack([t, t**2], axis=1)
    >>> res = LaplacianEditor(t).edit(P, start=[0.1, 0.0], goal=[1.0, 1.2])
    >>> bool(np.allclose(res.positions[-1], [1.0, 1.2]))
    True
    """

    def __init__(self, t, settings: LTESettings = LTESettings()):
        self.t = increasing_grid("t", t)
        if self.t.size < 4:
            raise InputError(f"LTE needs at least 4 samples for 4 boundary constraints, got {self.t.size}")
        self.settings = settings
        self._L, self._h_ref = _laplacian(self.t)
        self._Q = (self._L.T @ self._L).tocsc()
        self._cache: dict[tuple, tuple[np.ndarray, float]] = {}
        self._g_ends: np.ndarray | None = None

    @property
    def n_samples(self) -> int:
        """Number of samples N."""
        return self.t.size

    def _operator(self, via_index: np.ndarray, via_weight: tuple) -> tuple[np.ndarray, float]:
        key = (tuple(via_index.tolist()), via_weight)
        hit = self._cache.get(key)
        if hit is not None:
            return hit
        n = self.t.size
        rows = _boundary_rows(self.t, via_index)
        bw = self.settings.boundary_weight
        weights = [bw] * 4 + list(via_weight)
        # Velocity rows carry 1/h; scaling them by h_ref keeps every KKT entry O(1).
        row_scale = np.where(np.abs(rows.c1) > 0, self._h_ref, 1.0)
        row_scale[4:] = 1.0
        cmat = sp.diags(row_scale) @ rows.matrix(n)
        hard = np.array([w is None for w in weights])
        soft = ~hard
        n_c = hard.size
        q = self._Q
        rhs_top = sp.csr_matrix((n, n_c))
        if soft.any():
            w_int = np.array([w for w in weights if w is not None], dtype=float)
            cs = cmat[np.flatnonzero(soft)]
            q = (q + cs.T @ sp.diags(w_int) @ cs).tocsc()
            # soft columns: C_s^T W (row_scale r_s)
            top = (cs.T @ sp.diags(w_int)).tocsc()
            rhs_top = sp.lil_matrix((n, n_c))
            rhs_top[:, np.flatnonzero(soft)] = top
            rhs_top = rhs_top.tocsr()
        ch = cmat[np.flatnonzero(hard)]
        nh = ch.shape[0]
        kkt = sp.bmat([[q, ch.T], [ch, None]], format="csc")
        rhs_bottom = sp.lil_matrix((nh, n_c))
        for r, c in enumerate(np.flatnonzero(hard)):
            rhs_bottom[r, c] = 1.0
        rhs = sp.vstack([rhs_top, rhs_bottom.tocsr()]).toarray()
        try:
            lu = spla.splu(kkt)
        except RuntimeError as exc:
            raise InputError(
                "the LTE constraints are singular for this grid: give distinct via indices and "
                "positive weights, with at least the boundary positions constrained"
            ) from exc
        g = lu.solve(rhs)[:n] * row_scale[None, :]
        # Residual of the operator on the hard rows, ||C_h G - E_h||_inf (row sums): with it
        # a call bounds its constraint violation by one max instead of re-applying C.
        resid = (rows.matrix(n)[np.flatnonzero(hard)] @ g) - np.eye(n_c)[hard]
        self._cache[key] = (g, float(np.abs(resid).sum(axis=1).max(initial=0.0)) + n_c * np.finfo(float).eps)
        logger.debug("LTE operator factorised: N=%d, %d constraints (%d hard)", n, n_c, nh)
        return self._cache[key]

    def _ends_operator(self, g: np.ndarray) -> np.ndarray:
        """The position columns (N, 2) of the boundary-only operator, contiguous (cached)."""
        if self._g_ends is None:
            self._g_ends = np.ascontiguousarray(g[:, [0, 2]])
            self._ends_resid = self._operator(_NO_VIA, ())[1]
        return self._g_ends

    def edit(self, P, start, goal, start_vel=None, goal_vel=None, via=()) -> LTEResult:
        """Deform a sampled trajectory to new boundary conditions.

        Parameters
        ----------
        P : array_like, shape (N, dim)
            Original samples on the editor's grid (task units).
        start, goal : array_like, shape (dim,)
            New first and last positions.
        start_vel, goal_vel : array_like, shape (dim,), optional
            New boundary velocities (units/s) as one-sided differences of ``P'``; ``None``
            keeps those of ``P``.
        via : sequence of ViaPoint
            Interior anchors.

        Returns
        -------
        LTEResult
            Status SOLVED; ``max_violation`` bounds the violation of the hard constraints
            by ``||C G - I||_inf max|r|`` (operator residual from the factorisation times
            the size of the requested change), plus the rounding of ``G r``.
        """
        p = _validate_path(self.t, P)
        dim = p.shape[1]
        if via:
            via = tuple(via)
            via_index = np.array([int(v.index) for v in via], dtype=int)
            _check_via(via_index, self.t.size)
            n_c = 4 + via_index.size
            if self.t.size < n_c:
                raise InputError(f"{n_c} constraints need at least {n_c} samples, got N={self.t.size}")
            via_pos = np.array([finite_array(f"via[{i}].position", v.position, shape=(dim,)) for i, v in enumerate(via)])
            via_weight = tuple(None if v.weight is None else float(v.weight) for v in via)
            for w in via_weight:
                if w is not None and not w > 0:
                    raise InputError(f"via point weights must be positive or None (hard), got {w}")
        elif start_vel is None and goal_vel is None:
            # The common case (positions only): two columns of G and no zero rows in r.
            if self._g_ends is None:
                self._ends_operator(self._operator(_NO_VIA, ())[0])
            try:
                ends = np.array((start, goal), dtype=float)
            except (TypeError, ValueError):
                ends = None
            if ends is None or ends.shape != (2, dim):
                _vector_pair(start, goal, dim)  # raises the precise error
            r = ends - p[0 :: p.shape[0] - 1]
            size = float(np.abs(r).max())
            if not math.isfinite(size):  # NaN/inf in start or goal (P was checked above)
                _vector_pair(start, goal, dim)
            d = self._g_ends @ r
            return LTEResult(status=LTEStatus.SOLVED, positions=p + d, deformation=d, max_violation=self._ends_resid * size)
        else:
            via_index, via_pos, via_weight = _NO_VIA, None, ()
        g, resid = self._operator(via_index, via_weight)
        r = _target_rows(self.t, p, start, goal, start_vel, goal_vel, via_index, via_pos)
        d = g @ r
        return LTEResult(
            status=LTEStatus.SOLVED,
            positions=p + d,
            deformation=d,
            max_violation=resid * float(np.abs(r).max()),
        )


# -------------------------------------------------------------------- constrained (QP)


@dataclass(frozen=True)
class QPSettings:
    """OSQP settings of :class:`ConstrainedLTE`.

    Attributes
    ----------
    eps_abs, eps_rel : float
        OSQP termination tolerances: inequalities hold to about ``eps_abs`` (task units).
        The equalities (boundary, via) are then met to rounding error by projecting the
        solution with the discrete-LTE operator (a correction of size ``eps_abs``).
    max_iter : int
    check_termination : int
        Iterations between OSQP's convergence checks (small: warm starts stop early).
    polish : bool
        OSQP's polishing; off by default because on this objective (a discrete biharmonic,
        condition number ~N^4) it rarely succeeds and costs a factorisation.  If on and it
        fails, the status is SOLVED_INACCURATE.
    """

    eps_abs: float = 1e-5
    eps_rel: float = 1e-5
    max_iter: int = 20000
    check_termination: int = 10
    polish: bool = False


@dataclass(frozen=True, eq=False)
class QPConstraints:
    """Inequality constraints on every sample of the deformed trajectory ``P'``.

    The structure (which kinds, the half-plane normals) is fixed when the problem is set
    up; box limits, half-plane offsets and speed limits can change per call.

    Attributes
    ----------
    box_lower, box_upper : numpy.ndarray, shape (dim,), optional
        Workspace box ``box_lower <= P'_i <= box_upper`` (task units).
    normals : numpy.ndarray, shape (n_h, dim), optional
        Half-plane obstacles ``normals[j] . P'_i <= offsets[j]``.
    offsets : numpy.ndarray, shape (n_h,), optional
    vel_max : numpy.ndarray, shape (dim,), optional
        Per-axis speed limit on the sample differences ``|P'_{i+1} - P'_i| / h_i`` (units/s).
    """

    box_lower: np.ndarray | None = None
    box_upper: np.ndarray | None = None
    normals: np.ndarray | None = None
    offsets: np.ndarray | None = None
    vel_max: np.ndarray | None = None


class ConstrainedLTE:
    """Inequality-constrained LTE of one trajectory, solved by OSQP with warm starts.

    Parameters
    ----------
    t : array_like, shape (N,)
        Sample times in s.
    P : array_like, shape (N, dim)
        Original trajectory (task units).
    constraints : QPConstraints
        Kinds of inequality constraints (and their initial values).
    via_index : sequence of int
        Sample indices of hard via points (positions given per call).
    settings : QPSettings

    Notes
    -----
    Decision variable: the deformation ``D`` flattened axis-major (``z[a N + i] = D[i, a]``),
    so the Hessian ``I_dim (x) L^T L`` is block diagonal.  Rows of ``A``: the boundary and
    via equalities, then the box and half-planes on the free samples, then the speed box on
    the free differences.  Samples fixed by an equality (0, N-1, the via samples) and the
    first and last differences (fixed by the boundary velocities) get no inequality rows:
    duplicated rows would make OSQP's polishing step singular.  Those are checked directly
    and give INFEASIBLE without calling OSQP.  Only ``l`` and ``u`` depend on the call, so
    one OSQP setup serves every call.
    """

    def __init__(self, t, P, constraints: QPConstraints = QPConstraints(), via_index=(), settings: QPSettings = QPSettings()):
        self.t = increasing_grid("t", t)
        self.P = _validate_path(self.t, P)
        n, dim = self.P.shape
        self.settings = settings
        self._via_index = np.asarray(via_index, dtype=int).reshape(-1)
        _check_via(self._via_index, n)
        n_c = 4 + self._via_index.size
        if n < n_c:
            raise InputError(f"{n_c} constraints need at least {n_c} samples, got N={n}")
        self._kinds = self._structure(constraints, dim)
        fixed = np.zeros(n, dtype=bool)
        fixed[[0, n - 1]] = True
        fixed[self._via_index] = True
        self._free = np.flatnonzero(~fixed)
        self._rows = _boundary_rows(self.t, self._via_index)
        self._a = self._constraint_matrix()
        lap, _ = _laplacian(self.t)
        self._solver = osqp.OSQP()
        self._constraints = constraints
        # Every bound is set per call (update), so the set-up needs none; the original P may
        # itself break the limits.
        rows = self._a.shape[0]
        self._solver.setup(
            sp.kron(sp.identity(dim), (lap.T @ lap), format="csc"),
            np.zeros(n * dim),
            self._a.tocsc(),
            np.full(rows, -np.inf),
            np.full(rows, np.inf),
            verbose=False,
            eps_abs=settings.eps_abs,
            eps_rel=settings.eps_rel,
            max_iter=settings.max_iter,
            polishing=settings.polish,
            check_termination=settings.check_termination,
            warm_starting=True,
        )
        # Minimum-change correction onto the equalities (same objective, hard rows).
        self._project = LaplacianEditor(self.t)._operator(self._via_index, (None,) * self._via_index.size)[0]
        self._warm: tuple[np.ndarray, np.ndarray] | None = None

    @staticmethod
    def _structure(c: QPConstraints, dim: int) -> dict:
        kinds: dict = {}
        if (c.box_lower is None) != (c.box_upper is None):
            raise InputError("give both box_lower and box_upper, or neither")
        if c.box_lower is not None:
            kinds["box"] = True
        if (c.normals is None) != (c.offsets is None):
            raise InputError("give both normals and offsets of the half-planes, or neither")
        if c.normals is not None:
            normals = finite_array("normals", c.normals)
            if normals.ndim != 2 or normals.shape[1] != dim:
                raise InputError(f"normals must have shape (n_h, {dim}), got {normals.shape}")
            kinds["half"] = normals
        if c.vel_max is not None:
            kinds["vel"] = True
        return kinds

    def _constraint_matrix(self) -> sp.csr_matrix:
        n, dim = self.P.shape
        eye_d = sp.identity(dim, format="csr")
        pick = sp.identity(n, format="csr")[self._free]
        blocks = [sp.kron(eye_d, self._rows.matrix(n))]
        if "box" in self._kinds:
            blocks.append(sp.kron(eye_d, pick))
        if "half" in self._kinds:
            # half-plane major, sample minor: row j n_free + i is normals[j] . D[free[i]]
            blocks.append(sp.kron(sp.csr_matrix(self._kinds["half"]), pick))
        if "vel" in self._kinds:
            h = np.diff(self.t)[1:-1]
            diff = sp.diags([-1.0 / h, 1.0 / h], [1, 2], shape=(n - 3, n))
            blocks.append(sp.kron(eye_d, diff))
        return sp.vstack(blocks, format="csr")

    def _bounds(self, start, goal, start_vel, goal_vel, via_pos, c: QPConstraints) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Bounds ``l, u`` of ``A z`` for the deformation z, and the equality targets r (n_c, dim).

        Raises _Infeasible when a sample fixed by the equalities breaks a limit.
        """
        p, t = self.P, self.t
        n, dim = p.shape
        r = _target_rows(t, p, start, goal, start_vel, goal_vel, self._via_index, via_pos)
        # Positions and end velocities of the deformed trajectory that the equalities fix.
        fixed_idx = np.concatenate([[0, n - 1], self._via_index])
        fixed_pos = p[fixed_idx] + np.concatenate([r[[0, 2]], r[4:]])
        end_vel = np.stack([(p[1] - p[0]) / (t[1] - t[0]), (p[-1] - p[-2]) / (t[-1] - t[-2])]) + r[[1, 3]]
        pf = p[self._free]
        lo = [r.T.ravel()]
        hi = [r.T.ravel()]
        if "box" in self._kinds:
            bl = finite_array("box_lower", c.box_lower, shape=(dim,))
            bu = finite_array("box_upper", c.box_upper, shape=(dim,))
            if np.any(bl > bu):
                raise InputError(f"box_lower must be <= box_upper on every axis, got {bl} and {bu}")
            if np.any(fixed_pos < bl) or np.any(fixed_pos > bu):
                raise _Infeasible("a boundary or via position lies outside the workspace box")
            lo.append((bl[None, :] - pf).T.ravel())
            hi.append((bu[None, :] - pf).T.ravel())
        if "half" in self._kinds:
            normals = self._kinds["half"]
            off = finite_array("offsets", c.offsets, shape=(normals.shape[0],))
            if np.any(fixed_pos @ normals.T > off[None, :]):
                raise _Infeasible("a boundary or via position lies inside a half-plane obstacle")
            hi.append((off[:, None] - normals @ pf.T).ravel())
            lo.append(np.full(normals.shape[0] * pf.shape[0], -np.inf))
        if "vel" in self._kinds:
            vmax = finite_array("vel_max", c.vel_max, shape=(dim,))
            if np.any(vmax < 0):
                raise InputError(f"vel_max must be >= 0 on every axis, got {vmax}")
            if np.any(np.abs(end_vel) > vmax[None, :]):
                raise _Infeasible("a boundary velocity exceeds vel_max")
            vp = (np.diff(p, axis=0) / np.diff(t)[:, None])[1:-1]
            lo.append((-vmax[None, :] - vp).T.ravel())
            hi.append((vmax[None, :] - vp).T.ravel())
        return np.concatenate(lo), np.concatenate(hi), r

    def solve(self, start, goal, start_vel=None, goal_vel=None, via_positions=None, constraints: QPConstraints | None = None) -> LTEResult:
        """Deform to new boundary conditions under the inequality constraints.

        Parameters
        ----------
        start, goal : array_like, shape (dim,)
        start_vel, goal_vel : array_like, shape (dim,), optional
            One-sided-difference boundary velocities (units/s); ``None`` keeps ``P``'s.
        via_positions : array_like, shape (n_via, dim), optional
            Positions at the via indices given at set-up (required when there are any).
        constraints : QPConstraints, optional
            New values of the inequality limits (same kinds and normals as at set-up);
            ``None`` keeps the previous call's.

        Returns
        -------
        LTEResult
            INFEASIBLE (positions ``None``) when no deformation meets the constraints;
            ``max_violation`` is the largest violation of any row of ``A`` (task units,
            units/s for speed rows).
        """
        n, dim = self.P.shape
        if self._via_index.size:
            if via_positions is None:
                raise InputError(f"via_positions (shape ({self._via_index.size}, {dim})) are required")
            via_pos = finite_array("via_positions", via_positions, shape=(self._via_index.size, dim))
        else:
            via_pos = None
        if constraints is not None:
            if self._structure(constraints, dim).keys() != self._kinds.keys():
                raise InputError("the kinds of constraints are fixed at set-up; build a new ConstrainedLTE to change them")
            if "half" in self._kinds and not np.array_equal(np.asarray(constraints.normals, float), self._kinds["half"]):
                raise InputError("half-plane normals are fixed at set-up; build a new ConstrainedLTE to change them")
            self._constraints = constraints
        try:
            l, u, r = self._bounds(start, goal, start_vel, goal_vel, via_pos, self._constraints)
        except _Infeasible as why:
            logger.info("constrained LTE infeasible before solving: %s", why)
            return LTEResult(status=LTEStatus.INFEASIBLE, positions=None, deformation=None, max_violation=float("nan"))
        # Solve for the correction E to the equality-only LTE solution D0 (exact, closed form):
        # the objective's linear term vanishes on C E = 0, so the QP is min ||L E||^2 with the
        # limits shifted by A D0.  OSQP's error (on an objective of condition ~N^4) then
        # scales with the size of E, which is zero when no inequality is active.
        d0 = self._project @ r
        shift = self._a @ d0.T.ravel()
        n_eq = self._rows.i0.size * dim
        le, ue = l - shift, u - shift
        le[:n_eq] = 0.0
        ue[:n_eq] = 0.0
        self._solver.update(l=le, u=ue)
        if self._warm is not None:
            self._solver.warm_start(x=self._warm[0], y=self._warm[1])
        res = self._solver.solve(raise_error=False)
        status = self._status(res)
        if status not in (LTEStatus.SOLVED, LTEStatus.SOLVED_INACCURATE):
            logger.info("constrained LTE: %s after %d iterations", res.info.status, res.info.iter)
            # A failed solve leaves meaningless iterates; the next call starts cold.
            self._warm = None
            return LTEResult(status=status, positions=None, deformation=None, max_violation=float("nan"), iterations=int(res.info.iter))
        self._warm = (res.x.copy(), res.y.copy())
        d = d0 + res.x.reshape(dim, n).T
        # The equalities to rounding error: minimum-change projection of OSQP's small residual.
        d = d + self._project @ (r - self._rows.apply(d))
        ax = self._a @ d.T.ravel()
        viol = max(float(np.max(l - ax, initial=0.0)), float(np.max(ax - u, initial=0.0)))
        return LTEResult(status=status, positions=self.P + d, deformation=d, max_violation=viol, iterations=int(res.info.iter))

    def _status(self, res) -> LTEStatus:
        val = res.info.status_val
        s = osqp.SolverStatus
        if val == s.OSQP_SOLVED:
            if self.settings.polish and res.info.status_polish != 1:
                return LTEStatus.SOLVED_INACCURATE
            return LTEStatus.SOLVED
        if val == s.OSQP_SOLVED_INACCURATE:
            return LTEStatus.SOLVED_INACCURATE
        if val in (s.OSQP_PRIMAL_INFEASIBLE, s.OSQP_PRIMAL_INFEASIBLE_INACCURATE):
            return LTEStatus.INFEASIBLE
        if val == s.OSQP_MAX_ITER_REACHED:
            return LTEStatus.MAX_ITERATIONS
        return LTEStatus.FAILED


class _Infeasible(Exception):
    """Internal: a limit is broken by a sample the equalities fix (never leaves this module)."""


# ------------------------------------------------------------------ spline deformation


def cubic_deformation_control_points(dp0, dv0, dp1, dv1, duration: float) -> np.ndarray:
    """Bezier control points of the one-segment cubic deformation (method.md section 4).

    ``a_0 = dp0, a_1 = dp0 + T dv0 / 3, a_2 = dp1 - T dv1 / 3, a_3 = dp1``: the cubic with
    the given changes of boundary position and velocity, which minimises
    ``int ||D''||^2 dt`` among all deformations with those boundary values.

    Parameters
    ----------
    dp0, dv0, dp1, dv1 : array_like, shape (dim,)
        Changes of start position, start velocity (units/s), goal position, goal velocity.
    duration : float
        Segment duration ``T`` in s.

    Returns
    -------
    numpy.ndarray, shape (4, dim)
    """
    dp0, dv0, dp1, dv1 = (np.asarray(v, dtype=float) for v in (dp0, dv0, dp1, dv1))
    return np.stack([dp0, dp0 + duration * dv0 / 3.0, dp1 - duration * dv1 / 3.0, dp1])


def _segment_map(m: int, span: float, with_via: bool) -> np.ndarray:
    """Linear map from the inputs ``r`` to the segment control points of the deformation.

    Inputs (rows of ``r``): ``dp0, dv0, dp1, dv1`` and, when ``with_via``, the deformation
    values at the ``m - 1`` interior knots.  Without via values the knot values come from
    the one-segment cubic, so the spline *is* that cubic, split at the knots.  The knot
    slopes solve the C2 conditions of a clamped cubic spline on equal segments,
    ``s_{k-1} + 4 s_k + s_{k+1} = 3 (D_{k+1} - D_{k-1}) / h``.

    Returns
    -------
    numpy.ndarray, shape (m, 4, n_inputs)
    """
    n_in = 4 + (m - 1 if with_via else 0)
    h = span / m
    eye = np.eye(n_in)
    values = np.zeros((m + 1, n_in))
    values[0], values[m] = eye[0], eye[2]
    if m > 1:
        if with_via:
            values[1:m] = eye[4:]
        else:
            a = cubic_deformation_control_points(eye[0], eye[1], eye[2], eye[3], span)
            s = np.arange(1, m) / m
            basis = np.stack([(1 - s) ** 3, 3 * s * (1 - s) ** 2, 3 * s**2 * (1 - s), s**3], axis=1)
            values[1:m] = basis @ a
    slopes = np.zeros((m + 1, n_in))
    slopes[0], slopes[m] = eye[1], eye[3]
    if m > 1:
        tri = 4.0 * np.eye(m - 1) + np.eye(m - 1, k=1) + np.eye(m - 1, k=-1)
        rhs = 3.0 * (values[2:] - values[:-2]) / h
        rhs[0] -= slopes[0]
        rhs[-1] -= slopes[m]
        slopes[1:m] = np.linalg.solve(tri, rhs)
    return np.stack([values[:-1], values[:-1] + h * slopes[:-1] / 3.0, values[1:] - h * slopes[1:] / 3.0, values[1:]], axis=1)


# Rows of the stacked per-interval quantities: 4 position control points, 3 velocity
# control points, the 2 acceleration control points padded to 3 (the last repeated) so
# velocity and acceleration reduce in one call.
_POS, _DER = slice(0, 4), slice(4, 10)


@dataclass(frozen=True, eq=False)
class DeformedTrajectory:
    """A deformed trajectory: piecewise cubic on the superimposed grid, with bounds.

    Built by :class:`SplineDeformer` (or :func:`spline_deformation`), not by hand.  All
    times are in the output time (after the optional uniform rescaling, see the module
    docstring); per-interval arrays are indexed by the superimposed intervals
    ``[t_grid[k], t_grid[k+1]]``.  The (P20) norm bounds are computed with the object;
    the per-axis bounds, the coordinate ranges and the control points are computed on
    first access (cached), so a caller that only needs the norm bounds pays for those only.

    Attributes
    ----------
    t_grid : numpy.ndarray, shape (K + 1,)
        Superimposed grid in s: union of the optimal grid and the segment knots.
    knots : numpy.ndarray, shape (m + 1,)
        Segment grid of the spline deformation in s.
    time_scale : float
        ``sigma = duration / optimal duration``.
    xd_bound, xdd_bound : numpy.ndarray, shape (K,)
        Upper bounds of ``||xd_d||_2`` (units/s) and ``||xdd_d||_2`` (units/s^2) on each
        interval: offline part plus online part, (P20).
    xd_bound_offline, xdd_bound_offline, xd_bound_online, xdd_bound_online : numpy.ndarray, shape (K,)
        The two parts: the optimal trajectory's bound (stored offline bound of the parent
        optimal interval, or the exact/control-point bound on the sub-interval) and the
        control-point bound of the spline restricted to the interval.
    """

    t_grid: np.ndarray
    knots: np.ndarray
    time_scale: float
    xd_bound: np.ndarray
    xdd_bound: np.ndarray
    xd_bound_offline: np.ndarray
    xdd_bound_offline: np.ndarray
    xd_bound_online: np.ndarray
    xdd_bound_online: np.ndarray
    # The spline's derivative rows (dim, 6, K) and the map (n_in, 4 K) to its position rows,
    # the optimal trajectory's position (dim, 4, K) and derivative (dim, 6, K) rows (all in
    # the optimal time), the segment map (4 m, n_in) and the inputs (n_in, dim): what the
    # lazy parts need.
    _spline_der: np.ndarray = field(repr=False)
    _position_map: np.ndarray = field(repr=False)
    _opt_pos: np.ndarray = field(repr=False)
    _opt_der: np.ndarray = field(repr=False)
    _segment_map: np.ndarray = field(repr=False)
    _inputs: np.ndarray = field(repr=False)

    @functools.cached_property
    def _pos(self) -> np.ndarray:
        """Position control points of x_d per interval, (dim, 4, K)."""
        dim, _, k = self._spline_der.shape
        return (self._inputs.T @ self._position_map).reshape(dim, 4, k) + self._opt_pos

    @functools.cached_property
    def _der(self) -> np.ndarray:
        """Velocity (3) and padded acceleration (3) control points of x_d, (dim, 6, K), optimal time."""
        return self._spline_der + self._opt_der

    @functools.cached_property
    def ctrl(self) -> np.ndarray:
        """Bezier control points of ``x_d = x_o + D`` on each interval, (K, 4, dim) (task units)."""
        return self._pos.transpose(2, 1, 0)

    @functools.cached_property
    def _axis(self) -> np.ndarray:
        k = self.xd_bound.size
        axis = np.maximum.reduce(np.abs(self._der).reshape(self.dim, 2, 3, k), axis=2)
        s = self.time_scale
        if s != 1.0:
            axis = axis * np.array([[1.0 / s], [1.0 / s**2]])
        # |v_i| <= ||v||: the per-axis bound never needs to exceed the norm bound.
        return np.minimum(axis, np.stack([self.xd_bound, self.xdd_bound]))

    @property
    def xd_bound_axis(self) -> np.ndarray:
        """Per-axis upper bounds of ``|xd_d,i|`` on each interval, (K, dim) (units/s).

        The control-point bound of the combined cubic ``x_o + D`` on the interval (P20
        applied to the sum, so no triangle inequality between the two parts), capped by
        :attr:`xd_bound`; never looser than the norm bound, usually much tighter.
        """
        return self._axis[:, 0].T

    @property
    def xdd_bound_axis(self) -> np.ndarray:
        """Per-axis upper bounds of ``|xdd_d,i|`` on each interval, (K, dim) (units/s^2)."""
        return self._axis[:, 1].T

    @functools.cached_property
    def x_range(self) -> np.ndarray:
        """Lower/upper bounds of each coordinate on each interval, (K, dim, 2) (task units).

        Convex hull of the combined control points (valid for the Hermite cubic plus spline).
        """
        pos = self._pos
        return np.array([np.minimum.reduce(pos, axis=1), np.maximum.reduce(pos, axis=1)]).transpose(2, 1, 0)

    @functools.cached_property
    def spline_ctrl(self) -> np.ndarray:
        """Bezier control points of the deformation ``D`` on each segment, (m, 4, dim)."""
        return (self._segment_map @ self._inputs).reshape(-1, 4, self.dim)

    @property
    def duration(self) -> float:
        """Motion time in s."""
        return float(self.t_grid[-1] - self.t_grid[0])

    @property
    def dim(self) -> int:
        """Task-space dimension."""
        return int(self._inputs.shape[1])

    @property
    def n_intervals(self) -> int:
        """Number K of superimposed intervals."""
        return int(self.xd_bound.size)

    def _locate(self, t, grid: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        t = np.atleast_1d(finite_array("t", t))
        if t.ndim != 1:
            raise InputError(f"t must be 1-D, got shape {t.shape}")
        tol = 1e-9 * (grid[-1] - grid[0])
        if t.size and (t.min() < grid[0] - tol or t.max() > grid[-1] + tol):
            raise InputError(
                f"t must lie in [{grid[0]}, {grid[-1]}] s (the deformed motion), got [{t.min()}, {t.max()}]"
            )
        k = np.clip(np.searchsorted(grid, t, side="right") - 1, 0, grid.size - 2)
        h = grid[k + 1] - grid[k]
        u = np.clip((t - grid[k]) / h, 0.0, 1.0)
        return k, u, h

    @staticmethod
    def _cubic(c: np.ndarray, u: np.ndarray, h: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        u = u[:, None]
        v = 1.0 - u
        x = v**3 * c[:, 0] + 3 * u * v * v * c[:, 1] + 3 * u * u * v * c[:, 2] + u**3 * c[:, 3]
        d1 = np.diff(c, axis=1)
        xd = 3.0 * (v * v * d1[:, 0] + 2 * u * v * d1[:, 1] + u * u * d1[:, 2]) / h[:, None]
        d2 = np.diff(d1, axis=1)
        xdd = 6.0 * (v * d2[:, 0] + u * d2[:, 1]) / (h * h)[:, None]
        return x, xd, xdd

    def evaluate(self, t) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Position, velocity and acceleration at times ``t``.

        Parameters
        ----------
        t : array_like, shape (M,)
            Times in s inside ``[t_grid[0], t_grid[-1]]``.

        Returns
        -------
        x, xd, xdd : numpy.ndarray, each shape (M, dim)
            Units, units/s, units/s^2.
        """
        k, u, _ = self._locate(t, self.t_grid)
        c = self._pos[:, :, k]  # (dim, 4, M) positions; velocity, acceleration below
        e = self._der[:, :, k]
        u = u[None, :]
        v = 1.0 - u
        # Velocity and acceleration come from their own control points (computed on the
        # parent intervals), not from differences of positions over a possibly tiny interval.
        x = v**3 * c[:, 0] + 3 * u * v * v * c[:, 1] + 3 * u * u * v * c[:, 2] + u**3 * c[:, 3]
        xd = v * v * e[:, 0] + 2 * u * v * e[:, 1] + u * u * e[:, 2]
        xdd = v * e[:, 3] + u * e[:, 4]
        s = self.time_scale
        return x.T, xd.T / s, xdd.T / (s * s)

    def evaluate_deformation(self, t) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The spline part ``D``, ``D'``, ``D''`` alone at times ``t`` (M,); each (M, dim)."""
        k, u, h = self._locate(t, self.knots)
        return self._cubic(self.spline_ctrl[k], u, h)

    def sample(self, rate_hz: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Sample at a fixed rate, both ends included.

        Parameters
        ----------
        rate_hz : float
            Sampling rate in Hz (> 0).

        Returns
        -------
        t : numpy.ndarray, shape (M,)
        x, xd, xdd : numpy.ndarray, each shape (M, dim)
        """
        if not (np.isfinite(rate_hz) and rate_hz > 0):
            raise InputError(f"rate_hz must be a positive number, got {rate_hz}")
        t0, t1 = self.t_grid[0], self.t_grid[-1]
        n = int(np.floor((t1 - t0) * rate_hz + 1e-9)) + 1
        t = t0 + np.arange(n) / rate_hz
        if t[-1] < t1 - 1e-12 * max(1.0, t1 - t0):
            t = np.append(t, t1)
        x, xd, xdd = self.evaluate(t)
        return t, x, xd, xdd


def retimed_durations(h, rates) -> np.ndarray:
    """The interval durations of :func:`retime`: ``h_k / L(r_k, r_{k+1})``, ``L`` the logarithmic
    mean ``(b - a) / ln(b / a)`` (the time the rate linear in path time takes over the interval).

    Parameters
    ----------
    h : array_like, shape (K,)
        The source's interval durations (s).
    rates : array_like, shape (K + 1,)
        Positive path rates at the grid points.
    """
    h = np.asarray(h, dtype=float)
    r = np.asarray(rates, dtype=float)
    a, b = r[:-1], r[1:]
    with np.errstate(divide="ignore", invalid="ignore"):
        m = (b - a) / (np.log(b) - np.log(a))
    return h / np.where(np.abs(b - a) <= 1e-12 * a, a, m)


@dataclass(frozen=True, eq=False)
class RetimedTrajectory:
    """A trajectory retimed non-uniformly along its path (:func:`retime`): piecewise cubic on
    its own grid, C1, with the same interface as :class:`DeformedTrajectory` for the check
    and the executor (``t_grid``, ``ctrl``, the bounds, :meth:`evaluate`, :meth:`sample`).

    What the checker bounds is what :meth:`evaluate` returns: the cubic Bezier pieces
    ``ctrl`` on ``t_grid``, velocity and acceleration their time derivatives.

    Attributes
    ----------
    t_grid : numpy.ndarray, shape (K + 1,)
        The grid in s (one interval per interval of the source).
    ctrl : numpy.ndarray, shape (K, 4, dim)
        Bezier control points of each interval (task units).
    rates : numpy.ndarray, shape (K + 1,)
        The path rates ``dtau / dt`` at the grid points (1: the source's speed there).
    source : DeformedTrajectory or RetimedTrajectory
        The trajectory retimed.
    time_scale : float
        ``duration / source duration`` times the source's own ``time_scale``: the mean
        time scale (for a uniform retiming the time scale itself).
    """

    t_grid: np.ndarray
    ctrl: np.ndarray
    rates: np.ndarray
    source: object = field(repr=False)
    time_scale: float = 1.0

    @functools.cached_property
    def _h(self) -> np.ndarray:
        return np.diff(self.t_grid)

    @functools.cached_property
    def _vel(self) -> np.ndarray:
        """Velocity control points per interval, (K, 3, dim), units/s."""
        return derivative_control_points(self.ctrl, 1, self._h)

    @functools.cached_property
    def _acc(self) -> np.ndarray:
        """Acceleration control points per interval, (K, 2, dim), units/s^2."""
        return derivative_control_points(self.ctrl, 2, self._h)

    @functools.cached_property
    def xd_bound(self) -> np.ndarray:
        """Upper bound of ``||xd||_2`` on each interval, (K,): the control points' largest norm."""
        return _norm_rows(self._vel)

    @functools.cached_property
    def xdd_bound(self) -> np.ndarray:
        """Upper bound of ``||xdd||_2`` on each interval, (K,) (exact: the acceleration is linear)."""
        return _norm_rows(self._acc)

    @functools.cached_property
    def xd_bound_axis(self) -> np.ndarray:
        """Exact per-axis ``max |xd_i|`` on each interval, (K, dim)."""
        return quadratic_abs_max(self._vel)

    @functools.cached_property
    def xdd_bound_axis(self) -> np.ndarray:
        """Exact per-axis ``max |xdd_i|`` on each interval, (K, dim)."""
        return np.abs(self._acc).max(axis=1)

    @functools.cached_property
    def x_range(self) -> np.ndarray:
        """Lower/upper bounds of each coordinate on each interval, (K, dim, 2): the control points' hull."""
        return np.stack([self.ctrl.min(axis=1), self.ctrl.max(axis=1)], axis=-1)

    @property
    def duration(self) -> float:
        """Motion time in s."""
        return float(self.t_grid[-1] - self.t_grid[0])

    @property
    def dim(self) -> int:
        return int(self.ctrl.shape[2])

    @property
    def n_intervals(self) -> int:
        return int(self.ctrl.shape[0])

    _locate = DeformedTrajectory._locate
    _cubic = staticmethod(DeformedTrajectory._cubic)
    sample = DeformedTrajectory.sample

    def evaluate(self, t) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Position, velocity and acceleration at times ``t`` (M,) inside the motion: each (M, dim)."""
        k, u, h = self._locate(t, self.t_grid)
        return self._cubic(self.ctrl[k], u, h)


def retime(trajectory, rates) -> RetimedTrajectory:
    """The trajectory moved along its own path at the path rates ``rates`` (a time warp).

    The path is the source's ``x(tau)`` (piecewise cubic on ``t_grid``, C1).  The warp
    ``tau(t)`` has the rate ``r = dtau / dt`` linear in ``tau`` between grid points, through
    ``rates[j]`` at grid point ``j``, so interval ``k`` lasts ``h_k / L(r_k, r_{k+1})`` (``L`` the
    logarithmic mean).  Each interval becomes the cubic Hermite piece through the warped
    motion's grid states: the source's position at the grid point and its velocity times
    ``r_j`` (the grid points' positions are kept, the path between them is the Hermite cubic's,
    equal to the source's where the rate is constant: uniform rates ``1 / sigma`` give the
    source slowed uniformly by ``sigma``).  The result is C1 (one velocity per grid point) and
    its boundary velocities are the source's times ``rates[0]`` and ``rates[-1]``: rates 1 at
    the ends keep them.

    Parameters
    ----------
    trajectory : DeformedTrajectory or RetimedTrajectory
        Anything with ``t_grid`` (K + 1,) and ``ctrl`` (K, 4, dim), C1.
    rates : array_like, shape (K + 1,)
        Positive path rates at the grid points.

    Returns
    -------
    RetimedTrajectory
    """
    t = np.asarray(trajectory.t_grid, dtype=float)
    c = np.asarray(trajectory.ctrl, dtype=float)
    r = finite_array("rates", rates, shape=(t.size,))
    if not r.min() > 0:
        raise InputError(f"rates must be positive, got min {r.min()}")
    h = np.diff(t)
    # The source's velocity at each grid point (its right piece; the last point's left one).
    v = np.concatenate([3.0 * (c[:, 1] - c[:, 0]) / h[:, None], 3.0 * (c[-1:, 3] - c[-1:, 2]) / h[-1:, None]])
    v = v * r[:, None]
    h_new = retimed_durations(h, r)
    ctrl = hermite_to_bezier(c[:, 0], v[:-1], c[:, 3], v[1:], h_new)
    t_new = t[0] + np.concatenate([[0.0], np.cumsum(h_new)])
    scale = float(getattr(trajectory, "time_scale", 1.0)) * (t_new[-1] - t_new[0]) / (t[-1] - t[0])
    return RetimedTrajectory(t_grid=t_new, ctrl=ctrl, rates=r, source=trajectory, time_scale=scale)


def _norm_rows(a: np.ndarray) -> np.ndarray:
    """Max over control points of the Euclidean norm over the last axis: (K, c, dim) -> (K,)."""
    return np.sqrt(np.einsum("kcd,kcd->kc", a, a)).max(axis=1)


def _stack_rows(parent: np.ndarray, h_parent: np.ndarray, index: np.ndarray, u0: np.ndarray, u1: np.ndarray) -> np.ndarray:
    """Stacked rows of cubic pieces restricted to sub-intervals.

    Parameters
    ----------
    parent : numpy.ndarray, shape (P, 4, c)
        Cubic Bezier control points on the parent intervals.
    h_parent : numpy.ndarray, shape (P,)
        Parent interval durations in s.
    index, u0, u1 : numpy.ndarray, shape (K,)
        Parent of each sub-interval and its normalised ends in that parent.

    Returns
    -------
    numpy.ndarray, shape (K, 10, c)
        Positions (4 rows), velocity (3) and acceleration (2, the last repeated) control
        points in time units.  The derivative curves are formed on the parents and then
        restricted: restriction leaves the values of a function of time unchanged, and
        differencing positions over a short sub-interval would lose ``eps / h^2``.
    """
    d1 = derivative_control_points(parent, 1, h_parent)
    d2 = derivative_control_points(parent, 2, h_parent)
    pos = restriction_matrices(3, u0, u1) @ parent[index]
    vel = restriction_matrices(2, u0, u1) @ d1[index]
    acc = restriction_matrices(1, u0, u1) @ d2[index]
    return np.concatenate([pos, vel, acc, acc[:, -1:]], axis=1)


#: Rows (start, goal, start_vel, goal_vel) -> the deformation's order (start, v0, goal, v1).
_DEFORM_ORDER = np.array([0, 2, 1, 3])


class SplineDeformer:
    """The spline deformation of one optimal trajectory, with everything call-independent precomputed.

    Construct once per library entry (and segment count); :meth:`deform` then costs one
    small matrix product and a dozen vectorised reductions over the K intervals.
    Parameters are those of :func:`spline_deformation` without the boundary values.

    Parameters
    ----------
    t_opt : array_like, shape (n,)
        Collocation grid in s, strictly increasing (``t_opt[0]`` may be non-zero).
    x_opt, xd_opt : array_like, shape (n, dim)
        Positions and velocities at the grid points; between them the optimal trajectory is
        the cubic Hermite through ``(x_j, xd_j)`` and ``(x_{j+1}, xd_{j+1})``.
    xdd_opt : array_like, shape (n, dim), optional
        Accelerations at the grid points, checked for shape only (the Hermite cubic defines
        the acceleration used in bounds).
    segments : int
        Number ``m >= 1`` of equal deformation segments.
    xd_bound, xdd_bound : array_like, shape (n-1,), optional
        Stored offline per-interval sup of ``||xd_o||_2`` and ``||xdd_o||_2``; ``None``
        computes them here (``xdd``: exact, it is linear; ``xd``: the smaller of the
        control-point bound and the norm of the exact per-axis sup).

    Attributes
    ----------
    grid : deformopt.bernstein.SuperimposedGrid
        Superimposed grid in the optimal trajectory's time.
    knots : numpy.ndarray, shape (m + 1,)
        Segment knots in the optimal trajectory's time.
    """

    def __init__(self, t_opt, x_opt, xd_opt, xdd_opt=None, *, segments: int = 1, xd_bound=None, xdd_bound=None):
        t = increasing_grid("t_opt", t_opt)
        n = t.size
        x = finite_array("x_opt", x_opt)
        if x.ndim != 2 or x.shape[0] != n:
            raise InputError(f"x_opt must have shape ({n}, dim) to match t_opt, got {x.shape}")
        dim = x.shape[1]
        xd = finite_array("xd_opt", xd_opt, shape=(n, dim))
        if xdd_opt is not None:
            finite_array("xdd_opt", xdd_opt, shape=(n, dim))
        if int(segments) != segments or segments < 1:
            raise InputError(f"segments must be a positive integer, got {segments!r}")
        m = int(segments)
        self.t_opt, self.x_opt, self.xd_opt, self.segments, self.dim = t, x, xd, m, dim
        span = t[-1] - t[0]
        self.knots = t[0] + span * np.arange(m + 1) / m
        grid = superimposed_grid(t, self.knots)
        self.grid = grid
        h = np.diff(grid.t)
        k = h.size
        self._k = k

        # Offline part: the optimal Hermite cubic restricted to every superimposed interval.
        herm = hermite_to_bezier(x[:-1], xd[:-1], x[1:], xd[1:], np.diff(t))
        u0, u1 = grid.local(t, grid.opt_interval)
        c_opt = _stack_rows(herm, np.diff(t), grid.opt_interval, u0, u1)  # (K, 10, dim)
        xd_axis = quadratic_abs_max(c_opt[:, 4:7])
        if xd_bound is None:
            xd_off = np.minimum(_norm_rows(c_opt[:, 4:7]), np.linalg.norm(xd_axis, axis=1))
        else:
            xd_off = finite_array("xd_bound", xd_bound, shape=(n - 1,))[grid.opt_interval]
        if xdd_bound is None:
            xdd_off = _norm_rows(c_opt[:, 7:])  # linear: the control-point bound is exact
        else:
            xdd_off = finite_array("xdd_bound", xdd_bound, shape=(n - 1,))[grid.opt_interval]
        # Internal layout (dim, 10, K): K is contiguous, so every reduction below runs over
        # contiguous rows (a reduction over a short middle axis costs ~10x more in numpy).
        c_opt = c_opt.transpose(2, 1, 0)
        self._opt_pos = np.ascontiguousarray(c_opt[:, _POS])
        self._opt_der = np.ascontiguousarray(c_opt[:, _DER])
        self._off = np.stack([xd_off, xdd_off])  # (2, K)
        self._base = np.stack([x[0], xd[0], x[-1], xd[-1]])

        # Online part: linear maps from the boundary changes to the restricted spline's
        # control points and their scaled differences, stacked so a call is one product.
        s0, s1 = grid.local(self.knots, grid.segment)
        self._x_at_knots = self.optimal_positions(self.knots[1:-1])
        self._maps = {}
        for with_via in (False, True) if m > 1 else (False,):
            seg = _segment_map(m, span, with_via)  # (m, 4, n_in)
            w = _stack_rows(seg, np.full(m, span / m), grid.segment, s0, s1)  # (K, 10, n_in)
            wt = w.transpose(2, 1, 0)  # (n_in, 10, K)
            # Only the derivative rows are needed for the norm bounds; positions are lazy.
            der = np.ascontiguousarray(wt[:, _DER].reshape(wt.shape[0], 6 * k))
            pos = np.ascontiguousarray(wt[:, _POS].reshape(wt.shape[0], 4 * k))
            self._maps[with_via] = (der, pos, seg.reshape(m * 4, -1))
        logger.debug("spline deformer: n=%d, m=%d, K=%d intervals, dim=%d", n, m, k, dim)

    def optimal_positions(self, times) -> np.ndarray:
        """The optimal trajectory (cubic Hermite between grid points) at given times.

        Parameters
        ----------
        times : array_like, shape (M,)
            Times in s inside ``[t_opt[0], t_opt[-1]]`` (the optimal trajectory's own time).

        Returns
        -------
        numpy.ndarray, shape (M, dim)
        """
        t, x, xd = self.t_opt, self.x_opt, self.xd_opt
        times = np.atleast_1d(finite_array("times", times))
        j = np.clip(np.searchsorted(t, times, side="right") - 1, 0, t.size - 2)
        h = t[j + 1] - t[j]
        u = ((times - t[j]) / h)[:, None]
        h00, h10, h01, h11 = 2 * u**3 - 3 * u**2 + 1, u**3 - 2 * u**2 + u, -2 * u**3 + 3 * u**2, u**3 - u**2
        return h00 * x[j] + h10 * h[:, None] * xd[j] + h01 * x[j + 1] + h11 * h[:, None] * xd[j + 1]

    def deform(self, start, goal, start_vel=None, goal_vel=None, *, via=None, duration=None) -> DeformedTrajectory:
        """Deform to new boundary values; see :func:`spline_deformation` for the parameters."""
        dim = self.dim
        sigma = 1.0
        if duration is not None:
            if not (np.isfinite(duration) and duration > 0):
                raise InputError(f"duration must be a positive number of seconds, got {duration!r}")
            sigma = float(duration) / (self.t_opt[-1] - self.t_opt[0])
        xd = self.xd_opt
        # Velocities are given in the output time; the deformation lives in the optimal time.
        # A None velocity enters as the optimal one itself, so its change is exactly zero.
        try:
            v0 = xd[0] if start_vel is None else sigma * np.asarray(start_vel, dtype=float)
            v1 = xd[-1] if goal_vel is None else sigma * np.asarray(goal_vel, dtype=float)
            r = np.array([start, v0, goal, v1], dtype=float)
        except (TypeError, ValueError):
            r = None
        # One scalar check: any NaN/inf entry makes the sum non-finite.
        if r is None or r.shape != (4, dim) or not math.isfinite(r.sum()):
            for name, value in (("start", start), ("start_vel", start_vel), ("goal", goal), ("goal_vel", goal_vel)):
                if value is not None:
                    finite_array(name, value, shape=(dim,))
            raise InputError(f"start, goal, start_vel, goal_vel must be finite vectors of shape ({dim},)")
        return self._deform(r, sigma, via)

    def deform_states(self, states: np.ndarray, duration=None) -> DeformedTrajectory:
        """:meth:`deform` for boundary states the caller has validated: ``states`` (4, dim)
        finite rows start, goal, start_vel, goal_vel (output time), ``duration`` None or a
        positive number of seconds (the online path's entry: no second validation)."""
        sigma = 1.0 if duration is None else float(duration) / (self.t_opt[-1] - self.t_opt[0])
        r = states.take(_DEFORM_ORDER, axis=0)
        if sigma != 1.0:
            r[1::2] *= sigma
        return self._deform(r, sigma, None)

    def _deform(self, r: np.ndarray, sigma: float, via) -> DeformedTrajectory:
        """The deformation for validated inputs ``r`` (4, dim; rows start, start velocity, goal,
        goal velocity in the optimal time; overwritten) at time scale ``sigma``."""
        dim, k = self.dim, self._k
        r -= self._base
        if via is not None:
            if self.segments < 2:
                raise InputError("via points sit at the interior knots: use segments >= 2 to pass via points")
            r = np.vstack([r, finite_array("via", via, shape=(self.segments - 1, dim)) - self._x_at_knots])
        der, pos, seg = self._maps[via is not None]
        fast = _native.helpers() if via is None else None
        ctrl = None
        if fast is not None:  # the products below and the control points in one compiled call
            dd, online, ctrl = np.empty((dim, 6, k)), np.empty((2, k)), np.empty((k, 4, dim))
            fast.deform(r, der, pos, self._opt_pos, dd, online, ctrl)
        else:
            dd = (r.T @ der).reshape(dim, 6, k)  # the spline's velocity and acceleration rows
            online = np.sqrt(np.maximum.reduce(np.square(dd).sum(axis=0).reshape(2, 3, k), axis=1))
        offline = self._off
        t_grid, knots = self.grid.t, self.knots
        if sigma != 1.0:
            scale = np.array([[1.0 / sigma], [1.0 / sigma**2]])
            online, offline = online * scale, offline * scale
            t_grid = t_grid[0] + sigma * (t_grid - t_grid[0])
            knots = knots[0] + sigma * (knots - knots[0])
        total = offline + online
        out = DeformedTrajectory(
            t_grid=t_grid,
            knots=knots,
            time_scale=sigma,
            xd_bound=total[0],
            xdd_bound=total[1],
            xd_bound_offline=offline[0],
            xdd_bound_offline=offline[1],
            xd_bound_online=online[0],
            xdd_bound_online=online[1],
            _spline_der=dd,
            _position_map=pos,
            _opt_pos=self._opt_pos,
            _opt_der=self._opt_der,
            _segment_map=seg,
            _inputs=r,
        )
        if ctrl is not None:  # the lazy control points, already computed
            out.__dict__["ctrl"] = ctrl
            out.__dict__["_pos"] = ctrl.transpose(2, 1, 0)
        return out


def spline_deformation(
    t_opt,
    x_opt,
    xd_opt,
    xdd_opt=None,
    *,
    start,
    goal,
    start_vel=None,
    goal_vel=None,
    segments: int = 1,
    xd_bound=None,
    xdd_bound=None,
    via=None,
    duration=None,
) -> DeformedTrajectory:
    """Closed-form LTE deformation: translation plus cubic Bernstein spline, with bounds.

    The deformed trajectory is ``x_d(t) = x_o(t) + D(t)`` where ``x_o`` is the optimal
    trajectory (cubic Hermite between its grid points) and ``D`` the C2 cubic spline on
    ``segments`` equal segments with the changes of boundary position and velocity, through
    the via points at the interior knots when given (otherwise ``D`` is the single cubic
    of method.md section 4, merely split at the knots, which tightens nothing in ``D`` but
    adds knots to the superimposed grid).  Bounds per superimposed interval follow (P20).

    Parameters
    ----------
    t_opt : array_like, shape (n,)
        Optimal trajectory's collocation grid in s (strictly increasing).
    x_opt, xd_opt : array_like, shape (n, dim)
        Positions (task units) and velocities (units/s) at the grid points.
    xdd_opt : array_like, shape (n, dim), optional
        Accelerations at the grid points (shape-checked, informational).
    start, goal : array_like, shape (dim,)
        New boundary positions.
    start_vel, goal_vel : array_like, shape (dim,), optional
        New boundary velocities in the output time (units/s); ``None`` keeps the optimal
        trajectory's (``xd_opt[0] / sigma``, ``xd_opt[-1] / sigma``).
    segments : int
        Number of equal deformation segments, ``>= 1``.
    xd_bound, xdd_bound : array_like, shape (n-1,), optional
        Stored offline per-interval sup of ``||xd_o||_2``, ``||xdd_o||_2`` (units/s, units/s^2,
        in the optimal trajectory's own time); ``None`` computes them from the Hermite cubic.
    via : array_like, shape (segments-1, dim), optional
        Positions the deformed trajectory must pass at the interior knots.
    duration : float, optional
        Motion time in s; ``None`` keeps the optimal trajectory's.  Time is rescaled
        uniformly about ``t_opt[0]`` (velocity bounds scale by ``1/sigma``, acceleration
        bounds by ``1/sigma**2``, ``sigma = duration / (t_opt[-1] - t_opt[0])``).

    Returns
    -------
    DeformedTrajectory

    Raises
    ------
    deformopt.errors.InputError
        On NaN/inf, mismatched shapes, a non-increasing grid or a bad segment count.

    Notes
    -----
    Precomputation (superimposed grid, restriction matrices, offline bounds) is redone on
    every call here; build a :class:`SplineDeformer` once per library entry for the fast
    path.
    """
    return SplineDeformer(
        t_opt, x_opt, xd_opt, xdd_opt, segments=segments, xd_bound=xd_bound, xdd_bound=xdd_bound
    ).deform(start, goal, start_vel, goal_vel, via=via, duration=duration)
