"""Generate notebooks/06_real_robot.ipynb (run: python notebooks/_make_06.py)."""

from __future__ import annotations

from _nb import Notebook

nb = Notebook()
md, code = nb.md, nb.code


md(r"""
# 06 — A real robot: the DFKI double pendulum through compare, diagnose and fit

Notebook 05 found a hidden effect in a simulated arm.  Here the arm is real: the open-source
double pendulum of the DFKI Robotics Innovation Center (BSD-3; Wiebe et al., IEEE RAM 31(2),
2024), two links in a vertical plane driven by quasi-direct-drive motors, logged at 500 Hz with
quantised encoders, motor-reported torques with current ripple, and jittery time stamps.  The
model is the **published rigid body with its friction removed**.  We

1. read the log as it comes (its own column names, gzip-compressed);
2. **compare**: the torque and the motion are low-passed alike in the log's motion band, and the
   noise floor comes from the torque outside it;
3. **diagnose** what is missing;
4. **fit** it on one run and check the fitted model on **another run**, the one it never saw.

On the command line: `deformopt compare MODEL.toml --data RUN.csv.gz --columns t=time,q=pos_meas1:2,tau=tau_meas1:2`,
then `deformopt diagnose ...`, `deformopt fit ... --out fitted.toml` and
`deformopt compare fitted.toml --data OTHER.csv.gz --columns ... --plots plots/ --before MODEL.toml`.
""")

code(r"""
import matplotlib.pyplot as plt
import numpy as np
from deformopt.validation import compare, diagnose, fit, read_log
from deformopt.validation.datasets import real_log_path, real_model, real_model_path
from deformopt.plotting.validation import plot_before_after, plot_log, plot_residual_views, plot_torque_spectrum

FIT_RUN, OTHER_RUN = "C1_20230629-143601", "C1_20230629-143704"
columns = "t=time,q=pos_meas1:2,tau=tau_meas1:2"
mlog = read_log(real_log_path(FIT_RUN), columns=columns)
print(real_log_path(FIT_RUN).name, f"{mlog.n_samples} samples, {mlog.duration:.2f} s, median step {mlog.sample_period * 1e3:.2f} ms")
print("what reading did:", mlog.cleaning.summary() or "nothing")
nominal = real_model("C.1", friction=False)
print(nominal.summary())
""")

code(r"""
fig = plot_log(mlog)
plt.close(fig)
fig
""")

md(r"""
## 1. Compare: far above the noise floor

The cutoff comes from the motion band (where 99.8 % of the velocity's power lies, times 1.5); the
noise floor is the torque's content just above it (ripple, quantisation), passed through the
same filter.  Nothing a rigid body does lives up there, so a model cannot beat that floor.
""")

code(r"""
bare = compare(nominal, mlog)
print(bare.summary().split("\n  joint")[0])
print("rms / floor:", np.round(bare.rms / bare.noise_floor, 1))
""")

code(r"""
fig = plot_torque_spectrum(mlog, bare)
plt.close(fig)
fig
""")

md(r"""
The residual against the state: a step at `sign(qd)` on both joints, Coulomb friction; a slope
against `qd` would be viscous friction.
""")

code(r"""
fig = plot_residual_views(bare)
plt.close(fig)
fig
""")

md(r"""
## 2. Diagnose

Every effect of the vocabulary, Coulomb and viscous friction together, and the rigid body's
inertial parameters are fitted on half of the log and scored on the other half.  A fitted value
on its search bound (a gain of 5, a delay of 0.1 s) is never a verdict.
""")

code(r"""
diag = diagnose(nominal, mlog)
print(diag.summary())
""")

md(r"""
## 3. Fit on one run, check on another

Coulomb and viscous friction trade off at the speeds reached (above 10 rad/s): expect a range of
fits, not the published values.  The test that matters is the error on a run the fit never saw.
""")

code(r"""
result = fit(nominal, mlog, add=["coulomb_friction", "viscous_friction"])
print(result.table())
published = real_model("C.1")
for name in ("coulomb_friction", "viscous_friction"):
    print(f"{name}: fitted {np.round(result.robot.effect(name).coefficient, 4)}, published {np.round(published.effect(name).coefficient, 4)}")
""")

code(r"""
other = read_log(real_log_path(OTHER_RUN), columns=columns)
before, after = compare(nominal, other), compare(result.robot, other)
print(f"on {OTHER_RUN} (not used for fitting): rms before {np.round(before.rms, 4)} N m, after {np.round(after.rms, 4)} N m")
print("the error falls on the other run:", bool(np.all(after.rms < before.rms)))
fig = plot_before_after(before, after, labels=("frictionless", "fitted"))
plt.close(fig)
fig
""")

md(r"""
The fitted friction lowers the error on the other run on both joints; what remains is still
well above the measurement floor (the published model with its own friction leaves about as
much): this rigid body plus friction is not the whole robot, and `diagnose` on the fitted model
says what it would try next.
""")

code(r"""
print(diagnose(result.robot, other).summary().splitlines()[0])
""")

nb.write("06_real_robot.ipynb")
