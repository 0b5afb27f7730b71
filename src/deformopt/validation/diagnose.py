"""Learn which effect is missing: rank the vocabulary by held-out explained residual (issue 7).

For every effect of :data:`deformopt.models.EFFECTS` a *candidate* model (the robot with that
effect added, or its parameters re-identified when it is already present) is fitted to the
residual of the current model and scored on data it was not fitted on.

Fitting
-------
Joints are weighted by ``1 / noise_floor`` (maximum likelihood for independent Gaussian noise).
Samples where a joint moves slower than 3 % of its largest speed in the log are left out for that
joint, in fits and scores alike (:func:`moving_mask`): there friction is in its stick regime,
where no ``sign(qd)`` model holds while the joint sticks or chatters, and the sign of an estimated
velocity is unreliable.  Stribeck friction is still seen between that speed and a few times its
Stribeck velocity.

* Linear effects (``viscous_friction``, ``coulomb_friction``, ``armature``) — bounded linear least
  squares on ``robot.with_effect(name, <zeros>).regressor(name, q, qd, qdd)`` with the physical
  bounds (total friction and inertia >= 0).
* ``torque_gain`` — linear in ``1 / gain``: the corrected prediction is ``tau_model g0 / g``.
* ``payload`` — a point mass is linear in ``(m, m o_x, m o_y, m |o|^2)``; the regressors of
  offsets (0, 0), (+-1, 0), (0, 1) give the four columns, a linear fit starts a bounded
  ``scipy.optimize.least_squares`` on ``(m, o_x, o_y)``.
* ``stribeck_friction`` — per joint a grid over the Stribeck velocity (amplitude by least squares
  at each), then ``least_squares`` on ``(amplitude, velocity)``; the velocity is kept in
  ``[0.01, 0.5] max|qd|`` (a larger one is Coulomb friction, a smaller one is not resolved).
* ``joint_offset`` — Gauss–Newton: two linearised steps with the exact ``d tau / d q`` (casadi).
* ``actuator_delay`` — per joint, the model torque shifted in time; ``least_squares`` on the delay
  in ``[0, 0.1]`` s started from the linearised estimate ``<r, dtau/dt> / <dtau/dt, dtau/dt>``.

* ``coulomb_friction+viscous_friction`` (:data:`FRICTION`) — both frictions per joint in one
  bounded linear problem (tried only when the model has neither: otherwise the missing one is
  tried with the present one re-identified, which is the same fit).
* ``inertial_parameters`` — the rigid body's base parameters refitted, linear and unbounded
  (:mod:`deformopt.validation.inertial`): the nominal model from CAD is often the part that is
  wrong.  When it (or the composite friction) is confounded with a simpler significant candidate
  whose score is within :data:`BIC_MARGIN`, the simpler one is the verdict.

Search bounds are not physics (:func:`search_bounds`: a gain in [0.2, 5], delays up to 0.1 s,
offsets of 0.5 rad, a payload within reach, a Stribeck velocity in [0.01, 0.5] max|qd|).  A
candidate with a fitted value on one of them, on a joint where it is significant, is never the
verdict (:attr:`Candidate.at_bound`); when only such candidates explain anything the status is
:attr:`DiagnosisStatus.NOT_EXPLAINED` and the summary shows the parameter.

With the low-pass method (:mod:`deformopt.validation.signal`) every regressor and correction is
filtered as the measured torque was (the Stribeck curve and the delayed torque too), and the
filter's edge samples are masked out of every fit and score.

Every candidate is first fitted alone on the current model's residual.  An effect the model
already has is a candidate too: its parameters are re-identified.  A new effect is also tried with
the linear effects already in the model (e.g. a nominal viscous friction, or a Coulomb friction
added in the previous step) re-identified jointly (``refit_linear``), and compared with that
re-identification alone: an effect fitted before its correlated partner was known has absorbed
part of it, and only a joint fit lets the partner show, while the comparison credits the new
effect only with what it adds.  The better-scoring of the two tries is reported.

Held-out scoring
----------------
The log is cut into ``blocks`` contiguous blocks (default 8); a candidate is fitted on the even
blocks and scored on the odd ones.  Contiguous blocks, not random samples: residuals are
autocorrelated, and random samples would let a candidate fit the noise of its test neighbours.
Reported parameters are those of this fit.

* ``rms_after``: held-out residual RMS per joint with the candidate.
* ``score``: ``-dBIC`` on the held-out part against the reference (above),
  ``sum_j n log(mse_ref_j / mse_after_j) - k log(n dof)`` (``k`` parameters, ``n`` held-out
  samples): the log-likelihood gain minus the information criterion's price for extra
  parameters.  Ranking: highest score first.
* ``significant`` on joint ``j``: the held-out mean-square drop exceeds ``z`` (default 3) times
  its standard error *and* ``min_gain`` (default 0.1) noise-floor variances.  The drop is
  ``mean(rb^2 - ra^2) = mean(2 ra c + c^2)`` (``c`` the correction, ``ra`` the residual after);
  ``c^2`` is a deterministic function of the motion, so the standard error is that of the cross
  term ``2 ra c``, from the means of 16-64 contiguous sub-blocks (so autocorrelation counts).  A
  candidate is significant when it is so on at least one joint (its ``joints``) and its score is
  positive.  The verdict is the best significant candidate, or ``"none"``: a model that fits is
  not "improved" with spurious effects.

Logs longer than :data:`MAX_SAMPLES` (8000) samples are decimated to that many evenly spaced
samples after the derivative filter has used the full rate (see :mod:`._model`), which bounds the
run time whatever the log's length.

Confounding
-----------
Two significant candidates whose held-out torque corrections have a correlation above
``confound`` (default 0.9) cannot be told apart on this log; :data:`SEPARATING_MOTION` says which
motion would separate them.
"""

from __future__ import annotations

import enum
import logging
from dataclasses import dataclass, field

import casadi as ca
import numpy as np
from scipy.optimize import least_squares, lsq_linear

