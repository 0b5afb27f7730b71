"""``deformopt build-library``, ``library-info``, ``library-stamp`` and ``solve``."""

from __future__ import annotations

import json
import sys

import numpy as np


def _floats(text: str, name: str) -> list:
    from ..errors import InputError

    try:
        return [float(v) for v in text.split(",")]
    except ValueError:
        raise InputError(f"--{name} must be comma-separated numbers like 0,0.3,0.785, got {text!r}") from None


def _build(args) -> int:
    from ..errors import InputError
    from ..library import BuildStatus, build, read_spec
    from ..models import load_robot
    from . import EXIT_INTERRUPTED

    robot = load_robot(args.robot)
    spec = read_spec(args.spec, robot=robot)
    if load_robot(spec.robot).name != robot.name:
        raise InputError(f"the spec {args.spec} is for robot {spec.robot!r}, not {robot.name!r}")
    rep = build(spec, args.out, workers=args.workers, executor=args.executor, scheduler=args.scheduler,
                progress=not args.no_progress, keep_entries=not args.pack_only, robot=robot, wait=args.wait)
    if rep.status is BuildStatus.INTERRUPTED:
        print(f"deformopt build-library: interrupted: {rep.reused + rep.built} of {rep.total} trajectories in {rep.path} "
              "(a partial library); run the same command again to resume", file=sys.stderr)
        return EXIT_INTERRUPTED
    print(f"{rep.path}: {rep.total} trajectories ({rep.built} solved now, {rep.reused} reused, {rep.failed} not converged, "
          f"{rep.skipped} requested states skipped) in {rep.wall_time:.1f} s")
    if not args.no_constants:
        # The online check needs the robot constants over the library's region: store them with it.
        from ..feasibility import compute_constants
        from ..library import load

        lib = load(rep.path, robot=robot)
        if lib.region is not None:
            path = lib.write_extra("constants", compute_constants(robot, region=lib.region).to_dict())
            print(f"robot constants of the feasibility check stored in {path}")
    return 0


def _info(args) -> int:
    from ..library import load

    lib = load(args.library)
    ok = lib.converged
    print(repr(lib))
    if not lib.complete:
        print(f"  PARTIAL: its build was interrupted after {len(lib)} of {lib.manifest.get('total', '?')} trajectories; "
              "run the same build-library command again to finish it")
    print(f"  robot fingerprint {lib.robot_fingerprint[:16]}..., built by deformopt {lib.manifest.get('deformopt_version')}")
    costs = {}
    for m, good in zip(lib.records, ok):
        c = costs.setdefault(m["cost_name"], [0, 0])
        c[0] += 1
        c[1] += int(good)
    for name, (n, g) in sorted(costs.items()):
        print(f"  cost {name}: {n} entries, {g} converged")
    if lib.region is not None:
        r = lib.region
        print(f"  task box: {np.round(r.x_min, 3).tolist()} .. {np.round(r.x_max, 3).tolist()}")
        print(f"  joint box: {np.round(r.q_min, 3).tolist()} .. {np.round(r.q_max, 3).tolist()} rad")
    if lib.extras:
        print(f"  extras (checksums verified): {', '.join(sorted(lib.extras))}")
    return 0


def _stamp(args) -> int:
    from ..library import stamp

    stamps = stamp(args.library, wait=args.wait)
    for name, digest in stamps.items():
        print(f"{args.library}: extras/{name}.json stamped (sha256 {digest[:16]}...)")
    if not stamps:
        print(f"{args.library}: no extras to stamp")
    return 0


def _solve(args) -> int:
    from ..collocation import Constraints, solve
    from ..models import load_robot

    robot = load_robot(args.robot)
    res = solve(
        robot, _floats(args.start, "start"), _floats(args.goal, "goal"),
        start_vel=_floats(args.start_vel, "start-vel") if args.start_vel else None,
        goal_vel=_floats(args.goal_vel, "goal-vel") if args.goal_vel else None,
        cost=args.cost, duration=args.duration, N=args.N, constraints=Constraints(torque_reserve=args.reserve),
    )
    summary = {"status": res.status.value, "duration": res.duration, "cost": res.cost, "cost_name": res.cost_name,
               "iterations": res.iterations, "solve_time": res.solve_time,
               "max_abs_tau": np.abs(res.tau).max(axis=0).tolist()}
    if args.json:
        summary.update({k: getattr(res, k).tolist() for k in ("t", "x", "xd", "xdd", "q", "qd", "qdd", "tau")})
    print(json.dumps(summary, indent=1))
    return 0 if res.ok else 1  # 1: no converged optimum (the answer is no; see deformopt.cli)


def register(sub) -> None:
    p = sub.add_parser("build-library", help="build a trajectory library from a spec (resumable)")
    p.add_argument("robot", help="shipped robot name or robot description (.toml)")
    p.add_argument("--spec", required=True, help="build spec (TOML; see deformopt.library.read_spec)")
    p.add_argument("--out", required=True, help="library folder (an existing partial build is resumed)")
    p.add_argument("--workers", type=int, default=1, help="local worker processes (default 1)")
    p.add_argument("--executor", choices=["process", "dask"], default="process", help="local processes or a dask cluster")
    p.add_argument("--scheduler", help="dask scheduler address, e.g. tcp://127.0.0.1:8786 (with --executor dask)")
    p.add_argument("--pack-only", action="store_true", help="keep only the packed library.npz (drop entries/)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--no-constants", action="store_true", help="do not compute the feasibility check's robot constants for the library")
    p.add_argument("--wait", type=float, default=0.0, metavar="SECONDS",
                   help="wait this long for another build that holds the folder's lock (default: fail at once, naming it)")
    p.set_defaults(func=_build)

    p = sub.add_parser("library-info", help="summary of a trajectory library")
    p.add_argument("library", help="library folder or shipped robot name")
    p.set_defaults(func=_info)

    p = sub.add_parser("library-stamp", help="record the checksums of a library's extras (e.g. robot constants) you trust")
    p.add_argument("library", help="library folder")
    p.add_argument("--wait", type=float, default=0.0, metavar="SECONDS", help="wait this long for a build that holds the folder's lock")
    p.set_defaults(func=_stamp)

    p = sub.add_parser("solve", help="solve one optimal trajectory and print a summary (JSON)")
    p.add_argument("robot")
    p.add_argument("--start", required=True, help="start pose, comma separated (e.g. 0,0.3,0.785)")
    p.add_argument("--goal", required=True, help="goal pose, comma separated")
    p.add_argument("--start-vel", help="start velocity (default at rest); write --start-vel=-0.4,0.4,0 for negative values")
    p.add_argument("--goal-vel", help="goal velocity (default at rest)")
    p.add_argument("--cost", default="energy", choices=["energy", "time", "torque_rate", "jerk"])
    p.add_argument("--duration", type=float, help="s (required for fixed-time costs)")
    p.add_argument("--N", type=int, default=40, help="grid intervals")
    p.add_argument("--reserve", type=float, default=0.0, help="torque reserve fraction")
    p.add_argument("--json", action="store_true", help="also print the grid values")
    p.set_defaults(func=_solve)
