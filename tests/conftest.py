"""Shared fixtures: both shipped robots and random admissible configurations."""

from __future__ import annotations

import os

import matplotlib
import numpy as np
import pytest
from hypothesis import settings

matplotlib.use("Agg")

# Locally hypothesis explores new random examples on every run; in CI (CI=true) it replays a
# fixed, derandomised set so that a red build always means a change, not the dice.
settings.register_profile("ci", derandomize=True, deadline=None, print_blob=True)
settings.register_profile("dev", deadline=None)
settings.load_profile("ci" if os.environ.get("CI") else "dev")

import deformopt  # noqa: E402

ROBOTS = ("planar3dof", "scara")


@pytest.fixture(params=ROBOTS)
def robot(request):
    """Each shipped robot model."""
    return deformopt.load_robot(request.param)


@pytest.fixture
def rng():
    return np.random.default_rng(20261213)


def random_configurations(robot, rng, n: int, margin: float = 0.15) -> np.ndarray:
    """``n`` joint configurations inside the joint limits, away from the elbow singularity."""
    lo, hi = robot.limits.q_min + margin, robot.limits.q_max - margin
    q = rng.uniform(lo, hi, (n, robot.dof))
    # |q2| in [0.2, pi - 0.2] on the configured elbow branch, clipped to the joint limits
    elbow = robot.kinematics.elbow
    a, b = (max(lo[1], 0.2), min(hi[1], np.pi - 0.2)) if elbow > 0 else (max(lo[1], 0.2 - np.pi), min(hi[1], -0.2))
    q[:, 1] = rng.uniform(a, b, n)
    return q
