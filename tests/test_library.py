"""Trajectory libraries: build, resume, integrity, query, and the shipped libraries."""

from __future__ import annotations

import json
import os
import pathlib
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

import deformopt
from deformopt import collocation as co
from deformopt import library as L
from deformopt.errors import InputError, LibraryError

PI4 = float(np.pi / 4)
START = [0.0, 0.30, PI4]


def small_spec(n_goals: int = 4, chunk: int = 2, N: int = 10, extra_groups=()) -> dict:
    xs = [0.05, 0.10, 0.15, 0.20, 0.25, -0.05, -0.10, -0.15][:n_goals]
    return {
        "robot": "planar3dof",
        "N": N,
        "chunk": chunk,
        "constraints": {"torque_reserve": 0.1},
        "group": [
            {"name": "e", "cost": "energy", "duration": 1.0, "starts": [START], "goals": [[x, 0.45, PI4] for x in xs],
             "goal_vels": [[0.0, 0.0, 0.0]]},
            *extra_groups,
        ],
    }


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """A small library with one deliberately infeasible entry (far goal in 0.05 s)."""
    out = tmp_path_factory.mktemp("lib") / "small"
    bad = {"name": "bad", "cost": "energy", "duration": 0.05, "starts": [START], "goals": [[-0.25, 0.5, 1.5]]}
    spec = small_spec(extra_groups=[bad])
    spec["solver"] = {"max_iter": 150}
    rep = L.build(spec, out, progress=False)
    return out, rep


def test_build_load_index_and_query(built):
    out, rep = built
    assert rep.total == 5 and rep.built == 5 and rep.reused == 0 and rep.failed == 1
    lib = L.load(out)
    assert len(lib) == 5
    assert lib.robot_name == "planar3dof"
    assert lib.robot_fingerprint == deformopt.load_robot("planar3dof").fingerprint()
    entries = list(lib)
    assert all(isinstance(e, co.TrajectoryResult) for e in entries)
    assert sum(e.ok for e in entries) == 4
    bad = [i for i, e in enumerate(entries) if not e.ok][0]
    assert lib[bad].status in (co.Status.INFEASIBLE, co.Status.ITERATION_LIMIT, co.Status.SOLVER_ERROR)
    # Querying an entry's own boundary states finds it at distance 0; failed entries never come back.
    for i, e in enumerate(entries):
        hits = lib.nearest(e.start, e.goal, e.start_vel, e.goal_vel, k=10)
        assert bad not in [h[0] for h in hits]
        if e.ok:
            assert hits[0] == (i, 0.0)
        assert [h[1] for h in hits] == sorted(h[1] for h in hits)
    # The entries carry the offline bounds of their own interpolant.
    e = entries[0]
    b = co.hermite_interval_bounds(e.t, e.x, e.xd)
    np.testing.assert_allclose(e.xd_bound, b.xd_norm)
    np.testing.assert_allclose(e.xdd_bound_axis, b.xdd_axis)
    assert e.sample([0.5]).q.shape == (1, 3)
    # The region contains every converged entry's joints and poses.
    reg = lib.region
    for e in entries:
        if e.ok:
            assert np.all(e.q >= reg.q_min - 1e-9) and np.all(e.q <= reg.q_max + 1e-9)
            assert np.all(e.x >= reg.x_min - 1e-12) and np.all(e.x <= reg.x_max + 1e-12)
    with pytest.raises(InputError):
        lib.nearest(START, [0.1, 0.4], k=1)


def test_warm_started_entries_match_cold_solves(built):
    out, _ = built
    lib = L.load(out)
    prob = co.CollocationProblem(deformopt.load_robot("planar3dof"), 10, cost="energy", constraints=co.Constraints(torque_reserve=0.1))
    for e in list(lib)[:4]:
        cold = prob.solve(e.start, e.goal, e.start_vel, e.goal_vel, e.duration)
        assert cold.cost == pytest.approx(e.cost, rel=1e-6)
        np.testing.assert_allclose(cold.x, e.x, atol=1e-6)


