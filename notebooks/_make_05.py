"""Generate notebooks/05_model_vs_measurements.ipynb (run: python notebooks/_make_05.py)."""

from __future__ import annotations

from _nb import Notebook

nb = Notebook()
md, code = nb.md, nb.code


md(r"""
# 05 — Model against measurements: see where it fails, learn what is missing, add it

**The question.** The torque check is only as good as the model behind it. Given a log from the
arm, does the model explain the measured torques? If not, which physical effect is missing, and
once it is added, how much does the honest disturbance bound shrink, and which motions does that
let through?

A robot model is a sum of named effects (method.md §8).  Here the "real" arm is the planar 3R
arm carrying a **payload the model does not know about**: 0.5 kg at 3 cm beyond the tool.  We

1. record a measurement log (the plant simulator tracks an exciting trajectory with a
   computed-torque controller that uses the nominal model; encoders are quantised, torques noisy);
2. **compare** the nominal model with the log: where and how it fails;
3. **diagnose**: rank every effect of the vocabulary by how much of the residual it explains on
   held-out data;
4. **fit** the winner and watch the error fall to the noise floor;
5. carry the measured joint-acceleration disturbance bound `delta` into the torque-feasibility
   check and the retarget pipeline: motions that the nominal model's `delta` rejects pass with the
   fitted model's.

The same steps on the command line: `deformopt simulate planar3dof --hidden payload:mass=0.5,offset=[0.03,0] --out log.csv`,
`deformopt compare planar3dof --data log.csv --plots plots/`, `deformopt diagnose planar3dof --data log.csv --json`,
`deformopt fit planar3dof --data log.csv --add payload --out fitted.toml`.
""")

code(r"""
import tempfile, pathlib
import numpy as np
import deformopt
from deformopt.validation import LogSettings, compare, diagnose, fit, read_log, simulate_log
from deformopt.plotting.validation import plot_ledger, plot_residual_time, plot_residual_views

robot = deformopt.load_robot("planar3dof")
hidden = {"payload": {"mass": 0.5, "offset": [0.03, 0.0]}}
mlog = simulate_log(robot, hidden, LogSettings(duration=6.0, rate=1000.0, velocities=False, seed=7))
path = mlog.save(pathlib.Path(tempfile.mkdtemp()) / "log.csv")
mlog = read_log(path, robot)          # what a user does with a log from the real arm
print(path.read_text().splitlines()[:8])
print(f"{mlog.n_samples} samples at {1 / mlog.sample_period:.0f} Hz; logged velocities: {mlog.qd is not None}")
""")

md(r"""
The log holds only what an arm measures: time, quantised joint angles and the torques the drives
report (`dq` columns are optional; here they are absent, so velocities and accelerations are
estimated with a zero-phase Savitzky–Golay filter whose window follows from the sample rate and
the noise, see `deformopt.validation.log`).

## 1. Where the nominal model fails

**What to look at.** Per joint, the residual (measured torque minus the model's) over time, with
the green band of plus/minus three noise standard deviations; red shading marks where the
residual is outside the band.
""")

code(r"""
before = compare(robot, mlog)
print(before.summary())
fig = plot_residual_time(before)
""")

md(r"""
**What it shows.** The residual is far outside the noise band on every joint, nearly all the
time, and it is not white: the model misses something large.

**What to look at next.** The same residual plotted, per joint (rows), against the quantity each
effect depends on (columns).  The views against velocity, its sign, acceleration and pose
are where each effect shows itself: Coulomb friction as a step at `sign(qd)`, viscous friction
as a line against `qd`, an inertia error as a line against `qdd`, gravity on an unknown mass or
a joint offset as a pattern over the pose.  Here there is no step and no single line: the
residual loops through every view, a pose-dependent torque mixed with the motion.  The eye cannot
name it; the diagnosis can.
""")

code(r"""
fig = plot_residual_views(before)
""")

md(r"""
## 2. Which effect is missing

Every effect of the vocabulary is fitted on the even contiguous blocks of the log and scored on
the odd ones; the score is the held-out log-likelihood gain minus a BIC penalty for its
parameters; "significant" means the held-out improvement is beyond its standard error and a
tenth of the noise variance.  Pairs that this motion cannot tell apart are reported with the
motion that would separate them.
""")

code(r"""
diag = diagnose(robot, mlog)
print(diag.summary())
""")

md(r"""
## 3. Add it and watch the error fall

`fit` adds the effect, identifies its parameters (physically bounded: mass >= 0, friction >= 0,
inertia > 0) and re-identifies the linear effects the model already has.

**What to look at.** The ledger: the held-out residual RMS per joint (log scale) for the nominal
model and after adding the diagnosed effect; the dotted lines are the noise floors, the dashed
ones 1.5 times them.
""")

code(r"""
result = fit(robot, mlog, add=[diag.verdict])
print(result.table())
print("payload truth:", hidden["payload"])
fig = plot_ledger(result)
""")

md(r"""
**What it shows.** Adding the payload takes every joint's error from up to a few newton-metres down to its
noise floor (within the 1.5x band): nothing the log can see is left to explain, which the
comparison and the diagnosis of the fitted model confirm:
""")

code(r"""
after = compare(result.robot, mlog)
print(after.summary())
print("diagnosis of the fitted model:", diagnose(result.robot, mlog).verdict)
fitted_path = result.robot.save(path.with_name("fitted.toml"))
print("saved", fitted_path.name, "-> deformopt.load_robot reads it back:", deformopt.load_robot(fitted_path).effect_names)
""")

