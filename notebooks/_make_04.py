"""Generate notebooks/04_feasibility.ipynb (run: python notebooks/_make_04.py)."""

from __future__ import annotations

from _nb import Notebook

nb = Notebook()
md, code = nb.md, nb.code


md(r"""
# 04 — Torque feasibility of a deformed trajectory, proven in closed loop

**The question.** A deformed motion is about to be sent to the robot. Will the torque the
controller commands stay within the drives' limits on the whole motion, whatever disturbance (in
a stated class) the arm meets, and if not, where, why, and can other PD gains fix it?

Before a deformed trajectory is executed, `deformopt.feasibility` bounds the torque the
computed-torque + PD controller will command on every interval of the superimposed grid,
for *any* disturbance in a stated class, and compares it with the limits (paper theorem
(P34), per joint).  If the check fails, `deformopt.tuning.retune` searches PD gains (P37).

Every constant is a proven upper bound (sampling plus a Lipschitz margin that is itself
proven for the trigonometric structure of planar-chain models; interval IK for the joint
range of each interval); the derivation is in the module docstring of
`deformopt.feasibility`.  This notebook shows the verdict on the paper's example, what the
bound is made of, how it compares with simulated torques, and what the disturbance bound and
the gains do.
""")

code(r"""
import numpy as np
import deformopt
from deformopt.feasibility import DisturbanceBound, FeasibilityChecker, compute_constants, interval_maxima
from deformopt.lte import spline_deformation
from deformopt.simulate import Disturbance, Reference, simulate
from deformopt.tuning import retune
from deformopt.plotting.feasibility import plot_bounds, plot_terms, plot_normalised

robot = deformopt.load_robot("planar3dof")
constants = compute_constants(robot)          # offline; stored with the library (to_dict / from_dict)
print(f"sigma_min lower bound over the whole reach: {constants.sigma_min:.3g} (singular poses inside: the per-interval constants matter)")
print(f"minv = {constants.minv:.3g}, per-joint |G| bounds {np.round(constants.g_row, 2)} N m")
""")

md(r"""
## The paper's example

Start `(0, 0.30, pi/4)` at rest.  The optimal trajectory is the shipped library's minimum-energy
motion to the optimal goal `(0.18, 0.46, pi/4)` with velocity `(-0.4, 0.4, 0.08)` in 1 s; it is
deformed to the paper's goal `(-0.23, 0.56, 0.64)` with velocity `(-0.53, 0.66, 0.03)` (which,
with this project's link data, needs more joint-2 speed than the arm has: see below).  Gains: the paper's `kp = (1369, 1089, 841)`,
`kv = (74, 66, 58)`; disturbance: the robot's documented default `|w_i| <= 2 rad/s^2`.
""")

code(r"""
import deformopt.library

# The paper's optimal trajectory, from the shipped library: minimum energy in 1 s from
# (0, 0.30, pi/4) at rest to (0.18, 0.46, pi/4) with velocity (-0.4, 0.4, 0.08).
start = np.array([0.0, 0.30, np.pi / 4])
lib = deformopt.library.load("planar3dof")
entry = lib[lib.nearest(start, [0.18, 0.46, np.pi / 4], goal_vel=[-0.4, 0.4, 0.08], k=1, cost_name="energy")[0][0]]
print(f"library entry: {entry.cost_name}, {entry.duration:.2f} s, goal {np.round(entry.goal, 3)}, goal velocity {np.round(entry.goal_vel, 3)}")
t, x, xd, xdd = entry.t, entry.x, entry.xd, entry.xdd
goal, goal_vel = np.array([-0.23, 0.56, 0.64]), np.array([-0.53, 0.66, 0.03])
deformed = spline_deformation(t, x, xd, xdd, start=start, goal=goal, goal_vel=goal_vel, segments=2)

kp, kv = np.array([1369.0, 1089.0, 841.0]), np.array([74.0, 66.0, 58.0])
checker = FeasibilityChecker(robot, constants, kp, kv, DisturbanceBound.linf(robot.disturbance.linf))
report = checker.check(deformed)
print(report.summary())
q_goal = robot.inverse_kinematics(goal)
print("joint speed the goal velocity needs:", np.round(robot.inverse_velocity(q_goal, goal_vel), 2), "rad/s; limits", robot.limits.qd_max)
""")

md(r"""
The verdict comes with the bound, the limit and the dominant term for every interval and
joint (`report.bound`, `report.limit`, `report.margin`, `report.dominant`).  Here the last
intervals fail: the paper's goal velocity needs more than 7 rad/s at the elbow with the link
data deformopt uses, above the joint-speed limits too, and near the goal the inertial term
dominates.  The last rows, then the figure.

**What to look at.** The bound of joint 2 on every interval, stacked by the term it is made of
(inertial, feedback, Coriolis, gravity, friction), against the joint's torque limit (black line).
""")

