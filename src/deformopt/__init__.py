"""deformopt: optimal trajectory libraries, Laplacian trajectory editing and torque-feasibility checks.

Offline, a direct-collocation optimiser builds libraries of optimal task-space trajectories;
online, :func:`retarget` bends a stored trajectory to new boundary states, bounds it with
Bernstein splines and checks torque feasibility before the robot moves.
"""

import logging

from .errors import (
    DeformoptError,
    InfeasibleGoal,
    InputError,
    LibraryError,
    LogFormatError,
    RobotDescriptionError,
    SingularityError,
    TuningError,
    UnreachableError,
)
from .models import EFFECTS, Robot, load_robot, shipped_robots

# deformopt.retarget is the function (it replaces the submodule's attribute); the module's names
# are imported with ``from deformopt.retarget import ...`` (the module stays in sys.modules).
from .retarget import Retargeter, RetargetResult, RetargetSettings, retarget

__version__ = "0.1.0"

logging.getLogger(__name__).addHandler(logging.NullHandler())

__all__ = [
    "EFFECTS",
    "DeformoptError",
    "InfeasibleGoal",
    "InputError",
    "LibraryError",
    "LogFormatError",
    "Retargeter",
    "RetargetResult",
    "RetargetSettings",
    "Robot",
    "RobotDescriptionError",
    "SingularityError",
    "TuningError",
    "UnreachableError",
    "__version__",
    "load_robot",
    "retarget",
    "shipped_robots",
]
