"""``deformopt simulate | compare | diagnose | fit``: the model against measurements (issue 7).

* ``deformopt simulate ROBOT --hidden EFFECT:PARAM=VALUE[,PARAM=VALUE...] --out log.csv`` — a log
  from the plant simulator (``ROBOT`` plus the hidden effects) tracking a Fourier excitation under
  a controller that uses ``ROBOT``; a parameter value is a number (broadcast to every joint) or a
  list ``[v1,v2,...]``.
* ``deformopt compare ROBOT_OR_TOML --data log.csv [--plots DIR] [--json]``
* ``deformopt diagnose ROBOT_OR_TOML --data log.csv [--json]``
* ``deformopt fit ROBOT_OR_TOML --data A.csv [--data B.csv ...] --add EFFECT[,EFFECT] --out fitted.toml [--json]``

Common options: ``--columns t=time,q=pos_meas1:2,tau=tau_meas1:2`` (other column names; gzip and
a byte-order mark are read as they come), ``--force`` (accept a log whose ``# robot:`` names
another robot), ``--lowpass auto|none|HZ`` (the signal processing of
:mod:`deformopt.validation.signal`).  What reading did to the data (dropped duplicates, replaced
spikes, gaps) is printed to stderr.

Cross-run validation: ``deformopt fit NOMINAL --data A.csv --add ... --out fitted.toml``, then
``deformopt compare fitted.toml --data B.csv --plots DIR --before NOMINAL`` checks the fitted model
on a run it was not fitted on, with the residual of both models on B in ``DIR/before_after.png``.
"""

from __future__ import annotations

import json
import pathlib
import re
import sys

from ..errors import InputError
from ..models import EFFECTS, load_robot

__all__ = ["parse_hidden", "register"]

_SPLIT = re.compile(r",(?![^\[]*\])")  # commas outside [...]


def parse_hidden(spec: str) -> tuple[str, dict]:
    """``"EFFECT:PARAM=VALUE[,PARAM=VALUE...]"`` -> ``(effect, {param: value})``.

    Values are numbers or bracketed lists ``[v1,v2]`` (also ``v1;v2``).

    Raises
    ------
    InputError
        Malformed text or an unknown effect.
    """
    if ":" not in spec:
        raise InputError(f"--hidden {spec!r}: expected EFFECT:PARAM=VALUE[,PARAM=VALUE...], e.g. coulomb_friction:coefficient=[2.0,1.0]")
    name, _, rest = spec.partition(":")
    name = name.strip()
    if name not in EFFECTS:
        raise InputError(f"--hidden {spec!r}: unknown effect {name!r}; known effects: {', '.join(sorted(EFFECTS))}")
    params = {}
    for item in filter(None, (s.strip() for s in _SPLIT.split(rest))):
        key, eq, value = item.partition("=")
        if not eq or not key.strip():
            raise InputError(f"--hidden {spec!r}: {item!r} is not PARAM=VALUE")
        text = value.strip()
        try:
            if text.startswith("[") and text.endswith("]"):
                params[key.strip()] = [float(v) for v in re.split(r"[,; ]+", text[1:-1].strip()) if v]
            elif ";" in text:
                params[key.strip()] = [float(v) for v in text.split(";")]
            else:
                params[key.strip()] = float(text)
        except ValueError:
            raise InputError(f"--hidden {spec!r}: {text!r} is not a number or a list of numbers") from None
    return name, params


def _simulate(args) -> int:
    from ..validation import LogSettings, simulate_log

    robot = load_robot(args.robot)
    hidden = {}
    for spec in args.hidden or ():
        name, params = parse_hidden(spec)
        hidden[name] = params
    settings = LogSettings(
        duration=args.duration,
        rate=args.rate,
        velocities=not args.no_velocities,
        seed=args.seed,
        torque_noise=args.torque_noise,
    )
    mlog = simulate_log(robot, hidden, settings)
    mlog.save(args.out)
    print(f"wrote {args.out}: {mlog.n_samples} samples at {args.rate:g} Hz, robot {robot.name!r}, hidden: {mlog.metadata['hidden']}")
    return 0


def _signal(args):
    from ..validation.signal import SignalSettings

    text = (args.lowpass or "auto").strip().lower()
    if text in ("auto", "none"):
        return SignalSettings(lowpass=None if text == "none" else "auto")
    try:
        return SignalSettings(lowpass=float(text))
    except ValueError:
        raise InputError(f"--lowpass {args.lowpass!r}: use auto, none or a cutoff in Hz") from None


def _read(path, robot, args):
    from ..validation import read_log

    mlog = read_log(path, robot, columns=args.columns, force=args.force)
    for line in mlog.cleaning.summary():
        print(f"{path}: {line}", file=sys.stderr)
    return mlog


