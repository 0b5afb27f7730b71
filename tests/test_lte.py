"""Tests of deformopt.lte: the discrete, constrained and spline deformations and their bounds."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from deformopt.errors import InputError
from deformopt.lte import (
    ConstrainedLTE,
    DeformedTrajectory,
    LaplacianEditor,
    LTESettings,
    LTEStatus,
    QPConstraints,
    QPSettings,
    SplineDeformer,
    ViaPoint,
    cubic_deformation_control_points,
    spline_deformation,
)

PROFILE = settings(max_examples=25, deadline=None)
T0, T1 = 0.5, 2.5  # a library entry's grid need not start at 0


def library_entry(n: int = 40, seed: int = 0):
    """A smooth 3-D 'optimal' trajectory on a non-uniform grid: t (n,), x, xd, xdd (n, 3)."""
    rng = np.random.default_rng(seed)
    inner = np.sort(rng.uniform(T0, T1, n - 2))
    t = np.concatenate([[T0], inner, [T1]])
    t = np.maximum.accumulate(t + np.arange(n) * 1e-6)  # strictly increasing
    t[-1] = T1
    w = rng.uniform(0.5, 2.0, 3)
    phase = rng.uniform(0, np.pi, 3)
    x = np.sin(w * t[:, None] + phase)
    xd = w * np.cos(w * t[:, None] + phase)
    xdd = -(w**2) * np.sin(w * t[:, None] + phase)
    return t, x, xd, xdd


def sampled(n: int):
    """A uniformly sampled 3-D path P (n, 3) on [T0, T1] for the discrete LTE."""
    t = np.linspace(T0, T1, n)
    return t, np.stack([np.sin(t), np.cos(2 * t), 0.3 * t**2], axis=1)


def interval_of(d: DeformedTrajectory, ts: np.ndarray) -> np.ndarray:
    return np.clip(np.searchsorted(d.t_grid, ts, side="right") - 1, 0, d.n_intervals - 1)


def dense_times(d: DeformedTrajectory, per_interval: int = 60) -> np.ndarray:
    """Sample every superimposed interval up to (a hair inside) both of its ends.

    A time exactly on a grid point belongs to the next interval, whose cubic differs in
    acceleration; staying 1e-10 inside keeps every sample on its own interval's piece.
    """
    u = np.linspace(1e-10, 1.0 - 1e-10, per_interval)
    a, b = d.t_grid[:-1, None], d.t_grid[1:, None]
    return (a + (b - a) * u).ravel()


# ---------------------------------------------------------------- spline deformation


@pytest.mark.parametrize("segments", [1, 2, 5])
@pytest.mark.parametrize("duration", [None, 1.3])
def test_spline_meets_boundary_conditions(segments, duration):
    t, x, xd, xdd = library_entry()
    start, goal = x[0] + [0.1, -0.2, 0.05], x[-1] + [-0.3, 0.1, 0.2]
    v0, v1 = np.array([0.2, 0.0, -0.1]), np.array([0.0, 0.4, 0.3])
    d = spline_deformation(t, x, xd, xdd, start=start, goal=goal, start_vel=v0, goal_vel=v1, segments=segments, duration=duration)
    pos, vel, _ = d.evaluate([d.t_grid[0], d.t_grid[-1]])
    np.testing.assert_allclose(pos, [start, goal], atol=1e-9, rtol=0)
    np.testing.assert_allclose(vel, [v0, v1], atol=1e-9, rtol=0)
    assert d.t_grid[0] == T0
    assert d.duration == pytest.approx(T1 - T0 if duration is None else duration, abs=1e-12)


def test_spline_keeps_optimal_velocities_when_none_in_scaled_time():
    t, x, xd, xdd = library_entry()
    d = spline_deformation(t, x, xd, start=x[0] + 0.1, goal=x[-1], duration=4.0)
    sigma = 4.0 / (T1 - T0)
    _, vel, _ = d.evaluate([d.t_grid[0], d.t_grid[-1]])
    np.testing.assert_allclose(vel, xd[[0, -1]] / sigma, atol=1e-12)


@pytest.mark.parametrize("segments", [1, 3])
@pytest.mark.parametrize("duration", [None, 3.0])
def test_zero_change_gives_exactly_zero_deformation(segments, duration):
    t, x, xd, xdd = library_entry()
    sigma = 1.0 if duration is None else duration / (T1 - T0)
    d = spline_deformation(t, x, xd, xdd, start=x[0], goal=x[-1], segments=segments, duration=duration)
    assert np.all(d.spline_ctrl == 0.0)
    assert np.all(d.xd_bound_online == 0.0) and np.all(d.xdd_bound_online == 0.0)
    # with explicit velocities equal to the (scaled) optimal ones as well
    d2 = spline_deformation(t, x, xd, start=x[0], goal=x[-1], start_vel=xd[0] / sigma, goal_vel=xd[-1] / sigma, segments=segments, duration=duration)
    np.testing.assert_allclose(d2.spline_ctrl, 0.0, atol=1e-15)
    # the trajectory is then the optimal Hermite cubic itself, at the grid points exactly
    pos, vel, _ = d.evaluate(T0 + sigma * (t - T0))
    np.testing.assert_allclose(pos, x, atol=1e-12)
    np.testing.assert_allclose(vel, xd / sigma, atol=1e-9)


def test_one_segment_is_the_cubic_of_method_section_4():
    t, x, xd, _ = library_entry()
    dp0, dv0, dp1, dv1 = np.array([[0.1, 0, 0], [0, 0.5, 0], [0, 0, -0.2], [0.3, 0, 0]])
    d = spline_deformation(t, x, xd, start=x[0] + dp0, goal=x[-1] + dp1, start_vel=xd[0] + dv0, goal_vel=xd[-1] + dv1)
    np.testing.assert_allclose(d.spline_ctrl[0], cubic_deformation_control_points(dp0, dv0, dp1, dv1, T1 - T0), atol=1e-14)


def test_more_segments_without_via_split_the_same_cubic():
    t, x, xd, _ = library_entry()
    kw = dict(start=x[0] + 0.2, goal=x[-1] - 0.1, start_vel=[0.3, 0, 0], goal_vel=[0, -0.2, 0.1])
    one = spline_deformation(t, x, xd, **kw)
    four = spline_deformation(t, x, xd, segments=4, **kw)
    ts = np.linspace(T0, T1, 777)
    for a, b in zip(one.evaluate(ts), four.evaluate(ts)):
        np.testing.assert_allclose(a, b, atol=1e-10)
    assert set(four.knots).issubset(set(four.t_grid)) and set(t).issubset(set(four.t_grid))


def test_via_points_give_a_c2_clamped_spline():
    t, x, xd, _ = library_entry()
    via = np.array([[0.0, 0.2, 0.1], [0.5, -0.3, 0.0], [0.1, 0.1, 0.4]])
    d = spline_deformation(t, x, xd, start=x[0], goal=x[-1] + 0.1, segments=4, via=via)
    np.testing.assert_allclose(d.evaluate(d.knots[1:-1])[0], via, atol=1e-9, rtol=0)
    c, h = d.spline_ctrl, np.diff(d.knots)[0]
    # position, velocity and acceleration of consecutive segments agree at each knot
    np.testing.assert_allclose(c[:-1, 3], c[1:, 0], atol=1e-12)
    np.testing.assert_allclose(3 * (c[:-1, 3] - c[:-1, 2]) / h, 3 * (c[1:, 1] - c[1:, 0]) / h, atol=1e-9)
    acc_end = 6 * (c[:-1, 3] - 2 * c[:-1, 2] + c[:-1, 1]) / h**2
    acc_start = 6 * (c[1:, 2] - 2 * c[1:, 1] + c[1:, 0]) / h**2
    np.testing.assert_allclose(acc_end, acc_start, atol=1e-8)


def _assert_bounds_hold(d: DeformedTrajectory) -> None:
    ts = dense_times(d)
    k = interval_of(d, ts)
    x, xd, xdd = d.evaluate(ts)
    tol = 1e-9
    assert np.all(np.linalg.norm(xd, axis=1) <= d.xd_bound[k] + tol)
    assert np.all(np.linalg.norm(xdd, axis=1) <= d.xdd_bound[k] + tol)
    assert np.all(np.abs(xd) <= d.xd_bound_axis[k] + tol)
    assert np.all(np.abs(xdd) <= d.xdd_bound_axis[k] + tol)
    assert np.all(x >= d.x_range[k, :, 0] - tol) and np.all(x <= d.x_range[k, :, 1] + tol)
    assert np.all(d.xd_bound_axis <= d.xd_bound[:, None] + 1e-15)


@given(
    seed=st.integers(0, 2**32 - 1),
    segments=st.integers(1, 4),
    duration=st.one_of(st.none(), st.floats(0.5, 5.0)),
    scale=st.floats(0.0, 2.0),
    with_via=st.booleans(),
)
@PROFILE
def test_every_bound_dominates_the_dense_sup(seed, segments, duration, scale, with_via):
    rng = np.random.default_rng(seed)
    t, x, xd, xdd = library_entry(int(rng.integers(5, 40)), seed=int(rng.integers(1000)))
    dp = scale * rng.normal(size=(4, 3))
    via = None
    if with_via and segments > 1:
        knots = np.linspace(T0, T1, segments + 1)[1:-1]
        via = SplineDeformer(t, x, xd).optimal_positions(knots) + scale * rng.normal(size=(segments - 1, 3))
    d = spline_deformation(
        t, x, xd, xdd, start=x[0] + dp[0], goal=x[-1] + dp[1], start_vel=dp[2], goal_vel=dp[3],
        segments=segments, duration=duration, via=via,
    )
    _assert_bounds_hold(d)


def test_stored_offline_bounds_are_used_and_stay_valid():
    t, x, xd, xdd = library_entry()
    # 'offline' bounds of the parent intervals, as a library would store them (dense sup + 1 %)
    base = SplineDeformer(t, x, xd)
    d0 = base.deform(x[0], x[-1])
    ts = dense_times(d0, 200)
    k = interval_of(d0, ts)
    _, v, a = d0.evaluate(ts)
    xd_store = 1.01 * np.array([np.linalg.norm(v[k == j], axis=1).max() for j in range(t.size - 1)])
    xdd_store = 1.01 * np.array([np.linalg.norm(a[k == j], axis=1).max() for j in range(t.size - 1)])
    d = spline_deformation(t, x, xd, start=x[0] + 0.3, goal=x[-1], segments=3, xd_bound=xd_store, xdd_bound=xdd_store)
    np.testing.assert_allclose(d.xd_bound_offline, xd_store[SplineDeformer(t, x, xd, segments=3).grid.opt_interval])
    _assert_bounds_hold(d)


def test_offline_acceleration_bound_is_exact():
    t, x, xd, _ = library_entry()
    d = spline_deformation(t, x, xd, start=x[0], goal=x[-1], segments=3)
    ts = dense_times(d, 3)  # xdd is linear per interval: its ends give the sup
    k = interval_of(d, ts)
    acc = np.linalg.norm(d.evaluate(ts)[2], axis=1)
    sup = np.array([acc[k == j].max() for j in range(d.n_intervals)])
    np.testing.assert_allclose(d.xdd_bound_offline, sup, rtol=1e-9)


def test_duration_scales_bounds_by_inverse_powers():
    t, x, xd, _ = library_entry()
    kw = dict(start=x[0] + 0.1, goal=x[-1] - 0.2, start_vel=[0.1, 0, 0], goal_vel=[0, 0, 0])
    base = spline_deformation(t, x, xd, **kw)
    sigma = 2.5
    # same deformation in the optimal time: velocities given scaled back
    slow = spline_deformation(t, x, xd, start=kw["start"], goal=kw["goal"], start_vel=np.array(kw["start_vel"]) / sigma, goal_vel=[0, 0, 0], duration=sigma * (T1 - T0))
    np.testing.assert_allclose(slow.xd_bound, base.xd_bound / sigma, rtol=1e-12)
    np.testing.assert_allclose(slow.xdd_bound, base.xdd_bound / sigma**2, rtol=1e-12)
    np.testing.assert_allclose(slow.x_range, base.x_range, atol=1e-14)


def test_sample_covers_the_motion():
    t, x, xd, _ = library_entry()
    d = spline_deformation(t, x, xd, start=x[0], goal=x[-1] + 0.1)
    ts, pos, vel, acc = d.sample(100.0)
    assert ts[0] == T0 and ts[-1] == pytest.approx(T1)
    assert pos.shape == vel.shape == acc.shape == (ts.size, 3)
    assert np.all(np.diff(ts) > 0) and np.all(np.diff(ts) <= 0.01 + 1e-12)


def test_deformer_precomputation_is_reusable():
    t, x, xd, _ = library_entry()
    sd = SplineDeformer(t, x, xd, segments=2)
    a = sd.deform(x[0] + 0.1, x[-1])
    b = spline_deformation(t, x, xd, start=x[0] + 0.1, goal=x[-1], segments=2)
    np.testing.assert_array_equal(a.xd_bound, b.xd_bound)
    np.testing.assert_array_equal(a.ctrl, b.ctrl)


@pytest.mark.parametrize("segments", [1, 3])
def test_compiled_deformation_equals_the_numpy_products(segments, monkeypatch):
    """The one-call deformation (deformopt._native.helpers().deform) gives the numpy products'
    control points, bounds and hulls up to their summation order; deform_states (the online
    entry, validated states) gives deform's trajectory."""
    from deformopt import _native

    if _native.helpers() is None:
        pytest.skip("no compiled helpers on this machine")
    t, x, xd, _ = library_entry()
    sd = SplineDeformer(t, x, xd, segments=segments)
    rng = np.random.default_rng(4)
    for duration in (None, 1.7):
        start, goal = x[0] + rng.normal(0, 0.05, 3), x[-1] + rng.normal(0, 0.05, 3)
        v0, v1 = rng.normal(0, 0.3, 3), rng.normal(0, 0.3, 3)
        a = sd.deform(start, goal, v0, v1, duration=duration)
        b = sd.deform_states(np.array([start, goal, v0, v1]), duration)
        with monkeypatch.context() as m:
            m.setattr(_native, "helpers", lambda: None)
            c = sd.deform(start, goal, v0, v1, duration=duration)
        for field in ("ctrl", "xd_bound", "xdd_bound", "x_range", "xd_bound_axis", "t_grid"):
            np.testing.assert_array_equal(getattr(a, field), getattr(b, field))
            np.testing.assert_allclose(getattr(a, field), getattr(c, field), rtol=1e-12, atol=1e-14)
        assert a.ctrl.flags.c_contiguous


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(start=[0.0, np.nan, 0.0]), "start"),
        (dict(start=[0.0, 0.0]), "start"),
        (dict(goal_vel=[0.0, 0.0, np.inf]), "goal_vel"),
        (dict(segments=0), "segments"),
        (dict(duration=-1.0), "duration"),
        (dict(via=[[0.0, 0.0, 0.0]]), "segments >= 2"),
        (dict(segments=3, via=[[0.0, 0.0, 0.0]]), "via"),
        (dict(xd_bound=np.ones(3)), "xd_bound"),
    ],
)
def test_spline_bad_input(kwargs, match):
    t, x, xd, _ = library_entry()
    args = dict(start=x[0], goal=x[-1])
    args.update(kwargs)
    with pytest.raises(InputError, match=match):
        spline_deformation(t, x, xd, **args)