code(r"""
rows = range(report.bound.shape[0] - 5, report.bound.shape[0])
print("interval  t0 [s]   bound [N m]              limit     dominant")
for k in rows:
    print(f"{k:8d}  {report.t_grid[k]:.3f}  {np.array2string(report.bound[k], precision=1):24s} {np.array2string(report.limit[k], precision=0):10s} {list(report.dominant[k])}")
fig = plot_terms(report, joint=1)
""")

md(r"""
**What it shows.** For most of the motion the bound sits well below the limit; only the last
intervals cross it, and the tall blue (inertial) blocks there show why: the motion must
accelerate the arm into the fast goal state.  Gravity is a steady share, feedback a thin one.

### What re-tuning does

With the amplitude-bounded disturbance every bound falls with `kp` (the feedback effort to
reject `|w| <= delta` is about `delta` whatever the gains), so the minimax gains are the
largest allowed ones — and they cannot remove an inertial term that the motion itself needs.
Re-tuning reports that honestly:
""")

code(r"""
tuned = retune(checker, deformed, report=report)
print(tuned.status.name, "-", tuned.status.value)
print("kp:", np.round(tuned.kp, 0), " max bound/limit:", round(tuned.initial_objective, 3), "->", round(tuned.objective, 3))
""")

md(r"""
The next fallbacks of the paper are more segments (already applied automatically: failing
intervals are re-bounded on finer pieces) and another library trajectory.  A slower motion
(the same path in 4 s, the goal velocity scaled with it) is accepted:
""")

code(r"""
slow = spline_deformation(t, x, xd, xdd, start=start, goal=goal, goal_vel=goal_vel * entry.duration / 4.0, segments=2, duration=4.0)
report_slow = checker.check(slow)
print(report_slow.summary())
""")

md(r"""
## Bounds against the closed loop

The soundness claim, made visible: the plant is the model plus a worst-case bang-bang
disturbance `w = -delta` (aligned with the error impulse response, which is positive); the
simulated commanded torque stays below the per-interval bound.

**What to look at.** One panel per joint, logarithmic torque axis: the per-joint bound per
interval (blue steps), the paper's all-joint bound (green dashed: one scalar compared with every
joint's limit), the limit (black) and the simulated `|tau|` under the worst of the disturbances
tried (orange).  The dip of the orange curve is where the torque changes sign.
""")

code(r"""
ts, xs, xds, xdds = slow.sample(500.0)
ref = Reference.from_task(robot, ts, xs, xds, xdds, check_limits=False)  # the optimum rides joint 3's limit
delta = robot.disturbance.linf
worst = None
for dist in (Disturbance.bang_bang(delta, signs=-np.ones(3)), Disturbance.bang_bang(delta), Disturbance.bounded(delta, seed=1, hold=0.02)):
    log = simulate(robot, ref, kp=kp, kv=kv, disturbance=dist)
    m = interval_maxima(report_slow.t_grid, log.t, log.tau_cmd)
    worst = m if worst is None else np.fmax(worst, m)
    if worst is m:
        first_log = log
print("simulated torque ever above the bound:", bool(np.any(worst > report_slow.bound)))
ratio = np.nanmax(report_slow.bound / robot.limits.torque.magnitude, axis=1) / np.nanmax(worst / robot.limits.torque.magnitude, axis=1)
print(f"bound / simulated worst case (utilisation, per interval): median {np.median(ratio):.2f}x, max {ratio.max():.2f}x")
others = {
    "paper all-joint": FeasibilityChecker(robot, constants, kp, kv, DisturbanceBound.linf(delta), form="paper").check(slow),
}
fig = plot_bounds(report_slow, simulated=first_log.tau_cmd, sim_t=first_log.t, reports=others)
""")

md(r"""
**What it shows.** Orange stays under blue everywhere (printed above: never above the bound) and
blue under black: the slow motion is proven feasible.  The paper's single scalar bound is looser
than the per-joint one on joints 2 and 3, and on the weak wrist (joint 3) it exceeds the limit:
bounding each joint separately is what accepts this motion.

## What the disturbance bound and the gains do

`linf` mode: the error and its rate shrink with `kp`, the feedback effort does not, so a
larger disturbance bound raises every bound by about `m_i * 1.27 delta`.  `paper` mode (an
energy bound `||tau_d||_2 <= d`): the feedback term grows like `kp^(1/4)` while the errors
shrink — a genuine trade-off, which is where the minimax re-tuning earns its keep.

**What to look at.** The largest bound/limit ratio over the motion (1 is the limit; the dotted
line) against the disturbance bound (first figure) and against a scale on the paper's gains
(second figure).
""")

code(r"""
deltas = np.array([0.5, 2.0, 8.0, 32.0, 128.0])
lin = [np.nanmax(FeasibilityChecker(robot, constants, kp, kv, DisturbanceBound.linf(d)).check(slow).normalised) for d in deltas]
scales = np.array([0.1, 0.3, 1.0, 3.0, 7.0])
pap = [np.nanmax(FeasibilityChecker(robot, constants, kp * s, 2 * np.sqrt(kp * s), DisturbanceBound.paper(0.2)).check(slow).normalised) for s in scales]
fig = plot_normalised({"linf: vs delta [rad/s^2]": (deltas, lin)}, xlabel="disturbance bound delta [rad/s^2]", title="amplitude-bounded disturbance")
fig = plot_normalised({"paper, d = 0.2: vs kp / kp_paper": (scales, pap)}, xlabel="gain scale kp / kp_paper (kv = 2 sqrt(kp))", title="energy-bounded disturbance")
""")