from ..errors import InputError
from ..models.effects import EFFECTS
from ..models.robot import Robot
from .inertial import INERTIAL, PARAMETER_NAMES, base_columns, inertial_regressor
from ._model import Prepared, delay_of, gain_of, lead, noise_floor, predict, prepare, shift
from .compare import ComparisonReport, CompareSettings, evaluate
from .log import MeasurementLog
from .signal import SignalSettings

__all__ = [
    "CANDIDATES",
    "COMPOSITES",
    "FRICTION",
    "SEPARATING_MOTION",
    "Candidate",
    "Confounded",
    "Diagnosis",
    "DiagnosisStatus",
    "DiagnoseSettings",
    "LINEAR_EFFECTS",
    "MAX_SAMPLES",
    "diagnose",
    "held_out_rms",
    "moving_mask",
    "search_bounds",
    "split_parameters",
]

logger = logging.getLogger(__name__)

_MAX_DELAY = 0.1  # s
_MIN_SPEED = 1e-4  # rad/s
_MAX_OFFSET = 0.5  # rad
_GAIN_RANGE = (0.2, 5.0)
_PAYLOAD_NFEV = 40  # a payload the log lacks leaves its offset flat: the fit would wander

SEPARATING_MOTION = {
    frozenset({"coulomb_friction", "stribeck_friction"}): "slow passes through zero speed (|qd| below and above the Stribeck speed) and some fast ones",
    frozenset({"coulomb_friction", "viscous_friction"}): "constant-speed moves at several different speeds in both directions",
    frozenset({"viscous_friction", "stribeck_friction"}): "constant-speed moves at several speeds, including very slow ones",
    frozenset({"viscous_friction", "actuator_delay"}): "a multi-frequency excitation (several harmonics): a delay grows with frequency, viscous friction does not",
    frozenset({"armature", "torque_gain"}): "fast accelerations at constant speed against large gravity or Coriolis torques (gain scales all torque, armature only acceleration)",
    frozenset({"armature", "payload"}): "accelerations in several poses (a payload's inertia changes with the pose, armature does not)",
    frozenset({"payload", "joint_offset"}): "slow motion through many poses with different accelerations",
    frozenset({"payload", "torque_gain"}): "slow motion through many poses and fast accelerations",
    frozenset({"armature", "actuator_delay"}): "accelerations of different frequency content",
    frozenset({"joint_offset", "torque_gain"}): "slow motion through many poses, held still at a few",
}
"""For pairs of effects: a motion that tells them apart."""


class DiagnosisStatus(enum.Enum):
    EFFECT_MISSING = "effect missing"
    MODEL_FITS = "model fits"
    NOT_EXPLAINED = "the vocabulary does not explain the residual"


@dataclass(frozen=True)
class DiagnoseSettings:
    """Settings of :func:`diagnose` (module docstring).

    Attributes
    ----------
    blocks : int
        Contiguous blocks (even: fit, odd: score).
    z : float
        Significance in standard errors of the held-out mean-square drop.
    min_gain : float
        Minimum held-out mean-square drop, in noise-floor variances.
    confound : float
        Correlation above which two candidates are confounded.
    effects : tuple of str or None
        Candidates (default: the whole vocabulary).
    refit_linear : bool
        Re-identify the linear effects already in the model with every candidate.
    signal : SignalSettings
        The low-pass applied to both sides (:mod:`deformopt.validation.signal`).
    """

    blocks: int = 8
    z: float = 3.0
    min_gain: float = 0.1
    confound: float = 0.9
    effects: tuple | None = None
    refit_linear: bool = True
    signal: SignalSettings = SignalSettings()

    def __post_init__(self):
        if int(self.blocks) < 2 or int(self.blocks) % 2:
            raise InputError(f"blocks must be an even number >= 2, got {self.blocks}")
        unknown = set(self.effects or ()) - set(CANDIDATES)
        if unknown:
            raise InputError(f"unknown candidate(s) {sorted(unknown)}; known: {list(CANDIDATES)}")


@dataclass(frozen=True, eq=False)
class Candidate:
    """One candidate effect, fitted on the even blocks and scored on the odd ones.

    Attributes
    ----------
    effect : str
    joints : tuple of int
        1-based joints where the improvement is significant.
    parameters : dict
        The effect's parameters (keyed as in robot descriptions; ``robot.with_effect(effect, **parameters)``).
    uncertainty : dict
        One standard deviation of each parameter (same keys; NaN where not identifiable).
    rms_after : (dof,) array, N m
        Held-out residual RMS with the candidate.
    gain : (dof,) array, N m^2
        Held-out mean-square drop per joint.
    gain_se : (dof,) array, N m^2
        Its standard error.
    score : float
        ``-dBIC`` on the held-out part (higher is better).
    significant : bool
    n_params : int
    refitted : dict
        Linear effects already in the model, re-identified with the candidate: effect -> parameters.
    correction : (M, dof) array, N m
        The candidate's torque correction on the held-out samples.
    at_bound : tuple of str
        Fitted values on a search bound (:func:`search_bounds`), e.g. ``"gain[1]=5 (search bound 5)"``:
        such a candidate is never the verdict.
    """

    effect: str
    joints: tuple
    parameters: dict
    uncertainty: dict
    rms_after: np.ndarray
    gain: np.ndarray
    gain_se: np.ndarray
    score: float
    significant: bool
    n_params: int
    refitted: dict = field(default_factory=dict)
    correction: np.ndarray = field(default=None, repr=False)
    at_bound: tuple = ()

    def to_json(self) -> dict:
        return {
            "at_bound": list(self.at_bound),
            "effect": self.effect,
            "joints": [int(j) for j in self.joints],
            "parameters": _jsonable(self.parameters),
            "rms_after": [_number(v) for v in self.rms_after],
            "score": _number(self.score),
            "significant": bool(self.significant),
            "uncertainty": _jsonable(self.uncertainty),
            "refitted": {k: _jsonable(v) for k, v in self.refitted.items()},
        }


@dataclass(frozen=True)
class Confounded:
    """Two candidates this log cannot tell apart."""

    effects: tuple
    correlation: float
    separating_motion: str