@pytest.mark.parametrize(
    "mutate, match",
    [
        (lambda t, x, xd: (t[::-1], x, xd), "increasing"),
        (lambda t, x, xd: (t, x[:-1], xd), "x_opt"),
        (lambda t, x, xd: (t, x, xd[:, :2]), "xd_opt"),
        (lambda t, x, xd: (t, np.where(x > 0.5, np.nan, x), xd), "NaN"),
    ],
)
def test_spline_bad_trajectory(mutate, match):
    t, x, xd, _ = library_entry()
    t2, x2, xd2 = mutate(t, x, xd)
    with pytest.raises(InputError, match=match):
        spline_deformation(t2, x2, xd2, start=x[0], goal=x[-1])


def test_evaluate_outside_the_motion_raises():
    t, x, xd, _ = library_entry()
    d = spline_deformation(t, x, xd, start=x[0], goal=x[-1])
    with pytest.raises(InputError, match="must lie in"):
        d.evaluate([T1 + 0.1])


# ------------------------------------------------------------------------ discrete LTE


@pytest.mark.parametrize("boundary_vel", [False, True])
def test_discrete_lte_meets_hard_constraints(boundary_vel):
    t, p = sampled(80)
    ed = LaplacianEditor(t)
    start, goal = p[0] + [0.2, 0.0, -0.1], p[-1] + [0.0, 0.3, 0.1]
    v0 = np.array([0.5, 0.0, 0.1]) if boundary_vel else None
    v1 = np.array([0.0, -0.4, 0.2]) if boundary_vel else None
    via = (ViaPoint(index=30, position=p[30] + [0.1, 0.1, 0.1]), ViaPoint(index=55, position=p[55] - 0.2))
    res = ed.edit(p, start, goal, v0, v1, via=via)
    assert res.status is LTEStatus.SOLVED and res.max_violation < 1e-9
    q = res.positions
    np.testing.assert_allclose(q[[0, -1]], [start, goal], atol=1e-9, rtol=0)
    vel0, vel1 = (q[1] - q[0]) / (t[1] - t[0]), (q[-1] - q[-2]) / (t[-1] - t[-2])
    want0 = v0 if boundary_vel else (p[1] - p[0]) / (t[1] - t[0])
    want1 = v1 if boundary_vel else (p[-1] - p[-2]) / (t[-1] - t[-2])
    np.testing.assert_allclose([vel0, vel1], [want0, want1], atol=1e-9, rtol=0)
    np.testing.assert_allclose(q[[30, 55]], [via[0].position, via[1].position], atol=1e-9, rtol=0)


