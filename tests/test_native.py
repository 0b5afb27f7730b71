"""The translated kernels (deformopt._native), in their AVX2 and portable builds, compute what
casadi computes, and fall back cleanly."""

from __future__ import annotations

import os
import re

import casadi as ca
import numpy as np
import pytest

from deformopt import _native
from deformopt import feasibility as F
from deformopt.feasibility import bound
from deformopt.compiled import RowEvaluator

needs_simd = pytest.mark.skipif(not _native.available(), reason="no C compiler on this machine")
#: The builds to compare: the portable one wherever a C compiler is, the AVX2 one where the machine has it.
BUILDS = [pytest.param("avx2", marks=pytest.mark.skipif(_native.mode() != "avx2", reason="no AVX2/FMA on this machine")), "portable"]


def _casadi_rows(fun, z):
    return np.asarray(fun(z.T)).T


@needs_simd
@pytest.mark.parametrize("build", BUILDS)
def test_every_statement_kind_matches_casadi(build):
    x = ca.SX.sym("x", 4)
    a, b, c, d = (x[i] for i in range(4))
    outs = [
        a * b + c - d / (1 + b * b), -a, 2.0 * a, a**2, ca.fmax(a, b), ca.fmin(c, d), ca.fabs(d),
        ca.if_else(a > b, c, d), ca.if_else(a < b, c, 0), a <= b, ca.logic_not(a < c),
        ca.logic_and(a > 0, b > 0), ca.logic_or(a > 0, b > 0), ca.sqrt(ca.fabs(a)), ca.floor(3 * b), ca.ceil(3 * b),
        ca.sin(a), ca.cos(b), ca.acos(ca.fmin(ca.fmax(c, -1), 1)), ca.atan2(a, d), ca.sin(a) * ca.cos(a),
    ]
    fun = ca.Function("every_kind", [x], [ca.vertcat(*outs)])
    kernel = _native.compile_rows(fun, 4, build=build)
    assert kernel is not None
    rng = np.random.default_rng(0)
    z = rng.uniform(-2, 2, (64, 4))
    z[5, 1] = np.nan  # fmin/fmax keep the number, the rest propagate NaN as C does
    z[6] = [0.0, -0.0, 0.0, 1.0]
    y = np.zeros((64, len(outs)))
    kernel.call(64, z.ctypes.data, 4, 0, y.ctypes.data, len(outs))
    ref = _casadi_rows(fun, z)
    assert np.array_equal(np.isnan(y), np.isnan(ref))
    ok = ~np.isnan(ref)
    if build == "portable":  # libm lane by lane: casadi's own arithmetic, bit for bit
        np.testing.assert_array_equal(y[ok], ref[ok])
    else:  # libmvec's sin/cos/acos/atan2 are within 4 ulp of libm; everything else is the same IEEE operation
        np.testing.assert_allclose(y[ok], ref[ok], rtol=1e-14, atol=1e-15)


def test_build_is_chosen_by_the_machine_and_the_environment(monkeypatch):
    """DEFORMOPT_SIMD=portable forces the portable build, 0 switches the kernels off; else the
    AVX2 build where the CPU has AVX2 and FMA, the portable one elsewhere (a C compiler given)."""
    expected = {"portable": "portable", "0": None, "1": "avx2" if _native._cpu_ok() else "portable"}
    for env, want in expected.items():
        monkeypatch.setenv("DEFORMOPT_SIMD", env)
        monkeypatch.setattr(_native, "_MODE", None)
        monkeypatch.setattr(_native, "_AVAILABLE", None)
        if _native._compiler() is None:
            want = None
        assert _native.mode() == want and _native.available() == (want is not None)
    monkeypatch.setenv("DEFORMOPT_SIMD", "1")
    monkeypatch.setattr(_native, "_MODE", None)
    monkeypatch.setattr(_native, "_AVAILABLE", None)
    monkeypatch.setattr(_native, "_cpu_ok", lambda: False)  # an aarch64 machine, or x86-64 without AVX2
    assert _native.mode() == ("portable" if _native._compiler() else None)


