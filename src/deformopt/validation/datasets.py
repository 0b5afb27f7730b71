"""The real measurement logs shipped with deformopt: four runs of the DFKI double pendulum.

Files and attribution: ``data/double_pendulum/README.md`` (BSD-3; Wiebe et al., IEEE RAM 31(2),
2024).  In an installed wheel they live in ``deformopt/_data/data``.

Example
-------
>>> from deformopt.validation import compare
>>> from deformopt.validation.datasets import read_real_log, real_model
>>> report = compare(real_model("C.1", friction=False), read_real_log("C1_20230629-143601"))
"""

from __future__ import annotations

import pathlib

from ..errors import InputError
from ..models import load_robot
from ..models.description import data_dir
from .log import MeasurementLog, read_log

__all__ = ["BUILDS", "COLUMNS", "REAL_RUNS", "real_log_path", "real_model", "real_model_path", "read_real_log"]

REAL_RUNS = {
    "A0_trajectory_00": "A.0",
    "A0_trajectory_02": "A.0",
    "C1_20230629-143601": "C.1",
    "C1_20230629-143704": "C.1",
}
"""Run name -> build.  In ``C1_20230629-143704`` joint 1 hardly moves."""

BUILDS = {"A.0": "a0", "C.1": "c1"}

COLUMNS = {"t": "time", "q": "pos_meas1:2", "tau": "tau_meas1:2"}
"""The logs' columns for :func:`~deformopt.validation.read_log` (motor-reported torque; the
commanded one is ``tau_con1:2``)."""


def _folder() -> pathlib.Path:
    return data_dir("data") / "double_pendulum"


def real_log_path(run: str) -> pathlib.Path:
    """The gzip-compressed CSV of ``run`` (a key of :data:`REAL_RUNS`)."""
    if run not in REAL_RUNS:
        raise InputError(f"unknown run {run!r}; shipped runs: {', '.join(REAL_RUNS)}")
    return _folder() / f"{run}.csv.gz"


def read_real_log(run: str, *, torque: str = "tau_meas") -> MeasurementLog:
    """One shipped run as a :class:`MeasurementLog`.

    Parameters
    ----------
    run : str
        A key of :data:`REAL_RUNS`.
    torque : {"tau_meas", "tau_con"}
        Motor-reported (default) or commanded torque (they differ by a gain of 0.75-1.1 and a lag
        of 12-34 ms).
    """
    if torque not in ("tau_meas", "tau_con"):
        raise InputError(f"torque must be 'tau_meas' or 'tau_con', got {torque!r}")
    return read_log(real_log_path(run), columns={**COLUMNS, "tau": f"{torque}1:2"})


def real_model_path(build: str, *, friction: bool = True) -> pathlib.Path:
    """The published model_2.0 description of ``build`` ("A.0" or "C.1"), with or without its friction."""
    if build not in BUILDS:
        raise InputError(f"unknown build {build!r}; use one of {list(BUILDS)}")
    return _folder() / "models" / f"{BUILDS[build]}_{'published' if friction else 'frictionless'}.toml"


def real_model(build: str, *, friction: bool = True):
    """:func:`real_model_path` loaded as a :class:`~deformopt.models.robot.Robot`."""
    return load_robot(real_model_path(build, friction=friction))