def test_discrete_lte_zero_change_is_exactly_zero():
    t, p = sampled(60)
    ed = LaplacianEditor(t)
    for res in (
        ed.edit(p, p[0], p[-1]),
        ed.edit(p, p[0], p[-1], (p[1] - p[0]) / (t[1] - t[0]), None),
        ed.edit(p, p[0], p[-1], via=(ViaPoint(20, p[20].copy()),)),
    ):
        assert np.all(res.deformation == 0.0)
        assert np.array_equal(res.positions, p)


def test_discrete_lte_factorisation_is_cached_per_pattern():
    t, p = sampled(50)
    ed = LaplacianEditor(t)
    ed.edit(p, p[0] + 0.1, p[-1])
    ed.edit(p + 1.0, p[0], p[-1] + 0.1, [0.0, 0.1, 0.0])
    assert len(ed._cache) == 1
    ed.edit(p, p[0], p[-1], via=(ViaPoint(10, p[10]),))
    ed.edit(p, p[0], p[-1], via=(ViaPoint(10, p[10] + 1.0),))
    assert len(ed._cache) == 2


def test_soft_constraints_approach_hard_ones_as_weight_grows():
    t, p = sampled(60)
    start, goal = p[0] + 0.3, p[-1] - 0.2
    hard = LaplacianEditor(t).edit(p, start, goal).positions
    errors = []
    for w in (1e1, 1e3, 1e5):
        soft = LaplacianEditor(t, LTESettings(boundary_weight=w)).edit(p, start, goal).positions
        errors.append(np.abs(soft - hard).max())
    assert errors[0] > errors[1] > errors[2] and errors[2] < 1e-3 * errors[0]
    # a soft via point is pulled towards, not onto, its target
    via = ViaPoint(30, p[30] + 1.0, weight=1.0)
    q = LaplacianEditor(t).edit(p, p[0], p[-1], via=(via,)).positions
    assert 0.0 < np.linalg.norm(q[30] - p[30]) < np.linalg.norm(via.position - p[30])


