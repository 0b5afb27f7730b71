"""Add effects and watch the error fall (issue 7, method.md §8).

:func:`fit` adds the requested effects to a model one at a time and identifies their parameters
with the methods of :mod:`deformopt.validation.diagnose` (physical bounds: friction and inertia
>= 0, gain in [0.2, 5], delays >= 0).  Several effects are fitted jointly: the linear ones
(viscous, Coulomb, armature) in one least-squares problem, the others by coordinate descent
(each in turn given the rest, three sweeps).  The linear effects already in the model are
re-identified with them (``FitSettings.refit_linear``), as in the diagnosis.

The *ledger* records each step (nominal -> +effect -> +effect ...) with the held-out RMS per joint:
every step is fitted on the even contiguous blocks of the log and scored on the odd ones, as in
:func:`~deformopt.validation.diagnose` (and, as there, without the samples where a joint is
nearly at rest: friction's stick regime).  The returned robot is then re-fitted on the whole log.

The joint-acceleration disturbance bound ``delta`` (method.md §8, the ``linf`` disturbance the
feasibility check of §6 consumes) is reported before and after, computed on the whole log as in
:func:`deformopt.validation.compare.disturbance_bound`.  With ``FitSettings.update_disturbance``
(default) the returned robot carries the measured ``delta`` as its ``disturbance.linf``, so a
saved description hands it to the feasibility checker.
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass, field

import numpy as np

from ..errors import InputError
from ..models.effects import EFFECTS
from ..models.robot import DisturbanceDefaults, Robot
from ._model import Prepared, predict, prepare_many
from .compare import FLOOR_FACTOR, ComparisonReport, CompareSettings, ResidualStatus, evaluate
from .diagnose import COMPOSITES, LINEAR_EFFECTS, MAX_SAMPLES, DiagnoseSettings, context, fit_candidate, fit_linear_group, held_out_rms, moving_mask, split_blocks
from .inertial import INERTIAL, with_inertial
from .log import MeasurementLog
from .signal import SignalSettings

__all__ = ["FitResult", "FitSettings", "LedgerStep", "fit"]

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class FitSettings:
    """Settings of :func:`fit`.

    Attributes
    ----------
    blocks : int
        Contiguous blocks for the held-out ledger (even: fit, odd: score).
    sweeps : int
        Coordinate-descent sweeps when several effects are fitted together.
    floor_factor : float
        ``status`` is ``AT_NOISE_FLOOR`` when every joint's held-out RMS is within this many noise floors.
    update_disturbance : bool
        Store the measured ``delta`` as the fitted robot's ``disturbance.linf``.
    refit_linear : bool
        Re-identify the linear effects already in the model (viscous, Coulomb, armature) together
        with the added ones (as :func:`~deformopt.validation.diagnose` does).
    signal : SignalSettings
        The low-pass applied to both sides (:mod:`deformopt.validation.signal`).
    """

    blocks: int = 8
    sweeps: int = 3
    floor_factor: float = FLOOR_FACTOR
    update_disturbance: bool = True
    refit_linear: bool = True
    signal: SignalSettings = SignalSettings()


@dataclass(frozen=True, eq=False)
class LedgerStep:
    """One step of the ledger.

    Attributes
    ----------
    label : str
        ``"nominal"`` or ``"+effect"``.
    effects : tuple of str
        Effects added so far.
    rms : (dof,) array, N m
        Held-out residual RMS per joint.
    parameters : dict
        Effect -> parameters (as in robot descriptions) of this step's fit.
    """

    label: str
    effects: tuple
    rms: np.ndarray
    parameters: dict


@dataclass(frozen=True, eq=False)
class FitResult:
    """The model with the added effects, and how the error fell.

    Attributes
    ----------
    robot : Robot
        The fitted model (parameters from the whole log).
    status : ResidualStatus
        ``AT_NOISE_FLOOR`` when the last ledger step's held-out RMS is within ``floor_factor`` noise floors.
    ledger : tuple of LedgerStep
    noise_floor : (dof,) array, N m
    parameters, uncertainty : dict
        Effect -> parameters / one standard deviation (whole-log fit), for the added effects and
        the re-identified linear ones.
    delta_before, delta_after : (dof,) arrays, rad/s^2
        Joint-acceleration disturbance bound of the original and the fitted model.
    before, after : ComparisonReport
        Both models on the whole log.
    """

    robot: Robot
    status: ResidualStatus
    ledger: tuple
    noise_floor: np.ndarray
    parameters: dict
    uncertainty: dict
    delta_before: np.ndarray
    delta_after: np.ndarray
    before: ComparisonReport = field(repr=False)
    after: ComparisonReport = field(repr=False)

    def to_json(self) -> dict:
        """The ``deformopt fit --json`` object: fitted effects with one-sigma uncertainties, the
        held-out RMS before (nominal) and after (last ledger step), the ledger (strict JSON)."""
        num = lambda v: float(v) if np.isfinite(v) else None  # noqa: E731
        arr = lambda v: num(v) if np.ndim(v) == 0 else [num(x) for x in np.ravel(v)]  # noqa: E731
        return {
            "robot": self.robot.name,
            "dof": int(self.noise_floor.size),
            "effects": {e: {k: arr(v) for k, v in p.items()} for e, p in self.parameters.items()},
            "uncertainty": {e: {k: arr(v) for k, v in p.items()} for e, p in self.uncertainty.items()},
            "rms_before": arr(self.ledger[0].rms),
            "rms_after": arr(self.ledger[-1].rms),
            "noise_floor": arr(self.noise_floor),
            "status": self.status.name.lower(),
            "ledger": [{"step": s.label, "rms": arr(s.rms)} for s in self.ledger],
            "delta_before": arr(self.delta_before),
            "delta_after": arr(self.delta_after),
        }

    def table(self) -> str:
        """The ledger as text (what ``deformopt fit`` prints)."""
        dof = self.noise_floor.size
        head = f"{'step':<24}" + "".join(f"  rms{j + 1} [N m]" for j in range(dof)) + "   max rms/floor"
        lines = [head]
        for s in self.ledger:
            lines.append(f"{s.label:<24}" + "".join(f"  {v:11.4g}" for v in s.rms) + f"   {np.max(s.rms / self.noise_floor):8.2f}")
        lines.append(f"{'noise floor':<24}" + "".join(f"  {v:11.4g}" for v in self.noise_floor))
        lines.append("delta before: " + ", ".join(f"{v:.4g}" for v in self.delta_before) + " rad/s^2")
        lines.append("delta after:  " + ", ".join(f"{v:.4g}" for v in self.delta_after) + " rad/s^2")
        for name, params in self.parameters.items():
            unc = self.uncertainty.get(name, {})
            text = ", ".join(f"{k}={_fmt(v)} +- {_fmt(unc.get(k, np.nan))}" for k, v in params.items())
            lines.append(f"{name}: {text}")
        lines.append(f"status: {self.status.value}")
        return "\n".join(lines)


def _fmt(v):
    return f"{float(v):.4g}" if np.ndim(v) == 0 else "[" + ", ".join(f"{x:.4g}" for x in np.ravel(v)) + "]"


def _fit_effects(robot: Robot, data: Prepared, sigma: np.ndarray, effects, rows: np.ndarray, settings: FitSettings):
    """Linear effects jointly (one least-squares problem), the others in turn; repeated ``sweeps`` times.

    With ``settings.refit_linear`` the linear effects already in ``robot`` join the linear group.
    Returns the model and the parameters / uncertainties of every effect fitted.
    """
    model = robot
    params, unc = {}, {}
    cache: dict = {}
    linear = [e for e in effects if e in LINEAR_EFFECTS]
    if settings.refit_linear:
        linear += [e for e in robot.effect_names if e in LINEAR_EFFECTS and e not in linear]
    other = [e for e in effects if e not in LINEAR_EFFECTS]
    for _ in range(settings.sweeps if other and len(linear) + len(other) > 1 else 1):
        # The new nonlinear effects first: re-identifying the present linear ones before them
        # would let those absorb what the new effects explain.
        for name in other:
            outcome = fit_candidate(context(model, data, sigma, cache), rows, name)
            if name == INERTIAL:  # a change of the rigid body, accumulated over the sweeps
                model = with_inertial(model, outcome.parameters)
                total = params.get(name, {k: 0.0 for k in outcome.parameters})
                params[name] = {k: total[k] + v for k, v in outcome.parameters.items()}
                unc[name] = outcome.uncertainty
                continue
            model = model.with_effect(name, **outcome.parameters)
            params[name], unc[name] = outcome.parameters, outcome.uncertainty
        if linear:
            for name, outcome in fit_linear_group(context(model, data, sigma, cache), rows, linear).items():
                model = model.with_effect(name, **outcome.parameters)
                params[name], unc[name] = outcome.parameters, outcome.uncertainty
    return model, params, unc


def fit(robot: Robot, log, add, settings: FitSettings = FitSettings()) -> FitResult:
    """Add effects to a model and identify their parameters from one or several measurement logs.

    Parameters
    ----------
    robot : Robot
        The current model.
    log : MeasurementLog or sequence of MeasurementLog
        Several logs (runs of one robot) are fitted together: filtered alike and joined
        (:func:`~deformopt.validation._model.prepare_many`); the ledger's blocks then span them all.
    add : sequence of str
        Effects to add (or re-identify), in ledger order, e.g. ``["coulomb_friction"]``; a
        composite verdict of :func:`~deformopt.validation.diagnose` (``"coulomb_friction+viscous_friction"``)
        stands for its effects; ``"inertial_parameters"`` refits the links' base parameters
        (:func:`~deformopt.validation.inertial.with_inertial`; its parameters are the changes).
    settings : FitSettings

    Returns
    -------
    FitResult
        ``result.robot.save(path)`` writes the fitted model as a robot description.

    Raises
    ------
    InputError
        Unknown or repeated effect names, or nothing to add.
    LogFormatError
        The log does not match the robot or is too short.
    """
    add = tuple(e for a in add for e in COMPOSITES.get(a, (a,)))  # a diagnosis verdict such as "coulomb_friction+viscous_friction"
    if not add:
        raise InputError("add at least one effect, e.g. add=['coulomb_friction']")
    unknown = [a for a in add if a not in EFFECTS and a != INERTIAL]
    if unknown:
        raise InputError(f"unknown effect(s) {unknown}; known: {', '.join(sorted(EFFECTS))}, {INERTIAL}")
    if len(set(add)) != len(add):
        raise InputError(f"each effect once, got {list(add)}")
    DiagnoseSettings(blocks=settings.blocks)  # validates the block count
    logs = [log] if isinstance(log, MeasurementLog) else list(log)
    data = prepare_many(robot, logs, max_samples=MAX_SAMPLES, signal=settings.signal)
    before = evaluate(robot, data, CompareSettings())
    sigma = before.noise_floor
    fit_rows, test_rows, _ = split_blocks(data.n, int(settings.blocks))
    mask = moving_mask(data)
    ledger = [LedgerStep("nominal", (), held_out_rms(data.tau - predict(robot, data), mask, test_rows), {})]
    for k in range(len(add)):
        model, params, _ = _fit_effects(robot, data, sigma, add[: k + 1], fit_rows, settings)
        rms = held_out_rms(data.tau - predict(model, data), mask, test_rows)
        ledger.append(LedgerStep("+" + add[k], add[: k + 1], rms, params))
        logger.info("ledger %s: held-out rms %s", ledger[-1].label, ledger[-1].rms)
    final, params, unc = _fit_effects(robot, data, sigma, add, np.arange(data.n), settings)
    after = evaluate(final, data, CompareSettings())
    if settings.update_disturbance:
        final = dataclasses.replace(final, disturbance=DisturbanceDefaults(linf=np.asarray(after.delta, float), paper=robot.disturbance.paper))
    ok = bool(np.all(ledger[-1].rms <= settings.floor_factor * sigma))
    return FitResult(
        robot=final,
        status=ResidualStatus.AT_NOISE_FLOOR if ok else ResidualStatus.ABOVE_NOISE_FLOOR,
        ledger=tuple(ledger),
        noise_floor=sigma,
        parameters=params,
        uncertainty=unc,
        delta_before=before.delta,
        delta_after=after.delta,
        before=before,
        after=after,
    )
