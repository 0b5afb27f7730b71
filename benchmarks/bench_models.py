"""Foundation benchmarks: vectorised inverse dynamics and the closed-loop simulator."""

from __future__ import annotations

import numpy as np

import deformopt
from deformopt.simulate import Reference, SimulationSettings, simulate

from _timing import percentiles


def rows(quick: bool) -> list[dict]:
    out = []
    rng = np.random.default_rng(0)
    for name in ("planar3dof", "scara"):
        robot = deformopt.load_robot(name)
        n = 10_000
        q = rng.uniform(0.2, 1.2, (n, robot.dof))
        qd, qdd = rng.normal(size=(2, n, robot.dof))
        robot.inverse_dynamics(q[:2], qd[:2], qdd[:2])  # build the casadi graph outside the timing
        st = percentiles(lambda: robot.inverse_dynamics(q, qd, qdd), repeat=5 if quick else 30)
        out.append({"name": f"{name}: inverse dynamics, 10,000 samples", "value": st["p50"] * 1e3, "unit": "ms", "note": f"{st['p50'] / n * 1e9:.0f} ns/sample"})

        t = np.linspace(0, 5, 501)
        q0 = robot.inverse_kinematics(robot.forward_kinematics(np.array([0.3, 1.2, -0.5][: robot.dof])))
        amp = 0.2 * np.sin(2 * np.pi * 0.4 * t)[:, None] * np.ones(robot.dof)
        vel = 0.2 * 2 * np.pi * 0.4 * np.cos(2 * np.pi * 0.4 * t)[:, None] * np.ones(robot.dof)
        acc = -0.2 * (2 * np.pi * 0.4) ** 2 * np.sin(2 * np.pi * 0.4 * t)[:, None] * np.ones(robot.dof)
        ref = Reference.from_joint(t, q0 + amp, vel, acc)
        st = percentiles(lambda: simulate(robot, ref, settings=SimulationSettings(dt=1e-3)), repeat=2 if quick else 5, warmup=1)
        out.append({"name": f"{name}: closed-loop simulation, 5 s at 1 kHz (RK4)", "value": st["p50"] * 1e3, "unit": "ms", "note": "includes building the step function"})
    return out