def _load(args):
    robot = load_robot(args.robot)
    return robot, _read(args.data, robot, args)


def _compare(args) -> int:
    from ..validation import CompareSettings, compare

    robot, mlog = _load(args)
    settings = CompareSettings(signal=_signal(args))
    report = compare(robot, mlog, settings)
    if args.json:
        print(json.dumps(report.to_json(), indent=2))
    else:
        print(report.summary())
    if args.plots:
        from ..plotting.validation import save_before_after_plot, save_comparison_plots

        paths = save_comparison_plots(report, args.plots)
        if args.before:
            paths.append(save_before_after_plot(compare(load_robot(args.before), mlog, settings), report, pathlib.Path(args.plots)))
        print(f"plots: {', '.join(str(p) for p in paths)}", file=sys.stderr if args.json else sys.stdout)
    elif args.before:
        raise InputError("--before draws the before/after plot: give --plots DIR too")
    return 0


def _diagnose(args) -> int:
    from ..validation import DiagnoseSettings, diagnose

    robot, mlog = _load(args)
    result = diagnose(robot, mlog, DiagnoseSettings(signal=_signal(args)))
    if args.json:
        print(json.dumps(result.to_json(), indent=2))
    else:
        print(result.summary())
    return 0


def _fit(args) -> int:
    from ..validation import FitSettings, fit

    robot = load_robot(args.robot)
    logs = [_read(path, robot, args) for path in args.data]
    add = [a.strip() for item in args.add for a in item.split(",") if a.strip()]
    result = fit(robot, logs, add=add, settings=FitSettings(signal=_signal(args)))
    out = result.robot.save(args.out)
    if args.json:
        print(json.dumps({**result.to_json(), "out": str(out)}, indent=2))
    else:
        print(result.table())
        print(f"wrote {out}")
    if args.plots:
        from ..plotting.validation import save_ledger_plot

        print(f"plot: {save_ledger_plot(result, pathlib.Path(args.plots))}", file=sys.stderr if args.json else sys.stdout)
    return 0


def register(sub) -> None:
    p = sub.add_parser("simulate", help="write a measurement log from the plant simulator with hidden effects")
    p.add_argument("robot", help="shipped robot name or robot description (.toml): the nominal model")
    p.add_argument("--hidden", action="append", metavar="EFFECT:PARAM=VALUE[,...]", help="an effect the plant has and the model lacks (repeatable)")
    p.add_argument("--out", required=True, help="output CSV")
    p.add_argument("--duration", type=float, default=8.0, help="seconds (default 8)")
    p.add_argument("--rate", type=float, default=1000.0, help="control and logging rate, Hz (default 1000)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--torque-noise", type=float, default=None, help="torque noise std, N m (default 0.1%% of the largest torque limit)")
    p.add_argument("--no-velocities", action="store_true", help="do not log dq columns")
    p.set_defaults(func=_simulate)

    for name, fn, text in (
        ("compare", _compare, "predicted vs measured torque: residuals, noise floor, where the model fails"),
        ("diagnose", _diagnose, "rank the missing effects by held-out explained residual"),
        ("fit", _fit, "add effects, identify them, write the fitted robot description"),
    ):
        p = sub.add_parser(name, help=text)
        p.add_argument("robot", help="shipped robot name or robot description (.toml)")
        if name == "fit":
            p.add_argument("--data", required=True, action="append", help="measurement log (CSV or CSV.gz); repeat to fit several runs together")
        else:
            p.add_argument("--data", required=True, help="measurement log (CSV or CSV.gz)")
        p.add_argument("--columns", metavar="GROUP=COLS[,...]", help="the log's column names, e.g. t=time,q=pos_meas1:2,dq=vel_meas1:2,tau=tau_meas1:2")
        p.add_argument("--force", action="store_true", help="accept a log whose '# robot:' line names another robot")
        p.add_argument("--lowpass", metavar="auto|none|HZ", default="auto", help="zero-phase low-pass of torque and motion (default auto: from the log)")
        p.add_argument("--json", action="store_true", help="print one JSON object (the documented contract)")
        if name == "compare":
            p.add_argument("--plots", help="write the residual plots into this folder")
            p.add_argument("--before", metavar="ROBOT_OR_TOML", help="with --plots: also draw this (e.g. the nominal) model's residual on the same log")
        if name == "fit":
            p.add_argument("--add", required=True, action="append", metavar="EFFECT[,EFFECT]", help="effects to add")
            p.add_argument("--out", required=True, help="fitted robot description (.toml)")
            p.add_argument("--plots", help="write the ledger plot into this folder")
        p.set_defaults(func=fn)