@dataclass(frozen=True, eq=False)
class Diagnosis:
    """Ranked candidates and the verdict.

    Attributes
    ----------
    robot : str
    dof : int
    status : DiagnosisStatus
    verdict : str
        The best significant effect, or ``"none"``.
    rms_before : (dof,) array, N m
        Held-out residual RMS of the current model.
    noise_floor : (dof,) array, N m
    ranking : tuple of Candidate
        Best first.
    confounded : tuple of Confounded
    comparison : ComparisonReport
        The current model on the whole log.
    """

    robot: str
    dof: int
    status: DiagnosisStatus
    verdict: str
    rms_before: np.ndarray
    noise_floor: np.ndarray
    ranking: tuple
    confounded: tuple
    comparison: ComparisonReport = field(repr=False)

    def candidate(self, effect: str) -> Candidate:
        for c in self.ranking:
            if c.effect == effect:
                return c
        raise InputError(f"{effect!r} was not a candidate; candidates: {[c.effect for c in self.ranking]}")

    def to_json(self) -> dict:
        """The ``deformopt diagnose --json`` object (issue 7 contract, plus ``confounded``, ``status``
        (``effect_missing`` / ``model_fits`` / ``not_explained``), ``lowpass_hz`` and, per candidate,
        ``uncertainty``, ``refitted`` and ``at_bound``); strict JSON: a non-identifiable value is ``null``."""
        return {
            "robot": self.robot,
            "dof": int(self.dof),
            "rms_before": [_number(v) for v in self.rms_before],
            "noise_floor": [_number(v) for v in self.noise_floor],
            "ranking": [c.to_json() for c in self.ranking],
            "verdict": self.verdict,
            "status": self.status.name.lower(),
            "lowpass_hz": float(self.comparison.cutoff) if self.comparison.cutoff else None,
            "confounded": [
                {"effects": list(c.effects), "correlation": float(c.correlation), "separating_motion": c.separating_motion}
                for c in self.confounded
            ],
        }

    def summary(self) -> str:
        lines = [f"model {self.robot!r}: verdict {self.verdict!r} ({self.status.value})"]
        lines.append("held-out rms before: " + ", ".join(f"{v:.4g}" for v in self.rms_before) + " N m; noise floor: " + ", ".join(f"{v:.4g}" for v in self.noise_floor))
        for c in self.ranking:
            params = ", ".join(f"{k}={_fmt(v)}" for k, v in c.parameters.items())
            lines.append(
                f"  {c.effect:<18} score {c.score:10.1f}  {'SIGNIFICANT' if c.significant else 'not significant':<15} joints {list(c.joints)}  "
                f"rms after {', '.join(f'{v:.4g}' for v in c.rms_after)}  [{params}]"
            )
        for c in self.ranking:
            if c.significant and c.at_bound:
                lines.append(f"  {c.effect}: {'; '.join(c.at_bound)}: on its search bound, so not a verdict")
        if self.status is DiagnosisStatus.NOT_EXPLAINED:
            lines.append("  no candidate of the vocabulary explains the residual within its search bounds: the model lacks something "
                         "the vocabulary does not name (check the log's columns and units, the rigid-body description, the torque signal)")
        for c in self.confounded:
            lines.append(f"  confounded: {c.effects[0]} ~ {c.effects[1]} (correlation {c.correlation:.3f}); to separate: {c.separating_motion}")
        return "\n".join(lines)


def _fmt(v):
    return f"{v:.4g}" if np.ndim(v) == 0 else "[" + ", ".join(f"{x:.4g}" for x in np.ravel(v)) + "]"


def _number(x):
    """A JSON-safe float: ``None`` for NaN/inf (not identifiable), which strict JSON cannot hold."""
    x = float(x)
    return x if np.isfinite(x) else None


def _jsonable(d: dict) -> dict:
    return {k: (_number(v) if np.ndim(v) == 0 else [_number(x) for x in np.ravel(v)]) for k, v in d.items()}


# ------------------------------------------------------------------------------------------------
# fitting machinery
# ------------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class Context:
    """What every candidate fit needs: the prepared log, the base model and its residual."""

    robot: Robot
    data: Prepared
    predicted: np.ndarray  # (N, dof) base prediction (shifted)
    residual: np.ndarray  # (N, dof)
    sigma: np.ndarray  # (dof,) noise floor (weights)
    lead: np.ndarray  # (dof,) s
    mask: np.ndarray  # (N, dof) bool: samples used (not in the stick regime)
    cache: dict = field(default_factory=dict)  # regressors, shared by the fits of one call

    @property
    def weight(self) -> np.ndarray:
        """(N, dof) least-squares weights: ``mask / noise_floor``."""
        return self.mask / self.sigma

    def shifted(self, series):
        """A model torque or regressor as the log records it: delayed and filtered like the torque."""
        return self.data.filter(shift(self.data.t, series, self.lead))

    def key(self, name: str) -> tuple:
        """What a regressor of ``name`` depends on besides its own parameters."""
        offset = self.robot.effect("joint_offset").offset if self.robot.has_effect("joint_offset") else ()
        return (name, tuple(gain_of(self.robot)), tuple(np.ravel(offset)), tuple(self.lead))


def moving_mask(data: Prepared, fraction: float = 0.03) -> np.ndarray:
    """(N, dof) bool: joint ``j`` moves faster than ``fraction`` of its largest speed in the log (and 1e-4 rad/s)."""
    speed = np.abs(data.qd)
    # 1e-4 rad/s: below any encoder's resolution per second; a joint that never moves has no samples.
    mask = speed > np.maximum(fraction * np.max(speed, axis=0), _MIN_SPEED)
    mask[:, ~np.any(mask, axis=0)] = True  # a joint at rest all along: judge it on every sample
    return mask & data.core[:, None]  # the low-pass filter's edge samples are in no statistic


def context(robot: Robot, data: Prepared, sigma: np.ndarray | None = None, cache: dict | None = None, mask: np.ndarray | None = None) -> Context:
    predicted = predict(robot, data)
    residual = data.tau - predicted
    if sigma is None:
        sigma = noise_floor(robot, data, residual)[0]
    sigma = np.where(sigma > 0, sigma, 1e-12)
    mask = moving_mask(data) if mask is None else mask
    return Context(robot, data, predicted, residual, sigma, lead(robot, data), mask, {} if cache is None else cache)