@needs_simd
def test_portable_build_has_no_target_code():
    """The portable build asks for no target flags and no libmvec, and its source selects
    vec4.h's lane-by-lane libm functions (the AVX2 one defines VEC4_AVX2)."""
    x = ca.SX.sym("x", 2)
    fun = ca.Function("lanes", [x], [ca.vertcat(ca.sin(x[0]), ca.sqrt(x[1]), ca.atan2(x[0], x[1]))])
    portable, avx2 = _native.source(fun, 2, build="portable"), _native.source(fun, 2, build="avx2")
    assert "VEC4_AVX2" not in portable and "#define VEC4_AVX2 1" in avx2
    assert "_mm256" not in portable + avx2 and "_ZGV" not in portable + avx2  # only vec4.h names them, under VEC4_AVX2
    assert _native.MODES["portable"]["flags"] == () and "-lmvec" not in _native.MODES["portable"]["libs"]
    header = (_native.NATIVE_DIR / "vec4.h").read_text()
    avx2_part = header[header.index("#ifdef VEC4_AVX2") : header.index("#else")]
    assert "immintrin.h" in avx2_part and "_ZGVdN4v_sin" in avx2_part and "immintrin.h" not in header.replace(avx2_part, "")
    y = np.zeros((8, 3))
    z = np.abs(np.random.default_rng(1).normal(size=(8, 2)))
    kernel = _native.compile_rows(fun, 2, build="portable")
    kernel.call(8, z.ctypes.data, 2, 0, y.ctypes.data, 3)
    np.testing.assert_array_equal(y, np.stack([np.sin(z[:, 0]), np.sqrt(z[:, 1]), np.arctan2(z[:, 0], z[:, 1])], axis=1))


@needs_simd
def test_fixed_inputs_come_from_p():
    x = ca.SX.sym("x", 3)
    fun = ca.Function("fixed", [x], [ca.vertcat(x[0] * x[2], x[1] + x[2])])
    kernel = _native.compile_rows(fun, 2)
    z = np.arange(16, dtype=float).reshape(8, 2)
    p = np.array([10.0])
    y = np.zeros((8, 2))
    kernel.call(8, z.ctypes.data, 2, p.ctypes.data, y.ctypes.data, 2)
    np.testing.assert_array_equal(y, np.stack([z[:, 0] * 10, z[:, 1] + 10], axis=1))


def test_unknown_statement_is_refused():
    with pytest.raises(_native.Unsupported, match="no vector form"):
        _native.translate("  a0=tanh(a1);", 1)


def test_untested_casadi_version_falls_back(monkeypatch):
    """casadi's C from a version outside CASADI_TESTED is not translated: the evaluator uses casadi."""
    lo, hi = _native.CASADI_TESTED
    assert _native.casadi_tested(".".join(map(str, lo))) and not _native.casadi_tested(".".join(map(str, hi)))
    assert not _native.casadi_tested("3.5.5") and not _native.casadi_tested("4.0.0") and not _native.casadi_tested("nightly")
    x = ca.SX.sym("x", 2)
    fun = ca.Function("untested", [x], [ca.sin(x[0]) * x[1]])
    monkeypatch.setattr(_native, "casadi_tested", lambda version=None: False)
    assert _native.one_row_code(fun) is None
    with pytest.raises(_native.Unsupported, match="not a version the translator was tested on"):
        _native.source(fun, 2)
    ev = RowEvaluator(fun, jit=True)
    assert ev.backend != "simd"
    z = np.array([[0.5, 2.0], [1.0, -1.0]])
    np.testing.assert_allclose(ev(z)[:, 0], np.sin(z[:, 0]) * z[:, 1])


def test_installed_casadi_is_in_the_tested_range():
    """pyproject's casadi pin and CASADI_TESTED agree with what is installed (the CI's fresh venv)."""
    assert _native.casadi_tested(), f"casadi {ca.__version__} is outside CASADI_TESTED {_native.CASADI_TESTED}"


