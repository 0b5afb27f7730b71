"""Generate notebooks/01_quickstart.ipynb (run: python notebooks/_make_01.py)."""

from __future__ import annotations

from _nb import Notebook

nb = Notebook()
md, code = nb.md, nb.code


md(r"""
# 01 — Quick start: retarget a stored optimal trajectory, check it, simulate it

**The question.** A robot is asked, online, to move from a start to a goal that no stored motion
matches exactly. Can we give it a near-optimal motion within milliseconds, *and* know before it
moves that its drives will never be asked for more torque than they have?

`deformopt` ships a library of optimal trajectories per robot (`precomputed/`).  Online,
`Retargeter` picks the nearest entry to the requested boundary states, bends it with the
closed-form Laplacian trajectory editing (translation + cubic Bernstein spline), bounds the
torque the computed-torque + PD controller will command on every interval, and accepts or
rejects the motion *before* the robot moves.

We retarget the paper's example on the planar 3-DOF arm, look at the proven torque bounds
against a closed-loop simulation (figure 1), see which harder requests are rejected and why, and
end with a SCARA whose torque limits fall with speed (figure 2).
""")
code(r"""
import math
import numpy as np
import matplotlib.pyplot as plt  # inline figures in Jupyter (and when executed headless by nbclient)

import deformopt
from deformopt.retarget import Retargeter
from deformopt.plotting.retarget import plot_retarget

rt = Retargeter("planar3dof")          # loads the shipped library, robot constants, checker
print(rt.library)
print(f"ready in {rt.setup_time:.2f} s; gains kp = {rt.gains.kp}, disturbance {rt.disturbance.to_dict()}")
""")
md(r"""
## The paper's example

Start $(0, 0.30, \pi/4)$ at rest, deformed goal $(-0.23, 0.56, 0.64)$.  We first ask for the
goal at rest.
""")
code(r"""
start = np.array([0.0, 0.30, math.pi / 4])
goal = np.array([-0.23, 0.56, 0.64])
res = rt(start, goal)
print(res.accepted, "-", res.reason)
print(f"library entry {res.entry}, duration {res.duration:.2f} s, {len(res.t)} samples at 1 kHz")
print(res.report.summary())
print({k: f"{v * 1e3:.2f} ms" for k, v in res.timings.to_dict().items()})
""")
md(r"""
The accepted result carries the trajectory in task and joint space, sampled at the
controller rate, and evaluable at any time.  The report holds per interval and joint the
torque bound, the limit and the term that dominates.
""")
code(r"""
bound, limit = np.asarray(res.report.bound), np.asarray(res.report.limit)
print("bound/limit per joint (max over intervals):", (bound / limit).max(axis=0).round(3))
print("dominant terms of the tightest intervals:", [res.report.dominant[int(np.argmax(bound[:, j] / limit[:, j])), j] for j in range(3)])
x, xd, xdd = res.evaluate([0.0, res.duration / 2, res.duration])
print("x at start / middle / end:\n", x.round(4))
""")
md(r"""
## Simulate it in closed loop

The plant is the model plus a joint-acceleration disturbance inside the assumed class
($|w_i| \le \delta_i$).  The commanded torque must stay below the per-interval bound.

**What to look at in the figure.** Left: the tool path (blue) from the start (square) to the goal
(star), with the arm drawn at a few instants. Right, one panel per joint: the torque the
controller commanded in the simulation (blue), the proven bound on every interval (orange steps,
plus and minus) and the drive's limit (dashed).
""")
code(r"""
log = res.simulate(seed=0)
ratio = np.abs(log.tau_cmd) / res.torque_bound_at(log.t)
print("max |tau| / bound per joint:", ratio.max(axis=0).round(3), "-> inside the bounds:", bool(np.all(ratio <= 1)))
fig = plot_retarget(res, log, title="paper example, goal at rest")
""")
md(r"""
**What it shows.** The blue curves stay inside the orange steps, and the orange steps stay inside
the dashed limits (joint 1 comes closest, as the summary above says): the motion was accepted
because the bound fits under the limit on every interval, and the simulation, one disturbance
drawn from the class, respects the bound.  The gap between blue and orange is the price of a bound that holds for *every* disturbance in the
class, not only for this run.

## The paper's goal velocity, and what the pipeline does with harder requests

With this project's link data the paper's goal velocity $(-0.53, 0.66, 0.03)$ needs
$\dot q_2 = -6.05$ rad/s at the goal pose, beyond the 5 rad/s speed limit: no motion can end
in that state, and the request is rejected at once.  Slower goal velocities go through the
fallback chain (re-tuning, finer bounds, other library entries).
""")
code(r"""
for scale in (1.0, 0.7, 0.4):
    gv = scale * np.array([-0.53, 0.66, 0.03])
    r = rt(start, goal, goal_vel=gv)
    print(f"goal velocity x{scale}: {'ACCEPTED' if r.accepted else 'REJECTED'} - {r.reason[:140]}")
    for f in r.fallbacks[:4]:
        print(f"    {f.kind.value:<10} entry {f.entry:>3}: {'pass' if f.accepted else 'fail'} ({f.seconds * 1e3:.1f} ms)")
""")
md(r"""
## A SCARA retarget with its speed-dependent torque limits

Too fast in the library's 2 s, accepted when we allow 2.5 s.

**What to look at.** The same figure for the SCARA (the accepted 2.5 s motion): the dashed limit
of joint 1 is not constant, because the drive's torque limit falls with joint speed (method.md,
the thesis's SCARA).  The check compares each interval's bound with the limit at the
interval's joint-speed bound (the fastest the joint can turn there, tracking error included);
the library's 2 s version fails on exactly that (joint 1's speed-dependent limit).  With
``duration=None`` the retargeter searches the shortest passing duration itself (the first line
printed below); at 2.5 s the bound stays under the limit also where the limit dips.
""")
code(r"""
rs = Retargeter("scara")
for duration in (None, 2.5):
    r = rs([0.8, 0.3], [-0.45, 0.65], duration=duration)
    print(f"duration {duration}: {'ACCEPTED' if r.accepted else 'REJECTED'} - {r.reason[:150]}")
fig = plot_retarget(r, r.simulate(), title="scara, 2.5 s")
""")