def test_rebuild_reuses_everything_and_extras_roundtrip(built, tmp_path):
    out, _ = built
    rep = L.build(L.read_spec(json.loads((out / "manifest.json").read_text())["spec"]), out, progress=False)
    assert rep.built == 0 and rep.reused == 5
    lib = L.load(out)
    lib.write_extra("notes", {"m": [1.0, 2.0], "note": "test"})
    assert L.load(out).extras["notes"] == {"m": [1.0, 2.0], "note": "test"}
    with pytest.raises(InputError):
        lib.write_extra("../evil", {})
    with pytest.raises(InputError):
        lib.write_extra("x", {"a": object()})
    with pytest.raises(InputError, match="robot-constants"):  # the constants must be a constants record
        lib.write_extra("constants", {"m": [1.0, 2.0]})
    # Every extra is checksummed like the entries: an edit is refused.
    (out / "extras" / "notes.json").write_text(json.dumps({"m": [1.0, 2.5], "note": "test"}))
    with pytest.raises(LibraryError, match="notes.json fails its checksum"):
        L.load(out)
    L.stamp(out)  # vouch for it as it is now
    assert L.load(out).extras["notes"]["m"] == [1.0, 2.5]
    (out / "extras" / "notes.json").unlink()  # deleting an extra is how a refused one is replaced
    assert L.load(out).extras == {}
    assert L.stamp(out) == {} and L.load(out).manifest["extras"] == {}


def _copy(src: pathlib.Path, dst: pathlib.Path) -> pathlib.Path:
    import shutil

    shutil.copytree(src, dst)
    return dst