@dataclass(frozen=True, eq=False)
class FitOutcome:
    """A candidate fitted on some rows: its effect parameters and the correction on all samples."""

    parameters: dict
    uncertainty: dict
    correction: np.ndarray  # (N, dof)
    n_params: int


def _score_covariance(jac: np.ndarray, res: np.ndarray, per_sample: int) -> np.ndarray:
    """Covariance of a least-squares estimate that stays honest on real logs.

    Parameters
    ----------
    jac : (R, p) array
        The (weighted) regressors or Jacobian of the residual.
    res : (R,) array
        The (weighted) residual at the estimate.
    per_sample : int
        Rows per log sample (``dof`` when the rows interleave joints, else 1), rows in time order.

    Returns
    -------
    (p, p) array
        ``B^-1 S B^-1`` with ``B = J^T J`` and ``S`` the Newey-West (Bartlett) long-run
        covariance of the per-sample score ``g_t = sum_j J_tj r_tj``.

    Notes
    -----
    A log's residual is neither white (filtered velocities and accelerations, unmodelled
    dynamics) nor of one variance (friction and quantisation errors cluster at velocity
    reversals), so ``s^2 (J^T J)^-1`` is too small.  The sandwich keeps the correlation across
    joints, the autocorrelation and the changing variance.  Its bandwidth is Andrews' (1991)
    AR(1) plug-in for the Bartlett kernel, ``1.1447 (alpha T)^(1/3)`` samples.  On ten simulated
    SCARA logs the Coulomb coefficients' errors have an RMS of 1.2 reported standard deviations
    (2.3 with the AR(1) variance inflation used before, which also read the interleaved joints
    as one series).
    """
    m = res.size // per_sample
    g = (jac * res[:, None]).reshape(m, per_sample, -1).sum(axis=1)
    x = g - g.mean(axis=0)
    rho = np.clip(np.sum(x[1:] * x[:-1], axis=0) / np.maximum(np.sum(x * x, axis=0), 1e-300), -0.99, 0.99)
    s4 = (np.mean(x * x, axis=0) * (1.0 - rho**2)) ** 2  # innovation variances, squared
    alpha = np.sum(4.0 * rho**2 * s4 / ((1.0 - rho) ** 6 * (1.0 + rho) ** 2)) / max(float(np.sum(s4 / (1.0 - rho) ** 4)), 1e-300)
    lags = int(min(np.ceil(1.1447 * (alpha * m) ** (1.0 / 3.0)), m - 1)) if m > 1 else 0
    S = g.T @ g
    for lag in range(1, lags + 1):
        G = g[lag:].T @ g[:-lag]
        S += (1.0 - lag / (lags + 1.0)) * (G + G.T)
    inv = np.linalg.pinv(jac.T @ jac)
    return inv @ S @ inv


def _linear_fit(ctx: Context, Y: np.ndarray, rows: np.ndarray, lb, ub, target=None):
    """Weighted bounded LS of ``target`` (default: the residual) on ``Y`` (N, dof, p) over ``rows``.

    Returns ``(theta, std)``.
    """
    target = ctx.residual if target is None else target
    w = ctx.weight[rows]
    A = (Y[rows] * w[:, :, None]).reshape(-1, Y.shape[2])
    b = (target[rows] * w).ravel()
    scale = np.linalg.norm(A, axis=0)
    # A column this much weaker than the strongest is not excited by the log (e.g. a joint that
    # never moves): its parameter is left unchanged and reported with NaN uncertainty.
    ok = scale > 1e-8 * max(float(scale.max()), 1e-300)
    theta = np.zeros(Y.shape[2])
    std = np.full(Y.shape[2], np.nan)
    if not np.any(ok):
        return theta, std
    As = A[:, ok] / scale[ok]
    lb = np.broadcast_to(np.asarray(lb, float), theta.shape)[ok] * scale[ok]
    ub = np.broadcast_to(np.asarray(ub, float), theta.shape)[ok] * scale[ok]
    sol = lsq_linear(As, b, bounds=(lb, ub), method="bvls" if As.shape[1] <= 8 else "trf")
    theta[ok] = sol.x / scale[ok]
    std[ok] = _std_errors(As, b - As @ sol.x, Y.shape[1]) / scale[ok]
    return theta, std


def _std_errors(jac: np.ndarray, res: np.ndarray, per_sample: int = 1) -> np.ndarray:
    """Standard deviations of a (linear or nonlinear) least-squares estimate (:func:`_score_covariance`)."""
    return np.sqrt(np.maximum(np.diag(_score_covariance(jac, res, per_sample)), 0.0))


def _regressor(robot: Robot, name: str, data: Prepared, **params) -> np.ndarray:
    model = robot if robot.has_effect(name) and not params else robot.with_effect(name, **params)
    return model.regressor(name, data.q, data.qd, data.qdd)


def _current(robot: Robot, name: str, key: str, default: np.ndarray) -> np.ndarray:
    if robot.has_effect(name):
        from ..models.effects import effect_dict

        return np.asarray(effect_dict(robot.effect(name))[key], float)
    return default


LINEAR_EFFECTS = {"viscous_friction": "coefficient", "coulomb_friction": "coefficient", "armature": "inertia"}
"""Effects fitted by bounded linear least squares on their regressors (parameter name)."""

FRICTION = "coulomb_friction+viscous_friction"
"""The candidate of Coulomb and viscous friction fitted together, per joint."""

COMPOSITES = {FRICTION: ("coulomb_friction", "viscous_friction")}
"""Candidates made of several linear effects fitted in one problem: name -> effects."""

CANDIDATES = (*EFFECTS, FRICTION, INERTIAL)
"""Everything :func:`diagnose` tries: the effect vocabulary, friction of both kinds together, and
the rigid body's inertial parameters (:mod:`deformopt.validation.inertial`)."""


def _linear_regressor(ctx: Context, name: str) -> np.ndarray:
    key = ctx.key(name)
    if key not in ctx.cache:
        extra = {} if ctx.robot.has_effect(name) else {LINEAR_EFFECTS[name]: 0.0}
        ctx.cache[key] = ctx.shifted(_regressor(ctx.robot, name, ctx.data, **extra))
    return ctx.cache[key]


