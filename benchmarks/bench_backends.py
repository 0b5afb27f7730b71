"""The hand-written SIMD kernels (deformopt._native) against casadi's own generated C.

Issue 15 asks whether the translator earns its place: keep it only if it is at least 2x faster
on the K = 100 check than casadi's generated C compiled at ``-O3 -march=native``.  Measured in
one run, on the same deformed trajectories as ``bench_feasibility`` (K ~ 100 superimposed
intervals), per robot and backend:

* ``simd``: the default on x86-64 with AVX2 and FMA, the AVX2 build of the kernels (4 rows per
  instruction, libmvec) with the whole first pass in one compiled call (``check_all``);
* ``portable``: the portable build of the same C (``DEFORMOPT_SIMD=portable``; no target flags,
  libm lane by lane), what runs on any other machine with a C compiler, first pass included;
* ``casadi -O1``: casadi's JIT at its fallback flags (what runs with a casadi version the
  translator was not tested on): no compiled first pass, so the check takes its step-by-step
  route, with its own verdicts;
* ``casadi -O3 -march=native``: the same with casadi's C compiled at ``-O3 -march=native``.

Rows: the per-piece graph alone on the K rows, one piece per interval (pure arithmetic, one batch), the whole check
(``FeasibilityChecker.check``), the accept path (deform + check), and the ratios of the other
backends to ``simd``.  The portable build's reports are compared with the ``simd`` ones (same
verdicts, bounds equal to 1e-8 relative) before timing; the casadi routes' verdicts are counted
(their step-by-step route is sound and may be looser).

The K = 100 check and the accept path are also timed side by side with another checkout
(``DEFORMOPT_BASELINE_SRC``, default ``/work/main/src``; ``_check_path.py`` in subprocesses,
interleaved, the better of two), to show the AVX2 path unchanged by a change to the kernels.

The extension's library query and deformation products (``_native.helpers``: ``nearest``,
``deform``) stay only if they shorten the whole accept path by at least 1.25x: the retarget
accept path over the acceptance grid's direct accepts (``_accept_path.py``, as
``bench_retarget``), with them and with their numpy routes (``DEFORMOPT_NATIVE_HELPERS=0``),
each the better of two interleaved subprocess runs.
"""

from __future__ import annotations

import json
import os
import pathlib
import subprocess
import sys

import numpy as np

from _timing import percentiles
from bench_feasibility import SETUPS, requests
from deformopt import _native, compiled
from deformopt.feasibility import cache
from deformopt.feasibility import DisturbanceBound, FeasibilityChecker

#: Per backend: the build of the translated kernels (a key of ``_native.MODES``) or casadi's JIT flags.
BACKENDS = {"simd": "avx2", "portable": "portable", "casadi -O1": ("-O1",), "casadi -O3 -march=native": ("-O3", "-march=native")}


def _checker(robot, constants, dist, backend):
    """A checker whose compiled graphs use the backend (a build name, or casadi's JIT flags)."""
    saved = (_native._AVAILABLE, _native._MODE, compiled.JIT_FLAGS, dict(cache._ENTRY_CACHE))
    try:
        cache._ENTRY_CACHE.clear()  # compile this backend's graphs, not reuse another's
        if isinstance(backend, tuple):
            _native._AVAILABLE = False
            compiled.JIT_FLAGS = backend
        else:
            _native._AVAILABLE, _native._MODE = None, backend
        checker = FeasibilityChecker(robot, constants, robot.gains.kp, robot.gains.kv, dist)
    finally:
        _native._AVAILABLE, _native._MODE, compiled.JIT_FLAGS = saved[:3]
        cache._ENTRY_CACHE.clear()
        cache._ENTRY_CACHE.update(saved[3])
    return checker


def _baseline_check_path(reps: int) -> dict:
    """Per robot: {"here"|"base": (check p50, accept p50)} (s), each the better of two subprocess
    runs of ``_check_path.py``, interleaved so both see the same machine; {} without a baseline."""
    base = os.environ.get("DEFORMOPT_BASELINE_SRC", "/work/main/src")
    here = pathlib.Path(__file__).resolve().parent
    if not pathlib.Path(base).is_dir():
        return {}
    runs = {"here": [], "base": []}
    for _ in range(2):
        for which, src in (("base", base), ("here", str(here.parent / "src"))):
            env = {**os.environ, "PYTHONPATH": os.pathsep.join([src, str(here)])}
            done = subprocess.run([sys.executable, str(here / "_check_path.py"), str(reps)], env=env, capture_output=True, text=True, timeout=1800, check=False)
            if done.returncode != 0:  # e.g. the other checkout mid-merge: no comparison, say so
                print(f"# baseline {src} failed: {done.stderr.strip().splitlines()[-1:]}", file=sys.stderr)
                return {}
            runs[which].append(json.loads(done.stdout.strip().splitlines()[-1]))
    return {
        name: {which: tuple(min(r[name][k] for r in runs[which]) for k in ("check", "accept")) for which in runs}
        for name in runs["here"][0]
    }