def test_corrupted_truncated_and_foreign_libraries_are_detected(built, tmp_path):
    out, _ = built
    # A changed number inside the packed file fails that entry's checksum.
    lib_dir = _copy(out, tmp_path / "flipped")
    pack = dict(np.load(lib_dir / "library.npz", allow_pickle=False))
    pack["x"] = pack["x"].copy()
    pack["x"][5] += 1e-3  # inside the first entry
    np.savez(lib_dir / "library.npz", **pack)
    first = json.loads((lib_dir / "manifest.json").read_text())["entries"][0]["key"]
    with pytest.raises(LibraryError, match=first):
        L.load(lib_dir)
    # A truncated packed file.
    lib_dir = _copy(out, tmp_path / "truncated")
    data = (lib_dir / "library.npz").read_bytes()
    (lib_dir / "library.npz").write_bytes(data[: len(data) // 2])
    with pytest.raises(LibraryError, match="corrupt or truncated"):
        L.load(lib_dir)
    # An entry file that disappeared (unpacked library).
    lib_dir = _copy(out, tmp_path / "missing")
    man = json.loads((lib_dir / "manifest.json").read_text())
    man["packed"] = None
    (lib_dir / "manifest.json").write_text(json.dumps(man))
    victim = man["entries"][2]["key"]
    (lib_dir / "entries" / f"{victim}.npz").unlink()
    with pytest.raises(LibraryError, match=victim):
        L.load(lib_dir)
    # Another robot description.
    heavier = deformopt.load_robot("planar3dof").with_effect("payload", mass=0.5)
    with pytest.raises(LibraryError, match="another description"):
        L.load(out, robot=heavier)
    with pytest.raises(LibraryError, match="missing"):
        L.load(tmp_path / "nowhere")


def test_kill_and_resume_loses_nothing(tmp_path):
    out = tmp_path / "killed"
    spec = small_spec(n_goals=8, chunk=1, N=10)
    spec_path = tmp_path / "spec.json"
    spec_path.write_text(json.dumps(spec))
    script = textwrap.dedent(f"""
        import json, time
        from deformopt import collocation, library
        _solve = collocation.CollocationProblem.solve
        def slow(self, *a, **k):  # slow enough to be killed mid-build
            time.sleep(0.4)
            return _solve(self, *a, **k)
        collocation.CollocationProblem.solve = slow
        library.build(json.load(open({str(spec_path)!r})), {str(out)!r}, progress=False)
    """)
    proc = subprocess.Popen([sys.executable, "-c", script], start_new_session=True)
    try:
        deadline = time.time() + 60
        while time.time() < deadline:
            files = list((out / "entries").glob("*.npz")) if (out / "entries").is_dir() else []
            if len(files) >= 3:
                break
            time.sleep(0.05)
        os.killpg(proc.pid, signal.SIGKILL)
    finally:
        proc.wait(timeout=30)
    assert not (out / "library.npz").exists()  # killed before the end
    before = {p.name: p.read_bytes() for p in (out / "entries").glob("*.npz")}
    assert 3 <= len(before) < 8
    rep = L.build(spec, out, progress=False)
    assert rep.reused >= len(before) and rep.reused + rep.built == 8
    lib = L.load(out)
    assert len(lib) == 8 and all(e.ok for e in lib)
    for name, data in before.items():  # nothing written before the kill was lost or rewritten
        assert (out / "entries" / name).read_bytes() == data
    assert not list((out / "entries").glob(".*.tmp"))


def test_process_pool_and_dask_builds_agree(tmp_path):
    from dask.distributed import LocalCluster

    spec = small_spec(n_goals=2, chunk=1, N=8)
    pool = L.build(spec, tmp_path / "pool", workers=2, progress=False)
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False, protocol="tcp", host="127.0.0.1",
                      dashboard_address=None) as cluster:
        assert cluster.scheduler_address.startswith("tcp://127.0.0.1")
        dask = L.build(spec, tmp_path / "dask", executor="dask", scheduler=cluster.scheduler_address, progress=False)
    assert pool.built == dask.built == 2
    a, b = L.load(tmp_path / "pool"), L.load(tmp_path / "dask")
    for ea, eb in zip(a, b):
        assert ea.cost == pytest.approx(eb.cost, rel=1e-8)
    with pytest.raises(InputError, match="scheduler"):
        L.build(spec, tmp_path / "x", executor="dask")


def test_spec_errors_are_clear(tmp_path):
    with pytest.raises(InputError, match="missing 'group'"):
        L.read_spec({"robot": "planar3dof", "N": 10})
    bad = tmp_path / "bad.toml"
    bad.write_text("robot = ")
    with pytest.raises(InputError, match="TOML"):
        L.read_spec(bad)
    spec = small_spec(n_goals=1)
    spec["group"][0]["goals"].append([2.0, 2.0, 0.0])  # outside the workspace: skipped, with the reason
    s = L.read_spec(spec)
    assert len(s.tasks) == 1 and len(s.skipped) == 1 and "outside the workspace" in s.skipped[0][1]


# ---- the shipped libraries ---------------------------------------------------------------------
@pytest.mark.parametrize("name", ["planar3dof", "scara"])
def test_shipped_libraries_load_and_match_current_robots(name):
    robot = deformopt.load_robot(name)
    lib = L.load(name)  # checks the fingerprint and every checksum
    assert lib.robot_fingerprint == robot.fingerprint()
    assert lib.manifest["deformopt_version"] == deformopt.__version__
    assert 50 <= len(lib) <= 400
    assert lib.converged.mean() > 0.95
    spec = L.read_spec(lib.path.parent / f"{name}.spec.toml")
    assert sorted(t.key for t in spec.tasks) == sorted(lib.keys)  # the committed spec built it
    rng = np.random.default_rng(0)
    for i in rng.choice(len(lib), 5, replace=False):
        e = lib[int(i)]
        lo, hi = robot.torque_limits(e.qd)
        tol = 1e-5 * robot.limits.torque.magnitude
        assert np.all(e.tau <= (1 - e.torque_reserve) * hi + tol) and np.all(e.tau >= (1 - e.torque_reserve) * lo - tol)
        np.testing.assert_allclose(e.x[0], e.start, atol=1e-7)
        np.testing.assert_allclose(e.xd[-1], e.goal_vel, atol=1e-7)
        np.testing.assert_allclose(e.xd_bound, co.hermite_interval_bounds(e.t, e.x, e.xd).xd_norm)


def test_shipped_planar_library_holds_the_paper_example():
    lib = L.load("planar3dof")
    hits = lib.nearest(START, [0.18, 0.46, PI4], goal_vel=[-0.4, 0.4, 0.08], k=3)
    assert hits[0][1] == pytest.approx(0.0, abs=1e-12)
    costs = {lib[i].cost_name for i, d in hits if d < 1e-12}
    assert "energy" in costs
    # Entries near the paper's deformed goal exist (its velocity exceeds qd2's limit: 0.8 x it is stored).
    hits = lib.nearest(START, [-0.23, 0.56, 0.64], goal_vel=[-0.53, 0.66, 0.03], k=1)
    e = lib[hits[0][0]]
    np.testing.assert_allclose(e.goal, [-0.23, 0.56, 0.64])


@pytest.mark.parametrize("compiled", [True, False])
def test_nearest_matches_the_documented_scaled_distance(compiled, monkeypatch):
    from deformopt import _native

    if compiled and _native.helpers() is None:
        pytest.skip("no compiled helpers on this machine")
    if not compiled:
        monkeypatch.setattr(_native, "helpers", lambda: None)
    lib = L.load("scara")
    Ls, V = lib.distance_scales
    rng = np.random.default_rng(5)
    start, goal = np.array([0.8, 0.3]), rng.uniform([-0.5, 0.3], [0.9, 0.9])
    gv = rng.normal(0, 0.2, 2)
    brute = []
    for i, e in enumerate(lib):
        if e.ok:
            d2 = np.sum(((e.start - start) / Ls) ** 2) + np.sum(((e.goal - goal) / Ls) ** 2)
            d2 += np.sum((e.start_vel / V) ** 2) + np.sum(((e.goal_vel - gv) / V) ** 2)
            brute.append((float(np.sqrt(d2)), i))
    brute.sort()
    hits = lib.nearest(start, goal, None, gv, k=6)
    assert [h[0] for h in hits] == [i for _, i in brute[:6]]
    np.testing.assert_allclose([h[1] for h in hits], [d for d, _ in brute[:6]], rtol=1e-12)


@pytest.mark.parametrize("compiled", [True, False])
def test_nearest_orders_ties_by_entry_index(compiled, monkeypatch):
    """The shipped planar library holds the paper's example twice (distance 0 from it): the
    query returns the lower index first, on either route."""
    from deformopt import _native

    if compiled and _native.helpers() is None:
        pytest.skip("no compiled helpers on this machine")
    if not compiled:
        monkeypatch.setattr(_native, "helpers", lambda: None)
    lib = L.load("planar3dof")
    hits = lib.nearest(np.array([0.0, 0.30, np.pi / 4]), np.array([-0.23, 0.56, 0.64]), k=4)
    zero = [i for i, d in hits if d == 0.0]
    assert len(zero) >= 2 and zero == sorted(zero) and [i for i, _ in hits[: len(zero)]] == zero
    assert all(a[1] <= b[1] for a, b in zip(hits, hits[1:]))


# ---- tampering, interrupts, locks (issue 18) ---------------------------------------------------
def _shipped_copy(name: str, dst: pathlib.Path) -> pathlib.Path:
    import shutil

    src = L.load(name).path
    dst.mkdir()
    for f in ("manifest.json", "library.npz"):
        shutil.copy(src / f, dst / f)
    shutil.copytree(src / "extras", dst / "extras")
    return dst


def _edit_constants(folder: pathlib.Path, edit) -> None:
    path = folder / "extras" / "constants.json"
    data = json.loads(path.read_text())
    edit(data)
    path.write_text(json.dumps(data))


def _scaled_table(factor: float):
    import base64

    def edit(data):
        table = np.frombuffer(base64.b64decode(data["table_float32_b64"]), dtype=np.float32) * np.float32(factor)
        data["table_float32_b64"] = base64.b64encode(table.astype(np.float32).tobytes()).decode()
    return edit


def _flip_base64(data):
    s = data["table_float32_b64"]
    i = len(s) // 3
    data["table_float32_b64"] = s[:i] + ("A" if s[i] != "A" else "B") + s[i + 1:]


@pytest.mark.parametrize("name, edit", [
    ("scaled", _scaled_table(0.3)),
    ("zero_lipschitz", lambda d: d.update(lipschitz=np.zeros_like(np.array(d["lipschitz"])).tolist())),
    ("flipped_base64", _flip_base64),
    ("nan_minv", lambda d: d.update(minv=float("nan"))),
])
def test_tampered_constants_fail_their_checksum(tmp_path, name, edit):
    lib_dir = _shipped_copy("planar3dof", tmp_path / name)
    L.load(lib_dir)  # the untouched copy loads
    _edit_constants(lib_dir, edit)
    with pytest.raises(LibraryError, match="constants.json fails its checksum"):
        L.load(lib_dir)
    with pytest.raises(LibraryError, match="constants.json fails its checksum"):
        deformopt.Retargeter(lib_dir)


@pytest.mark.parametrize("field, edit", [
    ("minv", lambda d: d.update(minv=float("nan"))),
    ("minv", lambda d: d.update(minv=-1.0)),
    ("viscous", lambda d: d.update(viscous=[0.05, -0.01, 0.02])),
    ("lipschitz", lambda d: d.update(lipschitz=(-np.array(d["lipschitz"])).tolist())),
    ("gain", lambda d: d.update(gain=[1.0, float("inf"), 1.0])),
    ("table", _scaled_table(-1.0)),
    ("task_box", lambda d: d.update(task_box=[[1.0, 0.0], [0.0, 1.0], [0.0, 1.0]])),
])
def test_invalid_constants_are_refused_naming_the_field_even_when_stamped(tmp_path, field, edit):
    lib_dir = _shipped_copy("planar3dof", tmp_path / "lib")
    _edit_constants(lib_dir, edit)
    with pytest.raises(LibraryError, match=f"'{field}'"):
        L.stamp(lib_dir)  # stamping refuses to vouch for them
    man = json.loads((lib_dir / "manifest.json").read_text())
    raw = (lib_dir / "extras" / "constants.json").read_bytes()
    import hashlib

    man["extras"]["constants"] = hashlib.sha256(raw).hexdigest()  # a checksum that matches the bad file
    (lib_dir / "manifest.json").write_text(json.dumps(man))
    with pytest.raises(LibraryError, match=f"'{field}'"):
        L.load(lib_dir)


def test_unstamped_constants_are_refused_until_stamped(tmp_path):
    lib_dir = _shipped_copy("scara", tmp_path / "old")
    man = json.loads((lib_dir / "manifest.json").read_text())
    del man["extras"]  # a manifest written before extras were checksummed
    (lib_dir / "manifest.json").write_text(json.dumps(man))
    with pytest.raises(LibraryError, match="no checksum.*library-stamp"):
        L.load(lib_dir)
    stamps = L.stamp(lib_dir)
    assert stamps == L.load("scara").manifest["extras"]
    assert L.load(lib_dir).extras["constants"] == L.load("scara").extras["constants"]
    # Constants of another robot description are refused even with a matching checksum.
    _edit_constants(lib_dir, lambda d: d.update(fingerprint="0" * 64))
    with pytest.raises(LibraryError, match="another robot description"):
        L.stamp(lib_dir)
    with pytest.raises(LibraryError, match="fails its checksum") as err:
        L.load(lib_dir)
    # The way out the message gives: delete the file, recompute (which stamps).
    assert "delete" in str(err.value) and "deformopt constants ROBOT --library" in str(err.value)
    (lib_dir / "extras" / "constants.json").unlink()
    from deformopt.cli import main

    assert main(["constants", "scara", "--library", str(lib_dir)]) == 0
    lib = L.load(lib_dir)
    assert lib.extras["constants"]["fingerprint"] == lib.robot_fingerprint


def test_lock_names_its_holder_and_a_second_build_waits(tmp_path):
    import socket
    import threading

    out = tmp_path / "locked"
    spec = small_spec(n_goals=1, N=8)
    with L._folder_lock(out, purpose="build-library"):
        t0 = time.perf_counter()
        with pytest.raises(LibraryError, match=rf"pid {os.getpid()} on host {socket.gethostname()}, build-library since"):
            L.build(spec, out, progress=False, wait=0.3)
        assert time.perf_counter() - t0 >= 0.3  # it waited before giving up
        with pytest.raises(LibraryError, match="locked"):
            L.stamp(out)
    assert not (out / L.LOCK_NAME).exists()  # released and removed
    held = threading.Event()

    def hold():
        with L._folder_lock(out):
            held.set()
            time.sleep(0.5)

    th = threading.Thread(target=hold)
    th.start()
    held.wait(5)
    t0 = time.perf_counter()
    rep = L.build(spec, out, progress=False, wait=30)  # waits for the holder, then builds
    th.join()
    assert time.perf_counter() - t0 >= 0.3 and rep.status is L.BuildStatus.COMPLETE and rep.built == 1


def test_resume_keeps_temporary_files_of_live_processes(tmp_path):
    out = tmp_path / "tmpfiles"
    spec = small_spec(n_goals=1, N=8)
    L.build(spec, out, progress=False)
    other = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True).stdout.strip()
        live_tmp = out / "entries" / f".e-x.npz.{other.pid}.abcd1234.tmp"
        dead_tmp = out / "entries" / f".e-y.npz.{dead}.abcd1234.tmp"
        live_tmp.write_bytes(b"in progress")
        dead_tmp.write_bytes(b"left over")
        rep = L.build(spec, out, progress=False)
        assert rep.reused == 1
        assert live_tmp.exists() and not dead_tmp.exists()
    finally:
        other.kill()
        other.wait()