def fit_linear_group(ctx: Context, rows: np.ndarray, names, target: np.ndarray | None = None) -> dict:
    """Several linear effects fitted together in one bounded least-squares problem.

    ``target`` defaults to the context's residual.  Returns effect name -> :class:`FitOutcome`
    (each with its own share of the correction).
    """
    n = ctx.robot.dof
    names = list(names)
    Ys = [_linear_regressor(ctx, e) for e in names]
    theta0 = [_current(ctx.robot, e, LINEAR_EFFECTS[e], np.zeros(n)) for e in names]
    Y = np.concatenate(Ys, axis=2)
    dtheta, std = _linear_fit(ctx, Y, rows, -np.concatenate(theta0), np.inf, target=target)
    out = {}
    for i, e in enumerate(names):
        sl = slice(i * n, (i + 1) * n)
        key = LINEAR_EFFECTS[e]
        out[e] = FitOutcome({key: theta0[i] + dtheta[sl]}, {key: std[sl]}, Ys[i] @ dtheta[sl], n)
    return out


def fit_linear_friction(ctx: Context, rows: np.ndarray, name: str) -> FitOutcome:
    """``viscous_friction`` / ``coulomb_friction`` / ``armature``: per-joint coefficient, total >= 0."""
    return fit_linear_group(ctx, rows, [name])[name]


def fit_torque_gain(ctx: Context, rows: np.ndarray) -> FitOutcome:
    n = ctx.robot.dof
    g0 = gain_of(ctx.robot)
    Y = np.zeros((ctx.data.n, n, n))
    Y[:, np.arange(n), np.arange(n)] = ctx.predicted
    # corrected prediction = predicted * g0 / g = predicted * (1 + c)
    lo, hi = g0 / _GAIN_RANGE[1] - 1.0, g0 / _GAIN_RANGE[0] - 1.0
    c, std_c = _linear_fit(ctx, Y, rows, lo, hi)
    gain = g0 / (1.0 + c)
    return FitOutcome({"gain": gain}, {"gain": g0 / (1.0 + c) ** 2 * std_c}, ctx.predicted * c, n)


def fit_payload(ctx: Context, rows: np.ndarray) -> FitOutcome:
    r = ctx.robot
    key = ctx.key("payload")
    if key not in ctx.cache:
        q, qd, qdd = ctx.data.q, ctx.data.qd, ctx.data.qdd
        f0, fp, fm, fy = (
            r.with_effect("payload", mass=0.0, offset=list(o)).regressor("payload", q, qd, qdd)[..., 0]
            for o in ((0.0, 0.0), (1.0, 0.0), (-1.0, 0.0), (0.0, 1.0))
        )
        Y1, Y3 = 0.5 * (fp - fm), 0.5 * (fp + fm) - f0
        # tau = m (Y0 + ox Y1 + oy Y2 + |o|^2 Y3)
        ctx.cache[key] = ctx.shifted(np.stack([f0, Y1, fy - f0 - Y3, Y3], axis=2))
    basis = ctx.cache[key]
    existing = ctx.shifted(r.effect_torque("payload", ctx.data.q, ctx.data.qd, ctx.data.qdd)) if r.has_effect("payload") else 0.0
    target = ctx.residual + existing
    lin, _ = _linear_fit(ctx, basis, rows, [0, -np.inf, -np.inf, -np.inf], np.inf, target=target)
    reach = float(np.sum(r.kinematics.link_lengths))
    m0 = max(lin[0], 1e-6)
    o0 = np.clip(lin[1:3] / m0, -0.9 * reach, 0.9 * reach) if lin[0] > 0 else np.zeros(2)
    w = ctx.weight[rows]
    B, T = basis[rows], target[rows]

    def fun(p):
        m, ox, oy = p
        pred = m * (B[..., 0] + ox * B[..., 1] + oy * B[..., 2] + (ox * ox + oy * oy) * B[..., 3])
        return ((T - pred) * w).ravel()

    # A payload the log does not have leaves the offsets flat (m -> 0): cap the evaluations.
    sol = least_squares(fun, [m0, *o0], bounds=([0.0, -reach, -reach], [np.inf, reach, reach]), x_scale=[max(m0, 1e-3), 0.05, 0.05], max_nfev=_PAYLOAD_NFEV)
    logger.debug("payload fit: %d evaluations", sol.nfev)
    m, ox, oy = sol.x
    std = _std_errors(sol.jac, sol.fun, r.dof)  # rows: samples x joints
    corr = m * (basis[..., 0] + ox * basis[..., 1] + oy * basis[..., 2] + (ox * ox + oy * oy) * basis[..., 3]) - existing
    return FitOutcome({"mass": float(m), "offset": np.array([ox, oy])}, {"mass": float(std[0]), "offset": std[1:3]}, corr, 3)


def fit_stribeck(ctx: Context, rows: np.ndarray) -> FitOutcome:
    r = ctx.robot
    n = r.dof
    g = gain_of(r)
    qd = shift(ctx.data.t, ctx.data.qd, ctx.lead)  # the states are not filtered again
    existing = ctx.shifted(r.effect_torque("stribeck_friction", ctx.data.q, ctx.data.qd, ctx.data.qdd)) if r.has_effect("stribeck_friction") else np.zeros_like(qd)
    target = ctx.residual + existing
    amp, vel = np.zeros(n), np.ones(n)
    s_amp, s_vel = np.full(n, np.nan), np.full(n, np.nan)
    corr = np.zeros_like(qd)
    for j in range(n):
        v_hi = 0.5 * float(np.max(np.abs(qd[:, j])))
        v_lo = 0.02 * v_hi
        if v_hi <= _MIN_SPEED or not np.any(ctx.mask[rows, j]):
            continue  # the joint never moves: no friction to see
        x, y = qd[:, j], target[rows, j]
        sg = np.sign(x) / g[j]
        w = ctx.weight[rows, j]

        def curve(v, x=x, sg=sg):  # the Stribeck shape on every sample, filtered like the torque
            return ctx.data.filter(np.exp(-((x / v) ** 2)) * sg)

        best = (np.inf, 0.0, v_hi)
        for v in np.geomspace(v_lo, v_hi, 24):
            phi = curve(v)[rows] * w
            a = max(float(np.dot(phi, y * w) / max(np.dot(phi, phi), 1e-300)), 0.0)
            cost = float(np.sum((y * w - a * phi) ** 2))
            if cost < best[0]:
                best = (cost, a, v)

        def fun(p, y=y, w=w):
            return (y - p[0] * curve(p[1])[rows]) * w

        sol = least_squares(fun, [best[1], best[2]], bounds=([0.0, v_lo], [np.inf, v_hi]), x_scale=[max(best[1], 1e-3), best[2]])
        amp[j], vel[j] = sol.x
        s_amp[j], s_vel[j] = _std_errors(sol.jac, sol.fun)
        corr[:, j] = amp[j] * curve(vel[j])
    return FitOutcome({"amplitude": amp, "velocity": vel}, {"amplitude": s_amp, "velocity": s_vel}, corr - existing, 2 * n)


