"""Benchmarks of the online deformation stage (issue 4): spline deformation with bounds,
discrete LTE with a cached factorisation, constrained LTE with a warm OSQP.

Each measured call changes the boundary values (a small goal sweep), so no call repeats
the previous one.  Sizes: N = 100 (the issue's goals), 1,000 and 10,000 samples of a
3-D task-space trajectory.
"""

from __future__ import annotations

import numpy as np

from _timing import percentiles
from deformopt.lte import ConstrainedLTE, LaplacianEditor, QPConstraints, SplineDeformer, spline_deformation

SIZES = (100, 1_000, 10_000)


def _trajectory(n: int):
    """Positions, velocities on a grid of n points over 2 s: a smooth 3-D reach."""
    t = np.linspace(0.0, 2.0, n)
    s = t / 2.0
    blend = 10 * s**3 - 15 * s**4 + 6 * s**5
    dblend = (30 * s**2 - 60 * s**3 + 30 * s**4) / 2.0
    a, b = np.array([0.0, 0.30, 0.785]), np.array([0.18, 0.46, 0.785])
    x = a + np.outer(blend, b - a) + 0.02 * np.sin(np.pi * s)[:, None]
    xd = np.outer(dblend, b - a) + 0.01 * np.pi * np.cos(np.pi * s)[:, None]
    return t, x, xd


def _goals(x: np.ndarray, count: int = 16) -> np.ndarray:
    return x[-1] + 0.01 * np.stack([np.sin(np.arange(count)), np.cos(np.arange(count)), np.zeros(count)], axis=1)


def _cycler(fn, goals):
    state = {"i": 0}

    def call():
        state["i"] = (state["i"] + 1) % len(goals)
        return fn(goals[state["i"]])

    return call


def _us(seconds: float) -> float:
    return seconds * 1e6


def rows(quick: bool) -> list[dict]:
    out: list[dict] = []
    base: dict[str, float] = {}
    for n in SIZES:
        small = n <= 1_000
        reps = (200 if small else 20) if quick else (3000 if small else 200)
        t, x, xd = _trajectory(n)
        goals = _goals(x)
        tag = f"N={n}"

        sd = SplineDeformer(t, x, xd, segments=2)
        v0 = np.array([0.01, 0.0, 0.0])
        spl = percentiles(_cycler(lambda g: sd.deform(x[0], g, v0, None), goals), repeat=reps, warmup=20)

        def full(g):
            d = sd.deform(x[0], g, v0, None)
            return d.xd_bound_axis, d.xdd_bound_axis, d.x_range

        spl_full = percentiles(_cycler(full, goals), repeat=reps, warmup=20)
        cold = percentiles(
            _cycler(lambda g: spline_deformation(t, x, xd, start=x[0], goal=g, segments=2), goals),
            repeat=max(5, reps // 20),
            warmup=2,
        )

        ed = LaplacianEditor(t)
        ed.edit(x, x[0], goals[0])  # factorise once (cached per pattern)
        lte = percentiles(_cycler(lambda g: ed.edit(x, x[0], g), goals), repeat=reps, warmup=20)

        cons = QPConstraints(
            box_lower=np.array([-1.0, 0.0, 0.0]),
            box_upper=np.array([1.0, 0.47, 1.0]),  # the y limit is active near the goal
            vel_max=np.array([0.5, 0.5, 0.5]),
        )
        qp = ConstrainedLTE(t, x, cons)
        qp.solve(x[0], goals[0])
        qp_reps = max(5, reps // (10 if small else 20))
        qps = percentiles(_cycler(lambda g: qp.solve(x[0], g), goals), repeat=qp_reps, warmup=3)
        status = qp.solve(x[0], goals[1]).status.name

        if n == SIZES[0]:
            base = {"spl": spl["p50"], "lte": lte["p50"], "qp": qps["p50"]}

        def growth(key, value):
            return "" if n == SIZES[0] else f"x{value / base[key]:.1f} vs N=100"

        out += [
            dict(name=f"spline deform + P20 bounds {tag} p50", value=_us(spl["p50"]), unit="us",
                 goal="<= 50 us" if n == 100 else "", note=f"SplineDeformer, 2 segments, K={sd.grid.t.size - 1}; {growth('spl', spl['p50'])}"),
            dict(name=f"spline deform + P20 bounds {tag} p99", value=_us(spl["p99"]), unit="us",
                 goal="<= 200 us" if n == 100 else ""),
            dict(name=f"spline deform + all bounds {tag} p50", value=_us(spl_full["p50"]), unit="us",
                 note="adds per-axis bounds and x_range"),
            dict(name=f"spline deform + all bounds {tag} p99", value=_us(spl_full["p99"]), unit="us"),
            dict(name=f"spline_deformation one-shot {tag} p50", value=_us(cold["p50"]), unit="us",
                 note="includes the per-entry precomputation"),
            dict(name=f"discrete LTE cached {tag} p50", value=_us(lte["p50"]), unit="us",
                 goal="<= 30 us" if n == 100 else "", note=growth("lte", lte["p50"])),
            dict(name=f"constrained LTE warm OSQP {tag} p50", value=_us(qps["p50"]), unit="us",
                 goal="<= 1 ms" if n == 100 else "", note=f"box+speed limits, status {status}; {growth('qp', qps['p50'])}"),
        ]
    return out