def test_sigint_mid_build_then_resume_equals_an_uninterrupted_build(tmp_path, caplog):
    """Ctrl-C in `deformopt build-library`: the running solve finishes, nothing interrupted is
    stored, the exit code is 130, the library is marked partial, and a resume completes it."""
    spec = small_spec(n_goals=6, chunk=1, N=14)
    spec["group"][0]["cost"] = "time"  # cold solves of tens of ms: the signal most likely lands inside IPOPT
    spec_path = tmp_path / "spec.json"
    spec_path.write_text(json.dumps(spec))
    toml = tmp_path / "spec.toml"
    import tomli_w

    toml.write_text(tomli_w.dumps(spec))
    out = tmp_path / "interrupted"
    proc = subprocess.Popen([sys.executable, "-m", "deformopt", "build-library", "planar3dof", "--spec", str(toml), "--out", str(out),
                             "--no-progress", "--no-constants"], stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.time() + 120
        while time.time() < deadline and proc.poll() is None:
            if (out / "entries").is_dir() and len(list((out / "entries").glob("*.npz"))) >= 2:
                break
            time.sleep(0.01)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=120)
    finally:
        proc.kill()
    assert proc.returncode == 130, err
    assert "Traceback" not in err and "interrupted" in err.splitlines()[-1]
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["complete"] is False and manifest["total"] == 6
    stored = manifest["entries"]
    assert 2 <= len(stored) < 6
    assert all(r["message"] not in ("NonIpopt_Exception_Thrown", "User_Requested_Stop") for r in stored), stored
    assert all(r["status"] == "converged" for r in stored)
    with caplog.at_level("WARNING", logger="deformopt.library"):
        partial = L.load(out)
    assert not partial.complete and "partial" in caplog.text and len(partial) == len(stored)
    # retarget on it warns too (constants of the same robot, from the shipped library, spare computing them)
    partial.write_extra("constants", L.load("planar3dof").extras["constants"])
    caplog.clear()
    with caplog.at_level("WARNING"):
        rt = deformopt.Retargeter(out)
    assert len(rt.library) == len(stored) and "is partial" in caplog.text
    rep = L.build(spec, out, progress=False)
    assert rep.status is L.BuildStatus.COMPLETE and rep.reused == len(stored) and rep.built == 6 - len(stored)
    assert L.load(out).extras["constants"] == L.load("planar3dof").extras["constants"]  # kept, still stamped
    whole = L.build(spec, tmp_path / "whole", progress=False)
    assert whole.built == 6
    a, b = L.load(out), L.load(tmp_path / "whole")
    assert a.complete and a.keys == b.keys
    for ea, eb in zip(a, b):
        assert ea.status == eb.status and ea.message == eb.message
        for f in ("t", "x", "q", "qd", "tau", "xd_bound", "q_range"):
            np.testing.assert_array_equal(getattr(ea, f), getattr(eb, f))


