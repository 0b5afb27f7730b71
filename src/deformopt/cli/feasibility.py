"""``deformopt constants ROBOT``: compute (and store) the proven robot constants of the feasibility check."""

from __future__ import annotations

import json
import pathlib

import numpy as np

from ..errors import InputError
from ..models import load_robot


def _parse_region(text: str | None, dof: int):
    if text is None:
        return None
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError as exc:
        raise InputError(f"--region must be comma-separated numbers lo1,hi1,lo2,hi2,...; got {text!r}") from exc
    if len(values) != 2 * dof:
        raise InputError(f"--region needs {2 * dof} numbers (lower, upper per task coordinate), got {len(values)}")
    return np.asarray(values).reshape(dof, 2)


def _constants(args) -> int:
    from ..feasibility import compute_constants

    robot = load_robot(args.robot)
    try:
        cells = None if args.cells is None else [int(c) for c in args.cells.split(",")]
    except ValueError as exc:
        raise InputError(f"--cells must be comma-separated integers, e.g. 32,32,24; got {args.cells!r}") from exc
    lib = None
    if args.library:
        from ..library import load

        lib = load(args.library, robot=robot)
    region = _parse_region(args.region, robot.dof)
    if region is None and lib is not None:
        region = lib.region
    constants = compute_constants(robot, region=region, cells=cells)
    print(f"robot constants for {robot.name} over the task box {constants.task_box.tolist()}")
    print(f"  cells {list(constants.cells)}, reachable {int(np.isfinite(constants.table[..., 0]).sum())}")
    print(f"  region: sigma_min >= {constants.sigma_min:.4g}, j_max <= {constants.j_max:.4g}, ||M|| <= {constants.m:.4g}, "
          f"||M^-1|| <= {constants.minv:.4g}")
    print(f"  per joint: ||M_i.|| <= {np.round(constants.m_row, 4).tolist()}, ||Gamma_i|| <= {np.round(constants.c_row, 4).tolist()}, "
          f"|G_i| <= {np.round(constants.g_row, 4).tolist()}")
    if args.output:
        path = pathlib.Path(args.output)
        path.write_text(json.dumps(constants.to_dict()), encoding="utf-8")
        print(f"  written to {path}")
    if lib is not None:
        print(f"  stored with the library: {lib.write_extra('constants', constants.to_dict())}")
    return 0


def register(sub) -> None:
    p = sub.add_parser("constants", help="proven robot constants of the torque-feasibility check (offline)")
    p.add_argument("robot", help="shipped robot name or path to a robot description (.toml)")
    p.add_argument("--region", help="task box lo1,hi1,lo2,hi2[,lo3,hi3] (m, m[, rad]); default: the arm's reach")
    p.add_argument("--cells", help="cells per task coordinate, e.g. 32,32,24")
    p.add_argument("-o", "--output", help="write the constants as JSON (RobotConstants.from_dict reads it)")
    p.add_argument("--library", help="a library folder (or shipped robot name): its region by default, and store the constants in it")
    p.set_defaults(func=_constants)
