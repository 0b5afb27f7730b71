"""The ``deformopt`` command line.

Each module of this package adds its subcommands through ``register(subparsers)``; the
function it sets as ``func`` receives the parsed arguments and returns the exit code.
Errors deformopt raises on purpose (:class:`~deformopt.errors.DeformoptError`) are printed as
one line on stderr with exit code 2; anything else is a bug and shows its traceback.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import pkgutil
import re
import sys

from ..errors import DeformoptError

__all__ = ["main", "build_parser"]


def build_parser() -> argparse.ArgumentParser:
    from .. import __version__

    parser = argparse.ArgumentParser(prog="deformopt", description="Optimal trajectory libraries, retargeting and torque-feasibility checks.")
    parser.add_argument("--version", action="version", version=f"deformopt {__version__}")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more logging (-v info, -vv debug)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for mod in sorted(pkgutil.iter_modules(__path__), key=lambda m: m.name):
        if mod.name.startswith("_"):
            continue
        module = importlib.import_module(f"{__name__}.{mod.name}")
        register = getattr(module, "register", None)
        if register is not None:
            register(sub)
    return parser


_NUMBER_LIST = re.compile(r"^-[0-9.]+(e-?[0-9]+)?(,-?[0-9.]+(e-?[0-9]+)?)*$")


def _glue_negative_vectors(argv: list[str]) -> list[str]:
    """``--goal -0.23,0.56`` -> ``--goal=-0.23,0.56``: argparse would read the value as an option."""
    out = []
    i = 0
    while i < len(argv):
        a = argv[i]
        if a.startswith("--") and "=" not in a and i + 1 < len(argv) and _NUMBER_LIST.match(argv[i + 1]):
            out.append(f"{a}={argv[i + 1]}")
            i += 2
            continue
        out.append(a)
        i += 1
    return out


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(_glue_negative_vectors(list(sys.argv[1:] if argv is None else argv)))
    logging.basicConfig(level=[logging.WARNING, logging.INFO, logging.DEBUG][min(args.verbose, 2)], format="%(levelname)s %(name)s: %(message)s")
    if not getattr(args, "func", None):
        parser.print_help()
        return 1
    try:
        return int(args.func(args) or 0)
    except DeformoptError as exc:
        print(f"deformopt {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # output piped into `head` and closed early: not an error
        sys.stderr.close()
        return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