def _discrete_vs_spline(n: int, segments: int = 1, via_offsets=None) -> float:
    """max |D_discrete - D_spline| over the samples, for the same boundary (and via) changes."""
    t = np.linspace(T0, T1, n)
    x = np.stack([np.sin(t), np.cos(t), t], axis=1)
    xd = np.stack([np.cos(t), -np.sin(t), np.ones_like(t)], axis=1)
    dp0, dv0, dp1, dv1 = np.array([[0.3, -0.2, 0.1], [0.5, 0.2, -0.4], [-0.2, 0.4, 0.3], [0.1, -0.6, 0.2]])
    fd0, fd1 = (x[1] - x[0]) / (t[1] - t[0]), (x[-1] - x[-2]) / (t[-1] - t[-2])
    via = ()
    via_pos = None
    if via_offsets is not None:
        idx = (np.arange(1, segments) * (n - 1)) // segments
        via = tuple(ViaPoint(int(i), x[i] + off) for i, off in zip(idx, via_offsets))
        via_pos = x[idx] + via_offsets
    lte = LaplacianEditor(t).edit(x, x[0] + dp0, x[-1] + dp1, fd0 + dv0, fd1 + dv1, via=via)
    spl = spline_deformation(t, x, xd, start=x[0] + dp0, goal=x[-1] + dp1, start_vel=xd[0] + dv0, goal_vel=xd[-1] + dv1, segments=segments, via=via_pos)
    return float(np.abs(lte.deformation - spl.evaluate_deformation(t)[0]).max())