@pytest.mark.parametrize("n", [2, 3, 6])
def test_check_layout_is_generated_from_fused_layout(n):
    """check.c reads the row's columns and the plan at #defines generated from Python's layout;
    a kernel of another shape gets no check_all."""
    from deformopt.feasibility.bound import fused_layout

    lay = fused_layout(n)
    text = _native._check_defines(4 * n + 1, lay["size"])
    got = dict(re.findall(r"#define (\w+) (\d+)\n", text))
    assert int(got["DOF"]) == n and int(got["COL_FAIL"]) == lay["fail"]
    for name in ("bound", "limit", "speed", "neg_q_lo", "q_hi"):
        assert int(got["COL_" + name.upper()]) == lay[name].start
    # the terms (5, n) sit between fail and the bound, and the row ends after q_hi
    assert lay["terms"] == slice(1, lay["bound"].start) and lay["bound"].start == 1 + 5 * n and lay["q_hi"].stop == lay["size"]
    # the plan: matrices for m0, then 2, 3, 4 parts (4 parts x 4 each), then every column's joint
    m0 = 8
    plan = {k: 16 * m0 + int(c) for k, c in re.findall(r"#define (PLAN_\w+)\(m0\) \(16 \* \(m0\) \+ (\d+)\)\n", text)}
    assert plan == {"PLAN_S2": 16 * m0, "PLAN_S3": 16 * m0 + 32, "PLAN_S4": 16 * m0 + 80, "PLAN_TJ": 16 * m0 + 144}
    assert _native._check_defines(4 * n + 1, lay["size"] + 1) is None and _native._check_defines(4 * n, lay["size"]) is None


def test_c_sources_ship_with_the_package():
    """The C lives in files under deformopt/native (package data in pyproject), not in Python strings."""
    import pathlib

    names = {p.name for p in _native.NATIVE_DIR.iterdir()}
    assert {"vec4.h", "check.c", "caller.c"} <= names
    pyproject = pathlib.Path(__file__).resolve().parents[1] / "pyproject.toml"
    if pyproject.exists():
        text = pyproject.read_text()
        assert '"native/*.c"' in text and '"native/*.h"' in text


@pytest.mark.skipif(os.environ.get("DEFORMOPT_EXPECT_SIMD") != "1",
                    reason="DEFORMOPT_EXPECT_SIMD=1 not set (.ci/run sets it on x86-64 Linux with AVX2, FMA and gcc)")
def test_expected_simd_backend_is_active():
    """Where the fast backend is expected, the checker's kernels and its first pass run on it
    (a silent fallback to casadi would pass every other test, only slower)."""
    import pathlib
    import sysconfig

    from test_feasibility import deform, robot_and_constants

    assert _native.mode() == "avx2", f"DEFORMOPT_EXPECT_SIMD=1 but the AVX2 kernels are not active on this machine (build: {_native.mode()})"
    assert _native.casadi_tested(), f"casadi {ca.__version__} is outside CASADI_TESTED: the translator falls back"
    robot, constants = robot_and_constants("scara")
    checker = F.FeasibilityChecker(robot, constants, robot.gains.kp, robot.gains.kv, F.DisturbanceBound.from_robot(robot))
    evaluators = checker._fused
    assert [ev.backend for ev in evaluators] == ["simd"] * 2
    assert all(ev.kernel() is not None for ev in evaluators) and evaluators[0].kernel().has_check
    assert checker._first_pass() is not None, "the compiled first pass (check_all) is not bound"
    assert checker.check(deform("scara", np.array([0.05, -0.05]), np.array([0.6, -0.6]), 2)).accepted
    if pathlib.Path(sysconfig.get_paths()["include"], "Python.h").exists():
        assert _native.caller() is not None, "Python's headers are there but the kernel caller did not build"


def test_switched_off_falls_back_to_casadi(monkeypatch):
    monkeypatch.setattr(_native, "_AVAILABLE", False)
    x = ca.SX.sym("x", 2)
    ev = RowEvaluator(ca.Function("off", [x], [ca.sin(x[0]) + x[1]]), jit=False)
    assert ev.backend == "vm"
    assert _native.compile_rows(ca.Function("off2", [x], [x[0]]), 2) is None
    z = np.array([[0.5, 1.0], [1.0, 2.0]])
    np.testing.assert_allclose(ev(z)[:, 0], np.sin(z[:, 0]) + z[:, 1])


