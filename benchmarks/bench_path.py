"""Minimum time along a dense path: deformopt's path grid against its collocation route and TOPP-RA.

Rows (all measured in one run, side by side):

* the thesis circle (SCARA, speed-dependent limits) through 61 and 1,000 waypoints: duration,
  wall and CPU time of ``deformopt.path.time_optimal`` (grid of 1,000 intervals);
* scaling: wall and CPU time against 100 / 1,000 / 10,000 waypoints (the plot, of CPU time,
  which a shared machine inflates less than wall time, is written to ``docs/path_scaling.png``,
  or ``out/path_scaling.png`` with ``--quick``);
* TOPP-RA (``pip install deformopt[compare]``) on the same paths with box torque limits (the
  SCARA with its peak torque only, the planar arm without its viscous friction, which TOPP-RA's
  torque constraint cannot express): durations, wall times, TOPP-RA's converged duration on a
  fine grid, and the largest torque excess of both results on a 10 kHz resampling.
"""

from __future__ import annotations

import pathlib
import time

import numpy as np

import deformopt
from deformopt import collocation as co
from deformopt import path as P
from deformopt.models import robot_from_dict

ROOT = pathlib.Path(__file__).resolve().parents[1]
THESIS_TF = 3.683


def thesis_circle(k: int) -> np.ndarray:
    s = np.linspace(0, 2 * np.pi, k)
    return np.column_stack([0.55 - np.sqrt(0.125) * np.cos(s), 0.55 + np.sqrt(0.125) * np.sin(s)])


def planar_path(k: int) -> np.ndarray:
    """The paper's start to its deformed goal through (0.1, 0.42, 0.7), densely resampled."""
    coarse = P.GeometricPath.through(np.array([[0.0, 0.30, np.pi / 4], [0.1, 0.42, 0.7], [-0.23, 0.56, 0.64]]))
    return coarse.evaluate(np.linspace(0, coarse.length, k))[0]


def scara_peak_only():
    d = deformopt.load_robot("scara").to_dict()
    d["limits"]["torque"] = {"type": "box", "max": list(d["limits"]["torque"]["peak"])}
    return robot_from_dict(d, source="scara, peak torque only")


def _timed(fn):
    t0, c0 = time.perf_counter(), time.process_time()
    out = fn()
    return out, time.perf_counter() - t0, time.process_time() - c0