# ---- A too-fast request, its feasible duration, and the slower motion (retarget's duration search) ----
md(r"""
## A too-fast request: its feasible duration, and the slower motion accepted

A long SCARA swing in a fixed 2 s is too fast for the drives: every library entry fails at
that duration.  The duration search finds the shortest uniform time scale that passes (within
2 %); the shortest motion that passed is reported as `feasible_duration`.  With
`allow_slower=True` and a `max_duration` the slower motion is returned instead (without a
requested duration it is returned anyway).  The fast chain (`RetargetSettings.fast()`: `FAST_ORDER`, `time_entries=4`)
also slows minimum-time entries and retimes the result along its path, faster where its torque
bound leaves room: a shorter motion, but one whose torque changes so fast that a 1 kHz
controller's intersample effect is no longer a small part of the disturbance bound (README,
"Guarantees"), so it is not the default.  No deadline here, so that the output does not
depend on the machine's load.
""")
code(r"""
from deformopt.retarget import RetargetSettings

slow = Retargeter("scara", settings=RetargetSettings(deadline=None))
fast = slow([0.8, 0.3], [-0.55, 0.3], duration=2.0)
print("at 2.0 s:", fast.status.name, "- feasible duration %.3f s" % fast.feasible_duration)
ok = slow([0.8, 0.3], [-0.55, 0.3], duration=2.0, allow_slower=True, max_duration=5.0)
print("allow_slower:", ok.status.name, "- %.3f s (%.3fx); probes tried:" % (ok.duration, ok.time_scale),
      [round(f.time_scale, 3) for f in ok.fallbacks if f.kind.value == "slower"])
from deformopt.simulate import intersample_disturbance

quick = Retargeter(slow.library, settings=RetargetSettings.fast(deadline=None))
short = quick([0.8, 0.3], [-0.55, 0.3], duration=2.0, allow_slower=True, max_duration=5.0)
for label, r in (("default chain", ok), ("fast chain", short)):
    share = intersample_disturbance(r) / np.asarray(r.disturbance.bound, float)
    print(f"{label}: {r.duration:.3f} s, intersample effect at 1 kHz {np.round(share, 3)} of the disturbance bound")
log = ok.simulate(seed=0)
print("slower motion inside its bounds in closed loop:", bool(np.all(np.abs(log.tau_cmd) <= ok.torque_bound_at(log.t))))
fig = plot_retarget(ok, log, title="scara, slowed to %.2f s" % ok.duration)
""")

md(r"""
**Certify before running a fast motion.**  `certify_sampled` proves a bound of the intersample
effect for the motion at its rate and re-checks it there (README, "Guarantees").  The fast
chain's motion above is proven for a 1 kHz controller; the same request for a 100 Hz controller
gives a motion the certificate refutes, and `certify=True` returns the one it proves instead.
""")
code(r"""
from deformopt.feasibility import certify_sampled

print("fast chain, 1 kHz:", f"{short.duration:.3f} s,", certify_sampled(short, quick).status.name)
q100 = Retargeter(slow.library, settings=RetargetSettings.fast(deadline=None, rate_hz=100.0))
s100 = q100([0.8, 0.3], [-0.55, 0.3], duration=2.0, allow_slower=True, max_duration=5.0)
c100 = certify_sampled(s100, q100)
print("fast chain, 100 Hz:", f"{s100.duration:.3f} s,", c100.status.name, "-", c100.reason[:120], "...")
sure = Retargeter(slow.library, settings=RetargetSettings.fast(deadline=None, rate_hz=100.0, certify=True))
proven = sure([0.8, 0.3], [-0.55, 0.3], duration=2.0, allow_slower=True, max_duration=5.0)
print("certify=True, 100 Hz:", f"{proven.duration:.3f} s,", proven.certificate.status.name)
assert proven.certificate.proven
""")

nb.write("01_quickstart.ipynb")