@needs_simd
@pytest.mark.parametrize("build", BUILDS)
@pytest.mark.parametrize("name", ["planar3dof", "scara"])
def test_check_graph_matches_casadi_on_real_pieces(name, build, monkeypatch):
    """The whole per-piece check graph and the screen, each build of the translated kernels
    against casadi's virtual machine, on the rows of real deformations (reachable, mostly
    passing) and on perturbed ones (failing, NaN)."""
    from test_feasibility import deform, portable_checker, robot_and_constants

    robot, constants = robot_and_constants(name)
    if build == "portable":
        checker = portable_checker(monkeypatch, robot, constants)
    else:
        checker = F.FeasibilityChecker(robot, constants, robot.gains.kp, robot.gains.kv, F.DisturbanceBound.from_robot(robot))
    assert {ev.backend for ev in checker._fused} == {{"avx2": "simd", "portable": "portable"}[build]}
    rng = np.random.default_rng(3)
    n = robot.dof
    rows = []
    for _ in range(3):
        deformed = deform(name, rng.uniform(-0.04, 0.04, n), rng.uniform(-0.1, 0.1, n))
        z = np.concatenate([deformed.ctrl.reshape(-1, 4 * n), np.diff(deformed.t_grid)[:, None]], axis=1)
        rows += [z, z * rng.uniform(0.8, 1.25, z.shape)]
    z = np.concatenate(rows)
    for compiled, graph in zip(checker._fused, (bound._fused_function, bound._screen_function)):
        a, b = compiled(z), RowEvaluator(graph(robot), jit=False).with_fixed(compiled.fixed)(z)
        assert np.isfinite(b).all(axis=1).mean() > 0.3 and (b[:, 0] == 0).any() and (b[:, 0] > 0).any()
        assert np.array_equal(np.isnan(a), np.isnan(b))
        ok = ~np.isnan(b)
        np.testing.assert_allclose(a[ok], b[ok], rtol=1e-9, atol=1e-9)


@needs_simd
def test_whole_first_pass_without_the_extension_uses_ctypes(monkeypatch):
    """check_all (bound with RowKernel.bind_check) through ctypes gives what the CPython caller gives; the caller refuses too
    short a buffer, and check_all refuses input that is not finite or a grid that does not
    increase before it evaluates anything."""
    from test_feasibility import deform, robot_and_constants

    robot, constants = robot_and_constants("scara")
    checker = F.FeasibilityChecker(robot, constants, robot.gains.kp, robot.gains.kv, F.DisturbanceBound.from_robot(robot))
    per_piece, screen = checker._fused
    deformed = deform("scara", np.array([0.05, -0.05]), np.array([0.6, -0.6]), 2)  # passes, 9 intervals flagged
    ctrl, t = np.ascontiguousarray(deformed.ctrl), np.ascontiguousarray(deformed.t_grid)
    kernel = per_piece.kernel()
    args = (screen.kernel().rows_at, screen._fixed_at, 1, 2, 64,
            checker._refine_plan(2), per_piece._fixed_at, robot.dof, 1, checker._torque_curve, checker._joint_limits)
    runs = []
    for caller in (True, False):
        if not caller:
            monkeypatch.setattr(_native, "_EXTENSION", False)
        check = _native.RowKernel(kernel.path, kernel.n_vars, kernel.n_out).bind_check(*args)
        out, info = np.full((ctrl.shape[0], kernel.n_out), -1.0), np.full(2, -1.0)
        runs.append((check(ctrl.shape[0], ctrl, t, out, info), out, info))
    assert runs[0][0] == runs[1][0] == 0  # this motion passes: info is written
    np.testing.assert_array_equal(runs[0][1], runs[1][1])
    np.testing.assert_array_equal(runs[0][2], runs[1][2])
    assert 0 < runs[0][2][0] < 1 and runs[0][2][1] in (0.0, 1.0)
    monkeypatch.setattr(_native, "_EXTENSION", None)
    check = _native.RowKernel(kernel.path, kernel.n_vars, kernel.n_out).bind_check(*args)
    assert check(ctrl.shape[0], ctrl, t[:-1].copy(), np.empty((ctrl.shape[0], kernel.n_out)), np.empty(2)) == 2
    # its own input checks: not finite (1) before a grid that does not increase (2), nothing evaluated
    bad = ctrl.copy()
    bad[3, 1, 0] = np.nan
    out = np.full((ctrl.shape[0], kernel.n_out), -7.0)
    assert check(ctrl.shape[0], bad, t, out, np.empty(2)) == 1 and (out == -7.0).all()
    assert check(ctrl.shape[0], ctrl, t[::-1].copy(), out, np.empty(2)) == 2
    inf_t = t.copy()
    inf_t[5] = np.inf
    assert check(ctrl.shape[0], ctrl, inf_t, out, np.empty(2)) == 1 and (out == -7.0).all()