def _tau_and_dq(robot: Robot) -> ca.Function:
    n = robot.dof
    q, qd, qdd = (ca.SX.sym(k, n) for k in ("q", "qd", "qdd"))
    tau = robot.functions.tau(q, qd, qdd)
    return ca.Function("tau_dq", [q, qd, qdd], [tau, ca.jacobian(tau, q)])


def fit_joint_offset(ctx: Context, rows: np.ndarray) -> FitOutcome:
    r = ctx.robot
    n, N = r.dof, ctx.data.n
    fn = _tau_and_dq(r)
    o0 = _current(r, "joint_offset", "offset", np.zeros(n))
    delta = np.zeros(n)
    std = np.full(n, np.nan)
    for _ in range(2):
        out = fn((ctx.data.q + delta).T, ctx.data.qd.T, ctx.data.qdd.T)
        tau = np.asarray(out[0]).reshape(n, N).T
        J = np.asarray(out[1]).reshape(n, N, n).transpose(1, 0, 2)
        corr_now = ctx.shifted(tau) - ctx.predicted
        step, std = _linear_fit(ctx, ctx.shifted(J), rows, -_MAX_OFFSET - delta, _MAX_OFFSET - delta, target=ctx.residual - corr_now)
        delta = delta + step
    out = fn((ctx.data.q + delta).T, ctx.data.qd.T, ctx.data.qdd.T)
    corr = ctx.shifted(np.asarray(out[0]).reshape(n, N).T) - ctx.predicted
    ident = np.isfinite(std)
    return FitOutcome({"offset": o0 + np.where(ident, delta, 0.0)}, {"offset": std}, corr, n)


def fit_delay(ctx: Context, rows: np.ndarray) -> FitOutcome:
    r = ctx.robot
    n = r.dof
    t = ctx.data.t
    model = ctx.data.filter(r.inverse_dynamics(ctx.data.q, ctx.data.qd, ctx.data.qdd))  # filtering commutes with the shift
    rate = np.gradient(model, t, axis=0)
    d0 = delay_of(r)
    delay, std = np.zeros(n), np.full(n, np.nan)
    corr = np.zeros_like(model)
    for j in range(n):
        def shifted_j(d, j=j):
            return np.interp(np.clip(t + d, t[0], t[-1]), t, model[:, j])

        rd = shift(t, rate[:, j : j + 1], [d0[j]])[:, 0]
        y = ctx.residual[rows, j] * ctx.mask[rows, j]
        guess = d0[j] + float(np.dot(rd[rows], y) / max(np.dot(rd[rows] * ctx.mask[rows, j], rd[rows]), 1e-300))
        guess = float(np.clip(guess, 0.0, _MAX_DELAY))

        def fun(p, j=j):
            return (ctx.data.tau[rows, j] - shifted_j(p[0])[rows]) * ctx.weight[rows, j]

        sol = least_squares(fun, [guess], bounds=([0.0], [_MAX_DELAY]), x_scale=[1e-3], diff_step=[1e-4])
        delay[j] = sol.x[0]
        std[j] = _std_errors(sol.jac, sol.fun)[0]
        corr[:, j] = shifted_j(delay[j]) - ctx.predicted[:, j]
    return FitOutcome({"delay": delay}, {"delay": std}, corr, n)


def fit_candidate(ctx: Context, rows: np.ndarray, name: str) -> FitOutcome:
    """Fit effect ``name`` on ``rows`` of the context (see the module docstring for each method)."""
    if name in LINEAR_EFFECTS:
        return fit_linear_friction(ctx, rows, name)
    if name == "torque_gain":
        return fit_torque_gain(ctx, rows)
    if name == "payload":
        return fit_payload(ctx, rows)
    if name == "stribeck_friction":
        return fit_stribeck(ctx, rows)
    if name == "joint_offset":
        return fit_joint_offset(ctx, rows)
    if name == "actuator_delay":
        return fit_delay(ctx, rows)
    if name in COMPOSITES:
        outs = fit_linear_group(ctx, rows, COMPOSITES[name])
        return _merge(outs)
    if name == INERTIAL:
        return fit_inertial(ctx, rows)
    raise InputError(f"no fitting method for effect {name!r}")


def _merge(outs: dict) -> FitOutcome:
    """Several linear effects' outcomes as one candidate; parameters keyed ``effect.param``."""
    params = {f"{e}.{k}": v for e, o in outs.items() for k, v in o.parameters.items()}
    unc = {f"{e}.{k}": v for e, o in outs.items() for k, v in o.uncertainty.items()}
    return FitOutcome(params, unc, sum(o.correction for o in outs.values()), sum(o.n_params for o in outs.values()))


def split_parameters(parameters: dict) -> dict:
    """``{"effect.param": v}`` (a composite candidate's parameters) -> ``{effect: {param: v}}``."""
    out: dict = {}
    for key, v in parameters.items():
        effect, _, param = key.partition(".")
        out.setdefault(effect, {})[param] = v
    return out


