"""Model against measurements: see where the model fails, learn which effect is missing, add it.

The stages (issue 7, method.md §8):

* :func:`read_log` / :func:`write_log` — the measurement-log CSV (format in :mod:`.log`);
  :func:`simulate_log` writes such logs from the plant simulator with hidden effects;
* :func:`compare` — predicted vs measured torque, noise floor, where the residual leaves the noise
  band, whiteness, the disturbance bound ``delta``;
* :func:`diagnose` — every effect of the vocabulary ranked by held-out explained residual;
* :func:`fit` — the model with effects added and identified, the ledger of the falling error.
"""

from .compare import ComparisonReport, CompareSettings, MotionState, ResidualStatus, ResidualWindow, Whiteness, compare, disturbance_bound
from .diagnose import Candidate, Confounded, Diagnosis, DiagnoseSettings, DiagnosisStatus, diagnose
from .excitation import Excitation, ExcitationSettings, LogSettings, fourier_excitation, plant_with, simulate_log
from .fit import FitResult, FitSettings, LedgerStep, fit
from .log import DerivativeEstimate, MeasurementLog, TorqueHold, estimate_derivatives, read_log, write_log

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
    "LogSettings",
    "MeasurementLog",
    "MotionState",
    "ResidualStatus",
    "ResidualWindow",
    "TorqueHold",
    "Whiteness",
    "compare",
    "diagnose",
    "disturbance_bound",
    "estimate_derivatives",
    "fit",
    "fourier_excitation",
    "plant_with",
    "read_log",
    "simulate_log",
    "write_log",
]
