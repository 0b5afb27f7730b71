"""Trajectory libraries: many optimal trajectories of one robot, built offline, queried online.

A library is a folder::

    DIR/manifest.json       format, robot name and fingerprint, deformopt version, the build
                            spec, the region covered, and one record per entry (key, status,
                            scalars, SHA-256 checksum of its arrays)
    DIR/library.npz         all entries packed field by field (written when a build finishes)
    DIR/entries/KEY.npz     one file per entry (written during a build; may be deleted after
                            packing, e.g. for the shipped libraries)
    DIR/extras/NAME.json    JSON data other stages store beside the library (robot constants)
    DIR/.build.lock         held by the process building into (or stamping) the folder

Everything is ``.npz`` (read with ``allow_pickle=False``) and JSON: no pickle.  Each write goes
to a temporary file in the same folder and is renamed into place (``os.replace``), so a build
killed at any moment leaves only complete files behind; the manifest is rewritten after every
batch of entries, and a restarted build skips the entries it finds (resumable).  SIGINT and
SIGTERM stop a build after the running solves and mark the manifest partial (see :func:`build`).

Loading checks the robot fingerprint, every entry's checksum and status, and the SHA-256 of every
``extras/*.json`` recorded in the manifest's ``extras`` table (:meth:`Library.write_extra` and
:func:`stamp` record them); the robot constants must also be finite, non-negative and of the
library's robot, because the torque proof rests on them.  A failure raises
:class:`~deformopt.errors.LibraryError` naming the entry or file and what to do.  An extra
without a checksum (a library written before they existed) is refused too, with the command that
stamps it.  A partial library loads, with a logged warning (:attr:`Library.complete`).

Each entry is a :class:`~deformopt.collocation.TrajectoryResult` including the per-interval
bounds of method.md §4 (``xd_bound``, ``xdd_bound`` and their per-axis versions), and the
IPOPT primal/dual solution so that an entry can warm-start a re-optimisation.

**Query distance.**  :meth:`Library.nearest` ranks converged entries by

    d^2 = sum_i [((s_i - s'_i)^2 + (g_i - g'_i)^2) / L_i^2
                 + ((v0_i - v0'_i)^2 + (v1_i - v1'_i)^2) / V_i^2]

over task axes ``i``, with ``s, g`` the start and goal poses and ``v0, v1`` the boundary
velocities; ``L_i`` is the extent of the library's task box along axis ``i`` (so positions and
orientations weigh alike) and ``V_i = L_i / T_med`` with ``T_med`` the median entry duration
(a velocity that crosses the box in one typical motion).  Both are in
:attr:`Library.distance_scales`.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import dataclasses
import enum
import functools
import hashlib
import json
import logging
import math
import os
import pathlib
import re
import signal
import socket
import sys
import tempfile
import threading
import time
from dataclasses import dataclass

import numpy as np

from . import _native
from .collocation import Constraints, Cost, SolverSettings, SolverState, Status, TrajectoryResult, joint_map
from .errors import InputError, LibraryError

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

__all__ = [
    "Library",
    "LibraryRegion",
    "BuildSpec",
    "Task",
    "BuildReport",
    "BuildStatus",
    "stamp",
    "LOCK_NAME",
    "load",
    "build",
    "read_spec",
    "entry_checksum",
    "FORMAT",
    "FORMAT_VERSION",
]

log = logging.getLogger(__name__)

FORMAT = "deformopt-trajectory-library"
FORMAT_VERSION = 1

# Arrays of one entry, in checksum order; "node" fields have n rows, "interval" fields n-1 rows.
_NODE = ("t", "x", "xd", "xdd", "q", "qd", "qdd", "tau")
_INTERVAL = ("xdd_centre", "xd_bound", "xdd_bound", "xd_bound_axis", "xdd_bound_axis", "q_range")
_BOUNDARY = ("start", "goal", "start_vel", "goal_vel")
_SOLVER = ("sol_x", "sol_lam_x", "sol_lam_g")
_FIELDS = _NODE + _INTERVAL + _BOUNDARY + _SOLVER
_META = ("key", "status", "duration", "cost", "cost_name", "iterations", "solve_time", "message", "torque_reserve", "robot_name", "nlp_key")


# --------------------------------------------------------------------------------------------
# files
# --------------------------------------------------------------------------------------------
def _atomic_write(path: pathlib.Path, write) -> None:
    """Write through ``write(fileobj)`` to a temp file beside ``path``, fsync, rename into place.

    The temp file's name carries this process's id (``.NAME.PID.XXXX.tmp``), so a cleanup can
    tell the leftovers of a dead process from another live process's write in progress.
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.{os.getpid()}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)  # mkstemp creates 0600; libraries are shared read-only data
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def _write_json(path: pathlib.Path, data) -> bytes:
    """Write ``data`` as JSON (atomic); returns the bytes written (what a checksum covers)."""
    raw = (json.dumps(data, indent=1, sort_keys=True) + "\n").encode()
    _atomic_write(path, lambda f: f.write(raw))
    return raw


_TMP_PID = re.compile(r"\.(\d+)\.[^.]*\.tmp$")


def _pid_alive(pid: int) -> bool:
    """Whether process ``pid`` exists on this host (``kill(pid, 0)``; a permission error means it does)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _remove_dead_temporaries(folder: pathlib.Path) -> None:
    """Delete the ``.*.tmp`` leftovers of killed writes in ``folder``, never a live process's.

    The writer's process id is in the name (:func:`_atomic_write`).  A name without one was
    written by an older deformopt; it is deleted, because the caller holds the folder's build
    lock (:func:`_folder_lock`), so no build is writing into the folder.
    """
    for p in folder.glob(".*.tmp"):
        m = _TMP_PID.search(p.name)
        pid = int(m.group(1)) if m else None
        if pid is not None and pid != os.getpid() and _pid_alive(pid):
            log.debug("keeping %s: process %d is writing it", p, pid)
            continue
        with contextlib.suppress(FileNotFoundError):
            p.unlink()


LOCK_NAME = ".build.lock"


def _lock_holder(path: pathlib.Path) -> str:
    """Who holds a folder lock, from the lock file's JSON (pid, host, since, purpose)."""
    try:
        info = json.loads(path.read_text(encoding="utf-8"))
        return f"pid {info['pid']} on host {info['host']}, {info['purpose']} since {info['since']}"
    except (OSError, ValueError, KeyError, TypeError):
        return "a process that has not yet written its name"