md(r"""
**What it shows.** First figure: the ratio grows with `delta`, slowly while the motion's own
torque dominates, then in proportion once the disturbance does; above about `delta = 8 rad/s^2`
this motion is no longer proven safe.  Second figure: with an energy bound the ratio *grows*
with the gains (the feedback term grows like `kp^(1/4)`), the opposite of the amplitude-bounded
case: stiffer is not safer, and the best gains depend on the motion and the bound, which is
what the re-tuning below searches.
""")

md(r"""
## Re-tuning in action

In paper mode with `d = 0.1 N m s^1/2`, the largest allowed gains make the motion infeasible
(the feedback term); the minimax search looks for gains in range that make it feasible, and we
run the closed loop with them against the new bounds.
""")

code(r"""
dist = DisturbanceBound.paper(0.1)
hi = robot.gains.kp_max
stiff = FeasibilityChecker(robot, constants, hi, 2 * np.sqrt(hi), dist)
before = stiff.check(slow)
print("at kp_max:", before.status.name, f"(max bound/limit {np.nanmax(before.normalised):.2f})")
res = retune(stiff, slow, report=before)
print("retune:", res.status.name, "kp =", np.round(res.kp, 1), f"max bound/limit {np.nanmax(res.report.normalised):.2f}", f"({res.elapsed * 1e3:.1f} ms, {res.evaluations} gain vectors)")
log = simulate(robot, ref, kp=res.kp, kv=res.kv, disturbance=Disturbance.energy(constants.minv * dist.bound, slow.duration, seed=3, hold=0.02))
sim = interval_maxima(res.report.t_grid, log.t, log.tau_cmd)
print("closed loop at the tuned gains above the bound:", bool(np.any(sim > res.report.bound)))
""")

md(r"""
**What it shows.** Under an energy-bounded disturbance, much softer gains (all three joints) lower
the feedback share of the bound enough to bring the motion under the limits, and the simulated
closed loop at those gains stays under the new bounds.  Together with the amplitude-bounded case
above: which gains are safest depends on the disturbance class, which is why the class is part
of the robot description and of every verdict.
""")

md(r"""
## The sampled controller: what the online check leaves out, and the certificate

The online check proves the torque bound for the error loop of a zero-order-hold controller at
`rate_hz`, but leaves one `O(dt)` term to the disturbance class: within a control period the
controller holds `qdd_d(t_k)` and the torque of the sampled state while the reference and the
plant move on.  `certify_sampled(res, rt)` proves a bound `eta_bar` of that term for the motion
and re-checks it at `delta + eta_bar` (README, "Guarantees").  Below: a SCARA motion at 100 Hz,
the robot held at the start by `kp = 400` and then run at the description's `kp = 100` (a gain
switch).  We run the closed loop under the worst-case disturbance of the class for its interval
closest to the limit, from the worst corner of the holding loop's error box, and compare the
commanded torque with both bounds.
""")

code(r"""
import dataclasses
from deformopt.feasibility import certify_sampled, holding_box
from deformopt.retarget import Retargeter, RetargetSettings
from deformopt.simulate import worst_case_ratios

kh = np.full(2, 400.0)
rs = Retargeter("scara", settings=RetargetSettings(rate_hz=100.0, deadline=None, holding_kp=kh))
r = rs(np.array([0.8, 0.3]), np.array([0.175, 0.3]))
cert = certify_sampled(r, rs)
box = holding_box(r, kh, constants=rs.constants)
print(f"{r.status.name} at 100 Hz, kp = {r.gains.kp}, held by kp = {kh}")
print(f"certificate: {cert.status.name}, eta_bar = {np.round(cert.eta_bar, 4)} rad/s^2 (delta = {r.disturbance.bound})")
plain = worst_case_ratios(r, box)
certified = worst_case_ratios(dataclasses.replace(r, report=cert.report), box)
print(f"worst-case closed loop: max |tau| / online bound {plain.bound:.4f}, / certified bound {certified.bound:.4f}, / limit {plain.limit:.3f}")
assert cert.proven and plain.bound > 1.0 and certified.bound <= 1.0
""")

md(r"""
**What it shows.** The online check's bound is exceeded, by about 0.1 %, in the worst-case closed
loop at 100 Hz.  The intersample term is what exceeds it.  The certified bound, at
`delta + eta_bar`, holds.  The limit itself is far away here (this slow motion uses a quarter of
it); on a motion that rides its limit, the same effect can cross it.  Certify a motion before
running it on a slow controller, or retarget with `RetargetSettings(certify=True, deadline=None)`,
which returns only certified motions.
""")

nb.write("04_feasibility.ipynb")