@pytest.mark.parametrize("segments, via", [(1, None), (3, np.array([[0.2, 0.0, -0.1], [-0.3, 0.2, 0.0]]))])
def test_discrete_lte_converges_to_the_spline_at_first_order(segments, via):
    # Observed (boundary only): 9.3e-3, 4.6e-3, 2.3e-3, 1.1e-3 for N = 49..385, log2 ratios
    # 1.03, 1.01, 1.007 -> first order; with via points 1.07, 1.03, 1.02.  The one-sided
    # boundary velocity difference is the O(h) term.
    ns = np.array([48, 96, 192, 384]) + 1
    errors = np.array([_discrete_vs_spline(int(n), segments, via) for n in ns])
    rates = np.log2(errors[:-1] / errors[1:])
    assert np.all(rates > 0.9) and np.all(rates < 1.2), (errors, rates)
    assert errors[-1] < 3e-3


@given(seed=st.integers(0, 2**32 - 1), n=st.integers(8, 120))
@PROFILE
def test_discrete_lte_constraints_hold_on_random_grids(seed, n):
    rng = np.random.default_rng(seed)
    t = np.cumsum(rng.uniform(0.01, 0.1, n)) + T0
    p = np.cumsum(rng.normal(size=(n, 2)), axis=0) * 0.01
    start, goal, v0, v1 = rng.normal(size=(4, 2))
    via = (ViaPoint(int(n // 2), rng.normal(size=2)),) if n >= 7 else ()
    res = LaplacianEditor(t).edit(p, start, goal, v0, v1, via=via)
    q = res.positions
    scale = 1.0 + np.abs(q).max()
    assert np.abs(q[0] - start).max() < 1e-9 * scale and np.abs(q[-1] - goal).max() < 1e-9 * scale
    assert np.abs((q[1] - q[0]) / (t[1] - t[0]) - v0).max() < 1e-9 * scale / (t[1] - t[0])
    assert res.max_violation < 1e-9 * scale / min(t[1] - t[0], t[-1] - t[-2])


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda ed, p: ed.edit(p[:-1], p[0], p[-1]), "shape"),
        (lambda ed, p: ed.edit(np.where(p > 0.5, np.nan, p), p[0], p[-1]), "NaN"),
        (lambda ed, p: ed.edit(p, p[0][:2], p[-1]), "start"),
        (lambda ed, p: ed.edit(p, p[0], p[-1], via=(ViaPoint(1, p[1]),)), "via point indices"),
        (lambda ed, p: ed.edit(p, p[0], p[-1], via=(ViaPoint(5, p[5]), ViaPoint(5, p[5]))), "distinct"),
        (lambda ed, p: ed.edit(p, p[0], p[-1], via=(ViaPoint(5, p[5], weight=-1.0),)), "positive"),
    ],
)
def test_discrete_lte_bad_input(call, match):
    t, p = sampled(20)
    with pytest.raises(InputError, match=match):
        call(LaplacianEditor(t), p)


