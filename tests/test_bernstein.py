"""Tests of deformopt.bernstein: the mathematics of Bezier curves and their bounds."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from deformopt.bernstein import (
    bernstein_basis,
    bezier_evaluate,
    control_point_bound,
    control_point_range,
    de_casteljau,
    derivative_control_points,
    hermite_to_bezier,
    quadratic_abs_max,
    restrict,
    restriction_matrices,
    superimposed_grid,
)
from deformopt.errors import InputError

S = np.linspace(0.0, 1.0, 2001)
PROFILE = settings(max_examples=40, deadline=None)


def _power_form(ctrl: np.ndarray, s: np.ndarray) -> np.ndarray:
    """The same curve through the binomial expansion, independent of bernstein_basis."""
    from math import comb

    degree = ctrl.shape[0] - 1
    out = np.zeros((s.size, ctrl.shape[1]))
    for k in range(degree + 1):
        out += comb(degree, k) * (s**k * (1 - s) ** (degree - k))[:, None] * ctrl[k]
    return out


def _sup_norm(values: np.ndarray) -> float:
    return float(np.linalg.norm(values, axis=-1).max())


@given(degree=st.integers(0, 7), seed=st.integers(0, 2**32 - 1))
@PROFILE
def test_basis_is_a_nonnegative_partition_of_unity(degree, seed):
    s = np.random.default_rng(seed).uniform(0, 1, 50)
    b = bernstein_basis(degree, s)
    assert b.shape == (50, degree + 1)
    assert np.all(b >= 0)
    np.testing.assert_allclose(b.sum(axis=1), 1.0, atol=1e-13)


def test_evaluate_matches_power_form_and_interpolates_ends():
    ctrl = np.random.default_rng(0).normal(size=(5, 3))
    np.testing.assert_allclose(bezier_evaluate(ctrl, S), _power_form(ctrl, S), atol=1e-13)
    ends = bezier_evaluate(ctrl, [0.0, 1.0])
    np.testing.assert_allclose(ends, ctrl[[0, -1]], atol=1e-15)


@pytest.mark.parametrize("order", [1, 2, 3])
def test_derivative_control_points_match_finite_differences(order):
    rng = np.random.default_rng(order)
    ctrl = rng.normal(size=(4, 2))
    duration = 0.7
    dctrl = derivative_control_points(ctrl, order, duration)
    assert dctrl.shape == (4 - order, 2)
    # d/dt of x((t - t0) / T): compare with a polynomial fit of the sampled curve.
    t = S * duration
    x = bezier_evaluate(ctrl, S)
    for axis in range(2):
        poly = np.polynomial.Polynomial.fit(t, x[:, axis], 3).convert()
        want = poly.deriv(order)(t)
        got = bezier_evaluate(dctrl, S)[:, axis]
        np.testing.assert_allclose(got, want, atol=1e-8 * max(1.0, np.abs(want).max()))


@given(u=st.floats(0.01, 0.99), seed=st.integers(0, 2**32 - 1))
@PROFILE
def test_de_casteljau_pieces_reproduce_the_curve(u, seed):
    ctrl = np.random.default_rng(seed).normal(size=(4, 3))
    left, right = de_casteljau(ctrl, u)
    whole = bezier_evaluate(ctrl, S)
    np.testing.assert_allclose(bezier_evaluate(left, S), bezier_evaluate(ctrl, u * S), atol=1e-12)
    np.testing.assert_allclose(bezier_evaluate(right, S), bezier_evaluate(ctrl, u + (1 - u) * S), atol=1e-12)
    np.testing.assert_allclose(left[-1], right[0], atol=1e-15)
    assert np.allclose(whole[0], left[0]) and np.allclose(whole[-1], right[-1])


@given(a=st.floats(0.0, 0.9), w=st.floats(0.05, 1.0), seed=st.integers(0, 2**32 - 1))
@PROFILE
def test_restrict_and_its_matrices_reparametrise_the_sub_interval(a, w, seed):
    u0, u1 = a, min(1.0, a + w)
    ctrl = np.random.default_rng(seed).normal(size=(4, 2))
    sub = restrict(ctrl, u0, u1)
    np.testing.assert_allclose(bezier_evaluate(sub, S), bezier_evaluate(ctrl, u0 + (u1 - u0) * S), atol=1e-12)
    mat = restriction_matrices(3, [u0], [u1])[0]
    np.testing.assert_allclose(mat @ ctrl, sub, atol=1e-14)


@given(seed=st.integers(0, 2**32 - 1), duration=st.floats(0.01, 10.0), degree=st.integers(2, 5))
@PROFILE
def test_control_point_bounds_dominate_the_dense_sup(seed, duration, degree):
    ctrl = np.random.default_rng(seed).normal(size=(degree + 1, 3))
    for order in range(3):
        dense = bezier_evaluate(derivative_control_points(ctrl, order, duration), S)
        assert control_point_bound(ctrl, order, duration) >= _sup_norm(dense) - 1e-12
        assert np.all(control_point_bound(ctrl, order, duration, axis=True) >= np.abs(dense).max(axis=0) - 1e-12)
    rng_ = control_point_range(ctrl)
    x = bezier_evaluate(ctrl, S)
    assert np.all(rng_[:, 0] <= x.min(axis=0) + 1e-12) and np.all(rng_[:, 1] >= x.max(axis=0) - 1e-12)


def _gap_around_peak(ctrl: np.ndarray, order: int, h: float) -> float:
    """Control-point bound on the sub-interval of length h centred at the peak, minus the sup."""
    fine = np.linspace(0.0, 1.0, 400001)
    norms = np.linalg.norm(bezier_evaluate(derivative_control_points(ctrl, order), fine), axis=1)
    peak = fine[norms.argmax()]
    sub = restrict(ctrl, peak - h / 2, peak + h / 2)
    return float(control_point_bound(sub, order, h) - norms.max())


@pytest.mark.parametrize(
    "ctrl, order",
    [
        # planar cubic whose norm peaks inside (0, 1), at s = 0.485
        (np.array([[1.0, 0.0], [0.0, 3.0], [-2.0, 2.0], [-1.0, -1.0]]), 0),
        # planar cubic whose speed peaks inside (0, 1), at s = 0.497
        (np.array([[0.0, 0.0], [1.0, 0.2], [4.0, 0.5], [5.0, 0.0]]), 1),
    ],
)
def test_subdivision_converges_quadratically(ctrl, order):
    # The gap of the control-point bound to the true sup on the piece holding the peak
    # falls like h^2: observed log2 ratios 2.00-2.02 per halving of h.
    gaps = np.array([_gap_around_peak(ctrl, order, 0.5**j) for j in range(2, 8)])
    assert np.all(gaps > 0)
    rates = np.log2(gaps[:-1] / gaps[1:])
    np.testing.assert_allclose(rates, 2.0, atol=0.05)


def test_uniform_subdivision_tightens_the_bound_monotonically():
    ctrl = np.array([[1.0, 0.0], [0.0, 3.0], [-2.0, 2.0], [-1.0, -1.0]])
    true = _sup_norm(bezier_evaluate(ctrl, np.linspace(0, 1, 200001)))
    bounds = []
    for pieces in (1, 2, 4, 8, 16, 32):
        edges = np.arange(pieces + 1) / pieces
        sub = restrict(np.broadcast_to(ctrl, (pieces, 4, 2)), edges[:-1], edges[1:])
        bounds.append(control_point_bound(sub).max())
    gaps = np.array(bounds) - true
    assert np.all(gaps >= -1e-12)
    assert np.all(np.diff(gaps) <= 1e-15)
    assert gaps[-1] < 1e-3 * gaps[0]


@given(seed=st.integers(0, 2**32 - 1))
@PROFILE
def test_quadratic_abs_max_is_exact(seed):
    ctrl = np.random.default_rng(seed).normal(size=(6, 3, 2))
    got = quadratic_abs_max(ctrl)
    dense = np.abs(np.stack([bezier_evaluate(c, S) for c in ctrl])).max(axis=1)
    assert np.all(got >= dense - 1e-12)
    np.testing.assert_allclose(got, dense, atol=1e-6)


def test_hermite_to_bezier_matches_end_values_and_slopes():
    rng = np.random.default_rng(3)
    x0, xd0, x1, xd1 = rng.normal(size=(4, 5, 2))
    h = rng.uniform(0.1, 2.0, 5)
    ctrl = hermite_to_bezier(x0, xd0, x1, xd1, h)
    np.testing.assert_allclose(ctrl[:, 0], x0)
    np.testing.assert_allclose(ctrl[:, 3], x1)
    d = derivative_control_points(ctrl, 1, h)
    np.testing.assert_allclose(d[:, 0], xd0, atol=1e-13)
    np.testing.assert_allclose(d[:, -1], xd1, atol=1e-13)


def test_superimposed_grid_is_the_union_with_parents():
    t_opt = np.array([0.5, 0.8, 1.0, 1.7, 2.5])
    knots = np.linspace(0.5, 2.5, 5)  # 1.0 coincides with a grid time, 1.5 and 2.0 do not
    g = superimposed_grid(t_opt, knots)
    np.testing.assert_allclose(g.t, [0.5, 0.8, 1.0, 1.5, 1.7, 2.0, 2.5])
    np.testing.assert_array_equal(g.opt_interval, [0, 1, 2, 2, 3, 3])
    np.testing.assert_array_equal(g.segment, [0, 0, 1, 2, 2, 3])
    u0, u1 = g.local(t_opt, g.opt_interval)
    assert np.all((0 <= u0) & (u0 < u1) & (u1 <= 1))


def test_superimposed_grid_merges_near_coincident_knots():
    t_opt = np.linspace(0.0, 1.0, 11)
    knots = np.array([0.0, 0.5 + 1e-14, 1.0])
    assert superimposed_grid(t_opt, knots).t.size == 11


@pytest.mark.parametrize(
    "call",
    [
        lambda: superimposed_grid([0.0, 1.0, 0.5], [0.0, 1.0]),
        lambda: superimposed_grid([0.0, 1.0], [0.0, 0.9]),
        lambda: superimposed_grid([0.0, np.nan], [0.0, 1.0]),
        lambda: restrict(np.zeros((4, 1)), 0.5, 0.5),
        lambda: bernstein_basis(-1, [0.5]),
        lambda: derivative_control_points(np.zeros((3, 1)), 3),
        lambda: bezier_evaluate(np.zeros(3), [0.5]),
    ],
)
def test_bad_input_raises_input_error(call):
    with pytest.raises(InputError):
        call()
