"""Model against measurements: see where the model fails, learn which effect is missing, add it.

The stages (issue 7, method.md §8):

* :func:`read_log` / :func:`write_log` — the measurement-log CSV (format in :mod:`.log`), real
  logs as they come (column mapping, gzip, duplicates, spikes, gaps: :class:`LogCleaning`);
  :func:`simulate_log` writes such logs from the plant simulator with hidden effects;
  :mod:`.datasets` — the shipped real logs of the DFKI double pendulum;
* :class:`SignalSettings` — the zero-phase low-pass on both sides of ``tau = Y theta`` with the
  cutoff from the log's motion band and the noise floor from the torque outside it
  (:mod:`.signal`);
* :func:`compare` — predicted vs measured torque, noise floor, where the residual leaves the noise
  band, whiteness, the disturbance bound ``delta``;
* :func:`diagnose` — every effect of the vocabulary, Coulomb and viscous friction together and the
  rigid body's inertial parameters, ranked by held-out explained residual; a value on a search
  bound is never a verdict;
* :func:`fit` — the model with effects added and identified on one or several logs, the ledger of
  the falling error.  Check a fitted model on a run it was not fitted on with :func:`compare`.
"""

from .compare import ComparisonReport, CompareSettings, MotionState, ResidualStatus, ResidualWindow, Whiteness, compare, disturbance_bound
from .diagnose import Candidate, Confounded, Diagnosis, DiagnoseSettings, DiagnosisStatus, diagnose
from .excitation import Excitation, ExcitationSettings, LogSettings, fourier_excitation, plant_with, simulate_log
from .fit import FitResult, FitSettings, LedgerStep, fit
from .log import DerivativeEstimate, LogCleaning, MeasurementLog, TorqueHold, estimate_derivatives, parse_columns, read_log, write_log
from .signal import SignalSettings

__all__ = [
    "Candidate",
    "ComparisonReport",
    "CompareSettings",
    "Confounded",
    "DerivativeEstimate",
    "Diagnosis",
    "DiagnoseSettings",
    "DiagnosisStatus",
    "Excitation",
    "ExcitationSettings",
    "FitResult",
    "FitSettings",
    "LedgerStep",
    "LogCleaning",
    "LogSettings",
    "MeasurementLog",
    "MotionState",
    "ResidualStatus",
    "ResidualWindow",
    "SignalSettings",
    "TorqueHold",
    "Whiteness",
    "compare",
    "diagnose",
    "disturbance_bound",
    "estimate_derivatives",
    "fit",
    "fourier_excitation",
    "parse_columns",
    "plant_with",
    "read_log",
    "simulate_log",
    "write_log",
]
