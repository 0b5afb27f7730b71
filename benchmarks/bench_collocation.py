"""Offline stage: collocation solve times (cold / warm), library build throughput, library load time."""

from __future__ import annotations

import pathlib
import shutil
import tempfile
import time

import numpy as np

import deformopt
from deformopt import collocation as co
from deformopt import library as L

ROOT = pathlib.Path(__file__).resolve().parents[1]
CASES = {
    "planar3dof": (np.array([0.0, 0.30, np.pi / 4]), np.array([0.18, 0.46, np.pi / 4]), np.array([-0.4, 0.4, 0.08]), 1.0),
    "scara": (np.array([0.8, 0.3]), np.array([0.2, 0.9]), np.array([0.0, 0.2]), 2.0),
}


def _solve_rows(name: str, N: int, cost: str, repeat: int) -> list[dict]:
    robot = deformopt.load_robot(name)
    start, goal, goal_vel, T = CASES[name]
    t0 = time.perf_counter()
    prob = co.CollocationProblem(robot, N, cost=cost)
    build = time.perf_counter() - t0
    base = prob.solve(start, goal, None, goal_vel, T)
    rng = np.random.default_rng(0)
    goals = goal + 0.02 * rng.standard_normal((repeat, goal.size))
    prob.solve(start, goals[0], None, goal_vel, T, warm=base)  # builds the warm-start IPOPT instance
    cold = [prob.solve(start, g, None, goal_vel, T) for g in goals]
    warm = [prob.solve(start, g, None, goal_vel, T, warm=base) for g in goals]
    med = lambda rs: float(np.median([r.solve_time for r in rs]))  # noqa: E731
    its = lambda rs: float(np.median([r.iterations for r in rs]))  # noqa: E731
    goal_cold = {"planar3dof": {60: "<= 250 ms"}}.get(name, {}).get(N, "") if cost == "energy" else ""
    goal_warm = {"planar3dof": {60: "<= 40 ms"}}.get(name, {}).get(N, "") if cost == "energy" else ""
    ok = sum(r.ok for r in cold + warm)
    return [
        {"name": f"{name} {cost} N={N} cold solve (median)", "value": 1e3 * med(cold), "unit": "ms", "goal": goal_cold,
         "note": f"{its(cold):.0f} IPOPT iterations; {ok}/{2 * repeat} converged"},
        {"name": f"{name} {cost} N={N} warm solve from a neighbour", "value": 1e3 * med(warm), "unit": "ms", "goal": goal_warm,
         "note": f"{its(warm):.0f} IPOPT iterations (primal+dual warm start, goal moved ~2 cm)"},
        {"name": f"{name} {cost} N={N} NLP build (once)", "value": build, "unit": "s", "goal": "", "note": "incl. IPOPT setup"},
    ]


def _build_rows(quick: bool) -> list[dict]:
    rows = []
    spec = L.read_spec(ROOT / "precomputed" / "planar3dof.spec.toml")
    energy = [t for t in spec.tasks if t.cost == {"energy": 1.0}]
    subset = spec.__class__(**{**spec.__dict__, "tasks": tuple(energy[: 24 if quick else 48]), "skipped": ()})
    tmp = pathlib.Path(tempfile.mkdtemp(prefix="bench_lib_"))
    try:
        for workers in (1, 2):
            out = tmp / f"w{workers}"
            rep = L.build(subset, out, workers=workers, progress=False)
            rows.append({"name": f"library build, {len(subset.tasks)} energy entries N=40, {workers} worker(s)",
                         "value": len(subset.tasks) / rep.wall_time, "unit": "traj/s", "goal": "",
                         "note": f"{rep.wall_time:.1f} s incl. worker start and NLP builds"})
        if not quick:
            rep = L.build(spec, tmp / "full", workers=2, progress=False)
            rows.append({"name": f"planar3dof shipped spec ({rep.total} entries, N=40), 2 workers", "value": rep.wall_time,
                         "unit": "s", "goal": "< 30 s (200 entries)", "note": f"{rep.failed} not converged; incl. 18 minimum-time entries"})
        t0 = time.perf_counter()
        for _ in range(3):
            L.load("planar3dof")
        rows.append({"name": "load shipped planar3dof library", "value": 1e3 * (time.perf_counter() - t0) / 3, "unit": "ms",
                     "goal": "< 500 ms", "note": "checksums of every entry verified"})
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return rows


def _path_rows(quick: bool) -> list[dict]:
    """Thesis §2.5.1 circle for the SCARA: convergence of the time-optimal t_f in N (published: 3.683 s)."""
    robot = deformopt.load_robot("scara")
    s = np.linspace(0, 2 * np.pi, 49)
    wp = np.column_stack([0.55 - np.sqrt(0.125) * np.cos(s), 0.55 + np.sqrt(0.125) * np.sin(s)])
    out = []
    for N in (25, 50) if quick else (25, 50, 100, 200):
        t0 = time.perf_counter()
        res = co.min_time_along_path(robot, wp, N=N, velocity_limits=False)
        out.append({"name": f"scara thesis circle min time along path, N={N}", "value": res.duration, "unit": "s",
                    "goal": "3.683 s published", "note": f"{res.status.name}, {time.perf_counter() - t0:.1f} s wall incl. build "
                    "(PMP shooting 3.683 s, thesis DP 3.727 s)"})
    return out


def rows(quick: bool) -> list[dict]:
    repeat = 3 if quick else 9
    out = []
    for name in CASES:
        for N in (30, 60):
            out += _solve_rows(name, N, "energy", repeat)
        out += _solve_rows(name, 30, "time", max(2, repeat // 3))
    return out + _path_rows(quick) + _build_rows(quick)


if __name__ == "__main__":
    for r in rows(quick=True):
        print(r)