@contextlib.contextmanager
def _folder_lock(folder: pathlib.Path, *, wait: float = 0.0, purpose: str = "build"):
    """Hold the exclusive lock of a library folder (``DIR/.build.lock``) for the ``with`` block.

    An advisory ``flock`` on the lock file: the kernel releases it when its holder exits, even
    when killed, so a lock is never stale (a killed holder only leaves the file behind).  The
    file holds the holder's pid, host, start time and purpose for the message another process
    gets.  The holder deletes it on release; a waiter that then gets the lock of the deleted
    file sees that the path no longer names it and tries again.  On systems without ``fcntl``
    no lock is taken.

    Parameters
    ----------
    folder : pathlib.Path
        The library folder (created).
    wait : float, s
        How long to wait for another holder to finish before giving up.
    purpose : str
        What the holder does (shown to a process that waits).

    Raises
    ------
    LibraryError
        Another process still holds the lock after ``wait`` seconds (the message says who).
    """
    try:
        import fcntl
    except ImportError:  # pragma: no cover - not POSIX
        log.warning("no file locking on this system: do not build into %s from two processes at once", folder)
        yield
        return
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / LOCK_NAME
    deadline = time.monotonic() + max(float(wait), 0.0)
    told = False
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            if time.monotonic() >= deadline:
                raise LibraryError(
                    f"library folder {folder} is locked by {_lock_holder(path)}; wait for it to finish "
                    f"(or let this one wait: --wait SECONDS / wait=SECONDS)"
                ) from None
            if not told:
                log.warning("library folder %s is locked by %s; waiting up to %.0f s", folder, _lock_holder(path), wait)
                told = True
            time.sleep(min(0.2, max(deadline - time.monotonic(), 0.0)))
            continue
        try:
            same = os.stat(path).st_ino == os.fstat(fd).st_ino
        except FileNotFoundError:
            same = False
        if same:
            break
        os.close(fd)  # the lock of a file its holder deleted on release: take the new one
    try:
        info = {"pid": os.getpid(), "host": socket.gethostname(), "purpose": purpose,
                "since": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
        os.ftruncate(fd, 0)
        os.pwrite(fd, (json.dumps(info) + "\n").encode(), 0)
        yield
    finally:
        with contextlib.suppress(OSError):
            os.unlink(path)  # while still holding it (see above)
        os.close(fd)  # releases the flock


def entry_checksum(arrays: dict) -> str:
    """SHA-256 over an entry's arrays (fixed field order, dtype, shape and bytes)."""
    h = hashlib.sha256()
    for k in _FIELDS:
        a = np.ascontiguousarray(arrays[k], dtype=float)
        h.update(k.encode())
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()


def _result_arrays(r: TrajectoryResult) -> dict:
    st = r.solver_state
    empty = np.zeros(0)
    return {
        **{k: np.asarray(getattr(r, k), float) for k in _NODE + _INTERVAL + _BOUNDARY},
        "sol_x": st.x if st is not None else empty,
        "sol_lam_x": st.lam_x if st is not None else empty,
        "sol_lam_g": st.lam_g if st is not None else empty,
    }


def _result_meta(key: str, r: TrajectoryResult) -> dict:
    return {
        "key": key, "status": r.status.value, "duration": float(r.duration), "cost": float(r.cost), "cost_name": r.cost_name,
        "iterations": int(r.iterations), "solve_time": float(r.solve_time), "message": r.message,
        "torque_reserve": float(r.torque_reserve), "robot_name": r.robot_name,
        "nlp_key": r.solver_state.nlp_key if r.solver_state is not None else "",
    }


def _make_result(meta: dict, arrays: dict, jm) -> TrajectoryResult:
    st = None
    if arrays["sol_x"].size:
        st = SolverState(meta["nlp_key"], arrays["sol_x"], arrays["sol_lam_x"], arrays["sol_lam_g"])
    return TrajectoryResult(
        status=Status(meta["status"]), duration=meta["duration"], cost=meta["cost"], cost_name=meta["cost_name"],
        iterations=meta["iterations"], solve_time=meta["solve_time"], robot_name=meta["robot_name"], message=meta["message"],
        torque_reserve=meta["torque_reserve"], solver_state=st, joint_map=jm,
        **{k: arrays[k] for k in _NODE + _INTERVAL + _BOUNDARY},
    )


def _write_entry(folder: pathlib.Path, meta: dict, arrays: dict) -> None:
    def w(f):
        np.savez(f, meta=np.array(json.dumps(meta)), **arrays)

    _atomic_write(folder / "entries" / f"{meta['key']}.npz", w)


def _read_entry(path: pathlib.Path) -> tuple[dict, dict]:
    try:
        with np.load(path, allow_pickle=False) as z:
            meta = json.loads(str(z["meta"]))
            arrays = {k: np.asarray(z[k], float) for k in _FIELDS}
    except Exception as exc:  # zipfile.BadZipFile, KeyError, ValueError, EOFError...
        raise LibraryError(f"entry file {path.name} is unreadable (corrupt or truncated): {exc}") from None
    return meta, arrays


# --------------------------------------------------------------------------------------------
# the library
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class LibraryRegion:
    """The region the converged entries cover.

    Attributes
    ----------
    q_min, q_max : (dof,) arrays, rad
        Joint-space box of every entry's (sampled) joint range.
    x_min, x_max : (dim,) arrays
        Task-space box of every entry's grid poses (m, rad).
    """

    q_min: np.ndarray
    q_max: np.ndarray
    x_min: np.ndarray
    x_max: np.ndarray

    def to_dict(self) -> dict:
        return {k: [float(v) for v in getattr(self, k)] for k in ("q_min", "q_max", "x_min", "x_max")}


class Library:
    """A loaded trajectory library (use :func:`load`).

    ``len(lib)``, ``lib[i]`` (a :class:`~deformopt.collocation.TrajectoryResult`), iteration,
    :meth:`nearest`, :attr:`region`, :attr:`extras` and :meth:`write_extra`.

    Attributes
    ----------
    path : pathlib.Path
    robot_name : str
    robot_fingerprint : str
    manifest : dict
    keys : list of str
        Entry keys, in library order.
    """

    def __init__(self, path: pathlib.Path, manifest: dict, metas: list, arrays: list, robot):
        self.path = path
        self.manifest = manifest
        self.robot_name = manifest["robot_name"]
        self.robot_fingerprint = manifest["robot_fingerprint"]
        self.robot = robot
        self._metas = metas
        self._arrays = arrays
        self.keys = [m["key"] for m in metas]
        self._jm = joint_map(robot) if robot is not None else None
        self._cache: dict = {}
        self._tables: dict = {}  # query tables by cost name (see _query_table)
        self.extras = self._read_extras()
        self._ok = np.array([Status(m["status"]).ok for m in metas], dtype=bool)
        d = lambda k: np.array([a[k] for a in arrays]).reshape(len(arrays), -1)  # noqa: E731
        self._bnd = {k: d(k) for k in _BOUNDARY} if arrays else {}
        self.region = _region(metas, arrays)

    # ---- container ---------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self._metas)

    def __getitem__(self, i) -> TrajectoryResult:
        if isinstance(i, str):
            i = self.keys.index(i)
        i = range(len(self))[i]
        r = self._cache.get(i)
        if r is None:
            r = self._cache[i] = _make_result(self._metas[i], self._arrays[i], self._jm)
        return r

    def __iter__(self):
        return (self[i] for i in range(len(self)))

    def __repr__(self) -> str:
        return f"Library({self.robot_name!r}, {len(self)} entries, {int(self._ok.sum())} converged, path={str(self.path)!r})"

    @property
    def records(self) -> list[dict]:
        """Per entry: key, status, duration, cost, cost_name, iterations, solve_time, ... (copies)."""
        return [dict(m) for m in self._metas]

    @property
    def converged(self) -> np.ndarray:
        """(E,) bool: which entries converged (or were solved to IPOPT's acceptable level)."""
        return self._ok.copy()

    # ---- query ---------------------------------------------------------------------------------
    @functools.cached_property
    def distance_scales(self) -> tuple[np.ndarray, np.ndarray]:
        """``(L, V)``: the position and velocity scales of the query distance (see the module docstring)."""
        if self.region is None:
            raise LibraryError(f"library {self.path} has no converged entry")
        L = np.maximum(self.region.x_max - self.region.x_min, 1e-3)
        durations = np.array([m["duration"] for m, ok in zip(self._metas, self._ok) if ok])
        return L, L / float(np.median(durations))

    @functools.cached_property
    def _scaled_boundaries(self) -> tuple[np.ndarray, np.ndarray]:
        """Boundary states of every entry, stacked and scaled once: ``(E, 4 dim)`` and the scale row."""
        L, V = self.distance_scales
        scale = np.concatenate([L, L, V, V])
        stacked = np.hstack([self._bnd[k] for k in ("start", "goal", "start_vel", "goal_vel")])
        return stacked / scale, scale

    def nearest(self, start, goal, start_vel=None, goal_vel=None, *, k: int = 5, cost_name: str | None = None) -> list[tuple[int, float]]:
        """The ``k`` converged entries nearest to the requested boundary states.

        Parameters
        ----------
        start, goal : (dim,) arrays
            Task poses.
        start_vel, goal_vel : (dim,) arrays, optional
            Boundary velocities; ``None`` means at rest.
        k : int
        cost_name : str, optional
            Only entries of this cost.

        Returns
        -------
        list of (index, distance)
            Sorted by the scaled distance of the module docstring (dimensionless).
        """
        dim = self._bnd["start"].shape[1] if self._bnd else 0
        from ._validate import finite_array

        zero = self._zero_state
        values = (start, goal, zero if start_vel is None else start_vel, zero if goal_vel is None else goal_vel)
        try:  # one conversion and one finiteness test on the online path
            query = np.array(values, dtype=float).ravel()
            ok = query.shape == (4 * dim,) and math.isfinite(query.sum())
        except (TypeError, ValueError):
            ok = False
        if not ok:  # name the culprit
            for name, value in zip(("start", "goal", "start_vel", "goal_vel"), values):
                finite_array(name, value, shape=(dim,))
        if int(k) != k or k < 1:
            raise InputError(f"k must be a positive integer, got {k!r}")
        return self._nearest(query, int(k), cost_name)

    def nearest_states(self, states: np.ndarray, k: int) -> list[tuple[int, float]]:
        """:meth:`nearest` for boundary states the caller has already validated (the online
        path's entry: no second validation).

        Parameters
        ----------
        states : (4, dim) float array
            Finite rows start, goal, start_vel, goal_vel (not modified).
        k : int
            How many entries, >= 1.

        Returns
        -------
        list of (index, distance)
            As :meth:`nearest`.
        """
        return self._nearest(states.ravel(), k)

    def _nearest(self, query: np.ndarray, k: int, cost_name: "str | None" = None) -> list[tuple[int, float]]:
        """:meth:`nearest` of boundary states already validated: ``query`` (4 dim,) finite,
        start, goal, start_vel, goal_vel (not modified), ``k >= 1``."""
        idx, table = self._query_table(cost_name)
        fast = _native.helpers()
        if fast is not None:  # the same selection in one compiled call
            return fast.nearest(table, idx, query, self._scaled_boundaries[1], k)
        d2 = np.square(table - query / self._scaled_boundaries[1]).sum(axis=1)
        if k < d2.size:
            # The k smallest without sorting all entries: every entry at most as far as the
            # k-th (ties included), then a stable sort of those, so ties keep index order.
            kth = np.partition(d2, k - 1)[k - 1]
            near = np.flatnonzero(d2 <= kth)
            near = near[np.argsort(d2[near], kind="stable")][:k]
        else:
            near = np.argsort(d2, kind="stable")
        return list(zip(idx[near].tolist(), np.sqrt(d2[near]).tolist()))

    @functools.cached_property
    def _zero_state(self) -> np.ndarray:
        return np.zeros(self._bnd["start"].shape[1] if self._bnd else 0)

    def _query_table(self, cost_name: "str | None") -> tuple[np.ndarray, np.ndarray]:
        """The entries a query may return, (n,) indices, and their scaled boundary rows (n, 4 dim)."""
        got = self._tables.get(cost_name)
        if got is None:
            mask = self._ok
            if cost_name is not None:
                mask = mask & np.array([m["cost_name"] == cost_name for m in self._metas], dtype=bool)
            idx = np.flatnonzero(mask)
            got = self._tables[cost_name] = (idx, np.ascontiguousarray(self._scaled_boundaries[0][idx]))
        return got

    # ---- extras ----------------------------------------------------------------------------
    def _read_extras(self) -> dict:
        """``extras/*.json``, each verified against its SHA-256 in ``manifest["extras"]``."""
        return _verified_extras(self.path, self.manifest)

    @property
    def complete(self) -> bool:
        """Whether the build that wrote the library finished (``False``: interrupted, resume it).

        Manifests written before builds recorded it count as complete when they hold the
        library's region, which only the final manifest of a build did.
        """
        done = self.manifest.get("complete")
        return bool(done) if done is not None else self.manifest.get("region") is not None

    def write_extra(self, name: str, data: dict, *, wait: float = 0.0) -> pathlib.Path:
        """Store a JSON-serialisable dict as ``extras/NAME.json`` and stamp its checksum.

        The file is written atomically, then its SHA-256 is recorded in the manifest (under the
        folder's build lock), so :func:`load` refuses it when it is later modified.  An extra
        named ``"constants"`` must be a valid robot-constants record of the library's robot
        (finite, non-negative bounds).

        Parameters
        ----------
        name : str
            Letters, digits, ``-`` and ``_``.
        data : dict
        wait : float, s
            How long to wait for a build that holds the folder's lock.

        Raises
        ------
        InputError
            A bad name, data that is not JSON-serialisable, or invalid robot constants.
        LibraryError
            Another process holds the folder's lock after ``wait`` seconds.
        """
        if not name or not all(c.isalnum() or c in "-_" for c in name):
            raise InputError(f"extra name must be letters, digits, '-' or '_', got {name!r}")
        try:
            json.dumps(data, allow_nan=False)
        except (TypeError, ValueError) as exc:
            raise InputError(f"extra {name!r} is not JSON-serialisable (NaN and infinity are not JSON either): {exc}") from None
        if name == "constants":
            try:
                _check_constants(data, self.robot_fingerprint, self.path)
            except LibraryError as exc:
                raise InputError(str(exc)) from None
        path = self.path / "extras" / f"{name}.json"
        with _folder_lock(self.path, wait=wait, purpose=f"write extras/{name}.json"):
            raw = _write_json(path, data)
            self.manifest = _stamp_manifest(self.path, {name: hashlib.sha256(raw).hexdigest()})
        self.extras[name] = json.loads(raw)
        return path


def _recompute_hint(folder, name: str = "constants") -> str:
    """How to replace a refused extra (the recompute command loads the library, so the bad file goes first)."""
    if name != "constants":
        return f"delete {folder}/extras/{name}.json and write it again"
    return f"delete {folder}/extras/constants.json and recompute them: deformopt constants ROBOT --library {folder}"


def _verified_extras(folder: pathlib.Path, manifest: dict) -> dict:
    """Read ``folder/extras/*.json`` and check each against its SHA-256 in the manifest.

    Every extra must be stamped (the robot constants are part of the torque proof, so a file
    nobody vouched for is refused, not trusted), and the constants must be a valid record of
    the library's robot (:func:`_check_constants`).  A stamped extra whose file was deleted is
    only a warning: without stored constants the retargeter computes them afresh (sound), and
    deleting a refused file is how it is replaced.
    """
    stamps = manifest.get("extras") or {}
    if not isinstance(stamps, dict):
        raise LibraryError(f"manifest of library {folder}: 'extras' must map names to SHA-256 checksums; re-stamp it: deformopt library-stamp {folder}")
    edir = folder / "extras"
    files = {q.stem: q for q in sorted(edir.glob("*.json"))} if edir.is_dir() else {}
    for name in sorted(set(stamps) - set(files)):
        log.warning("library %s: extras/%s.json is in the manifest but missing (deleted?); loading without it", folder, name)
    out = {}
    for name, f in files.items():
        try:
            raw = f.read_bytes()
        except OSError as exc:
            raise LibraryError(f"extra {f.name} of library {folder} is unreadable: {exc}") from None
        want = stamps.get(name)
        if want is None:
            raise LibraryError(
                f"library {folder}: extras/{f.name} has no checksum in the manifest (written by an older deformopt, or "
                f"by hand); if you trust the file as it is, stamp it: deformopt library-stamp {folder}; else "
                f"{_recompute_hint(folder, name)}"
            )
        if hashlib.sha256(raw).hexdigest() != want:
            raise LibraryError(f"library {folder}: extras/{f.name} fails its checksum (the file was modified or corrupted); "
                               f"{_recompute_hint(folder, name)}")
        try:
            data = json.loads(raw.decode("utf-8"))
        except ValueError as exc:
            raise LibraryError(f"extra {f.name} of library {folder} is unreadable: {exc}") from None
        if name == "constants":
            _check_constants(data, manifest.get("robot_fingerprint"), folder)
        out[name] = data
    return out


def _check_constants(data, fingerprint: str, folder):
    """The robot constants of the library in ``folder``, decoded and checked: a bound that is
    NaN, infinite or negative would make the torque proof wrong, so it is refused, naming the field.

    Returns the :class:`~deformopt.feasibility.RobotConstants`; raises :class:`LibraryError`.
    """
    from .feasibility import RobotConstants

    where = f"library {folder}: extras/constants.json"
    if not isinstance(data, dict):
        raise LibraryError(f"{where}: robot constants must be a JSON object, got {type(data).__name__}")
    try:
        c = RobotConstants.from_dict(data)
    except InputError as exc:
        raise LibraryError(f"{where}: {exc}; {_recompute_hint(folder)}") from None
    if c.fingerprint != fingerprint:
        raise LibraryError(f"{where}: the constants are of another robot description (fingerprint {c.fingerprint[:12]}..., "
                           f"the library's {str(fingerprint)[:12]}...); {_recompute_hint(folder)}")

    def refuse(field: str, problem: str):
        raise LibraryError(f"{where}: robot constant {field!r} {problem}; the constants bound the torque proof, so they "
                           f"are refused: {_recompute_hint(folder)}")

    n_col = c.table.shape[-1] if c.table.ndim else 0
    if c.table.shape != (*c.cells, n_col):
        refuse("table", f"has shape {c.table.shape}, inconsistent with cells {c.cells}")
    box = c.task_box
    if box.shape != (len(c.cells), 2) or not np.all(np.isfinite(box)) or np.any(box[:, 1] <= box[:, 0]):
        refuse("task_box", f"must be finite (lower, upper) rows with lower < upper, got {box.tolist()}")
    # (field, value, expected shape, whether zero is refused too)
    for field, value, shape, strict in (("minv", c.minv, (), True), ("gain", c.gain, (c.dof,), True),
                                        ("lipschitz", c.lipschitz, (n_col, c.dof), False),
                                        ("viscous", c.viscous, (c.dof,), False), ("coulomb", c.coulomb, (c.dof,), False)):
        a = np.asarray(value, float)
        if a.shape != shape:
            refuse(field, f"has shape {a.shape}, expected {shape}")
        if not np.all(np.isfinite(a)):
            refuse(field, f"is not finite ({a.tolist()})")
        if np.any(a <= 0 if strict else a < 0):
            refuse(field, f"must be {'positive' if strict else 'non-negative'}, got {a.tolist()}")
    rows = c.table.reshape(-1, n_col)
    unreachable = np.isnan(rows).all(axis=1)  # cells where no pose is reachable are NaN rows by design
    kept = rows[~unreachable]
    if not np.all(np.isfinite(kept)):
        refuse("table", "holds NaN or infinite bounds in reachable cells")
    # Column 0 is -sigma_min (either sign); every other column is an upper bound of a norm.
    if kept.size and np.any(kept[:, 1:] < 0):
        refuse("table", f"holds negative bounds (column {1 + int(np.argmin(kept[:, 1:].min(axis=0)))})")
    return c


def _stamp_manifest(folder: pathlib.Path, stamps: dict, *, replace: bool = False) -> dict:
    """Record extras' SHA-256 checksums in ``folder/manifest.json`` (atomic rewrite); the caller
    holds the folder's lock.  ``replace`` drops the stamps not in ``stamps``."""
    mpath = folder / "manifest.json"
    try:
        manifest = json.loads(mpath.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise LibraryError(f"manifest of library {folder} is unreadable: {exc}") from None
    extras = {} if replace else dict(manifest.get("extras") or {})
    extras.update(stamps)
    manifest["extras"] = dict(sorted(extras.items()))
    _write_json(mpath, manifest)
    return manifest


def stamp(path, *, wait: float = 0.0) -> dict:
    """Vouch for a library's extras as they are: record the SHA-256 of every ``extras/*.json``.

    For extras (re)computed outside :meth:`Library.write_extra`, and for libraries written
    before extras were checksummed.  :func:`load` refuses an extra without a checksum, or one
    that fails it.  Stamping checks the robot constants first (finite, non-negative, of the
    library's robot), but it cannot know whether someone edited them: stamp only files you
    trust, or recompute them (``deformopt constants ROBOT --library DIR`` stamps by itself, once
    a refused file is deleted).

    Parameters
    ----------
    path : path-like
        The library folder.
    wait : float, s
        How long to wait for a build that holds the folder's lock.

    Returns
    -------
    dict
        ``{name: sha256}`` as now recorded (extras whose file is gone are dropped).

    Raises
    ------
    LibraryError
        No manifest, invalid constants, or the folder is locked by a build.
    """
    folder = pathlib.Path(path)
    with _folder_lock(folder, wait=wait, purpose="stamp extras"):
        edir = folder / "extras"
        stamps = {}
        try:
            manifest = json.loads((folder / "manifest.json").read_text(encoding="utf-8"))
        except (OSError, ValueError) as exc:
            raise LibraryError(f"no readable library manifest in {folder}: {exc}") from None
        for f in sorted(edir.glob("*.json")) if edir.is_dir() else []:
            raw = f.read_bytes()
            if f.stem == "constants":
                try:
                    data = json.loads(raw.decode("utf-8"))
                except ValueError as exc:
                    raise LibraryError(f"library {folder}: extras/{f.name} is unreadable: {exc}") from None
                _check_constants(data, manifest.get("robot_fingerprint"), folder)
            stamps[f.stem] = hashlib.sha256(raw).hexdigest()
        _stamp_manifest(folder, stamps, replace=True)
    log.info("library %s: stamped %s", folder, ", ".join(sorted(stamps)) or "no extras")
    return stamps


def _region(metas: list, arrays: list) -> LibraryRegion | None:
    """The joint and task boxes of the converged entries (``None`` if none converged)."""
    ok = [a for m, a in zip(metas, arrays) if Status(m["status"]).ok]
    if not ok:
        return None
    qr = np.concatenate([a["q_range"] for a in ok])
    xs = np.concatenate([a["x"] for a in ok])
    return LibraryRegion(q_min=qr[:, :, 0].min(axis=0), q_max=qr[:, :, 1].max(axis=0), x_min=xs.min(axis=0), x_max=xs.max(axis=0))


def _shipped_dir(name: str) -> pathlib.Path:
    from .models import data_dir

    return data_dir("precomputed") / name


def load(path_or_robot_name, *, robot=None, check_robot: bool = True) -> Library:
    """Load a library folder, or the shipped library of a robot by name.

    Parameters
    ----------
    path_or_robot_name : str or path-like
        A library folder, or ``"planar3dof"`` / ``"scara"`` for ``precomputed/<name>/``.
    robot : Robot, optional
        The model to check against (default: ``load_robot(manifest robot name)``).
    check_robot : bool
        Require the robot fingerprint to match (a changed robot description makes the stored
        optima and bounds stale).

    Raises
    ------
    LibraryError
        Missing or unreadable manifest (or one without ``robot_name``), another robot, an entry
        that is missing, corrupt, truncated, fails its checksum or has an unknown status (the
        message names the entry), or an extra that is unstamped, fails its checksum, or holds
        invalid robot constants (the message names the field).

    A partial library (an interrupted build) loads, with a logged warning.
    """
    p = pathlib.Path(str(path_or_robot_name))
    if not (p / "manifest.json").exists() and not p.is_absolute() and len(p.parts) == 1:
        shipped = _shipped_dir(p.name)
        if (shipped / "manifest.json").exists():
            p = shipped
    mpath = p / "manifest.json"
    try:
        manifest = json.loads(mpath.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise LibraryError(f"no library at {p}: {mpath.name} is missing (build one with `deformopt build-library`)") from None
    except (OSError, ValueError) as exc:
        raise LibraryError(f"manifest of library {p} is unreadable: {exc}") from None
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT or manifest.get("format_version") != FORMAT_VERSION:
        raise LibraryError(f"{mpath} is not a deformopt library of format version {FORMAT_VERSION}")
    for k in ("robot_name", "robot_fingerprint"):
        if not isinstance(manifest.get(k), str) or not manifest[k]:
            raise LibraryError(f"manifest of library {p} lacks {k!r} (a string); rebuild the library")
    if robot is None:
        from .models import load_robot

        robot = load_robot(manifest["robot_name"])
    if check_robot and robot.fingerprint() != manifest["robot_fingerprint"]:
        raise LibraryError(
            f"library {p} was built for another description of robot {manifest['robot_name']!r} "
            f"(fingerprint {manifest['robot_fingerprint'][:12]}..., current {robot.fingerprint()[:12]}...); rebuild it"
        )
    records = manifest.get("entries")
    if not isinstance(records, list) or not all(isinstance(r, dict) and "key" in r and "checksum" in r for r in records):
        raise LibraryError(f"manifest of library {p} has no valid entry list; rebuild the library")
    metas = []
    for rec in records:  # the manifest's own fields first: they cost nothing to check
        key = rec["key"]
        try:
            metas.append({k: rec[k] for k in _META})
        except KeyError as exc:
            raise LibraryError(f"library {p}: the manifest record of entry {key} lacks {exc}; rebuild that entry") from None
        try:
            Status(rec["status"])
        except ValueError:
            known = ", ".join(s.value for s in Status)
            raise LibraryError(f"library {p}: entry {key} has an unknown status {rec['status']!r} (known: {known}); rebuild that entry") from None
    arrays = []
    packed = _read_pack(p, manifest) if manifest.get("packed") else {}
    for rec in records:
        key = rec["key"]
        if key in packed:
            arr = packed[key]
        else:
            f = p / "entries" / f"{key}.npz"
            if not f.exists():
                raise LibraryError(f"library {p}: entry {key} is missing (neither in {manifest.get('packed')} nor entries/{key}.npz)")
            _, arr = _read_entry(f)  # its scalars are in the manifest record
        if entry_checksum(arr) != rec["checksum"]:
            raise LibraryError(f"library {p}: entry {key} fails its checksum (the file was modified or corrupted); rebuild that entry")
        arrays.append(arr)
    lib = Library(p, manifest, metas, arrays, robot)
    if not lib.complete:
        log.warning("library %s is partial: its build stopped after %d of %s trajectories; finish it by running the same "
                    "`deformopt build-library ... --out %s` again", p, len(lib), manifest.get("total", "?"), p)
    return lib


# --------------------------------------------------------------------------------------------
# packing: one npz with every field concatenated over entries (loads in milliseconds)
# --------------------------------------------------------------------------------------------
def _pack(folder: pathlib.Path, keys: list, arrays: list) -> str:
    """Write ``library.npz``: per field, the entries' arrays flattened and concatenated, with shapes."""
    out = {"keys": np.array(keys, dtype=str)}
    for f in _FIELDS:
        parts = [np.asarray(a[f], float) for a in arrays]
        shapes = np.full((len(parts), 3), -1, dtype=np.int64)
        for i, a in enumerate(parts):
            shapes[i, : a.ndim] = a.shape
        out[f] = np.concatenate([a.ravel() for a in parts]) if parts else np.zeros(0)
        out[f + "__shape"] = shapes
    _atomic_write(folder / "library.npz", lambda fh: np.savez(fh, **out))
    return "library.npz"


def _read_pack(folder: pathlib.Path, manifest: dict) -> dict:
    """``{key: {field: array}}`` from ``library.npz``."""
    path = folder / manifest["packed"]
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except FileNotFoundError:
        raise LibraryError(f"library {folder}: the packed file {path.name} is missing") from None
    except Exception as exc:  # zipfile.BadZipFile, EOFError, ValueError...
        raise LibraryError(f"library {folder}: the packed file {path.name} is unreadable (corrupt or truncated): {exc}") from None
    try:
        keys = [str(k) for k in data["keys"]]
        out = {k: {} for k in keys}
        for f in _FIELDS:
            shapes, flat = data[f + "__shape"], data[f]
            if shapes.shape != (len(keys), 3):
                raise ValueError(f"field {f} has shapes for {shapes.shape[0]} entries, the file has {len(keys)} keys")
            sizes = np.where(shapes >= 0, shapes, 1).prod(axis=1)
            offs = np.concatenate([[0], np.cumsum(sizes)]).tolist()
            if offs[-1] != flat.size:
                raise ValueError(f"field {f} holds {flat.size} numbers, its shapes need {offs[-1]}")
            for i, (k, row) in enumerate(zip(keys, shapes.tolist())):
                out[k][f] = flat[offs[i]:offs[i + 1]].reshape([d for d in row if d >= 0])
    except (KeyError, ValueError) as exc:
        raise LibraryError(f"library {folder}: the packed file {path.name} is inconsistent ({exc}); rebuild the library") from None
    return out


# --------------------------------------------------------------------------------------------
# build specs
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Task:
    """One trajectory to build: boundary states, cost and duration.

    Attributes
    ----------
    key : str
        ``GROUP-HASH``: the hash covers everything that determines the solution, so a resumed
        build recognises finished entries and a changed spec never reuses stale ones.
    group : str
    cost : dict
        Cost weights (see :class:`~deformopt.collocation.Cost`).
    start, goal, start_vel, goal_vel : tuple of float
    duration : float, s
        Fixed duration, or the initial guess of a free-time cost.
    """

    key: str
    group: str
    cost: dict
    start: tuple
    goal: tuple
    start_vel: tuple
    goal_vel: tuple
    duration: float


@dataclass(frozen=True)
class BuildSpec:
    """A parsed build spec (see :func:`read_spec` for the TOML format).

    Attributes
    ----------
    robot : str
        Shipped robot name or description path.
    N : int
        Grid intervals of every trajectory.
    constraints : Constraints
    solver : SolverSettings
    tasks : tuple of Task
    skipped : tuple of (group, reason) pairs
        Requested boundary states that cannot be planned (unreachable, singular, too fast).
    raw : dict
        The spec as read (recorded in the manifest).
    chunk : int
        Trajectories per work item; each item is solved in order, warm-starting from its
        predecessor, so larger chunks warm-start more and parallelise less.
    store_solver_state : bool
        Keep each entry's IPOPT primal/dual vectors (for warm-started re-optimisation); they
        more than double an entry's size, so the shipped libraries leave them out.
    warm_free_time : bool
        Warm-start free-time (minimum-time) costs too.  Off by default: measured on planar3dof
        at N = 40, a primal-dual warm start of minimum time from a neighbour took 200-300 IPOPT
        iterations against 30-40 cold (the active torque limits switch elsewhere).
    """

    robot: str
    N: int
    constraints: Constraints
    solver: SolverSettings
    tasks: tuple
    skipped: tuple
    raw: dict
    chunk: int = 8
    warm_free_time: bool = False
    store_solver_state: bool = True


def _grid(group: dict, name: str, dim: int, task_names) -> list:
    """Explicit list ``name + 's'`` plus the cartesian product ``name + '_grid'`` (one list per task axis)."""
    pts = [tuple(float(v) for v in p) for p in group.get(name + "s", [])]
    grid = group.get(name + "_grid")
    if grid is not None:
        missing = [a for a in task_names if a not in grid]
        if missing:
            raise InputError(f"{name}_grid needs a list for every task axis {list(task_names)}; missing {missing}")
        axes = [np.asarray(grid[a], float).ravel() for a in task_names]
        mesh = np.meshgrid(*axes, indexing="ij")
        pts += [tuple(float(v) for v in row) for row in np.stack([m.ravel() for m in mesh], axis=1)]
    for p in pts:
        if len(p) != dim:
            raise InputError(f"{name} {p} has {len(p)} coordinates, the robot's task space has {dim}")
    return pts


def read_spec(spec, *, robot=None) -> BuildSpec:
    """Parse a build spec (a TOML path or the equivalent dict) and expand its groups into tasks.

    Format::

        robot = "planar3dof"
        N = 40
        chunk = 8                      # optional
        [constraints]                  # optional, fields of collocation.Constraints
        torque_reserve = 0.15
        [solver]                       # optional, fields of collocation.SolverSettings
        tol = 1e-8
        [[group]]
        name = "paper"
        cost = "energy"                # or a table of weights: {energy = 1.0, time = 0.2}
        duration = 1.0                 # s: fixed, or the initial guess of a free-time cost
        starts = [[0.0, 0.30, 0.785]]  # and/or start_grid = {x = [...], y = [...], phi = [...]}
        goals = [[0.18, 0.46, 0.785]]  # and/or goal_grid
        start_vels = [[0, 0, 0]]       # default: at rest
        goal_vels = [[-0.4, 0.4, 0.08]]
        same_start_goal = false        # optional: keep start == goal pairs (default skipped)

    Every group expands to the product starts x goals x start_vels x goal_vels.  States the
    robot cannot plan (unreachable, singular, too fast) are listed in ``skipped`` instead.
    """
    from .collocation import check_boundary_state
    from .models import load_robot

    if isinstance(spec, dict):
        raw = spec
    else:
        path = pathlib.Path(spec)
        try:
            raw = tomllib.loads(path.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise InputError(f"build spec {path} does not exist") from None
        except tomllib.TOMLDecodeError as exc:
            raise InputError(f"build spec {path} is not valid TOML: {exc}") from None
    for k in ("robot", "N", "group"):
        if k not in raw:
            raise InputError(f"build spec: missing {k!r} (see deformopt.library.read_spec for the format)")
    robot = robot or load_robot(raw["robot"])
    dim = robot.task_dim
    try:
        constraints = Constraints(**raw.get("constraints", {}))
        solver = SolverSettings(**raw.get("solver", {}))
    except TypeError as exc:
        raise InputError(f"build spec: {exc}") from None
    N = int(raw["N"])
    tasks, skipped, seen = [], [], set()
    for gi, g in enumerate(raw["group"]):
        gname = "".join(c if c.isalnum() or c in "-_" else "_" for c in str(g.get("name", f"g{gi}")))
        cost = Cost.parse(g.get("cost", "energy"))
        weights = {k: getattr(cost, k) for k in ("time", "energy", "torque_rate", "jerk") if getattr(cost, k) > 0}
        duration = float(g.get("duration", 1.0))
        starts, goals = _grid(g, "start", dim, robot.task_names), _grid(g, "goal", dim, robot.task_names)
        v0s = [tuple(map(float, v)) for v in g.get("start_vels", [[0.0] * dim])]
        v1s = [tuple(map(float, v)) for v in g.get("goal_vels", [[0.0] * dim])]
        if not starts or not goals:
            raise InputError(f"build spec group {gname!r} needs starts (or start_grid) and goals (or goal_grid)")
        bad = {}
        for s0 in starts:
            for s1 in goals:
                if s0 == s1 and not g.get("same_start_goal", False):
                    continue
                for v0 in v0s:
                    for v1 in v1s:
                        reason = None
                        for nm, pose, vel in (("start", s0, v0), ("goal", s1, v1)):
                            if (pose, vel) not in bad:
                                try:
                                    check_boundary_state(robot, pose, vel, constraints=constraints, name=nm)
                                    bad[(pose, vel)] = None
                                except InputError as exc:
                                    bad[(pose, vel)] = str(exc)
                            reason = reason or bad[(pose, vel)]
                        if reason:
                            skipped.append((gname, reason))
                            continue
                        ident = json.dumps([weights, s0, s1, v0, v1, duration, N, constraints.to_dict()], sort_keys=True)
                        key = f"{gname}-{hashlib.sha256(ident.encode()).hexdigest()[:12]}"
                        if key in seen:
                            continue
                        seen.add(key)
                        tasks.append(Task(key, gname, weights, s0, s1, v0, v1, duration))
    if skipped:
        log.warning("build spec: %d requested trajectories skipped (boundary states that cannot be planned), e.g. %s",
                    len(skipped), skipped[0][1])
    return BuildSpec(robot=str(raw["robot"]), N=N, constraints=constraints, solver=solver, tasks=tuple(tasks),
                     skipped=tuple(skipped), raw=raw, chunk=int(raw.get("chunk", 8)),
                     warm_free_time=bool(raw.get("warm_free_time", False)),
                     store_solver_state=bool(raw.get("store_solver_state", True)))


# --------------------------------------------------------------------------------------------
# building
# --------------------------------------------------------------------------------------------
class BuildStatus(enum.Enum):
    """How a build ended."""

    COMPLETE = "complete"  # every trajectory of the spec is in the library (converged or not)
    INTERRUPTED = "interrupted"  # stopped by SIGINT/SIGTERM: the library is partial, build again to resume


@dataclass(frozen=True)
class BuildReport:
    """What a build did.

    Attributes
    ----------
    path : pathlib.Path
    total : int
        Trajectories in the spec.
    built : int
        Solved by this run.
    reused : int
        Found finished from an earlier (interrupted) run.
    failed : int
        Entries (of all) whose solve did not converge (recorded with their status).
    skipped : int
        Boundary states the spec asked for that cannot be planned.
    wall_time : float, s
    status : BuildStatus
        ``INTERRUPTED`` when a signal stopped the build; ``built`` then counts what it stored.
    """

    path: pathlib.Path
    total: int
    built: int
    reused: int
    failed: int
    skipped: int
    wall_time: float
    status: BuildStatus = BuildStatus.COMPLETE


def _order_chain(tasks: list) -> list:
    """Greedy nearest-neighbour order over the boundary states (consecutive tasks warm-start each other)."""
    if len(tasks) <= 2:
        return list(tasks)
    feats = np.array([t.start + t.goal + t.start_vel + t.goal_vel for t in tasks])
    scale = np.maximum(feats.std(axis=0), 1e-6)
    f = feats / scale
    left = list(range(len(tasks)))
    order = [left.pop(0)]
    while left:
        d = np.linalg.norm(f[left] - f[order[-1]], axis=1)
        order.append(left.pop(int(np.argmin(d))))
    return [tasks[i] for i in order]


def _chunks(spec: BuildSpec, todo: list) -> list:
    """Work items: runs of neighbouring tasks of one cost (warm-started in order).

    Tasks that are not warm-started (free time, unless ``warm_free_time``) gain nothing from
    long runs and are the slowest solves, so they go in pairs and first: the pool then ends
    with short items instead of waiting on a long minimum-time tail.
    """
    groups: dict = {}
    for t in todo:
        groups.setdefault(json.dumps(sorted(t.cost.items())), []).append(t)
    slow, fast = [], []
    for ts in groups.values():
        free = ts[0].cost.get("time", 0) > 0
        size = 2 if (free and not spec.warm_free_time) else spec.chunk
        ordered = _order_chain(ts)
        (slow if free else fast).extend(ordered[i:i + size] for i in range(0, len(ordered), size))
    return slow + fast


# Problem caches per thread: dask workers may run several tasks in threads of one process.
_LOCAL = threading.local()

# A stop request (SIGINT or SIGTERM during a build): the signal handlers only set a flag, so the
# running IPOPT solve finishes normally (casadi's interrupt check calls the Python handler, which
# returns), and the build stops before the next solve.  Pool workers also watch _SHARED_STOP, a
# multiprocessing event the parent sets when it was the one signalled.
_STOP = threading.Event()
_SHARED_STOP = None
_STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)
# What IPOPT returns for a solve that an exception (e.g. a KeyboardInterrupt raised in casadi's
# callback by deformopt < 0.2) cut short: entries with these messages are solved again on resume.
_INTERRUPTED = ("NonIpopt_Exception_Thrown", "User_Requested_Stop")


def _stop_requested() -> bool:
    return _STOP.is_set() or (_SHARED_STOP is not None and _SHARED_STOP.is_set())


def _on_stop_signal(signum, frame) -> None:
    if not _STOP.is_set():
        log.warning("%s received: finishing the running solves, then stopping (build again to resume)", signal.Signals(signum).name)
    _STOP.set()


def _on_stop_signal_quietly(signum, frame) -> None:  # in pool workers: the parent says it once
    _STOP.set()


def _worker_init(shared) -> None:
    """Initialise a pool worker: stop requests reach it by signal or through ``shared``."""
    global _SHARED_STOP
    _SHARED_STOP = shared
    _STOP.clear()
    for sig in _STOP_SIGNALS:
        signal.signal(sig, _on_stop_signal_quietly)


@contextlib.contextmanager
def _stop_on_signals():
    """SIGINT and SIGTERM request a stop for the ``with`` block (main thread only: elsewhere
    Python delivers no signals, and the caller's handlers stay)."""
    _STOP.clear()
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    saved = {sig: signal.signal(sig, _on_stop_signal) for sig in _STOP_SIGNALS}
    try:
        yield
    finally:
        for sig, handler in saved.items():
            signal.signal(sig, handler)


@contextlib.contextmanager
def _signals_ignored():
    """Ignore SIGINT/SIGTERM while pool workers are spawned: they inherit the ignored disposition
    (Python then installs no KeyboardInterrupt handler) until :func:`_worker_init` installs the
    stop handlers, so a Ctrl-C cannot kill a worker while it imports.  A signal arriving in this
    window (the submit loop, milliseconds) is lost."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    saved = {sig: signal.signal(sig, signal.SIG_IGN) for sig in _STOP_SIGNALS}
    try:
        yield
    finally:
        for sig, handler in saved.items():
            signal.signal(sig, handler)


def _solve_chunk(robot_desc: dict, N: int, constraints: dict, solver: dict, tasks: list, warm_free_time: bool,
                 store_solver_state: bool = True) -> list:
    """Solve ``tasks`` (dicts) in order, each warm-started from its converged predecessor.

    Runs in worker processes (local pool or dask): takes and returns plain data only.  After a
    stop request it returns the tasks solved so far (the rest are solved on resume).
    """
    from .collocation import CollocationProblem
    from .models import robot_from_dict

    cache = getattr(_LOCAL, "problems", None)
    if cache is None:
        cache = _LOCAL.problems = {}
    cons = Constraints(**constraints)
    sett = SolverSettings(**solver)
    out, prev = [], None
    robot = None
    for t in tasks:
        if _stop_requested():
            break
        cost = Cost(**t["cost"])
        # The whole constraint set, not only its structure: a cached problem solves with its own
        # values (e.g. the torque reserve) unless told otherwise.
        key = (json.dumps(robot_desc, sort_keys=True), N, cost.structure, json.dumps(constraints, sort_keys=True), sett)
        prob = cache.get(key)
        if prob is None:
            robot = robot or robot_from_dict(robot_desc)
            prob = cache[key] = CollocationProblem(robot, N, cost=cost, constraints=cons, settings=sett)
        warm = prev if (prev is not None and prev.ok and (warm_free_time or not cost.free_time)) else None
        # solve() itself falls back to a cold start when the warm start stalls.
        res = prob.solve(t["start"], t["goal"], t["start_vel"], t["goal_vel"], t["duration"], warm=warm, cost=cost)
        prev = res
        arrays = _result_arrays(res)
        if not store_solver_state:
            arrays.update({k: np.zeros(0) for k in _SOLVER})
        out.append((_result_meta(t["key"], res), arrays))
    return out


def _existing(folder: pathlib.Path, manifest: dict | None, wanted: set) -> dict:
    """Finished entries of an earlier run: ``{key: (meta, arrays)}`` (unreadable files are rebuilt)."""
    found = {}
    if manifest and manifest.get("packed") and (folder / manifest["packed"]).exists():
        try:
            packed = _read_pack(folder, manifest)
            recs = {r["key"]: r for r in manifest["entries"]}
            for k, arr in packed.items():
                if k in wanted and k in recs and entry_checksum(arr) == recs[k]["checksum"]:
                    found[k] = ({m: recs[k][m] for m in _META}, arr)
        except (LibraryError, KeyError, TypeError) as exc:
            log.warning("ignoring the packed file of %s (%s); its entries are rebuilt", folder, exc)
    edir = folder / "entries"
    if edir.is_dir():
        _remove_dead_temporaries(edir)
        for p in edir.glob("*.npz"):
            if p.stem in wanted and p.stem not in found:
                try:
                    found[p.stem] = _read_entry(p)
                except LibraryError as exc:
                    log.warning("rebuilding entry %s: %s", p.stem, exc)
    cut = sorted(k for k, (meta, _) in found.items() if meta.get("message") in _INTERRUPTED)
    if cut:
        log.warning("%s: %d entries were cut short by an interrupt (e.g. %s, %s); solving them again", folder, len(cut),
                    cut[0], found[cut[0]][0]["message"])
        for k in cut:
            del found[k]
    return found


def _write_manifest(folder: pathlib.Path, spec: BuildSpec, robot, entries: dict, order: list, packed: str | None, region,
                    *, complete: bool, extras: dict) -> dict:
    """Write ``manifest.json``: ``complete`` is False until the build has every entry of the
    spec; ``extras`` are the checksums of ``extras/*.json`` (carried over from the last manifest)."""
    from . import __version__

    records = []
    for k in order:
        if k in entries:
            meta, arr = entries[k]
            if "checksum" not in meta:  # computed once per entry, the manifest is rewritten often
                meta["checksum"] = entry_checksum(arr)
            records.append(dict(meta))
    manifest = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "robot_name": robot.name,
        "robot_fingerprint": robot.fingerprint(),
        "deformopt_version": __version__,
        "settings": {
            "N": spec.N,
            "constraints": spec.constraints.to_dict(),
            "solver": dataclasses.asdict(spec.solver),
            "chunk": spec.chunk,
            "warm_free_time": spec.warm_free_time,
            "store_solver_state": spec.store_solver_state,
        },
        "spec": spec.raw,
        "packed": packed,
        "region": region.to_dict() if region is not None else None,
        "skipped": [{"group": g, "reason": r} for g, r in spec.skipped],
        "complete": bool(complete),
        "total": len(order),
        "extras": dict(sorted(extras.items())),
        "entries": records,
    }
    _write_json(folder / "manifest.json", manifest)
    return manifest


@contextlib.contextmanager
def _single_threaded_children():
    """One BLAS/OpenMP thread per worker process while the pool starts (one worker per core;
    threaded linear algebra inside every worker oversubscribes the cores and was measured to
    double each solve's time)."""
    names = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
    saved = {k: os.environ.get(k) for k in names}
    for k in names:
        os.environ.setdefault(k, "1")
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def build(spec, out, *, workers: int = 1, executor: str = "process", scheduler: str | None = None,
          progress: bool = True, keep_entries: bool = True, robot=None, wait: float = 0.0) -> BuildReport:
    """Build (or finish building) a library.

    Interrupts: SIGINT (Ctrl-C) or SIGTERM stop the build after the running solves (in every
    local worker); their entries are stored, nothing half-solved ever is, the manifest is marked
    partial (``"complete": false``; :func:`load` warns) and the report says ``INTERRUPTED``.
    Running the same build again resumes it.  With ``executor="dask"`` the work items not yet
    finished are cancelled instead (their entries are solved on resume).  Signals are only
    handled when ``build`` runs in the main thread.

    Only one process builds into a folder at a time (a lock file, ``DIR/.build.lock``, which
    names its holder); a second one waits up to ``wait`` seconds, then raises.

    Parameters
    ----------
    spec : BuildSpec, dict or path
        See :func:`read_spec`.
    out : path
        Library folder (created).  Entries already there are kept (resume).
    workers : int
        Local worker processes (``executor="process"``); ``1`` solves in this process.
    executor : {"process", "dask"}
        ``"dask"`` submits the work items to a dask.distributed scheduler.
    scheduler : str
        The dask scheduler address (``tcp://host:port``), required with ``executor="dask"``.
    progress : bool
        Show a tqdm progress bar (on stderr).
    keep_entries : bool
        Keep ``entries/*.npz`` after packing (``False`` leaves only ``library.npz``).
    robot : Robot, optional
        Overrides the spec's robot (it must have the same name).
    wait : float, s
        How long to wait for another process that holds the folder's lock.

    Returns
    -------
    BuildReport

    Raises
    ------
    LibraryError
        The folder holds another robot's library, or another process holds its lock.
    """
    from .models import load_robot

    t0 = time.perf_counter()
    if not isinstance(spec, BuildSpec):
        spec = read_spec(spec, robot=robot)
    robot = robot if robot is not None else load_robot(spec.robot)
    if robot.name != load_robot(spec.robot).name:
        raise InputError(f"the spec is for robot {spec.robot!r}, the model given is {robot.name!r}")
    if executor not in ("process", "dask"):
        raise InputError(f"executor must be 'process' or 'dask', got {executor!r}")
    if executor == "dask" and not scheduler:
        raise InputError("executor='dask' needs scheduler='tcp://HOST:PORT' (a running dask.distributed scheduler)")
    if int(workers) != workers or workers < 1:
        raise InputError(f"workers must be a positive integer, got {workers!r}")
    folder = pathlib.Path(out)
    if folder.exists() and not folder.is_dir():
        raise InputError(f"--out {folder} is a file, not a library folder")
    folder.mkdir(parents=True, exist_ok=True)
    with _folder_lock(folder, wait=wait, purpose="build-library"), _stop_on_signals():
        report = _build_locked(spec, folder, robot, workers, executor, scheduler, progress, keep_entries)
    return dataclasses.replace(report, wall_time=time.perf_counter() - t0)


def _build_locked(spec: BuildSpec, folder: pathlib.Path, robot, workers: int, executor: str, scheduler,
                  progress: bool, keep_entries: bool) -> BuildReport:
    """:func:`build` once the folder is locked and the stop signals are handled."""
    from tqdm import tqdm

    manifest = None
    if (folder / "manifest.json").exists():
        try:
            manifest = json.loads((folder / "manifest.json").read_text(encoding="utf-8"))
        except ValueError:
            manifest = None
        if not isinstance(manifest, dict):
            manifest = None
        if manifest and manifest.get("robot_fingerprint") != robot.fingerprint():
            raise LibraryError(
                f"{folder} holds a library of another robot description ({manifest.get('robot_name')!r}, "
                f"fingerprint {str(manifest.get('robot_fingerprint'))[:12]}...); choose another --out or delete it"
            )
    order = [t.key for t in spec.tasks]
    entries = _existing(folder, manifest, set(order))
    reused = len(entries)
    todo = [t for t in spec.tasks if t.key not in entries]
    packed = manifest.get("packed") if manifest and manifest.get("packed") and (folder / manifest["packed"]).exists() else None
    # The extras (robot constants) stay vouched for: they cover the robot, which is unchanged.
    extras = dict(manifest.get("extras") or {}) if manifest and isinstance(manifest.get("extras"), dict) else {}
    log.info("library %s: %d trajectories, %d already built, %d to solve", folder, len(order), reused, len(todo))

    chunks = _chunks(spec, todo)
    desc = robot.to_dict()
    cons, sett = spec.constraints.to_dict(), dataclasses.asdict(spec.solver)
    bar = tqdm(total=len(todo), desc=f"build {robot.name}", unit="traj", disable=not progress, file=sys.stderr)
    last_manifest = time.perf_counter()

    def write_manifest(packed_file, region, complete):
        return _write_manifest(folder, spec, robot, entries, order, packed_file, region, complete=complete, extras=extras)

    def record(items):
        nonlocal last_manifest
        for meta, arr in items:
            _write_entry(folder, meta, arr)
            entries[meta["key"]] = (meta, arr)
        bar.update(len(items))
        if time.perf_counter() - last_manifest > 2.0:
            write_manifest(packed, None, False)
            last_manifest = time.perf_counter()

    payloads = [[dataclasses.asdict(t) for t in c] for c in chunks]
    args = (desc, spec.N, cons, sett)
    try:
        if executor == "dask":
            from dask.distributed import Client, as_completed

            with Client(scheduler, timeout="30s") as client:
                futs = [client.submit(_solve_chunk, *args, p, spec.warm_free_time, spec.store_solver_state, pure=False) for p in payloads]
                for fut in as_completed(futs):
                    record(fut.result())
                    if _stop_requested():
                        client.cancel([f for f in futs if not f.done()])
                        break
        elif workers == 1:
            for p in payloads:
                if _stop_requested():
                    break
                record(_solve_chunk(*args, p, spec.warm_free_time, spec.store_solver_state))
        else:
            import multiprocessing

            ctx = multiprocessing.get_context("spawn")  # casadi objects must not be forked mid-use
            shared = ctx.Event()
            with _single_threaded_children(), concurrent.futures.ProcessPoolExecutor(
                    max_workers=int(workers), mp_context=ctx, initializer=_worker_init, initargs=(shared,)) as pool:
                with _signals_ignored():  # the workers are spawned here
                    pending = {pool.submit(_solve_chunk, *args, p, spec.warm_free_time, spec.store_solver_state) for p in payloads}
                while pending:
                    # A short timeout: a stop request reaches the workers within 50 ms.
                    done, pending = concurrent.futures.wait(pending, timeout=0.05, return_when=concurrent.futures.FIRST_COMPLETED)
                    for fut in done:
                        if not fut.cancelled():
                            record(fut.result())
                    if _stop_requested() and not shared.is_set():
                        shared.set()  # workers finish their running solve and return what they have
                        for fut in pending:
                            fut.cancel()
    finally:
        bar.close()
        write_manifest(packed, None, False)

    keys = [k for k in order if k in entries]
    failed = sum(1 for k in keys if not Status(entries[k][0]["status"]).ok)
    built = len(keys) - reused
    if len(keys) < len(order):
        log.warning("library %s: interrupted with %d of %d trajectories built; run the same build again to resume",
                    folder, len(keys), len(order))
        return BuildReport(path=folder, total=len(order), built=built, reused=reused, failed=failed,
                           skipped=len(spec.skipped), wall_time=0.0, status=BuildStatus.INTERRUPTED)
    packed = _pack(folder, keys, [entries[k][1] for k in keys])
    region = _region([entries[k][0] for k in keys], [entries[k][1] for k in keys])
    write_manifest(packed, region, True)
    if not keep_entries and (folder / "entries").is_dir():
        for p in (folder / "entries").glob("*.npz"):
            p.unlink()
        with contextlib.suppress(OSError):  # a leftover temporary file of another process may remain
            (folder / "entries").rmdir()
    log.info("library %s: %d entries (%d failed)", folder, len(keys), failed)
    return BuildReport(path=folder, total=len(order), built=built, reused=reused, failed=failed,
                       skipped=len(spec.skipped), wall_time=0.0)
