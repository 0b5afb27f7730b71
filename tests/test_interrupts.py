"""Interrupts: a Ctrl-C during an IPOPT solve is never a result, and a library build stops
cleanly on SIGINT/SIGTERM, in this process or in pool workers (issue 18)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time

import pytest

import deformopt
from deformopt import collocation as co
from deformopt import library as L

START, GOAL = [0.0, 0.30, 0.785], [-0.23, 0.56, 0.64]


@pytest.fixture(scope="module")
def slow_problem():
    """A cold minimum-time solve of a few hundred ms: long enough to be interrupted inside IPOPT."""
    return co.CollocationProblem(deformopt.load_robot("planar3dof"), 30, cost="time")


def _sigint_after(seconds: float) -> threading.Timer:
    timer = threading.Timer(seconds, lambda: os.kill(os.getpid(), signal.SIGINT))
    timer.start()
    return timer


def test_ctrl_c_inside_ipopt_raises_instead_of_returning_a_failed_result(slow_problem):
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    t0 = time.perf_counter()
    reference = slow_problem.solve(START, GOAL, duration=1.0)
    took = time.perf_counter() - t0
    assert reference.status is co.Status.CONVERGED and took > 0.05
    timer = _sigint_after(0.02)
    try:
        with pytest.raises(KeyboardInterrupt):
            slow_problem.solve(START, GOAL, duration=1.0)
    finally:
        timer.cancel()
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # restored
    again = slow_problem.solve(START, GOAL, duration=1.0)  # the problem is intact
    assert again.status is co.Status.CONVERGED and again.cost == pytest.approx(reference.cost, rel=1e-9)


def test_a_build_stop_request_lets_the_running_solve_finish(slow_problem):
    with L._stop_on_signals():
        timer = _sigint_after(0.02)
        res = slow_problem.solve(START, GOAL, duration=1.0)
        timer.join()
        assert L._stop_requested()
    assert res.status is co.Status.CONVERGED and res.message == "Solve_Succeeded"
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


def test_sigterm_stops_a_pool_build_after_the_running_solves(tmp_path):
    import tomli_w

    goals = [[x, 0.45, 0.785] for x in (0.05, 0.10, 0.15, 0.20, -0.05, -0.10)]
    spec = {"robot": "planar3dof", "N": 20, "chunk": 2, "group": [
        {"name": "t", "cost": "time", "duration": 1.0, "starts": [START], "goals": goals}]}
    (tmp_path / "spec.toml").write_text(tomli_w.dumps(spec))
    out = tmp_path / "lib"
    proc = subprocess.Popen([sys.executable, "-m", "deformopt", "build-library", "planar3dof", "--spec", str(tmp_path / "spec.toml"),
                             "--out", str(out), "--workers", "2", "--no-progress", "--no-constants"], stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.time() + 120
        while time.time() < deadline and proc.poll() is None:
            if (out / "entries").is_dir() and list((out / "entries").glob("*.npz")):
                break
            time.sleep(0.01)
        proc.send_signal(signal.SIGTERM)  # the parent only: it tells the workers
        _, err = proc.communicate(timeout=120)
    finally:
        proc.kill()
    assert proc.returncode == 130 and "Traceback" not in err, err
    man = json.loads((out / "manifest.json").read_text())
    assert man["complete"] is False and 1 <= len(man["entries"]) < 6
    assert all(r["message"] == "Solve_Succeeded" for r in man["entries"])
    assert not (out / L.LOCK_NAME).exists()
    # (resuming is tested in test_library.py)
