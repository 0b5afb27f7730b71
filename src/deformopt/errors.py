"""The exception hierarchy of deformopt.

Every error deformopt raises on purpose derives from :class:`DeformoptError`, so
``except DeformoptError`` catches them all.  Errors about malformed input also
derive from :class:`ValueError`, so code that already guards against
``ValueError`` keeps working.  Messages say what to change, not only what broke.
"""

from __future__ import annotations

__all__ = [
    "DeformoptError",
    "InputError",
    "RobotDescriptionError",
    "UnreachableError",
    "SingularityError",
    "InfeasibleGoal",
    "LibraryError",
    "LogFormatError",
    "TuningError",
]


class DeformoptError(Exception):
    """Base class of every deformopt error."""


class InputError(DeformoptError, ValueError):
    """An argument has the wrong shape, contains NaN/inf, or is out of its domain."""


class RobotDescriptionError(DeformoptError, ValueError):
    """A robot description (TOML) is missing a field or holds an invalid value.

    The message names the file and the field.
    """


class UnreachableError(InputError):
    """A task-space pose lies outside the robot's workspace (or its joint limits).

    Attributes
    ----------
    distance : float
        Distance from the requested pose to the reachable set, in task units
        (m for positions); ``0.0`` when only a joint limit is violated.
    """

    def __init__(self, message: str, distance: float = float("nan")):
        super().__init__(message)
        self.distance = float(distance)


class SingularityError(InputError):
    """A configuration is at (or numerically too close to) a kinematic singularity."""


class InfeasibleGoal(DeformoptError):
    """A goal is reachable but no admissible motion to it could be found."""


class LibraryError(DeformoptError):
    """A trajectory library is corrupt, truncated, or built for another robot."""


class LogFormatError(InputError):
    """A measurement log does not follow the documented CSV format."""


class TuningError(DeformoptError):
    """No PD gains inside the allowed range make the motion feasible."""
