"""``deformopt robots`` and ``deformopt info ROBOT``."""

from __future__ import annotations

import json

from ..models import load_robot, shipped_robots


def _robots(args) -> int:
    for name in shipped_robots():
        robot = load_robot(name)
        print(f"{name:<12} dof={robot.dof}  task=({', '.join(robot.task_names)})  {robot.description}")
    return 0


def _info(args) -> int:
    robot = load_robot(args.robot)
    if args.json:
        print(json.dumps({**robot.to_dict(), "fingerprint": robot.fingerprint(), "source": robot.source}, indent=2))
    else:
        print(robot.summary())
    return 0


def register(sub) -> None:
    p = sub.add_parser("robots", help="list the shipped robots")
    p.set_defaults(func=_robots)
    p = sub.add_parser("info", help="parameters, effects and limits of a robot")
    p.add_argument("robot", help="shipped robot name or path to a robot description (.toml)")
    p.add_argument("--json", action="store_true", help="print the description as JSON")
    p.set_defaults(func=_info)