def fit_inertial(ctx: Context, rows: np.ndarray) -> FitOutcome:
    """``inertial_parameters``: the base parameters of the rigid body refitted (linear, unbounded)."""
    n = ctx.robot.dof
    key = ctx.key(INERTIAL)
    if key not in ctx.cache:
        ctx.cache[key] = ctx.shifted(inertial_regressor(ctx.robot, ctx.data.q, ctx.data.qd, ctx.data.qdd))
    Y = ctx.cache[key]
    w = ctx.weight[rows]
    base = base_columns((Y[rows] * w[:, :, None]).reshape(-1, Y.shape[2]))
    theta, std = np.zeros(3 * n), np.full(3 * n, np.nan)
    if base.size:
        theta[base], std[base] = _linear_fit(ctx, Y[:, :, base], rows, -np.inf, np.inf)
    params = {k: theta[i * n : (i + 1) * n] for i, k in enumerate(PARAMETER_NAMES)}
    unc = {k: std[i * n : (i + 1) * n] for i, k in enumerate(PARAMETER_NAMES)}
    return FitOutcome(params, unc, Y @ theta, int(base.size))


def search_bounds(ctx: Context, name: str) -> dict:
    """The search bounds (not physical ones) of a candidate: ``{param: (lo, hi)}`` (arrays or floats).

    A fitted value on one of these is no verdict: the vocabulary does not explain the residual.
    """
    if name == "torque_gain":
        return {"gain": _GAIN_RANGE}
    if name == "actuator_delay":
        return {"delay": (-np.inf, _MAX_DELAY)}
    if name == "joint_offset":
        o0 = _current(ctx.robot, "joint_offset", "offset", np.zeros(ctx.robot.dof))
        return {"offset": (o0 - _MAX_OFFSET, o0 + _MAX_OFFSET)}
    if name == "payload":
        reach = float(np.sum(ctx.robot.kinematics.link_lengths))
        return {"offset": (-reach, reach)}
    if name == "stribeck_friction":
        v_hi = 0.5 * np.max(np.abs(ctx.data.qd), axis=0)
        return {"velocity": (0.02 * v_hi, v_hi)}
    return {}


def _at_bound(ctx: Context, name: str, parameters: dict, joints: tuple) -> tuple:
    """``"param[j]=value (search bound b)"`` for every fitted value on a search bound (significant joints only)."""
    out = []
    for key, (lo, hi) in search_bounds(ctx, name).items():
        v = np.atleast_1d(np.asarray(parameters[key], float))
        lo_a, hi_a = (np.broadcast_to(np.asarray(b, float), v.shape) for b in (lo, hi))
        for i in range(v.size):
            if key != "offset" or name == "joint_offset":
                if i + 1 not in joints:
                    continue  # a joint where the candidate claims nothing
            for b in (lo_a[i], hi_a[i]):
                if np.isfinite(b) and abs(v[i] - b) <= 1e-3 * max(abs(b), 1e-3):
                    out.append(f"{key}[{i + 1}]={v[i]:.4g} (search bound {b:.4g})")
    return tuple(out)


def with_refit(ctx: Context, rows: np.ndarray, name: str, alone: FitOutcome, refit) -> tuple[FitOutcome, dict]:
    """Candidate ``name`` with the linear effects ``refit`` already in the model re-identified.

    A linear candidate is refitted together with them in one least-squares problem; any other
    keeps its fit ``alone`` and they are fitted to what it leaves.  Returns the outcome (its
    correction includes the re-identification) and ``{effect: parameters}`` of the re-identified.
    """
    parts = COMPOSITES.get(name, (name,))
    refit = [e for e in refit if e not in parts]
    if name in LINEAR_EFFECTS:
        outs = fit_linear_group(ctx, rows, [name, *refit])
        main = outs.pop(name)
    elif name in COMPOSITES:
        outs = fit_linear_group(ctx, rows, [*parts, *refit])
        main = _merge({e: outs.pop(e) for e in parts})
    else:
        main = alone
        outs = fit_linear_group(ctx, rows, refit, target=ctx.residual - main.correction)
    total = main.correction + sum(o.correction for o in outs.values())
    return FitOutcome(main.parameters, main.uncertainty, total, main.n_params), {e: o.parameters for e, o in outs.items()}


