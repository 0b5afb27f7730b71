"""Regenerate every notebook of this folder from its ``_make_NN.py`` generator.

``python notebooks/_make_all.py --execute`` rewrites and executes them all, storing their outputs
(the command to run before committing a notebook change); ``--check`` writes nothing and fails
when a stored notebook's cells differ from its generator's; ``--counts`` prints, per stored
notebook, its cells that draw, its image outputs and its size (the CI prints this table); without
a flag the notebooks are written without outputs. Each generator runs in its own process, one after the other (the
notebooks time some of their calls, so running them side by side would distort those figures).
Names after the flag select generators: ``python notebooks/_make_all.py --execute 03 05``.
"""

from __future__ import annotations

import argparse
import pathlib
import subprocess
import sys
import time

import nbformat

import _nb

FOLDER = pathlib.Path(__file__).resolve().parent


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument("--execute", action="store_true", help="execute every notebook and store its outputs")
    mode.add_argument("--check", action="store_true", help="write nothing; fail if a stored notebook is stale")
    mode.add_argument("--counts", action="store_true", help="print the image outputs of every stored notebook")
    parser.add_argument("only", nargs="*", help="notebook numbers to regenerate (default: all)")
    args = parser.parse_args(argv)
    scripts = sorted(FOLDER.glob("_make_[0-9][0-9]*.py"))
    if args.only:
        scripts = [s for s in scripts if s.stem.removeprefix("_make_") in args.only]
        if not scripts:
            parser.error(f"no generator _make_NN.py for {args.only}")
    if args.counts:
        return counts(sorted(FOLDER.glob("[0-9][0-9]_*.ipynb")))
    flag = ["--execute"] if args.execute else ["--check"] if args.check else []
    failed = []
    start = time.perf_counter()
    for script in scripts:
        t0 = time.perf_counter()
        rc = subprocess.run([sys.executable, script.name, *flag], cwd=FOLDER, check=False).returncode
        print(f"{script.name}: {'ok' if rc == 0 else f'FAILED (exit {rc})'} in {time.perf_counter() - t0:.0f} s", flush=True)
        if rc:
            failed.append(script.name)
    print(f"{len(scripts) - len(failed)} of {len(scripts)} generators ok in {time.perf_counter() - start:.0f} s" + (f"; failed: {', '.join(failed)}" if failed else ""))
    return 1 if failed else 0


def counts(paths) -> int:
    """Print cells that draw, image outputs and size per stored notebook; 1 if one shows too few."""
    print(f"{'notebook':32s} {'cells that draw':>15s} {'images':>6s} {'size':>8s}  check")
    bad = 0
    for path in paths:
        nb = nbformat.read(path, as_version=4)
        problems = _nb.check_images(nb)
        bad += bool(problems)
        drawing = sum(n > 0 for n in _nb.figure_sites(nb))
        print(f"{path.stem:32s} {drawing:15d} {sum(_nb.cell_images(nb)):6d} {path.stat().st_size / 1e3:6.0f} kB  {'; '.join(problems) or 'ok'}")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