def test_too_few_samples_for_the_constraints():
    with pytest.raises(InputError, match="at least 4 samples"):
        LaplacianEditor([0.0, 1.0, 2.0])
    t, p = sampled(6)
    with pytest.raises(InputError, match="via point indices"):
        LaplacianEditor(t).edit(p, p[0], p[-1], via=(ViaPoint(2, p[2]), ViaPoint(3, p[3]), ViaPoint(4, p[4])))
    with pytest.raises(InputError, match="increasing"):
        LaplacianEditor([0.0, 1.0, 1.0, 2.0, 3.0])


# --------------------------------------------------------------------- constrained LTE


def test_constrained_lte_without_active_constraints_equals_the_discrete_one():
    t, p = sampled(60)
    box = QPConstraints(box_lower=np.full(3, -10.0), box_upper=np.full(3, 10.0))
    c = ConstrainedLTE(t, p, box)
    res = c.solve(p[0] + 0.1, p[-1] - 0.1)
    ref = LaplacianEditor(t).edit(p, p[0] + 0.1, p[-1] - 0.1)
    assert res.status is LTEStatus.SOLVED
    # inactive limits: the QP's correction is zero and the solution is the closed form
    np.testing.assert_allclose(res.positions, ref.positions, atol=1e-9)
    np.testing.assert_allclose(res.positions[[0, -1]], [p[0] + 0.1, p[-1] - 0.1], atol=1e-9, rtol=0)