def split_blocks(n: int, blocks: int) -> tuple[np.ndarray, np.ndarray, list]:
    """Even blocks (fit), odd blocks (score) and the sub-blocks of the odd part (for standard errors)."""
    edges = np.linspace(0, n, blocks + 1).astype(int)
    fit_rows = np.concatenate([np.arange(edges[i], edges[i + 1]) for i in range(0, blocks, 2)])
    test_rows = np.concatenate([np.arange(edges[i], edges[i + 1]) for i in range(1, blocks, 2)])
    sub = np.array_split(np.arange(test_rows.size), int(np.clip(test_rows.size // 50, 16, 64)))
    return fit_rows, test_rows, sub


# ------------------------------------------------------------------------------------------------
def _score(ctx: Context, outcome: FitOutcome, test_rows, sub, settings: DiagnoseSettings, name: str, refitted: dict, reference) -> Candidate:
    """Held-out comparison of the candidate with ``reference`` (a correction; ``None`` = the current model)."""
    m = ctx.mask[test_rows]
    rb = (ctx.residual[test_rows] - (0.0 if reference is None else reference[test_rows])) * m
    ra = rb - outcome.correction[test_rows] * m
    count = np.maximum(m.sum(axis=0), 1)
    mse_b, mse_a = np.sum(rb**2, axis=0) / count, np.sum(ra**2, axis=0) / count
    gain = mse_b - mse_a
    # The gain's noise: rb^2 - ra^2 = 2 ra c + c^2 with c the correction; only the cross term
    # 2 ra c varies with the noise left in ra (c^2 is a deterministic function of the motion), so
    # its sub-block means (contiguous: autocorrelation included) give the standard error.
    cross = 2.0 * ra * outcome.correction[test_rows] * m
    means = np.array([cross[s].sum(axis=0) / np.maximum(m[s].sum(axis=0), 1) for s in sub])
    se = means.std(axis=0, ddof=1) / np.sqrt(len(sub))
    n = test_rows.size
    tiny = 1e-300  # a joint that never moves has no samples: it adds nothing to the score
    score = float(np.sum(n * np.log(np.maximum(mse_b, tiny) / np.maximum(mse_a, tiny))) - outcome.n_params * np.log(n * ctx.robot.dof))
    joint_sig = (gain > settings.z * se) & (gain > settings.min_gain * ctx.sigma**2)
    joints = tuple(int(j) + 1 for j in np.flatnonzero(joint_sig))
    return Candidate(
        at_bound=_at_bound(ctx, name, outcome.parameters, joints),
        effect=name,
        joints=joints,
        parameters=outcome.parameters,
        uncertainty=outcome.uncertainty,
        rms_after=held_out_rms(ctx.residual - outcome.correction, ctx.mask, test_rows),
        gain=gain,
        gain_se=se,
        score=score,
        significant=bool(joints) and score > 0,
        n_params=outcome.n_params,
        refitted=refitted,
        correction=outcome.correction[test_rows],
    )


def held_out_rms(residual: np.ndarray, mask: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """RMS per joint of ``residual[rows]`` over the samples the mask keeps."""
    m = mask[rows]
    return np.sqrt(np.sum((residual[rows] * m) ** 2, axis=0) / np.maximum(m.sum(axis=0), 1))


def _confounded(ranking, ctx: Context, threshold: float) -> tuple:
    sig = [c for c in ranking if c.significant]
    out = []
    for i, a in enumerate(sig):
        for b in sig[i + 1 :]:
            x, y = (a.correction / ctx.sigma).ravel(), (b.correction / ctx.sigma).ravel()
            den = np.linalg.norm(x) * np.linalg.norm(y)
            rho = float(np.dot(x, y) / den) if den > 0 else 0.0
            if rho > threshold:
                hint = SEPARATING_MOTION.get(frozenset({a.effect, b.effect}), "motion that excites one effect without the other (different speeds, accelerations and poses)")
                out.append(Confounded((a.effect, b.effect), rho, hint))
    return tuple(out)


MAX_SAMPLES = 8000
"""Diagnosis and fitting use at most this many (evenly spaced) samples of a log."""


def diagnose_prepared(robot: Robot, data: Prepared, settings: DiagnoseSettings = DiagnoseSettings()) -> Diagnosis:
    """:func:`diagnose` on an already prepared log."""
    report = evaluate(robot, data, CompareSettings())
    ctx = context(robot, data, report.noise_floor)
    fit_rows, test_rows, sub = split_blocks(data.n, int(settings.blocks))
    names = settings.effects or CANDIDATES
    ranking = []
    refit = [e for e in robot.effect_names if e in LINEAR_EFFECTS] if settings.refit_linear else []
    baseline = sum(o.correction for o in fit_linear_group(ctx, fit_rows, refit).values()) if refit else None
    for name in names:
        if name in COMPOSITES and any(robot.has_effect(e) for e in COMPOSITES[name]):
            continue  # the other part, tried with the present one re-identified (refit_linear), is this candidate
        alone = fit_candidate(ctx, fit_rows, name)
        best = _score(ctx, alone, test_rows, sub, settings, name, {}, None)
        if refit and not all(robot.has_effect(e) for e in COMPOSITES.get(name, (name,))):
            joint, refitted = with_refit(ctx, fit_rows, name, alone, refit)
            other = _score(ctx, joint, test_rows, sub, settings, name, refitted, baseline)
            if other.score > best.score:
                best = other
            if not best.significant and other.significant:
                best = other
        ranking.append(best)
        logger.debug("candidate %s: score %.1f", name, best.score)
    ranking.sort(key=lambda c: c.score, reverse=True)
    confounded = _confounded(ranking, ctx, settings.confound)
    best = _verdict(ranking, confounded)
    if best:
        status = DiagnosisStatus.EFFECT_MISSING
    elif any(c.significant for c in ranking):
        status = DiagnosisStatus.NOT_EXPLAINED  # only candidates on a search bound explain anything
    else:
        status = DiagnosisStatus.MODEL_FITS
    return Diagnosis(
        robot=robot.name,
        dof=robot.dof,
        status=status,
        verdict=best.effect if best else "none",
        rms_before=held_out_rms(ctx.residual, ctx.mask, test_rows),
        noise_floor=report.noise_floor,
        ranking=tuple(ranking),
        confounded=confounded,
        comparison=report,
    )


BIC_MARGIN = 10.0
"""A score (-dBIC) difference above this is strong evidence for the larger candidate (Kass and Raftery, 1995)."""


def _verdict(ranking, confounded) -> Candidate | None:
    """The best significant candidate with no value on a search bound.

    A composite or ``inertial_parameters`` candidate contains simpler ones as special cases (one
    friction kind; an armature on the first joint, a payload on the last link); when it is
    confounded with a significant simpler candidate whose score is within :data:`BIC_MARGIN` of
    its own, the simpler one is the verdict (the extra parameters explain nothing this log can
    tell apart).
    """
    ok = [c for c in ranking if c.significant and not c.at_bound]
    if not ok:
        return None
    best = ok[0]
    if best.effect in COMPOSITES or best.effect == INERTIAL:
        pairs = {frozenset(c.effects) for c in confounded}
        simpler = [
            c for c in ok[1:] if c.n_params < best.n_params and frozenset({best.effect, c.effect}) in pairs and best.score - c.score < BIC_MARGIN
        ]
        if simpler:
            best = simpler[0]
    return best


def diagnose(robot: Robot, log: MeasurementLog, settings: DiagnoseSettings = DiagnoseSettings()) -> Diagnosis:
    """Rank every candidate effect by how much of the residual it explains on held-out data.

    Parameters
    ----------
    robot : Robot
        The current model.
    log : MeasurementLog
    settings : DiagnoseSettings

    Returns
    -------
    Diagnosis
        ``verdict`` is the best significant effect or ``"none"``.

    Raises
    ------
    LogFormatError
        The log does not match the robot or is too short.
    """
    return diagnose_prepared(robot, prepare(robot, log, max_samples=MAX_SAMPLES, signal=settings.signal), settings)
