"""The hand-written SIMD kernels (deformopt._native) against casadi's own generated C.

Issue 15 asks whether the translator earns its place: keep it only if it is at least 2x faster
on the K = 100 check than casadi's generated C compiled at ``-O3 -march=native``.  Measured in
one run, on the same deformed trajectories as ``bench_feasibility`` (K ~ 100 superimposed
intervals), per robot and backend:

* ``simd``: today's default, the AVX2 kernels (4 rows per instruction) with the whole first
  pass in one compiled call (``check_all``);
* ``casadi -O1``: casadi's JIT at today's fallback flags, the check stage by stage with numpy in
  between (what runs without AVX2);
* ``casadi -O3 -march=native``: the same with casadi's C compiled at ``-O3 -march=native``.

Rows: the per-interval graph alone on the K rows (pure arithmetic, one batch), the whole check
(``FeasibilityChecker.check``), the accept path (deform + check), and the ratios of the casadi
routes to ``simd``.  Every backend's reports are compared with the ``simd`` ones (same verdicts,
bounds equal to 1e-9 relative) before timing.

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

import deformopt
from _timing import percentiles
from bench_feasibility import SETUPS, _deformer, _goals
from deformopt import _native, compiled
from deformopt.feasibility import cache
from deformopt.feasibility import DisturbanceBound, FeasibilityChecker, compute_constants

BACKENDS = {"simd": None, "casadi -O1": ("-O1",), "casadi -O3 -march=native": ("-O3", "-march=native")}


def _checker(robot, constants, dist, flags):
    """A checker whose compiled graphs use the backend (``flags`` None: the SIMD kernels)."""
    saved = (_native._AVAILABLE, compiled.JIT_FLAGS, dict(cache._ENTRY_CACHE))
    try:
        cache._ENTRY_CACHE.clear()  # compile this backend's graphs, not reuse another's
        if flags is not None:
            _native._AVAILABLE = False
            compiled.JIT_FLAGS = flags
        else:
            _native._AVAILABLE = None  # detect again
        checker = FeasibilityChecker(robot, constants, robot.gains.kp, robot.gains.kv, dist)
    finally:
        _native._AVAILABLE, compiled.JIT_FLAGS = saved[0], saved[1]
        cache._ENTRY_CACHE.clear()
        cache._ENTRY_CACHE.update(saved[2])
    return checker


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
    for name, setup in SETUPS.items():
        robot = deformopt.load_robot(name)
        constants = compute_constants(robot, region=setup["region"], cells=setup["cells"])
        deformer, x = _deformer(setup)
        goals = _goals(setup, x, 8, np.random.default_rng(1))
        trajs = [deformer.deform(x[0], g) for g in goals]
        k = trajs[0].t_grid.size - 1
        dist = DisturbanceBound.linf(robot.disturbance.linf)
        n = robot.dof
        z = [np.concatenate([t.ctrl.reshape(-1, 4 * n), np.diff(t.t_grid)[:, None]], axis=1) for t in trajs]
        checkers = {b: _checker(robot, constants, dist, flags) for b, flags in BACKENDS.items()}
        reference = [checkers["simd"].check(t) for t in trajs]
        timed = {}
        for backend, checker in checkers.items():
            per_interval = checker._fused_evaluator()[1]
            if backend == "simd" and per_interval.backend != "simd":
                out.append(dict(name=f"{name}: no SIMD kernels on this machine", value=float("nan"), unit="-", note="nothing to compare"))
                break
            for ref, t in zip(reference, trajs):
                got = checker.check(t)
                assert got.accepted == ref.accepted, f"{backend}: another verdict"
                np.testing.assert_allclose(got.bound, ref.bound, rtol=1e-9, atol=1e-12)
            graph = percentiles(_cycle(per_interval, z), repeat=reps, warmup=3)
            check = percentiles(_cycle(checker.check, trajs), repeat=reps, warmup=3)
            accept = percentiles(_cycle(lambda g, c=checker: c.check(deformer.deform(x[0], g)), goals), repeat=reps, warmup=3)
            timed[backend] = (graph["p50"], check["p50"], accept["p50"])
            note = f"backend {per_interval.backend}; accepted {sum(r.accepted for r in reference)}/{len(trajs)}"
            out.append(dict(name=f"{name}: per-interval graph on {k} rows, {backend}", value=graph["p50"] * 1e6, unit="us p50", note=note))
            out.append(dict(name=f"{name}: check (K={k}), {backend}", value=check["p50"] * 1e6, unit="us p50", note=f"p99 {check['p99'] * 1e6:.0f} us"))
            out.append(dict(name=f"{name}: accept path deform + check, {backend}", value=accept["p50"] * 1e6, unit="us p50"))
        for backend in BACKENDS:
            if backend == "simd" or backend not in timed or "simd" not in timed:
                continue
            for i, what in enumerate(("per-interval graph", f"check (K={k})", "accept path")):
                out.append(dict(name=f"{name}: {what}, {backend} / simd", value=timed[backend][i] / timed["simd"][i], unit="x",
                                goal=">= 2 to keep _native" if i == 1 and "O3" in backend else ""))
    if _native.helpers() is None:
        out.append(dict(name="accept path: no native helpers on this machine", value=float("nan"), unit="-", note="nothing to compare"))
        return out
    for name, (native, numpy_route) in _accept_path_helpers(quick).items():
        what = f"{name}: retarget accept path (grid's direct accepts)"
        out.append(dict(name=f"{what}, native nearest + deform", value=native * 1e6, unit="us p50"))
        out.append(dict(name=f"{what}, numpy query + deformation", value=numpy_route * 1e6, unit="us p50"))
        out.append(dict(name=f"{what}, numpy / native helpers", value=numpy_route / native, unit="x", goal=">= 1.25 to keep them"))
    return out
