"""Threads sharing one Retargeter (and the cached one behind deformopt.retarget) get exactly the
single-threaded results: the online path keeps no per-call state on shared objects.

Without a deadline a call's result depends on its request only, so threads must reproduce the
single-threaded results exactly.  With a deadline how far the fallback chain gets depends on the
machine's load (by design); there every accept must still be one the check accepts on its own."""

from __future__ import annotations

import math
import sys
import threading

import numpy as np
import pytest

import deformopt
from deformopt.errors import DeformoptError
from deformopt.retarget import Retargeter, RetargetSettings

THREADS = 2


def _requests(rt, rng, n, every=3):
    """``n`` requests near the library's entries (start and goal moved by up to 3 % of the task
    box; every ``every``-th with a goal velocity): most are accepted directly, the rest exercise
    re-tuning, more pieces, other entries and rejects."""
    lib = rt.library
    box = np.asarray(rt.constants.task_box, float)
    span = box[:, 1] - box[:, 0]
    ok = np.flatnonzero(lib.converged)
    out = []
    while len(out) < n:
        e = lib[int(rng.choice(ok))]
        start = e.x[0] + rng.uniform(-0.03, 0.03, span.size) * span
        goal = e.x[-1] + rng.uniform(-0.03, 0.03, span.size) * span
        vel = rng.uniform(-0.3, 0.3, span.size) * span if len(out) % every == 0 else None
        try:
            rt.robot.inverse_kinematics(np.stack([start, goal]))
        except DeformoptError:  # moved out of the workspace or the joint limits
            continue
        out.append((start, goal, vel))
    return out


def _summary(res):
    """Everything the caller acts on: verdict, entry, gains, every bound and the fallbacks."""
    rep = res.report
    return (
        res.accepted,
        res.reason,
        res.entry,
        res.gains.kp.tobytes(),
        res.gains.kv.tobytes(),
        None if rep is None else np.asarray(rep.bound).tobytes(),
        None if rep is None else np.asarray(rep.limit).tobytes(),
        tuple((f.kind, f.entry, f.accepted, f.worst_ratio) for f in res.fallbacks),
    )


def _run_threads(call, requests, seed):
    """Every thread runs every request (each in its own order); returns {thread: {request: summary}}."""
    results = [dict() for _ in range(THREADS)]
    errors = []
    barrier = threading.Barrier(THREADS)

    def work(t):
        order = np.random.default_rng(seed + t).permutation(len(requests))
        barrier.wait()
        try:
            for i in order:
                start, goal, vel = requests[i]
                results[t][int(i)] = _summary(call(start, goal, None, vel))
        except Exception as exc:  # reported below, with the thread
            errors.append((t, exc))

    old = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)  # switch threads as often as the interpreter allows
    try:
        threads = [threading.Thread(target=work, args=(t,)) for t in range(THREADS)]
        for th in threads:
            th.start()
        for th in threads:
            th.join()
    finally:
        sys.setswitchinterval(old)
    assert not errors, errors
    return results


def _assert_same(reference, results):
    for t, got in enumerate(results):
        bad = [i for i, s in reference.items() if got[i] != s]
        assert not bad, f"thread {t}: {len(bad)} of {len(reference)} results differ from the single-threaded ones, e.g. request {bad[0]}"


@pytest.mark.parametrize("name", ["planar3dof", "scara"])
def test_a_shared_retargeter_gives_the_single_threaded_results(name, rng):
    # two entries: cheaper rejects, every step still taken; no deadline: results are the request's alone
    rt = Retargeter(name, settings=RetargetSettings(entries=2, deadline=None))
    requests = _requests(rt, rng, 200)
    reference = {i: _summary(rt(s, g, None, v)) for i, (s, g, v) in enumerate(requests)}
    kinds = {f[0] for s in reference.values() for f in s[-1]}
    assert len(kinds) >= 3 and any(not s[0] for s in reference.values()), "the requests must exercise the fallbacks and rejects"
    _assert_same(reference, _run_threads(rt, requests, 7))


def test_the_module_level_retargeter_is_safe_to_share(rng):
    rt = Retargeter("scara", settings=RetargetSettings(deadline=None))
    requests = _requests(rt, rng, 100, every=8)
    reference = {i: _summary(rt(s, g, None, v)) for i, (s, g, v) in enumerate(requests)}
    _assert_same(reference, _run_threads(lambda s, g, sv, gv: deformopt.retarget("scara", s, g, sv, gv, deadline=math.inf), requests, 11))


@pytest.mark.parametrize("name", ["planar3dof", "scara"])
def test_threads_under_a_deadline_accept_only_what_the_check_accepts(name, rng):
    """With the default deadline threads may get further or less far than one thread, but an
    accepted motion re-checked alone at its gains passes, and the shared cost records survive
    concurrent use."""
    rt = Retargeter(name, settings=RetargetSettings(entries=2))
    requests = _requests(rt, rng, 120)
    accepted = []
    lock = threading.Lock()

    def call(s, g, sv, gv):
        res = rt(s, g, sv, gv)
        if res.accepted:
            with lock:
                accepted.append(res)
        return res

    _run_threads(call, requests, 5)
    assert accepted
    # The finest check: it passes wherever a coarser refinement limit passes (finer pieces only
    # tighten the bound), so it judges every step's accepts alike.
    finest = rt.refined_checker or rt.checker
    for res in accepted:
        checker = finest.with_gains(res.gains.kp, res.gains.kv)
        assert checker.check(res.trajectory).accepted, res.reason


def _child(rt, requests, conn):
    conn.send([_summary(rt(s, g, None, v)) for s, g, v in requests])
    conn.close()


@pytest.mark.skipif(not hasattr(__import__("os"), "fork"), reason="no fork on this platform")
def test_a_forked_child_gets_the_parents_results(rng):
    """A process forked after the parent ran every step (the multi-threaded refinement rounds
    included) gets the same results, and does not hang in OpenMP's dead thread pool."""
    import multiprocessing as mp

    # (Without the minimum-time bases the duration search fails where the finer pieces run.)
    rt = Retargeter("planar3dof", settings=RetargetSettings(entries=2, deadline=None, time_entries=0))
    requests = _requests(rt, rng, 40)
    reference = [_summary(rt(s, g, None, v)) for s, g, v in requests]
    assert any(f[0].name == "SEGMENTS" for s in reference for f in s[-1]), "the parent must have refined on many pieces"
    ctx = mp.get_context("fork")
    here, there = ctx.Pipe(duplex=False)
    child = ctx.Process(target=_child, args=(rt, requests, there))
    child.start()
    got = here.recv() if here.poll(60) else None
    child.join(10)
    if child.is_alive():
        child.kill()
    assert got is not None, "the forked child hung (or died) instead of checking"
    assert got == reference