def _median_run(fn, repeat: int):
    runs = [_timed(fn) for _ in range(repeat)]
    i = int(np.argsort([r[1] for r in runs])[len(runs) // 2])
    return runs[i]


def _excess(robot, q, qd, qdd) -> float:
    """Largest torque excess over the limits (relative to the peak torque) of a motion."""
    tau = robot.inverse_dynamics(q, qd, qdd)
    lo, hi = robot.torque_limits(qd)
    return float((np.maximum(tau - hi, lo - tau) / robot.limits.torque.magnitude).max())


def _toppra(robot, path, grid):
    """TOPP-RA on the same geometric path (its joint geometry through the robot's IK); None if not installed."""
    try:
        import toppra.algorithm as algo
        import toppra.constraint as constraint
        from toppra.interpolator import AbstractGeometricPath
    except ImportError:
        return None

    class Joint(AbstractGeometricPath):
        def __call__(self, ss, order=0):
            scalar = np.ndim(ss) == 0
            out = path.joint(robot, np.atleast_1d(np.asarray(ss, float)))[order]
            return out[0] if scalar else out

        @property
        def dof(self):
            return robot.dof

        @property
        def path_interval(self):
            return np.array([0.0, path.length])

        @property
        def waypoints(self):
            return None

    fn = robot.functions.tau
    lim = np.column_stack([-robot.limits.torque.magnitude, robot.limits.torque.magnitude])

    def run():
        pc = constraint.JointTorqueConstraint(lambda q, qd, qdd: np.asarray(fn(q, qd, qdd)).ravel(), lim, np.zeros(robot.dof),
                                              discretization_scheme=constraint.DiscretizationType.Interpolation)
        gp = None if grid is None else np.linspace(0, path.length, grid + 1)
        inst = algo.TOPPRA([pc], Joint(), gridpoints=gp, solver_wrapper="seidel")
        traj = inst.compute_trajectory(0, 0)
        return traj, len(inst.gridpoints) - 1

    return run


def _thesis_rows(quick: bool) -> list[dict]:
    scara = deformopt.load_robot("scara")
    rows = []
    first, wall_first, _ = _timed(lambda: P.time_optimal(scara, thesis_circle(1000)))  # builds the NLP (once per process)
    res = {}
    for k in (61, 1000):
        res[k], wall, cpu = _median_run(lambda: P.time_optimal(scara, thesis_circle(k)), 1 if quick else 3)
        r = res[k]
        rows.append({"name": f"thesis circle, {k} waypoints, grid 1000: duration", "value": r.duration, "unit": "s",
                     "goal": "3.683 s +- 0.5 %", "note": f"{r.status.name}, {100 * (r.duration / THESIS_TF - 1):+.3f} % from the thesis"})
        rows.append({"name": f"thesis circle, {k} waypoints, grid 1000: wall time", "value": wall, "unit": "s",
                     "goal": "<= 1 s" if k == 1000 else "", "note": f"CPU {cpu:.3f} s; {r.iterations} IPOPT iterations, "
                     f"{r.rounds} refinement round(s), IPOPT {r.solve_time:.3f} s"})
    rows.append({"name": "thesis circle, 1000 waypoints: first call (NLP build included)", "value": wall_first, "unit": "s",
                 "goal": "", "note": f"{first.status.name}"})
    rows.append({"name": "thesis circle: 1000 against 61 waypoints", "value": 100 * (res[1000].duration / res[61].duration - 1),
                 "unit": "%", "goal": "|.| <= 0.2 %", "note": ""})
    for n in (250, 500) if quick else (250, 500, 2000):
        r = P.time_optimal(scara, thesis_circle(1000), settings=P.PathSettings(grid=n))
        rows.append({"name": f"thesis circle, 1000 waypoints, grid {n}: duration", "value": r.duration, "unit": "s", "goal": "",
                     "note": f"{r.status.name}; wall {r.wall_time:.3f} s"})
    return rows


def _scaling_rows(quick: bool) -> tuple[list[dict], dict, dict]:
    scara = deformopt.load_robot("scara")
    box = scara_peak_only()
    counts, walls, rows = {}, {}, []
    ks = (100, 1000, 10000)
    grid = [_median_run(lambda k=k: P.time_optimal(scara, thesis_circle(k)), 1 if quick else 3) for k in ks]
    counts["deformopt path grid (1000), speed-dependent limits"] = ks
    walls["deformopt path grid (1000), speed-dependent limits"] = [g[2] for g in grid]
    for k, (r, wall, cpu) in zip(ks, grid):
        rows.append({"name": f"scaling: deformopt grid 1000, {k} waypoints", "value": wall, "unit": "s", "goal": "flat",
                     "note": f"CPU {cpu:.3f} s; T = {r.duration:.5f} s"})
    gb = [_median_run(lambda k=k: P.time_optimal(box, thesis_circle(k), velocity_limits=False), 1 if quick else 3) for k in ks]
    counts["deformopt path grid (1000), peak torque only"] = ks
    walls["deformopt path grid (1000), peak torque only"] = [g[2] for g in gb]
    for k, (r, wall, cpu) in zip(ks, gb):
        rows.append({"name": f"scaling: deformopt grid 1000 (peak only), {k} waypoints", "value": wall, "unit": "s", "goal": "",
                     "note": f"CPU {cpu:.3f} s; T = {r.duration:.5f} s"})
    run = _toppra(box, P.GeometricPath.through(thesis_circle(100)), 1000)
    if run is not None:
        tp = []
        for k in ks:
            run = _toppra(box, P.GeometricPath.through(thesis_circle(k)), 1000)
            (traj, _), wall, cpu = _median_run(run, 1 if quick else 3)
            tp.append(cpu)
            rows.append({"name": f"scaling: TOPP-RA grid 1000 (peak only), {k} waypoints", "value": wall, "unit": "s", "goal": "",
                         "note": f"CPU {cpu:.3f} s; T = {traj.duration:.5f} s"})
        counts["TOPP-RA grid 1000, peak torque only"] = ks
        walls["TOPP-RA grid 1000, peak torque only"] = tp
    kc = (25, 61) if quick else (25, 61, 100)
    col = [_timed(lambda k=k: co.min_time_along_path(scara, thesis_circle(k), N=100, velocity_limits=False, method="collocation"))
           for k in kc]
    counts["deformopt collocation route (N = 100)"] = kc
    walls["deformopt collocation route (N = 100)"] = [c[2] for c in col]
    for k, (r, wall, cpu) in zip(kc, col):
        rows.append({"name": f"scaling: collocation route N=100, {k} waypoints", "value": wall, "unit": "s", "goal": "",
                     "note": f"{r.status.name}, T = {r.duration:.5f} s (incl. NLP build: the spline is inside it)"})
    return rows, counts, walls


def _toppra_rows(quick: bool) -> list[dict]:
    rows = []
    planar = deformopt.load_robot("planar3dof").without_effect("viscous_friction")
    cases = {"scara peak only, thesis circle": (scara_peak_only(), thesis_circle(1000)),
             "planar3dof (no viscous friction), paper path": (planar, planar_path(1000))}
    for label, (robot, wp) in cases.items():
        path = P.GeometricPath.through(wp)
        P.time_optimal(robot, path, velocity_limits=False)  # builds this row count's NLP
        r, wall, cpu = _median_run(lambda: P.time_optimal(robot, path, velocity_limits=False), 1 if quick else 3)
        ts = np.linspace(0, r.duration, int(r.duration * 1e4) + 1)
        m = r.evaluate(ts)
        rows.append({"name": f"{label}, 1000 waypoints: deformopt grid 1000", "value": r.duration, "unit": "s", "goal": "",
                     "note": f"{r.status.name}; wall {wall:.3f} s, CPU {cpu:.3f} s; torque excess on a 10 kHz resampling "
                     f"{_excess(robot, m.q, m.qd, m.qdd):.1e} of the peak"})
        if _toppra(robot, path, 1000) is None:
            rows.append({"name": f"{label}: TOPP-RA", "value": float("nan"), "unit": "", "goal": "", "note": "toppra is not installed"})
            continue
        (traj, n), twall, tcpu = _median_run(_toppra(robot, path, 1000), 1 if quick else 3)
        tts = np.linspace(0, traj.duration, int(traj.duration * 1e4) + 1)
        tex = _excess(robot, *(traj(tts, o) for o in range(3)))
        rows.append({"name": f"{label}: TOPP-RA grid {n}", "value": traj.duration, "unit": "s", "goal": "",
                     "note": f"wall {twall:.3f} s, CPU {tcpu:.3f} s; torque excess of its spline output on a 10 kHz resampling {tex:.1e}"})
        rows.append({"name": f"{label}: deformopt wall / TOPP-RA wall (grid 1000)", "value": wall / twall, "unit": "x",
                     "goal": "<= 3", "note": f"CPU ratio {cpu / tcpu:.2f}"})
        (dtraj, dn), dwall, _ = _timed(_toppra(robot, path, None))
        rows.append({"name": f"{label}: TOPP-RA default grid ({dn})", "value": dtraj.duration, "unit": "s", "goal": "",
                     "note": f"wall {dwall:.3f} s"})
        fine = 4000 if quick else 16000
        (ftraj, _), fwall, _ = _timed(_toppra(robot, path, fine))
        rows.append({"name": f"{label}: TOPP-RA grid {fine} (converged)", "value": ftraj.duration, "unit": "s", "goal": "",
                     "note": f"wall {fwall:.1f} s"})
        rows.append({"name": f"{label}: deformopt against converged TOPP-RA", "value": 100 * (r.duration / ftraj.duration - 1),
                     "unit": "%", "goal": "<= 0.5 %", "note": "positive: longer"})
    return rows


def rows(quick: bool) -> list[dict]:
    out = _thesis_rows(quick)
    scaling, counts, walls = _scaling_rows(quick)
    from deformopt.plotting.path import plot_scaling

    target = ROOT / ("out" if quick else "docs") / "path_scaling.png"
    target.parent.mkdir(exist_ok=True)
    fig = plot_scaling(counts, walls, ylabel="CPU time [s]", title="minimum time along the thesis circle")
    fig.savefig(target, dpi=110)
    out += scaling
    out.append({"name": "scaling plot", "value": float("nan"), "unit": "", "goal": "", "note": str(target.relative_to(ROOT))})
    return out + _toppra_rows(quick)


if __name__ == "__main__":
    for r in rows(quick=True):
        print(r)
