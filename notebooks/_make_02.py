"""Generate notebooks/02_offline_library.ipynb (run: python notebooks/_make_02.py)."""

from _nb import Notebook

nb = Notebook()
md, code = nb.md, nb.code

md("""
# 02 — Offline: optimal trajectories and the trajectory library

**The question.** What does the online stage start from? Which optimal motions does the library
hold, how different are they for different costs, how do they use the torque the drives have, and
which part of the workspace does the shipped library cover?

The offline stage (method.md §3) computes optimal task-space trajectories by Hermite–Simpson
direct collocation solved with IPOPT, and stores many of them — for a grid of boundary states
and several costs — in a **library** that the online stage deforms.

This notebook (small settings, so it runs in CI):

1. solves the paper's example once per cost and compares the results;
2. builds a small library with the progress bar, and inspects the coverage of the shipped one;
3. computes a path-constrained minimum-time motion of the SCARA and shows its torques against
   the speed-dependent limits.
""")
code("""
import logging, tempfile, pathlib
import numpy as np
%matplotlib inline
import matplotlib.pyplot as plt

import deformopt
from deformopt import collocation as co, library as lib
from deformopt.plotting import library as plots

robot = deformopt.load_robot("planar3dof")
start = np.array([0.0, 0.30, np.pi / 4])       # the paper's start, at rest
goal = np.array([0.18, 0.46, np.pi / 4])       # the paper's optimal goal ...
goal_vel = np.array([-0.4, 0.4, 0.08])         # ... reached with this velocity
N = 20                                          # grid intervals (small for CI)
""")
md("""
## 1. One trajectory per cost

`co.solve` builds the NLP for (robot, N, cost, constraints) once per process and reuses it.
Fixed-duration costs get the motion time; `cost="time"` frees it. The torques are piecewise
linear (P5), the states cubic Hermite (P6)–(P7), the dynamics hold at grid points and interval
centres, and the plan keeps a 10 % torque reserve for feedback and later deformation.
""")
code("""
cons = co.Constraints(torque_reserve=0.1)
results = {}
for cost in ["energy", "torque_rate", "jerk", "time"]:
    r = co.solve(robot, start, goal, goal_vel=goal_vel, cost=cost, duration=1.0, N=N, constraints=cons)
    results[cost] = r
    energy = float((np.diff(r.t)[:, None] / 3 * (r.tau[:-1]**2 + r.tau[:-1] * r.tau[1:] + r.tau[1:]**2)).sum())
    print(f"{cost:12s} {r.status.name:10s} T = {r.duration:.3f} s  int tau^2 dt = {energy:8.2f}  "
          f"max|tau| = {np.abs(r.tau).max(axis=0).round(2)}  {r.iterations} iterations, {1e3 * r.solve_time:.0f} ms")
""")
md("""
**What to look at.** Left: the four tool paths between the same start (square) and goal (star);
the dots are the collocation grid points. Right: the tool speed along each motion against time.
""")
code("""
fig = plots.plot_trajectories(results)
""")
md("""
**What it shows.** Same boundary states, four different motions: the cost decides the path, not
only the timing. The three fixed-duration motions take 1 s and move gently; minimum time
(red) is over in a fraction of that and reaches a much higher tool speed. The minimum-energy
trajectory has the smallest $\\int \\tau^2 dt$ of the fixed-duration ones (printed above).

**What to look at next.** The minimum-time torques per joint (blue, the collocation
interpolant) against the drive limit (solid) and the planning limit with the 10 % reserve
(dotted):
""")
code("""
fig = plots.plot_torques(robot, results["time"])
""")
md("""
**What it shows.** Bang-bang: every joint spends much of the motion on the dotted planning
limit, switching sides a few times. The solid line is never reached: the reserve is left for the
feedback and for the online deformation, whose torque the check of notebook 04 bounds.

**Warm starts.** The NLP's boundary states, duration and cost weights are parameters, so a
neighbouring result (same problem) starts IPOPT from its primal *and* dual solution:
""")
code("""
prob = co.get_problem(robot, N, cost="energy", constraints=cons)
near = goal + np.array([0.02, -0.01, 0.0])
cold = prob.solve(start, near, None, goal_vel, 1.0)
warm = prob.solve(start, near, None, goal_vel, 1.0, warm=results["energy"])
print(f"cold: {cold.iterations} iterations, warm from the neighbour: {warm.iterations} iterations; "
      f"same optimum: {abs(cold.cost - warm.cost) / cold.cost:.1e} relative difference")
""")
md("""
## 2. A small library, and the shipped one

A build spec lists groups of boundary states (explicit lists or grids) and costs. The build is
resumable (finished entries are skipped), writes every file atomically, verifies checksums on
load, and runs on a local process pool (`workers=`) or a dask cluster (`executor="dask"`).
""")
code("""
spec = {
    "robot": "planar3dof", "N": N, "chunk": 4, "constraints": {"torque_reserve": 0.1},
    "group": [{"name": "demo", "cost": "energy", "duration": 1.0, "starts": [start.tolist()],
               "goal_grid": {"x": [0.0, 0.1, 0.2], "y": [0.4, 0.5], "phi": [np.pi / 4]},
               "goal_vels": [[0, 0, 0], goal_vel.tolist()]}],
}
out = pathlib.Path(tempfile.mkdtemp()) / "demo_library"
report = lib.build(spec, out, progress=True)
print(report)
small = lib.load(out)
print(small, "\\nregion:", small.region)
""")
code("""
hits = small.nearest(start, goal, goal_vel=goal_vel, k=3)
for i, d in hits:
    e = small[i]
    print(f"entry {i}: goal {e.goal.round(3)}, goal_vel {e.goal_vel.round(3)}, distance {d:.3f}")
""")
md("""
The shipped library (`precomputed/planar3dof/`, built from `precomputed/planar3dof.spec.toml`)
covers goals around the paper's example and its deformed goal $(-0.23, 0.56, 0.64)$ with
several goal velocities and costs. Each entry stores its per-interval offline bounds
(method.md §4), so the online check never recomputes them.

**What to look at.** Every stored goal in the task plane, coloured by cost, with its goal
velocity as an arrow (scaled by 1/5); crosses mark entries whose solve did not converge; squares
are the starts; the dashed box is the task region the library claims to cover.
""")
code("""
shipped = lib.load("planar3dof")
print(shipped)
fig = plots.plot_coverage(shipped)
i, d = shipped.nearest(start, [-0.23, 0.56, 0.64], goal_vel=[-0.53, 0.66, 0.03], k=1)[0]
e = shipped[i]
print(f"nearest to the deformed goal: entry {i} ({e.cost_name}), goal {e.goal}, goal_vel {e.goal_vel}, distance {d:.3f}")
print("sup ||xd|| per interval (first 5):", e.xd_bound[:5].round(3))
""")
md("""
**What it shows.** The goals form a regular grid over the task box, most of them minimum-energy
motions, some minimum-time and torque-rate ones (the legend counts them), from a handful of
starts; the arrows show the goal velocities stored with them. A request inside the dashed box has stored
neighbours; the crossed entries did not converge and are never used (`Library.nearest` ranks
converged entries only).

## 3. Path-constrained minimum time (SCARA)

`min_time_along_path` fixes the path (a C2 spline through waypoints) and finds the fastest
rest-to-rest motion along it under the SCARA's speed-dependent torque limits
$\\max(-309.42, -1146 - 984.987\\,\\dot q_i) \\le \\tau_i \\le \\min(309.42, 1146 - 984.987\\,\\dot q_i)$.
The duration converges as N grows.

**What to look at.** The torques of the N = 40 solution (blue) against the speed-dependent limits
(black, moving with the joint speed), then the arm along the path.
""")
code("""
scara = deformopt.load_robot("scara")
waypoints = np.array([[0.8, 0.3], [0.6, 0.6], [0.2, 0.9]])
path = {n: co.min_time_along_path(scara, waypoints, N=n, method="collocation") for n in (10, 20, 40)}
for n, r in path.items():
    print(f"N = {n:3d}: {r.status.name}, t_f = {r.duration:.4f} s ({r.iterations} iterations)")
fig = plots.plot_torques(scara, path[40])
""")
md("""
**What it shows.** Time-optimal along a fixed path: joint 1 accelerates on its limit, follows
the limit down as its speed grows until the drive has almost no torque left (near 1.16 rad/s,
see `robots/scara.toml`), cruises there, and brakes on the other limit. The speed dependence,
not the peak torque, sets the duration. Joint 2 never binds. The arm sweeps the path once, with the dashed line
the commanded path:
""")
code("""
fig = plots.plot_arm(scara, path[40], frames=6)
""")
md("""
**Against a published result.** The thesis (§2.5.1) drives the same SCARA around the circle
$y(s) = (0.55 - \\sqrt{0.125}\\cos s,\\ 0.55 + \\sqrt{0.125}\\sin s)$, $s \\in [0, 2\\pi]$, from rest to rest;
its time-optimal $t_f$ is 3.683 s (PMP shooting after Bobrow et al.; 3.727 s by its dynamic
programming):
""")
code("""
s = np.linspace(0, 2 * np.pi, 25)
circle = np.column_stack([0.55 - np.sqrt(0.125) * np.cos(s), 0.55 + np.sqrt(0.125) * np.sin(s)])
for n in (25, 50):
    r = co.min_time_along_path(scara, circle, N=n, velocity_limits=False, method="collocation")
    print(f"N = {n}: {r.status.name}, t_f = {r.duration:.4f} s (published 3.683 s)")
""")