def test_refine_plan_is_laid_out_as_check_c_reads_it():
    """The checker's refinement plan holds, at the offsets generated for check.c (PLAN_*, from
    REFINE_PARTS), the de Casteljau matrices for m0 and for every part count a round may cut
    into, then each column's joint: the terms of joint j (fused_layout) are j's, the rest -1."""
    from test_feasibility import robot_and_constants

    from deformopt.bernstein import restriction_matrices
    from deformopt.feasibility.bound import fused_layout

    robot, constants = robot_and_constants("scara")
    checker = F.FeasibilityChecker(robot, constants, robot.gains.kp, robot.gains.kv, F.DisturbanceBound.from_robot(robot))
    n, m0 = robot.dof, 8
    plan = checker._refine_plan(m0)
    text = _native._plan_defines()
    at = {k: 16 * m0 + int(c) for k, c in re.findall(r"#define (PLAN_\w+)\(m0\) \(16 \* \(m0\) \+ (\d+)\)\n", text)}
    assert set(at) == {f"PLAN_S{p}" for p in _native.REFINE_PARTS} | {"PLAN_TJ"}

    def cut(parts):
        edges = np.arange(parts + 1) / parts
        return restriction_matrices(3, edges[:-1], edges[1:]).reshape(-1, 4).ravel()

    np.testing.assert_array_equal(plan[: 16 * m0], cut(m0))
    for parts in _native.REFINE_PARTS:
        np.testing.assert_array_equal(plan[at[f"PLAN_S{parts}"] : at[f"PLAN_S{parts}"] + 16 * parts], cut(parts))
    lay = fused_layout(n)
    tj = plan[at["PLAN_TJ"] :]
    assert tj.size == lay["size"] == checker._fused[0].n_out
    expected = np.full(lay["size"], -1.0)
    expected[lay["terms"]] = np.tile(np.arange(n), 5)
    np.testing.assert_array_equal(tj, expected)


def test_without_translated_kernels_the_check_is_the_step_by_step_route(monkeypatch):
    """Without a C compiler (casadi's VM) there is no compiled first pass: every check with
    control points is the step-by-step route (``prepared`` set), the same report as that route
    of a checker on the kernels, and an accepted motion is accepted by the first pass too on
    these requests (the first pass bounds every piece by its own kinematic bounds)."""
    from test_feasibility import deform, robot_and_constants

    from deformopt.feasibility import cache

    robot, constants = robot_and_constants("scara")
    dist = F.DisturbanceBound.from_robot(robot)
    with monkeypatch.context() as m:
        m.setattr(_native, "_AVAILABLE", False)
        m.setattr(cache, "_ENTRY_CACHE", {})
        m.setattr(cache, "_JIT", False)
        vm = F.FeasibilityChecker(robot, constants, robot.gains.kp, robot.gains.kv, dist)
    assert vm._kernel.backend == "vm" and vm._first_pass() is None
    compiled = F.FeasibilityChecker(robot, constants, robot.gains.kp, robot.gains.kv, dist)
    verdicts = set()
    rng = np.random.default_rng(5)
    for vel in (0.0, 0.6, 1.2, 2.4):
        deformed = deform("scara", rng.uniform(-0.05, 0.05, 2), rng.uniform(-vel, vel, 2), 2)
        a = vm.check(deformed)
        assert a.prepared is not None  # the step-by-step route
        b = compiled.report(compiled.prepare_deformed(deformed, refine=True))
        assert (a.accepted, a.reason) == (b.accepted, b.reason)
        np.testing.assert_allclose(a.bound, b.bound, rtol=1e-9, atol=1e-12)
        if a.accepted:
            assert compiled.check(deformed).accepted
        verdicts.add(a.accepted)
    assert verdicts == {True, False}