def _accept_path_helpers(quick: bool) -> dict:
    """Per robot: the grid accept path's p50 (s, the median over goals) with the helpers and with
    their numpy routes, each the better of two runs, interleaved so both see the same machine."""
    from _retarget_grid import CASES

    here = pathlib.Path(__file__).resolve().parent
    got = {}
    for name in CASES:
        runs = {"1": [], "0": []}
        for _ in range(2):
            for mode in runs:
                env = {**os.environ, "DEFORMOPT_NATIVE_HELPERS": mode, "PYTHONPATH": os.pathsep.join([str(here.parent / "src"), str(here)])}
                cmd = [sys.executable, str(here / "_accept_path.py"), name, "quick" if quick else "full"]
                done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=1800, check=True)
                runs[mode].append(float(np.median(json.loads(done.stdout.strip().splitlines()[-1])["p50s"])))
        got[name] = (min(runs["1"]), min(runs["0"]))
    return got


def _cycle(fn, items):
    state = {"i": 0}

    def call():
        state["i"] = (state["i"] + 1) % len(items)
        return fn(items[state["i"]])

    return call


def rows(quick: bool) -> list[dict]:
    out: list[dict] = []
    reps = 30 if quick else 300
    for name in SETUPS:
        req = requests(name)
        robot, constants, deformer, x, goals, trajs = req.robot, req.constants, req.deformer, req.x, req.goals, req.trajs
        k = trajs[0].t_grid.size - 1
        dist = DisturbanceBound.linf(robot.disturbance.linf)
        n = robot.dof
        z = [np.concatenate([t.ctrl.reshape(-1, 4 * n), np.diff(t.t_grid)[:, None]], axis=1) for t in trajs]
        checkers = {b: _checker(robot, constants, dist, how) for b, how in BACKENDS.items()}
        reference = [checkers["simd"].check(t) for t in trajs]
        timed = {}
        for backend, checker in checkers.items():
            piece = checker._fused_evaluator()
            if backend == "simd" and piece.backend != "simd":
                out.append(dict(name=f"{name}: no SIMD kernels on this machine", value=float("nan"), unit="-", note="nothing to compare"))
                break
            agree = 0
            for ref, t in zip(reference, trajs):
                got = checker.check(t)
                agree += got.accepted == ref.accepted
                if backend == "portable":  # the same first pass: the same reports, to libmvec's rounding
                    assert piece.backend == "portable" and got.accepted == ref.accepted, f"{backend}: another verdict"
                    np.testing.assert_allclose(got.bound, ref.bound, rtol=1e-8, atol=1e-12)
            graph = percentiles(_cycle(piece, z), repeat=reps, warmup=3)
            check = percentiles(_cycle(checker.check, trajs), repeat=reps, warmup=3)
            accept = percentiles(_cycle(lambda g, c=checker: c.check(deformer.deform(x[0], g)), goals), repeat=reps, warmup=3)
            timed[backend] = (graph["p50"], check["p50"], accept["p50"])
            note = f"backend {piece.backend}; simd accepted {sum(r.accepted for r in reference)}/{len(trajs)}, same verdict {agree}/{len(trajs)}"
            out.append(dict(name=f"{name}: per-piece graph on {k} rows, {backend}", value=graph["p50"] * 1e6, unit="us p50", note=note))
            out.append(dict(name=f"{name}: check (K={k}), {backend}", value=check["p50"] * 1e6, unit="us p50", note=f"p99 {check['p99'] * 1e6:.0f} us"))
            out.append(dict(name=f"{name}: accept path deform + check, {backend}", value=accept["p50"] * 1e6, unit="us p50"))
        for backend in BACKENDS:
            if backend == "simd" or backend not in timed or "simd" not in timed:
                continue
            for i, what in enumerate(("per-piece graph", f"check (K={k})", "accept path")):
                out.append(dict(name=f"{name}: {what}, {backend} / simd", value=timed[backend][i] / timed["simd"][i], unit="x",
                                goal=">= 2 to keep _native" if i == 1 and "O3" in backend else ""))
    for name, got in _baseline_check_path(reps).items():
        for i, what in enumerate(("check (K=100)", "accept path deform + check")):
            here, base = got["here"][i], got["base"][i]
            out.append(dict(name=f"{name}: {what}, this code / baseline ({os.environ.get('DEFORMOPT_BASELINE_SRC', '/work/main/src')})",
                            value=here / base, unit="x", goal="within noise (AVX2 path unchanged)",
                            note=f"p50 {here * 1e6:.1f} / {base * 1e6:.1f} us, better of two interleaved runs; load {open('/proc/loadavg').read().split()[0]}"))
    if _native.helpers() is None:
        out.append(dict(name="accept path: no native helpers on this machine", value=float("nan"), unit="-", note="nothing to compare"))
        return out
    for name, (native, numpy_route) in _accept_path_helpers(quick).items():
        what = f"{name}: retarget accept path (grid's direct accepts)"
        out.append(dict(name=f"{what}, native nearest + deform", value=native * 1e6, unit="us p50"))
        out.append(dict(name=f"{what}, numpy query + deformation", value=numpy_route * 1e6, unit="us p50"))
        out.append(dict(name=f"{what}, numpy / native helpers", value=numpy_route / native, unit="x", goal=">= 1.25 to keep them"))
    return out
