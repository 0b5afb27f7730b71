"""Run every benchmark module ``benchmarks/bench_*.py`` and print one table.

Usage::

    python benchmarks/run.py            # all benchmarks
    python benchmarks/run.py lte dyn    # only modules whose name contains one of the words
    python benchmarks/run.py --quick    # fewer repetitions (smoke run)

Each module defines ``rows(quick: bool) -> list[dict]``; a row has the keys
``name`` (what was measured), ``value`` (float), ``unit``, and optionally ``goal``
(the target from the issue, as text) and ``note``.  Timing goals live here, never in
the tests.
"""

from __future__ import annotations

import argparse
import importlib.util
import pathlib
import sys
import time

HERE = pathlib.Path(__file__).resolve().parent


def _load(path: pathlib.Path):
    spec = importlib.util.spec_from_file_location(path.stem, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[path.stem] = module
    spec.loader.exec_module(module)
    return module


def _fmt(value: float) -> str:
    if value != value:  # NaN
        return "nan"
    if abs(value) >= 1000 or (abs(value) < 0.01 and value != 0):
        return f"{value:.3g}"
    return f"{value:.3f}".rstrip("0").rstrip(".")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("only", nargs="*", help="substrings of module names to run")
    parser.add_argument("--quick", action="store_true", help="fewer repetitions")
    args = parser.parse_args(argv)
    sys.path.insert(0, str(HERE))
    modules = sorted(HERE.glob("bench_*.py"))
    if args.only:
        modules = [m for m in modules if any(w in m.stem for w in args.only)]
    table = []
    for path in modules:
        t0 = time.perf_counter()
        for row in _load(path).rows(args.quick):
            table.append((path.stem[6:], row))
        print(f"# {path.stem}: {time.perf_counter() - t0:.1f} s", file=sys.stderr)
    widths = [max([len(r[1]["name"]) for r in table] + [4]), 12, 8, 18]
    head = f"| {'stage':<14} | {'benchmark':<{widths[0]}} | {'value':>{widths[1]}} | {'unit':<{widths[2]}} | {'goal':<{widths[3]}} | note"
    print(head)
    print("|" + "-" * 16 + "|" + "-" * (widths[0] + 2) + "|" + "-" * (widths[1] + 2) + "|" + "-" * (widths[2] + 2) + "|" + "-" * (widths[3] + 2) + "|------")
    for stage, row in table:
        print(
            f"| {stage:<14} | {row['name']:<{widths[0]}} | {_fmt(float(row['value'])):>{widths[1]}} | "
            f"{row.get('unit', ''):<{widths[2]}} | {row.get('goal', ''):<{widths[3]}} | {row.get('note', '')}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
