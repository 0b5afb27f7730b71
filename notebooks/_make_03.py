"""Generate notebooks/03_deformation.ipynb (run: python notebooks/_make_03.py)."""

from __future__ import annotations

from _nb import Notebook

nb = Notebook()
md, code = nb.md, nb.code

md(r"""
# 03 — Online deformation: Laplacian trajectory editing and the Bernstein spline

**The question.** A stored optimal motion ends at the wrong place. How do we bend it to the new
boundary states in microseconds, keep what made it good, and know *in advance*, without
sampling, how fast and how hard the bent motion can be on every interval? The torque check of
notebook 04 needs exactly these velocity and acceleration bounds.

A stored optimal trajectory is moved to new boundary conditions online (method.md section 4):

* **discrete LTE** keeps the acceleration profile of the samples in the least-squares sense and meets new boundary positions and velocities;
* its continuous limit is closed-form: the optimal trajectory **plus a cubic Bernstein spline** built from the changes of boundary position and velocity;
* the spline's **control points bound** its velocity and acceleration on every interval of the **superimposed grid** (P20), which the torque-feasibility check (notebook 04) consumes.

Eight figures: the bent paths, via points, the grid the check works on, the control polygon,
the bounds against the true curves, how subdivision tightens them, and the QP with an obstacle.
This notebook runs headless in CI on small settings.
""")
code(r"""
import logging

import matplotlib.pyplot as plt
import numpy as np

from deformopt.bernstein import superimposed_grid
from deformopt.lte import ConstrainedLTE, LaplacianEditor, QPConstraints, SplineDeformer, ViaPoint, spline_deformation
from deformopt.plotting.deformation import plot_bounds, plot_paths, plot_spline, plot_subdivision, subdivision_gaps

logging.basicConfig(level=logging.WARNING)
np.set_printoptions(precision=4, suppress=True)
""")
md(r"""
## A library-like trajectory

The paper's example (section V) for the planar 3-DOF arm, task space `(x, y, phi)`: from `(0, 0.30, pi/4)` at rest to `(0.18, 0.46, pi/4)` arriving with velocity `(-0.4, 0.4, 0.08)`.
Instead of running the offline direct collocation here we use a smooth stand-in with the same boundary data, stored the way a library entry stores it: a non-uniform collocation grid with positions and velocities at the nodes (the trajectory is cubic Hermite between nodes).
""")
code(r"""
def library_like(n=41, duration=1.6):
    # a quintic with the paper's boundary states plus a bump, on a grid denser near the ends
    s = 0.5 - 0.5 * np.cos(np.pi * np.linspace(0, 1, n))
    t = duration * s
    x0, x1 = np.array([0.0, 0.30, np.pi / 4]), np.array([0.18, 0.46, np.pi / 4])
    v1 = np.array([-0.4, 0.4, 0.08])
    # Hermite quintic basis on [0, T]: position and velocity at both ends, zero end accelerations
    T = duration
    u = t / T
    h0 = 1 - 10 * u**3 + 15 * u**4 - 6 * u**5
    h1 = 10 * u**3 - 15 * u**4 + 6 * u**5
    g1 = T * (-4 * u**3 + 7 * u**4 - 3 * u**5)
    bump = np.array([0.05, 0.03, 0.2])[None, :] * np.sin(np.pi * u)[:, None] ** 2
    x = h0[:, None] * x0 + h1[:, None] * x1 + g1[:, None] * v1 + bump
    # velocities by differentiating the same closed form
    du = 1 / T
    dh0 = (-30 * u**2 + 60 * u**3 - 30 * u**4) * du
    dg1 = T * (-12 * u**2 + 28 * u**3 - 15 * u**4) * du
    dbump = np.array([0.05, 0.03, 0.2])[None, :] * (2 * np.sin(np.pi * u) * np.cos(np.pi * u) * np.pi * du)[:, None]
    xd = dh0[:, None] * x0 - dh0[:, None] * x1 + dg1[:, None] * v1 + dbump
    return t, x, xd


t_opt, x_opt, xd_opt = library_like()
print("grid:", t_opt.size, "points over", t_opt[-1], "s; end velocity", xd_opt[-1])
""")
md(r"""
## Deform to a new goal

The paper's deformed goal `(-0.23, 0.56, 0.64 rad)` with velocity `(-0.53, 0.66, 0.03)`, start unchanged. The deformation keeps the optimal trajectory's duration ("motion time is reduced to fit the time of the optimal trajectory"); `duration=` rescales time uniformly.

**What to look at.** The tool path in the `(x, y)` plane: the stored optimum (dashed), bent to the new goal in the stored 1.6 s (blue) and stretched to 2.4 s (orange); the dots are the start and the goal.
""")
code(r"""
goal = np.array([-0.23, 0.56, 0.64])
goal_vel = np.array([-0.53, 0.66, 0.03])
one = spline_deformation(t_opt, x_opt, xd_opt, start=x_opt[0], goal=goal, goal_vel=goal_vel)
three = spline_deformation(t_opt, x_opt, xd_opt, start=x_opt[0], goal=goal, goal_vel=goal_vel, segments=3,
                           via=None)
slow = spline_deformation(t_opt, x_opt, xd_opt, start=x_opt[0], goal=goal, goal_vel=goal_vel, duration=2.4)

x_end, v_end, _ = one.evaluate([one.t_grid[-1]])
print("goal error", np.abs(x_end[0] - goal).max(), " goal velocity error", np.abs(v_end[0] - goal_vel).max())
print("superimposed intervals: 1 segment ->", one.n_intervals, "; 3 segments ->", three.n_intervals)

ts = np.linspace(0, t_opt[-1], 300)
fine = spline_deformation(t_opt, x_opt, xd_opt, start=x_opt[0], goal=x_opt[-1])  # zero change = the optimal
fig = plot_paths(fine.evaluate(ts)[0], {"deformed (1 segment)": one, "deformed, duration 2.4 s": slow})
""")
md(r"""
**What it shows.** Both deformed paths leave the start tangent to the optimum (the change starts
with zero position and velocity) and bend smoothly to the new goal, arriving with the requested
velocity (errors printed above, at rounding level).  Stretching the time changes the path, not
only the timing: the spline's inner control points sit `T dv / 3` from its ends (see the control
polygon below), so over a longer duration `T` the same change of velocity pulls the path
further out.

With via points at the interior knots the spline becomes a clamped cubic spline, C2 at the knots:
""")
code(r"""
via = np.array([[0.02, 0.42, 0.75], [-0.12, 0.52, 0.7]])
with_via = spline_deformation(t_opt, x_opt, xd_opt, start=x_opt[0], goal=goal, goal_vel=goal_vel, segments=3, via=via)
print("via errors", np.abs(with_via.evaluate(with_via.knots[1:-1])[0] - via).max())
fig = plot_paths(fine.evaluate(ts)[0], {"no via": three, "through 2 via points": with_via})
fig = plot_spline(with_via, names=["x [m]", "y [m]", "phi [rad]"])
""")
md(r"""
**What to look at.** First figure: the path without and with the two via points. Second: the
deformation $D(t)$ added to each coordinate (blue) with the control polygon of each of its three
cubic segments (red); grey lines are the knots.  The curve passes through the polygon's end
points at the knots and stays inside the polygon's convex hull in between; that convex-hull
property is what the bounds below rest on.
""")
md(r"""
## The superimposed grid (paper Fig. 3)

The checker works on the union of the optimal trajectory's collocation grid and the deformation's segment knots; on each of its intervals `x` is cubic, `xd` quadratic and `xdd` linear.  **What to look at:** the three rows of ticks; the bottom row is the union of the two above.
""")
code(r"""
g = superimposed_grid(t_opt, three.knots)
print(f"{t_opt.size - 1} optimal intervals + {three.knots.size - 2} interior knots -> {g.t.size - 1} superimposed intervals")
fig, ax = plt.subplots(figsize=(8, 1.6), constrained_layout=True)
ax.eventplot([t_opt, three.knots, g.t], lineoffsets=[2, 1, 0], colors=["k", "C3", "C0"], linelengths=0.6)
ax.set_yticks([2, 1, 0], ["optimal grid", "LTE knots", "superimposed"])
ax.set_xlabel("t [s]")
ax.set_title("the grid the torque check works on");
""")
md(r"""
## The control polygon of the spline deformation

For one segment of length `T` the control points are `a0 = dp0, a1 = dp0 + T dv0/3, a2 = dp1 - T dv1/3, a3 = dp1`.  **What to look at:** with zero changes at the start (`dp0 = dv0 = 0`) the first two control points coincide at zero; the last two encode the change of goal position and velocity.
""")
code(r"""
print(one.spline_ctrl[0])
fig = plot_spline(one, names=["x [m]", "y [m]", "phi [rad]"])
""")
md(r"""
## Bounds against the true curves

Per superimposed interval: the offline bound of the optimal trajectory plus the control-point bound (P20) of the spline restricted (de Casteljau) to that interval. Every bound must lie above the true norm.

**What to look at.** The true norm of the velocity (left) and acceleration (right) of the deformed motion (black), the total bound per interval (orange steps) and its offline part, the stored optimum's own bound (green dashed). The task coordinates mix metres and radians, so the norms are in "units" (m or rad) per second.
""")
code(r"""
fig = plot_bounds(one)
u = np.linspace(1e-9, 1 - 1e-9, 50)
tt = (one.t_grid[:-1, None] + np.diff(one.t_grid)[:, None] * u)
_, xd, xdd = one.evaluate(tt.ravel())
sup_v = np.linalg.norm(xd, axis=1).reshape(tt.shape).max(axis=1)
sup_a = np.linalg.norm(xdd, axis=1).reshape(tt.shape).max(axis=1)
print("min margin velocity bound", (one.xd_bound - sup_v).min(), " acceleration", (one.xdd_bound - sup_a).min())
print("median relative slack: velocity %.2f, acceleration %.2f" % (np.median(one.xd_bound / sup_v - 1), np.median(one.xdd_bound / sup_a - 1)))
# the per-axis bounds (combined control points of optimal + spline) are much tighter
sup_ax = np.abs(xd).reshape(tt.shape + (3,)).max(axis=1)
print("median relative slack of the per-axis velocity bounds: %.3f" % np.median(one.xd_bound_axis / np.maximum(sup_ax, 1e-12) - 1))
""")
md(r"""
**What it shows.** Orange is above black on every interval (the printed minimum margins are
positive): the bounds are sound.  They are not tight for the norm, because the sum of two
separate bounds (optimum + spline) ignores that the two can partly cancel; the per-axis bounds
from the combined control points are much tighter (the last line).
""")
md(r"""
## Subdivision tightens the control-point bound

Bounding the whole spline segment at once (as P20 does per segment) is loose; cutting it by de Casteljau into `2^j` pieces closes the gap to the true sup like `h^2`.  **What to look at:** log-log, the gap between the control-point bound of the velocity and its true maximum against the number of pieces, with an `h^2` line for reference.  **What it shows:** the points follow the reference, a slope of -2: each doubling of the pieces cuts the gap about fourfold, which is why the pipeline's "more segments" fallback (up to 256 pieces) can rescue a motion whose bound was only just too loose.
""")
code(r"""
ctrl = one.spline_ctrl[0]
pieces, gaps = subdivision_gaps(ctrl, order=1, levels=7, duration=t_opt[-1])
for p, g in zip(pieces, gaps):
    print(f"{p:4d} pieces: gap {g:.3e}")
# per halving the rate wobbles (where the peak falls inside a piece matters); on average it is 2
print("average rate over 2..64 pieces: %.2f" % (np.log2(gaps[1] / gaps[-1]) / (len(gaps) - 2)))
fig = plot_subdivision(ctrl, order=1, levels=7, duration=t_opt[-1])
""")
md(r"""
## Discrete LTE converges to the spline deformation

The discrete LTE on `N` samples (boundary velocity as one-sided differences) converges to the spline at first order in `1/N`.
""")
code(r"""
dv1 = goal_vel - xd_opt[-1]
for n in (50, 100, 200, 400):
    t = np.linspace(0, t_opt[-1], n)
    sd = SplineDeformer(t_opt, x_opt, xd_opt)
    p = sd.optimal_positions(t)  # the optimal trajectory sampled
    fd1 = (p[-1] - p[-2]) / (t[-1] - t[-2])
    lte = LaplacianEditor(t).edit(p, p[0], goal, None, fd1 + dv1)
    spl = one.evaluate_deformation(t)[0]
    print(f"N={n:4d}: max |D_lte - D_spline| = {np.abs(lte.deformation - spl).max():.2e}")

# a hard interior anchor (via point) in the discrete LTE, met to rounding error
t = np.linspace(0, t_opt[-1], 200)
p = SplineDeformer(t_opt, x_opt, xd_opt).optimal_positions(t)
anchor = ViaPoint(index=120, position=p[120] + [0.03, -0.02, 0.0])
res = LaplacianEditor(t).edit(p, p[0], goal, via=(anchor,))
print("via point error", np.abs(res.positions[120] - anchor.position).max(), "| status", res.status.name)
""")
md(r"""
## Inequality-constrained LTE (OSQP)

A goal approached from above (`y` velocity -0.5 at the goal) makes the LTE overshoot in `y`; a half-plane obstacle `y <= 0.50` and a workspace box cut it. The QP is set up once and re-solved with warm starts as the goal moves. An unreachable goal gives status `INFEASIBLE`, not an exception.

**What to look at.** The path of the optimum (dashed), of the free LTE (blue) and of the LTE with the constraints (orange); the red band is the obstacle.  **What it shows:** the free LTE enters the obstacle to come down onto the goal; the constrained one runs along the obstacle's edge and keeps the LTE's shape elsewhere.
""")
code(r"""
n = 120
t = np.linspace(0, t_opt[-1], n)
p = SplineDeformer(t_opt, x_opt, xd_opt).optimal_positions(t)
cons = QPConstraints(box_lower=np.array([-0.4, 0.0, 0.0]), box_upper=np.array([0.4, 0.8, 1.5]),
                     normals=np.array([[0.0, 1.0, 0.0]]), offsets=np.array([0.50]))
qp = ConstrainedLTE(t, p, cons)
goal_qp, vel_qp = np.array([-0.23, 0.45, 0.64]), np.array([-0.53, -0.5, 0.03])
free = LaplacianEditor(t).edit(p, p[0], goal_qp, None, vel_qp)
res = qp.solve(p[0], goal_qp, None, vel_qp)
print(res.status, "iterations", res.iterations, "max y %.4f (free LTE: %.4f)" % (res.positions[:, 1].max(), free.positions[:, 1].max()))
print("goal error", np.abs(res.positions[-1] - goal_qp).max())
for k in range(1, 4):  # warm-started re-solves as the goal moves
    r = qp.solve(p[0], goal_qp + [0.01 * k, 0.0, 0.0], None, vel_qp)
    print(" goal x +%.2f: %s in %d iterations" % (0.01 * k, r.status.name, r.iterations))
print("goal inside the obstacle:", qp.solve(p[0], np.array([-0.23, 0.60, 0.64])).status)

fig, ax = plt.subplots(figsize=(5, 4), constrained_layout=True)
ax.plot(p[:, 0], p[:, 1], "k--", label="optimal")
ax.plot(free.positions[:, 0], free.positions[:, 1], "C0", label="LTE")
ax.plot(res.positions[:, 0], res.positions[:, 1], "C1", lw=2, label="LTE + obstacle (OSQP)")
ax.axhline(0.50, color="C3", lw=1)
ax.fill_between([-0.3, 0.3], 0.50, 0.56, color="C3", alpha=0.15)
ax.set_xlabel("x [m]"); ax.set_ylabel("y [m]"); ax.set_title("LTE with an obstacle y <= 0.50 m")
ax.legend(fontsize=8);
""")

nb.write("03_deformation.ipynb")