# ---- section 4 (issue 17): a dense path, side by side with TOPP-RA -------------------------------
md("""
## 4. A dense path: 1,000 waypoints, and TOPP-RA side by side

A path from CAD comes as many waypoints. `deformopt.path.time_optimal` (the default route of
`min_time_along_path`) puts the squared path speed $b = \\dot s^2$ on a fixed grid of the path
coordinate; the path's geometry is needed only at the grid points, so the cost does not depend
on the number of waypoints. Every limit is imposed at both ends of every grid interval, and the
result is sampled at the controller rate (1 kHz) and checked there with the robot's own inverse
dynamics. The thesis circle through 1,000 waypoints:
""")
code("""
from deformopt import path as tp
from deformopt.plotting import path as path_plots

dense = np.column_stack([0.55 - np.sqrt(0.125) * np.cos(np.linspace(0, 2 * np.pi, 1000)),
                         0.55 + np.sqrt(0.125) * np.sin(np.linspace(0, 2 * np.pi, 1000))])
plan = tp.time_optimal(scara, dense)
print(f"{plan.status.name}: t_f = {plan.duration:.4f} s (published 3.683 s), {plan.iterations} IPOPT iterations, "
      f"{plan.rounds} refinement round(s), {plan.wall_time:.2f} s wall")
print(f"largest relative torque excess: grid points {plan.grid_check.torque:.1e}, 1 kHz samples {plan.sample_check.torque:.1e}")
print(f"trajectory: {plan.trajectory.t.size} samples at 1 kHz, tau from the inverse dynamics")
fig = path_plots.plot_path_profile(plan)
""")
md("""
TOPP-RA (`pip install deformopt[compare]`) cannot express the SCARA's speed-dependent limit, so
the comparison uses the SCARA with its peak torque only, on the same path (TOPP-RA gets the
path's joint geometry through deformopt's IK) and the same grid:
""")
code("""
import time
from deformopt.models import robot_from_dict

try:
    import toppra
    import toppra.algorithm as talgo
    import toppra.constraint as tcon
    from toppra.interpolator import AbstractGeometricPath
except ImportError:
    toppra = None
    print("toppra is not installed (pip install deformopt[compare]): the comparison is skipped")

if toppra is not None:
    d = scara.to_dict()
    d["limits"]["torque"] = {"type": "box", "max": [309.42, 309.42]}
    peak_only = robot_from_dict(d, source="scara, peak torque only")
    geometry = tp.GeometricPath.through(dense)

    class JointPath(AbstractGeometricPath):
        def __call__(self, ss, order=0):
            out = geometry.joint(peak_only, np.atleast_1d(np.asarray(ss, float)))[order]
            return out[0] if np.ndim(ss) == 0 else out
        dof = property(lambda self: 2)
        path_interval = property(lambda self: np.array([0.0, geometry.length]))
        waypoints = property(lambda self: None)

    tau_fn = peak_only.functions.tau
    t0 = time.perf_counter()
    pc = tcon.JointTorqueConstraint(lambda q, qd, qdd: np.asarray(tau_fn(q, qd, qdd)).ravel(), np.array([[-309.42, 309.42]] * 2),
                                    np.zeros(2), discretization_scheme=tcon.DiscretizationType.Interpolation)
    inst = talgo.TOPPRA([pc], JointPath(), gridpoints=np.linspace(0, geometry.length, 1001), solver_wrapper="seidel")
    traj = inst.compute_trajectory(0, 0)
    t_toppra = time.perf_counter() - t0
    ours = tp.time_optimal(peak_only, geometry, velocity_limits=False)
    print(f"peak torque only: deformopt {ours.duration:.4f} s in {ours.wall_time:.2f} s, TOPP-RA {traj.duration:.4f} s in {t_toppra:.2f} s")
    fig = path_plots.plot_path_profile(ours, others={"TOPP-RA": (inst.problem_data.gridpoints, inst.problem_data.sd_vec)})
""")

nb.write("02_offline_library.ipynb")