def _objective(t: np.ndarray, d: np.ndarray) -> float:
    """The LTE objective: time-weighted squared second differences of the deformation."""
    h = np.diff(t)
    acc = (np.diff(d, axis=0)[1:] / h[1:, None] - np.diff(d, axis=0)[:-1] / h[:-1, None]) * (2 / (h[1:] + h[:-1]))[:, None]
    return float(((acc**2).sum(axis=1) * 0.5 * (h[1:] + h[:-1])).sum())


def test_constrained_lte_respects_box_half_plane_and_speed():
    t, p = sampled(60)
    goal = p[-1] + [0.0, 0.0, -0.2]
    via = p[[15]] + [0.05, 0.0, 0.1]
    free = LaplacianEditor(t).edit(p, p[0], goal, via=(ViaPoint(15, via[0]),))
    q0 = free.positions
    speed0 = np.abs(np.diff(q0, axis=0) / np.diff(t)[:, None]).max(axis=0)
    # limits that cut the unconstrained deformation inside (x peaks and y dips near t = 1.57,
    # y is fastest near t = 0.79), so every kind of constraint is active
    cons = QPConstraints(
        box_lower=np.array([-5.0, q0[:, 1].min() + 0.03, -5.0]),
        box_upper=np.full(3, 5.0),
        normals=np.array([[1.0, 0.0, 0.0]]),
        offsets=np.array([q0[:, 0].max() - 0.03]),
        vel_max=np.array([5.0, 0.97 * speed0[1], 5.0]),
    )
    res = ConstrainedLTE(t, p, cons, via_index=[15]).solve(p[0], goal, via_positions=via)
    assert res.status is LTEStatus.SOLVED, res.status
    q = res.positions
    tol = 1e-4  # OSQP's eps on the shifted rows
    assert q[:, 1].min() >= cons.box_lower[1] - tol and q[:, 0].max() <= cons.offsets[0] + tol
    assert np.all(np.abs(np.diff(q, axis=0) / np.diff(t)[:, None]) <= cons.vel_max + tol)
    assert res.max_violation < tol
    np.testing.assert_allclose(q[[0, 15, -1]], [p[0], via[0], goal], atol=1e-9, rtol=0)
    # constraints cost shape: the objective is above the unconstrained optimum
    assert _objective(t, res.deformation) > _objective(t, free.deformation)


