"""``deformopt retarget`` (one online retarget) and ``deformopt demo`` (the main job)."""

from __future__ import annotations

import json
import pathlib

import numpy as np

from ..errors import InputError


def _vector(text: str | None, name: str):
    if text is None:
        return None
    try:
        return np.array([float(v) for v in text.split(",")])
    except ValueError:
        raise InputError(f"--{name} must be comma-separated numbers like 0.1,0.4,0.7, got {text!r}") from None


def _retargeter(robot: str, library: str | None, mode: str, disturbance, resolve: bool = False, deadline: float | None = None,
                fast: bool = False, certify: bool = False):
    from ..retarget import Retargeter, RetargetSettings

    kw: dict = {"resolve": resolve}
    # A re-solve takes longer than the default deadline: with --resolve and no --deadline, none.
    if deadline is not None or resolve:
        kw["deadline"] = deadline
    if certify:  # offline work: no deadline
        if deadline is not None:
            raise InputError("--certify runs without a deadline (the certificate is offline work): drop --deadline")
        kw.update(certify=True, deadline=None)
    settings = RetargetSettings.fast(**kw) if fast else RetargetSettings(**kw)
    return Retargeter(library or robot, robot=robot if library else None, mode=mode, disturbance=disturbance, settings=settings)


def _retarget(args) -> int:
    from ..models import load_robot

    robot = load_robot(args.robot)
    start = _vector(args.start, "start")
    if start is None:
        if robot.home is None:
            raise InputError(f"robot {robot.name!r} has no home pose; give --start")
        start = robot.home
    deadline = None if args.deadline is None else args.deadline * 1e-3
    rt = _retargeter(args.robot, args.library, args.mode, _vector(args.disturbance, "disturbance"), args.resolve, deadline, args.fast, args.certify)
    res = rt(start, _vector(args.goal, "goal"), _vector(args.start_vel, "start-vel"), _vector(args.goal_vel, "goal-vel"), args.duration,
             allow_slower=args.allow_slower, max_duration=args.max_duration)
    if args.json:
        print(json.dumps(res.to_dict(samples=args.samples), indent=2))
    else:
        print(f"{robot.name}: {'ACCEPTED' if res.accepted else 'REJECTED'} — {res.reason}")
        print(f"  entry {res.entry}, gains kp = {np.round(res.gains.kp, 1).tolist()}, kv = {np.round(res.gains.kv, 1).tolist()}")
        for f in res.fallbacks:
            scale = f" x{f.time_scale:.3f}" if f.time_scale != 1.0 else ""
            print(f"  {f.kind.value:<10} entry {f.entry:>4} pieces {f.pieces:>3}{scale}: {'pass' if f.accepted else 'fail'}  {f.detail}  ({f.seconds * 1e6:.0f} us)")
        print(f"  time: {res.timings.total * 1e6:.0f} us (deform {res.timings.deform * 1e6:.0f}, check {res.timings.check * 1e6:.0f}, re-tune {res.timings.retune * 1e6:.0f})")
        if res.accepted and res.time_scale != 1.0:
            # A retimed motion moves faster than its entry where the bound leaves room: its mean
            # time scale can be below 1 even when it is slower than what was asked.
            from ..lte import RetimedTrajectory

            how = "retimed along its path" if isinstance(res.trajectory, RetimedTrajectory) else "slowed down"
            print(f"  {how}: {res.duration:.4g} s (mean time scale {res.time_scale:.3f}x of the entry's duration)")
        if not res.accepted and res.feasible_duration is not None:
            print(f"  feasible duration: {res.feasible_duration:.4g} s (accept it with --allow-slower --max-duration {res.feasible_duration:.4g})")
    if args.csv and res.accepted:
        res.to_csv(args.csv)
    if args.plot:
        from ..plotting.retarget import plot_retarget

        plot_retarget(res).savefig(args.plot, dpi=110)
    return 0 if res.accepted else 1


def _demo(args) -> int:
    from ._demo import run_demo

    return run_demo(pathlib.Path(args.out), simulate=not args.no_simulate)


def register(sub) -> None:
    p = sub.add_parser("retarget", help="deform a library trajectory to a new goal and check it")
    p.add_argument("robot", help="robot name (uses its shipped library unless --library)")
    p.add_argument("--goal", required=True, help="goal pose, e.g. -0.23,0.56,0.64")
    p.add_argument("--goal-vel", help="goal velocity (default rest)")
    p.add_argument("--start", help="start pose (default the robot's home pose)")
    p.add_argument("--start-vel", help="start velocity (default rest)")
    p.add_argument("--duration", type=float, help="motion time in s (default the library entry's, and a slower one is accepted when needed)")
    p.add_argument("--allow-slower", action="store_true", help="with --duration: accept a longer duration up to --max-duration")
    p.add_argument("--max-duration", type=float, help="the longest duration a slower motion may take, s")
    p.add_argument("--deadline", type=float, help="answer within this many ms (default 10; the search stops there)")
    p.add_argument("--library", help="path to a library (default the shipped one)")
    p.add_argument("--mode", choices=("linf", "paper"), default="linf", help="tracking-error bound (default linf)")
    p.add_argument("--disturbance", help="disturbance bound: per joint rad/s^2 (linf) or d (paper)")
    p.add_argument("--resolve", action="store_true", help="when no library entry passes, re-solve DirCol (warm) and check that")
    p.add_argument("--fast", action="store_true", help="retime a slowed motion and slow minimum-time entries too (shorter; "
                   "their intersample effect may exceed the disturbance bound: certify them at your controller rate)")
    p.add_argument("--certify", action="store_true", help="accept only motions proven for the sampled controller, intersample "
                   "effect included (certify_sampled; offline: no deadline)")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.add_argument("--samples", action="store_true", help="include the sampled trajectory in the JSON")
    p.add_argument("--csv", help="write the sampled trajectory to this CSV file")
    p.add_argument("--plot", help="write a PNG plot of the motion and its bounds")
    p.set_defaults(func=_retarget)
    p = sub.add_parser("demo", help="the main job: the paper's example and SCARA retargets, checked and simulated")
    p.add_argument("--out", default="deformopt-demo", help="folder for plots (default ./deformopt-demo)")
    p.add_argument("--no-simulate", action="store_true", help="skip the closed-loop simulations")
    p.set_defaults(func=_demo)
