"""Robot models: descriptions, kinematics, rigid body and the vocabulary of physical effects."""

from .description import data_dir, load_robot, robot_from_dict, shipped_robots
from .effects import COULOMB_SMOOTHING, EFFECTS, Effect, make_effect
from .kinematics import PlanarChain
from .robot import DisturbanceDefaults, Gains, Limits, Robot, RobotFunctions, TorqueLimits

__all__ = [
    "COULOMB_SMOOTHING",
    "EFFECTS",
    "DisturbanceDefaults",
    "Effect",
    "Gains",
    "Limits",
    "PlanarChain",
    "Robot",
    "RobotFunctions",
    "TorqueLimits",
    "data_dir",
    "load_robot",
    "make_effect",
    "robot_from_dict",
    "shipped_robots",
]