def test_constrained_lte_reports_infeasible_instead_of_raising():
    t, p = sampled(40)
    c = ConstrainedLTE(t, p, QPConstraints(box_lower=np.full(3, -5.0), box_upper=np.full(3, 5.0), vel_max=np.full(3, 2.0)))
    assert c.solve(p[0], p[-1] + [6.0, 0.0, 0.0]).status is LTEStatus.INFEASIBLE  # goal outside the box
    assert c.solve(p[0], p[-1], start_vel=[3.0, 0.0, 0.0]).status is LTEStatus.INFEASIBLE  # too fast at the start
    far = c.solve(p[0], p[0] + [4.9, 0.0, 0.0])  # 4.9 in 2 s needs > 2 units/s somewhere
    assert far.status is LTEStatus.INFEASIBLE and far.positions is None and not far.ok
    ok = c.solve(p[0] + 0.1, p[-1])  # and the solver recovers on the next call
    assert ok.status is LTEStatus.SOLVED


def test_constrained_lte_warm_start_matches_a_cold_solve():
    t, p = sampled(60)
    cons = QPConstraints(box_lower=np.full(3, -2.0), box_upper=np.array([2.0, 2.0, 1.9]))
    warm = ConstrainedLTE(t, p, cons)
    for k in range(5):
        last = warm.solve(p[0], p[-1] + [0.0, 0.05 * k, 0.0])
    cold = ConstrainedLTE(t, p, cons).solve(p[0], p[-1] + [0.0, 0.2, 0.0])
    assert last.status is cold.status is LTEStatus.SOLVED
    np.testing.assert_allclose(last.positions, cold.positions, atol=1e-4)


def test_constrained_lte_bad_input():
    t, p = sampled(30)
    with pytest.raises(InputError, match="box_lower"):
        ConstrainedLTE(t, p, QPConstraints(box_lower=np.zeros(3)))
    with pytest.raises(InputError, match="normals"):
        ConstrainedLTE(t, p, QPConstraints(normals=np.ones((1, 2)), offsets=np.ones(1)))
    c = ConstrainedLTE(t, p, QPConstraints(box_lower=np.full(3, 1.0), box_upper=np.full(3, 2.0)))
    with pytest.raises(InputError, match="box_lower must be <="):
        c.solve(p[0], p[-1], constraints=QPConstraints(box_lower=np.full(3, 3.0), box_upper=np.full(3, 2.0)))
    with pytest.raises(InputError, match="fixed at set-up"):
        c.solve(p[0], p[-1], constraints=QPConstraints(vel_max=np.ones(3)))
    with pytest.raises(InputError, match="via_positions"):
        ConstrainedLTE(t, p, via_index=[10]).solve(p[0], p[-1])


def test_constrained_lte_reports_the_iteration_limit():
    t, p = sampled(60)
    # y = cos(2t) dips to -1: a floor at -0.8 must lift it, which takes more than 1 iteration
    cons = QPConstraints(box_lower=np.array([-2.0, -0.8, -2.0]), box_upper=np.full(3, 2.0))
    c = ConstrainedLTE(t, p, cons, settings=QPSettings(max_iter=1, check_termination=1))
    res = c.solve(p[0], p[-1])
    assert res.status is LTEStatus.MAX_ITERATIONS and res.positions is None


@given(seed=st.integers(0, 2**32 - 1))
@settings(max_examples=15, deadline=None)
def test_constrained_lte_is_feasible_or_says_so(seed):
    rng = np.random.default_rng(seed)
    t, p = sampled(40)
    lo = p.min(axis=0) - rng.uniform(-0.1, 0.3, 3)
    hi = p.max(axis=0) + rng.uniform(-0.1, 0.3, 3)
    hi = np.maximum(hi, lo + 0.05)
    c = ConstrainedLTE(t, p, QPConstraints(box_lower=lo, box_upper=hi, vel_max=rng.uniform(1.0, 3.0, 3)))
    start, goal = p[0] + rng.normal(0, 0.1, 3), p[-1] + rng.normal(0, 0.1, 3)
    res = c.solve(start, goal)
    if res.ok:
        q = res.positions
        assert np.all(q >= lo - 1e-4) and np.all(q <= hi + 1e-4)
        np.testing.assert_allclose(q[[0, -1]], [start, goal], atol=1e-9, rtol=0)
    else:
        assert res.status in (LTEStatus.INFEASIBLE, LTEStatus.MAX_ITERATIONS)