md(r"""
## 4. A better model, a smaller disturbance, more accepted motions

The residual mapped to joint accelerations, `w = M(q)^-1 r`, bounds the modelling error as a
joint-acceleration disturbance `|w_i| <= delta_i` (the thesis's view, method.md §6/§8); the
torque-feasibility check is proven for that class.  With the nominal model the missing payload
*is* the disturbance; with the fitted model the controller compensates the payload and only the
small remainder is.  The fitted `delta` is stored in the saved description (`[disturbance] linf`).

The check below is `deformopt.feasibility.FeasibilityChecker` on the paper's example deformation
(start `(0, 0.30, pi/4)`, goal `(-0.23, 0.56, 0.64)`), slowed to 3.7 s, with the paper's gains.
""")

code(r"""
from deformopt.feasibility import DisturbanceBound, FeasibilityChecker, compute_constants
from deformopt.lte import spline_deformation
from deformopt.simulate import _quintic_hermite

def stand_in(start, goal, goal_vel, duration, n=41):
    t = np.linspace(0.0, duration, n)
    z = np.zeros(len(start))
    x, xd, xdd = _quintic_hermite(np.array([0.0, duration]), np.array([start, goal]), np.array([z, goal_vel]), np.array([z, z]), t)
    return t, x, xd, xdd

start = np.array([0.0, 0.30, np.pi / 4])
t, x, xd, xdd = stand_in(start, [0.18, 0.46, np.pi / 4], [-0.4, 0.4, 0.08], 2.0)
goal, goal_vel = np.array([-0.23, 0.56, 0.64]), np.array([-0.53, 0.66, 0.03])
duration = 3.7
deformed = spline_deformation(t, x, xd, xdd, start=start, goal=goal, goal_vel=goal_vel * 2.0 / duration, segments=2, duration=duration)
kp, kv = robot.gains.kp, robot.gains.kv

verdicts = {}
for label, model, delta in (
    ("nominal model, measured delta", robot, result.delta_before),
    ("fitted model, measured delta", result.robot, result.delta_after),
):
    report = FeasibilityChecker(model, compute_constants(model), kp, kv, DisturbanceBound.linf(delta)).check(deformed)
    verdicts[label] = report.status.name
    print(f"{label:32s} delta = {np.round(delta, 2)} rad/s^2 -> {report.status.name:13s} max bound/limit {np.nanmax(report.bound / report.limit):.3f}")
assert verdicts["nominal model, measured delta"] != "ACCEPTED" and verdicts["fitted model, measured delta"] == "ACCEPTED"
print(f"(the description's documented default delta = {robot.disturbance.linf} rad/s^2 was a guess: the measurement shows "
      f"the nominal model's real error is {np.round(result.delta_before / robot.disturbance.linf, 1)} times larger)")
""")

md(r"""
## 5. The retarget pipeline

`deformopt.retarget.Retargeter` runs the whole online pipeline (nearest library entries, spline
deformation, the check, re-tuning, more segments, other entries).  With the nominal model the
honest disturbance bound is the one just measured for it, and requests near the library's motions
that the pipeline must then reject exist (the search below asks for them 40 % faster than the
stored motions, where the torque bounds bind).  The fitted model is a re-identified model of the *same
arm* (same kinematics and limits, other dynamics), so it can use the same library:
`Retargeter(library, robot=fitted, allow_model_update=True)` checks every deformation with the
fitted model and its `delta` (the stored trajectories are optimal for the nominal model, but the
check is what makes a motion safe).
""")

code(r"""
from deformopt.retarget import Retargeter, RetargetSettings

# No deadline: what either pipeline accepts then does not depend on the machine's load.
nominal_rt = Retargeter("planar3dof", disturbance=result.delta_before, settings=RetargetSettings(deadline=None))
lib = nominal_rt.library
fitted_rt = Retargeter(lib, robot=result.robot, disturbance=result.delta_after, allow_model_update=True, settings=RetargetSettings(deadline=None))
rng = np.random.default_rng(1)
found = None
for _ in range(300):   # faster requests near library motions: the first the nominal pipeline rejects and the fitted one accepts
    e = lib[int(rng.integers(len(lib)))]
    if e.status.name != "CONVERGED":
        continue
    request = (e.x[0], e.x[-1] + rng.normal(0.0, [0.02, 0.02, 0.05]), e.xd[0], e.xd[-1], 0.6 * e.duration)
    try:
        res_nominal = nominal_rt(*request)
    except deformopt.DeformoptError:   # unreachable or singular request: draw another
        continue
    if res_nominal.accepted:
        continue
    res_fitted = fitted_rt(*request)
    if res_fitted.accepted:
        found = request
        break
assert found is not None
print("request: start", np.round(found[0], 3), "goal", np.round(found[1], 3), "goal velocity", np.round(found[3], 3), f"duration {found[4]:.2f} s")
print("retarget pipeline, nominal model, measured delta:", "accepted" if res_nominal.accepted else "rejected", "-", res_nominal.reason)
print("retarget pipeline, fitted model, measured delta:", "accepted" if res_fitted.accepted else "rejected", "-", res_fitted.reason)
# The entry the fitted pipeline used, deformed the same way, checked with both models (finest pieces):
deformed_entry = fitted_rt.deformer(res_fitted.entry).deform(*found[:4], duration=found[4])
for label, checker in (("nominal model, measured delta:", nominal_rt.refined_checker), ("fitted model, measured delta: ", fitted_rt.refined_checker)):
    rep = checker.check(deformed_entry)
    print(f"{label} entry {res_fitted.entry}, one segment: {rep.status.name} (max bound/limit {np.nanmax(rep.bound / rep.limit):.3f})")
log_fitted = res_fitted.simulate(plant=result.robot)
print("closed loop on the fitted plant: max |tau| / bound =", float(np.max(np.abs(log_fitted.tau_cmd) / res_fitted.torque_bound_at(log_fitted.t))).__round__(3))
""")

nb.write("05_model_vs_measurements.ipynb")