def test_builds_in_one_process_use_their_own_constraint_values(tmp_path):
    """Two builds that differ only in the torque reserve (a parameter, not the NLP's structure)
    each solve with their own: a per-process problem cache must not hand one the other's."""
    robot = deformopt.load_robot("planar3dof")
    for reserve in (0.0, 0.3):
        spec = small_spec(n_goals=2, N=8)
        spec["constraints"] = {"torque_reserve": reserve}
        L.build(spec, tmp_path / f"r{reserve}", progress=False)
        for e in L.load(tmp_path / f"r{reserve}"):
            assert e.ok and e.torque_reserve == reserve
            lo, hi = robot.torque_limits(e.qd)
            tol = 1e-6 * robot.limits.torque.magnitude
            assert np.all(e.tau <= (1 - reserve) * hi + tol) and np.all(e.tau >= (1 - reserve) * lo - tol)


def test_resume_solves_again_entries_an_old_interrupt_cut_short(tmp_path, caplog):
    """deformopt < 0.2 stored a Ctrl-C'd solve as solver_error / NonIpopt_Exception_Thrown and
    reused it on resume, losing its coverage for good: a resume now solves it again."""
    out = tmp_path / "poisoned"
    spec = small_spec(n_goals=2, N=8)
    L.build(spec, out, progress=False)
    man = json.loads((out / "manifest.json").read_text())
    man["entries"][1].update(status="solver_error", message="NonIpopt_Exception_Thrown")
    (out / "manifest.json").write_text(json.dumps(man))
    (out / "entries" / f"{man['entries'][1]['key']}.npz").unlink()  # only the packed copy (and its poisoned record) remain
    with caplog.at_level("WARNING", logger="deformopt.library"):
        rep = L.build(spec, out, progress=False)
    assert rep.reused == 1 and rep.built == 1 and "cut short by an interrupt" in caplog.text
    assert all(e.ok for e in L.load(out))
