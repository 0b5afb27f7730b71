"""The ``deformopt`` command line.

Each module of this package adds its subcommands through ``register(subparsers)``; the
function it sets as ``func`` receives the parsed arguments and returns the exit code.

Exit codes, for every subcommand (:func:`main` enforces them):

* ``0`` -- done (``retarget``: the motion is accepted);
* ``1`` -- done, and the answer is no: ``retarget`` rejected the motion, ``solve`` found no
  converged optimum, ``demo`` saw a simulated torque leave its proven bound.  Nothing else
  exits with 1, so a script may read it as "rejected";
* ``2`` -- the command could not run: bad arguments, a file that is missing, unreadable or a
  folder, a corrupt library, an unknown robot, or an internal error;
* ``130`` -- interrupted (Ctrl-C / SIGINT, or SIGTERM during ``build-library``, which stops
  after the running solves; running it again resumes).

Every failure is one line on stderr, ``deformopt COMMAND: error: ...``.  ``--debug`` (anywhere on
the command line) also prints the traceback; the exit code stays the same.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import pkgutil
import re
import sys
import traceback

from ..errors import DeformoptError

__all__ = ["main", "build_parser", "EXIT_OK", "EXIT_NO", "EXIT_ERROR", "EXIT_INTERRUPTED"]

EXIT_OK = 0
EXIT_NO = 1
EXIT_ERROR = 2
EXIT_INTERRUPTED = 130  # 128 + SIGINT, what shells report for a Ctrl-C


class _Parser(argparse.ArgumentParser):
    """argparse with a one-line error (``PROG: error: ... (see PROG --help)``), exit code 2."""

    def error(self, message: str):
        self.exit(EXIT_ERROR, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    from .. import __version__

    parser = _Parser(prog="deformopt", description="Optimal trajectory libraries, retargeting and torque-feasibility checks.")
    parser.add_argument("--version", action="version", version=f"deformopt {__version__}")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more logging (-v info, -vv debug)")
    parser.add_argument("--debug", action="store_true", help="show the traceback of an error (may also follow the subcommand)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for mod in sorted(pkgutil.iter_modules(__path__), key=lambda m: m.name):
        if mod.name.startswith("_"):
            continue
        module = importlib.import_module(f"{__name__}.{mod.name}")
        register = getattr(module, "register", None)
        if register is not None:
            register(sub)
    return parser


# An unsigned number as float() reads it (digits, exponent in either case, inf, nan), and a
# comma-separated list of signed ones whose first starts with "-".
_UNSIGNED = r"(?:(?:\d+\.?\d*|\.\d+)(?:e[-+]?\d+)?|inf(?:inity)?|nan)"
_NUMBER_LIST = re.compile(rf"^-{_UNSIGNED}(?:,[-+]?{_UNSIGNED})*$", re.IGNORECASE)


def _glue_negative_vectors(argv: list[str]) -> list[str]:
    """``--goal -0.23,0.56`` -> ``--goal=-0.23,0.56`` (also ``-2.3E-1``, ``-inf``): argparse would
    read a value that starts with "-" as an option."""
    out = []
    i = 0
    while i < len(argv):
        a = argv[i]
        if a == "--":  # everything after is positional
            out.extend(argv[i:])
            break
        if a.startswith("--") and len(a) > 2 and "=" not in a and i + 1 < len(argv) and _NUMBER_LIST.match(argv[i + 1]):
            out.append(f"{a}={argv[i + 1]}")
            i += 2
            continue
        out.append(a)
        i += 1
    return out


def _one_line(exc: BaseException) -> str:
    """An exception as one line: OSErrors as "STRERROR: FILENAME", others by their message."""
    if isinstance(exc, OSError) and exc.strerror:
        text = f"{exc.strerror}: {exc.filename}" if exc.filename is not None else exc.strerror
    else:
        text = str(exc) or type(exc).__name__
    return " ".join(text.split())  # a message's own line breaks would make it several lines


def main(argv=None) -> int:
    """Run the command line; returns the exit code (0, 1, 2 or 130, see the module docstring)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv[: argv.index("--")] if "--" in argv else "--debug" in argv
    if debug:
        argv = [a for a in argv if a != "--debug"]
    command = "deformopt"
    try:
        parser = build_parser()
        args = parser.parse_args(_glue_negative_vectors(argv))
        logging.basicConfig(level=[logging.WARNING, logging.INFO, logging.DEBUG][min(args.verbose, 2)], format="%(levelname)s %(name)s: %(message)s")
        if not getattr(args, "func", None):
            print("deformopt: error: give a command (see deformopt --help)", file=sys.stderr)
            return EXIT_ERROR
        command = f"deformopt {args.command}"
        return int(args.func(args) or EXIT_OK)
    except SystemExit as exc:  # argparse (--help, --version, errors) and sys.exit() in a command
        code = exc.code
        return code if isinstance(code, int) else (EXIT_OK if code is None else EXIT_ERROR)
    except KeyboardInterrupt:
        if debug:
            traceback.print_exc()
        print(f"{command}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except BrokenPipeError:  # output piped into `head` and closed early: not an error
        sys.stderr.close()
        return EXIT_OK
    except (DeformoptError, OSError) as exc:
        if debug:
            traceback.print_exc()
        print(f"{command}: error: {_one_line(exc)}", file=sys.stderr)
        return EXIT_ERROR
    except Exception as exc:  # a bug: still one line and exit code 2, never 1 (which means "rejected")
        if debug:
            traceback.print_exc()
        print(f"{command}: internal error: {type(exc).__name__}: {_one_line(exc)} (rerun with --debug for the traceback, "
              "and please report it)", file=sys.stderr)
        return EXIT_ERROR


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
