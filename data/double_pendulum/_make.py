"""Rebuild the shipped double-pendulum logs and model descriptions from the original files.

    python data/double_pendulum/_make.py /path/to/realdata/double_pendulum

Logs: the original CSVs of the DFKI double pendulum (BSD-3, see LICENSE and README.md), every
sample kept (no downsampling), only the columns deformopt uses (time, pos_meas*, vel_meas*,
tau_con*, tau_meas*; the pos_filt*/vel_filt* copies and the zero tau_fric* are dropped), written
with 9 significant digits (the encoders resolve 3.8e-4 rad, the torques 5.9e-3 N m) and gzip
compressed.  A ``# robot:`` line names the build's model, ``# torque_hold: zoh`` the drive.

Models (``models/*.toml``): the published model_2.0 parameters of both builds, with and without
their friction, in the form of ``robots/double_pendulum.toml`` (inertias about the joint axes;
the rotor term Ir [[gr^2 + 1, -gr], [-gr, gr^2]] as a link-2 joint inertia I2 - gr Ir plus the
armature ((gr^2 + gr + 1) Ir, (gr^2 + gr) Ir); Coulomb cf atan(100 qd) as coefficient cf pi/2 with
smoothing 0.01 rad/s).
"""

from __future__ import annotations

import gzip
import math
import pathlib
import sys

import numpy as np

HERE = pathlib.Path(__file__).resolve().parent
RUNS = {
    "A0_trajectory_00": "double_pendulum_a0",
    "A0_trajectory_02": "double_pendulum_a0",
    "C1_20230629-143601": "double_pendulum",
    "C1_20230629-143704": "double_pendulum",
}
KEEP = ["time", "pos_meas1", "pos_meas2", "vel_meas1", "vel_meas2", "tau_con1", "tau_con2", "tau_meas1", "tau_meas2"]
GR = 6.0


def _yml(path: pathlib.Path) -> dict:
    out = {}
    for line in path.read_text().splitlines():
        key, _, value = line.partition(":")
        if value.strip():
            out[key.strip()] = float(value)
    return out


def _toml(name: str, build: str, p: dict, friction: bool) -> str:
    ir = p["Ir"]
    lines = [
        f"# DFKI double pendulum, design {build}, published model_2.0 {'with' if friction else 'WITHOUT'} its friction.",
        "# Written by data/double_pendulum/_make.py from params/design_*_model_2.0.yml (BSD-3, see LICENSE).",
        f'name = "{name}"',
        f'description = "DFKI double pendulum {build} model_2.0{"" if friction else ", friction removed"}"',
        "dof = 2",
        "gravity = [9.81, 0.0]",
        f"home = [{0.8 * (p['l1'] + p['l2']):.4f}, 0.0]",
        "[kinematics]",
        'type = "planar_serial"',
        f"link_lengths = [{p['l1']!r}, {p['l2']!r}]",
        'task = ["x", "y"]',
        'task_units = ["m", "m"]',
        'elbow = "positive"',
        "[rigid_body]",
        'type = "links"',
        'inertia_about = "joint"',
        f"mass = [{p['m1']!r}, {p['m2']!r}]",
        f"com = [{p['r1']!r}, {p['r2']!r}]",
        f"inertia = [{p['I1']!r}, {p['I2'] - GR * ir!r}]",
        "[limits]",
        "q_min = [-3.0, 0.15]",
        "q_max = [3.0, 3.0]",
        "qd_max = [20.0, 20.0]",
        "[limits.torque]",
        'type = "box"',
        f"max = [{p['tl1']!r}, {p['tl2']!r}]",
        "[control]",
        "kp = [400.0, 400.0]",
        "kv = [40.0, 40.0]",
        "kp_min = [25.0, 25.0]",
        "kp_max = [10000.0, 10000.0]",
        "[disturbance]",
        "linf = [2.0, 2.0]",
        "paper = 1.0",
        "[effects.armature]",
        f"inertia = [{(GR * GR + GR + 1) * ir!r}, {(GR * GR + GR) * ir!r}]",
    ]
    if friction:
        lines += [
            "[effects.viscous_friction]",
            f"coefficient = [{p['b1']!r}, {p['b2']!r}]",
            "[effects.coulomb_friction]",
            f"coefficient = [{p['cf1'] * math.pi / 2!r}, {p['cf2'] * math.pi / 2!r}]",
            "smoothing = [0.01, 0.01]",
        ]
    return "\n".join(lines) + "\n"


def main(src: pathlib.Path) -> None:
    for run, robot in RUNS.items():
        with open(src / f"{run}.csv") as fh:
            header = fh.readline().strip().split(",")
        data = np.loadtxt(src / f"{run}.csv", delimiter=",", skiprows=1)
        cols = [header.index(c) for c in KEEP]
        text = [f"# robot: {robot}", "# torque_hold: zoh", f"# source: DFKI double pendulum {run}.csv (BSD-3, see LICENSE)", ",".join(KEEP)]
        text += [",".join(f"{v:.9g}" for v in row) for row in data[:, cols]]
        with gzip.open(HERE / f"{run}.csv.gz", "wt", encoding="utf-8", compresslevel=9) as out:
            out.write("\n".join(text) + "\n")
    for build, key, name in (("A.0", "A.0", "double_pendulum_a0"), ("C.1", "C.1", "double_pendulum")):
        p = _yml(src / "params" / f"design_{key}_model_2.0.yml")
        tag = build.replace(".", "").lower()
        (HERE / "models" / f"{tag}_published.toml").write_text(_toml(name, build, p, True))
        (HERE / "models" / f"{tag}_frictionless.toml").write_text(_toml(name, build, p, False))


if __name__ == "__main__":
    main(pathlib.Path(sys.argv[1]))
