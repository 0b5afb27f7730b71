"""The measurement log: a CSV file of sampled joint positions and torques (issue 7).

Format (UTF-8)
--------------
* Optional leading comment lines ``# key: value`` (metadata, e.g. ``# robot: scara``,
  ``# units: SI``, ``# torque_hold: zoh``).  Comment lines without ``key: value`` are ignored.
* A header row, then one row per sample, comma separated.
* Required columns: ``t`` (s, strictly increasing, uniform or not), ``q1..qn`` (rad),
  ``tau1..taun`` (N m, the torques the drives applied or report), ``n`` = the robot's dof.
* Optional: ``dq1..dqn`` (rad/s), ``ddq1..ddqn`` (rad/s^2); all of a group or none.
* Any other column is kept in :attr:`MeasurementLog.extra` and otherwise ignored.

Real logs as they come (issue 14)
---------------------------------
* Other column names: ``read_log(path, columns={"t": "time", "q": "pos_meas1:2", "tau":
  "tau_meas1:2"})`` (CLI ``--columns t=time,q=pos_meas1:2,tau=tau_meas1:2``).  A group is a list
  of names, ``"prefixA:B"`` for ``prefixA .. prefixB``, or ``"a;b"``.  Groups: ``t``, ``q``,
  ``tau``, ``dq``, ``ddq``; unmapped ones keep the default names.
* gzip-compressed files (``.gz`` or the gzip magic bytes) and a UTF-8 byte-order mark are read.
* Exact duplicate rows (a logger writing a sample twice) are dropped; two different rows with one
  time stamp are an error (which one is right cannot be known).
* Torque spikes: a sample whose torque leaves the running median (9 samples) by more than
  :data:`SPIKE_FACTOR` robust standard deviations and by 6 times the 99th percentile of all
  such deviations (current ripple is torque, not a fault), in a run of at most 3 samples, is
  replaced by that median.  The original values are kept in :attr:`MeasurementLog.cleaning`.
* Time gaps: a step longer than :data:`GAP_FACTOR` median periods splits the log into segments
  (:meth:`MeasurementLog.segments`); every stage processes the segments separately.
* What was done is in :attr:`MeasurementLog.cleaning` (:class:`LogCleaning`) and logged.

Metadata keys deformopt interprets: ``robot`` (a mismatch with the model is an error unless
``force=True``, then a warning) and ``torque_hold``: ``zoh`` (default: each torque sample is held by the drive over the
following sample interval, as in a sampled controller) or ``sample`` (the torque is the value at
the sample instant, e.g. computed from the model).  :mod:`deformopt.validation.compare` uses it.

Derivatives
-----------
When velocities or accelerations are not logged they are estimated from ``q`` by a zero-phase
(centred, symmetric) Savitzky-Golay filter of polynomial order 5 (:data:`POLYORDER`).  Its
half-width ``m`` (samples) follows from the sample period and the noise level, per joint, by
minimising the acceleration error predicted from the log's own spectrum:

    J(m) = 4^2 sum_{f in band} |H_m(f) + (2 pi f)^2|^2 (S(f) - S_n)  +  S_n (N / 2) sum_k c_k(m)^2

``S`` is the periodogram of ``q``, computed as that of ``Delta^2 q`` (Hann taper) divided by the
second difference's gain ``|2 - 2 cos(2 pi f dt)|^2`` (the spectrum of ``q`` itself spans too many
decades for any taper's side lobes).  ``S_n`` is the noise level: the mean over the upper half of
the band (``f > rate / 4``: encoder quantisation and position noise only), from the median of its
exponentially distributed bins.  The motion's band runs from the lowest frequency to the first
five bins in a row that fall below ``20 S_n`` (a white-noise bin exceeds it with probability 2e-9;
isolated tones above the band are noise).  ``c_k(m)`` are the filter's second-derivative
coefficients at the median sample period and ``H_m(f) = sum_k c_k cos(2 pi f k dt)`` their
response (ideal: ``-(2 pi f)^2``): the first term is the filter's bias on the motion, the second
the noise it lets through.  The window grows with the noise and shrinks with the sample period
and with fast motion; it is capped at 0.1 s.  The bias is weighted 4x (16x in power) because it
is systematic: it scales the acceleration like an inertia or torque-gain error that a diagnosis
would "explain" with a spurious effect, while noise only raises the noise floor.  The same window
gives ``qd``.

The position noise ``sigma_q`` (quantisation included; used for the noise floor) comes from fourth
differences of ``q`` (RMS; ``var(Delta^4 e) = 70 sigma^2`` for white ``e``; smooth motion adds
only ``q'''' dt^4``).  Non-uniform time stamps (sample-period jitter above 1e-6 relative) are
handled by local quintic least-squares fits in the actual times over the same number of
neighbours (the Savitzky-Golay filter is their uniform special case; the window follows from the
median period, on a cubic-spline resampling of ``q`` to it), and ``sigma_q`` then from the
residual of such a fit over 17 samples.
"""

from __future__ import annotations

import csv
import enum
import gzip
import logging
import math
import pathlib
import re
from dataclasses import dataclass, field

import numpy as np
from scipy.signal import savgol_coeffs, savgol_filter

from ..errors import LogFormatError

__all__ = [
    "GAP_FACTOR",
    "POLYORDER",
    "SPIKE_FACTOR",
    "DerivativeEstimate",
    "LogCleaning",
    "MeasurementLog",
    "TorqueHold",
    "derivative_windows",
    "estimate_derivatives",
    "parse_columns",
    "position_noise",
    "position_spectrum",
    "read_log",
    "write_log",
]

logger = logging.getLogger(__name__)

POLYORDER = 5
# A filter bias is systematic (it mimics an inertia or gain error), noise is not: weigh it 4x.
_BIAS_WEIGHT = 4.0
_MIN_HALF = 4  # samples: a quintic needs more than 7 points to smooth at all
_NOISE_HALF = 8
_MAX_HALF_SECONDS = 0.1  # s: beyond this the filter would smear the excitation's harmonics
_MIN_SAMPLES = 16
_UNIFORM_JITTER = 1e-6
GAP_FACTOR = 10.0
"""A time step longer than this many median sample periods is a gap between segments."""
SPIKE_FACTOR = 12.0
"""Torque spikes: deviation from the 9-sample running median, in robust standard deviations."""
_SPIKE_RUN = 3
_SPIKE_QUANTILE_FACTOR = 6.0
_META = re.compile(r"^#\s*([A-Za-z0-9_.\-]+)\s*:\s*(.*?)\s*$")


class TorqueHold(enum.Enum):
    """How the logged torque relates to time (the ``torque_hold`` metadata key)."""

    ZOH = "zoh"  # held by the drive over the following sample interval (sampled control)
    SAMPLE = "sample"  # the value at the sample instant


@dataclass(frozen=True, eq=False)
class LogCleaning:
    """What :func:`read_log` did to a log's data (nothing is dropped silently).

    Attributes
    ----------
    columns : dict of str -> tuple of str
        Group (``t``, ``q``, ``tau``, ``dq``, ``ddq``) -> the file's column names used.
    duplicates : tuple of int
        File lines of exact duplicate rows that were dropped.
    spikes : tuple of (int, int, float, float)
        ``(sample, joint (1-based), original torque, replacement)`` per replaced torque sample.
    gaps : tuple of (float, float)
        ``(t_before, t_after)`` of every time gap (s); the log is segmented there.
    max_step : float
        Largest time step in median sample periods (irregular stamps: > 1).
    """

    columns: dict = field(default_factory=dict)
    duplicates: tuple = ()
    spikes: tuple = ()
    gaps: tuple = ()
    max_step: float = 1.0

    def summary(self) -> list[str]:
        """One line per thing done (empty when the log needed nothing)."""
        lines = []
        renamed = {g: c for g, c in self.columns.items() if list(c) != _default_names(g, len(c))}
        if renamed:
            lines.append("columns: " + "; ".join(f"{g} = {', '.join(c)}" for g, c in renamed.items()))
        if self.duplicates:
            lines.append(f"dropped {len(self.duplicates)} exact duplicate row(s) (first at line {self.duplicates[0]})")
        if self.spikes:
            joints = sorted({s[1] for s in self.spikes})
            lines.append(f"replaced {len(self.spikes)} torque spike sample(s) on joint(s) {joints} by the running median")
        if self.gaps:
            lines.append(
                f"{len(self.gaps)} time gap(s) ({', '.join(f'{a:.3f}-{b:.3f} s' for a, b in self.gaps[:4])}{', ...' if len(self.gaps) > 4 else ''}): "
                f"processed as {len(self.gaps) + 1} separate segments"
            )
        if self.max_step > 1.5:
            lines.append(f"irregular time stamps: steps up to {self.max_step:.2f} median periods")
        return lines


def _default_names(group: str, n: int) -> list[str]:
    return ["t"] if group == "t" else [f"{group}{k + 1}" for k in range(n)]


@dataclass(frozen=True, eq=False)
class MeasurementLog:
    """One measurement log (immutable).

    Attributes
    ----------
    t : (N,) array, s
        Strictly increasing sample times.
    q : (N, dof) array, rad
    tau : (N, dof) array, N m
    qd : (N, dof) array or None, rad/s
        Logged velocities (``None`` when the log has no ``dq`` columns).
    qdd : (N, dof) array or None, rad/s^2
        Logged accelerations (``None`` when absent).
    extra : dict of str -> (N,) array
        Other numeric columns, kept but not interpreted.
    metadata : dict of str -> str
        The ``# key: value`` comments.
    source : str
        The file it was read from ("" when built in memory).
    cleaning : LogCleaning
        What reading did to the data (duplicates, spikes, gaps, column mapping).
    """

    t: np.ndarray
    q: np.ndarray
    tau: np.ndarray
    qd: np.ndarray | None = None
    qdd: np.ndarray | None = None
    extra: dict = field(default_factory=dict)
    metadata: dict = field(default_factory=dict)
    source: str = ""
    cleaning: LogCleaning = field(default_factory=LogCleaning)

    def __post_init__(self):
        t = _as_float("t", self.t)
        if t.ndim != 1 or t.size < _MIN_SAMPLES:
            raise LogFormatError(f"a log needs a 1-D time column with at least {_MIN_SAMPLES} samples, got shape {t.shape}")
        n = t.size
        q = _as_float("q", self.q)
        if q.ndim != 2 or q.shape[0] != n or q.shape[1] < 1:
            raise LogFormatError(f"q must have shape ({n}, dof), got {q.shape}")
        dof = q.shape[1]
        arrays = {"t": t, "q": q}
        for name in ("tau", "qd", "qdd"):
            v = getattr(self, name)
            if v is None:
                if name == "tau":
                    raise LogFormatError("a log needs torques tau")
                continue
            a = _as_float(name, v)
            if a.shape != (n, dof):
                raise LogFormatError(f"{name} must have shape ({n}, {dof}) like q, got {a.shape}")
            arrays[name] = a
        for name, a in arrays.items():
            if not np.all(np.isfinite(a)):
                i = int(np.argwhere(~np.isfinite(a))[0][0])
                raise LogFormatError(f"{name} contains NaN or inf (first at sample {i})")
        steps = np.diff(t)
        if np.any(steps <= 0):
            i = int(np.argmax(steps <= 0))
            raise LogFormatError(f"time must be strictly increasing: t[{i + 1}] = {t[i + 1]} <= t[{i}] = {t[i]}")
        for name, a in arrays.items():
            a.setflags(write=False)
            object.__setattr__(self, name, a)
        object.__setattr__(self, "extra", dict(self.extra))
        object.__setattr__(self, "metadata", {str(k): str(v) for k, v in self.metadata.items()})

    @property
    def dof(self) -> int:
        return int(self.q.shape[1])

    @property
    def n_samples(self) -> int:
        return int(self.t.size)

    @property
    def duration(self) -> float:
        """Time span of the log (s)."""
        return float(self.t[-1] - self.t[0])

    @property
    def sample_period(self) -> float:
        """Median sample period (s)."""
        return float(np.median(np.diff(self.t)))

    @property
    def uniform(self) -> bool:
        """True when every sample period equals the median within 1e-6 relative."""
        dt = np.diff(self.t)
        return bool(np.max(np.abs(dt - np.median(dt))) <= _UNIFORM_JITTER * np.median(dt))

    def segments(self) -> list[tuple[int, int]]:
        """``(start, stop)`` sample ranges between time gaps (steps > :data:`GAP_FACTOR` median periods)."""
        cut = np.flatnonzero(np.diff(self.t) > GAP_FACTOR * self.sample_period) + 1
        edges = [0, *cut.tolist(), self.n_samples]
        return list(zip(edges[:-1], edges[1:]))

    @property
    def torque_hold(self) -> TorqueHold:
        """:class:`TorqueHold` from the ``torque_hold`` metadata (default ``ZOH``)."""
        raw = self.metadata.get("torque_hold", TorqueHold.ZOH.value).strip().lower()
        try:
            return TorqueHold(raw)
        except ValueError:
            raise LogFormatError(f"metadata torque_hold: {raw!r}; use 'zoh' or 'sample'") from None

    def save(self, path) -> pathlib.Path:
        """Write the log as CSV in the documented format (see :func:`write_log`)."""
        return _write(path, self)

    def segment(self, start: int, stop: int) -> "MeasurementLog":
        """Samples ``start:stop`` as a new log (metadata kept)."""
        sl = slice(start, stop)
        pick = lambda a: None if a is None else a[sl]  # noqa: E731
        return MeasurementLog(
            t=self.t[sl], q=self.q[sl], tau=self.tau[sl], qd=pick(self.qd), qdd=pick(self.qdd),
            extra={k: v[sl] for k, v in self.extra.items()}, metadata=self.metadata, source=self.source,
            cleaning=self.cleaning,
        )


def _as_float(name, value) -> np.ndarray:
    try:
        return np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise LogFormatError(f"{name} must be numeric") from None


# ------------------------------------------------------------------------------------------------
# reading and writing
# ------------------------------------------------------------------------------------------------
def _joint_columns(header: list[str], prefix: str) -> list[int]:
    """Indices ``k`` (1-based) of columns ``prefix + k`` present in the header."""
    pat = re.compile(rf"^{re.escape(prefix)}([0-9]+)$")
    return sorted(int(m.group(1)) for h in header if (m := pat.match(h)))


_GROUPS = {"q": "q", "tau": "tau", "dq": "qd", "ddq": "qdd"}  # prefix -> MeasurementLog field
_RANGE = re.compile(r"^(.*?)([0-9]+):([0-9]+)$")


def parse_columns(spec) -> dict[str, tuple[str, ...]]:
    """A column mapping -> ``{group: column names}``.

    Parameters
    ----------
    spec : str or mapping
        ``"t=time,q=pos_meas1:2,dq=vel_meas1:2,tau=tau_meas1:2"`` (the CLI form) or a mapping
        ``{group: names}`` where ``names`` is a list, ``"prefixA:B"`` (``prefixA .. prefixB``) or
        ``"a;b"``.  Groups: ``t``, ``q``, ``tau``, ``dq``, ``ddq``.

    Raises
    ------
    LogFormatError
        Unknown group, malformed range, or ``t`` mapped to more than one column.
    """
    if isinstance(spec, str):
        items = {}
        for part in filter(None, (p.strip() for p in spec.split(","))):
            key, eq, value = part.partition("=")
            if not eq or not key.strip() or not value.strip():
                raise LogFormatError(f"columns {spec!r}: {part!r} is not GROUP=COLUMNS, e.g. q=pos_meas1:2")
            items[key.strip()] = value.strip()
        spec = items
    out = {}
    for group, names in dict(spec).items():
        if group not in ("t", *_GROUPS):
            raise LogFormatError(f"columns: unknown group {group!r}; use t, q, tau, dq, ddq")
        if isinstance(names, str):
            m = _RANGE.match(names.strip())
            if m and ";" not in names:
                a, b = int(m.group(2)), int(m.group(3))
                if b < a:
                    raise LogFormatError(f"columns: {group}={names!r}: the range {a}:{b} is empty")
                names = [f"{m.group(1)}{k}" for k in range(a, b + 1)]
            else:
                names = [n.strip() for n in names.split(";") if n.strip()]
        names = tuple(str(n) for n in names)
        if not names or (group == "t" and len(names) != 1):
            raise LogFormatError(f"columns: {group}={names!r}: give {'one column' if group == 't' else 'one column per joint'}")
        out[group] = names
    return out


def _read_text(path: pathlib.Path) -> str:
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise LogFormatError(f"{path}: no such log file") from None
    except IsADirectoryError:
        raise LogFormatError(f"{path}: is a folder, not a log file") from None
    if raw[:2] == b"\x1f\x8b":
        try:
            raw = gzip.decompress(raw)
        except (OSError, EOFError) as exc:
            raise LogFormatError(f"{path}: a damaged gzip file ({exc})") from None
    try:
        return raw.decode("utf-8-sig")  # a byte-order mark is not part of the first column's name
    except UnicodeDecodeError as exc:
        raise LogFormatError(f"{path}: not UTF-8 text ({exc.reason} at byte {exc.start})") from None


def _spikes(tau: np.ndarray) -> tuple[np.ndarray, tuple]:
    """Torque spikes replaced by the running median (module docstring); returns (tau, records)."""
    from scipy.ndimage import median_filter

    med = median_filter(tau, size=(9, 1), mode="nearest")
    dev = tau - med
    sigma = np.median(np.abs(dev), axis=0) / 0.6745
    step = np.median(np.abs(np.diff(tau, axis=0)), axis=0)  # quantised torques: MAD can be zero
    scale = np.maximum(sigma, np.maximum(step, 1e-12 * np.maximum(np.max(np.abs(tau), axis=0), 1e-300)))
    # Drive current ripple makes short dips that are torque, not faults: a spike must also stand
    # 6x above the 99th percentile of the deviations (the DFKI drives: at most 4x).
    limit = np.maximum(SPIKE_FACTOR * scale, _SPIKE_QUANTILE_FACTOR * np.quantile(np.abs(dev), 0.99, axis=0))
    out = tau.copy()
    records = []
    for j in range(tau.shape[1]):
        bad = np.abs(dev[:, j]) > limit[j]
        edges = np.flatnonzero(np.diff(np.concatenate([[0], bad.astype(int), [0]])))
        for a, b in zip(edges[::2], edges[1::2]):
            if b - a > _SPIKE_RUN:
                continue  # a sustained excursion is a torque, not a spike
            for k in range(a, b):
                records.append((int(k), j + 1, float(tau[k, j]), float(med[k, j])))
                out[k, j] = med[k, j]
    return out, tuple(sorted(records))


def read_log(path, robot=None, *, columns=None, force: bool = False) -> MeasurementLog:
    """Read a measurement-log CSV (format in the module docstring), plain or gzip-compressed.

    Parameters
    ----------
    path : str or path-like
    robot : Robot, optional
        When given, the log must have exactly ``robot.dof`` joints, and a ``# robot:`` metadata
        line must name it.
    columns : str or mapping, optional
        Other column names (:func:`parse_columns`), e.g. ``"t=time,q=pos_meas1:2,tau=tau_meas1:2"``.
    force : bool
        Accept a log whose ``# robot:`` names another robot (a warning instead of an error).

    Returns
    -------
    MeasurementLog
        Its :attr:`~MeasurementLog.cleaning` says what was done to the data.

    Raises
    ------
    LogFormatError
        Missing or duplicated columns, ragged rows, non-numeric or NaN cells, non-increasing time,
        a dof that does not match the robot, another robot's log.  The message names the file
        line and the column.
    """
    path = pathlib.Path(path)
    mapping = parse_columns(columns) if columns is not None else {}
    text = _read_text(path)
    lines = text.splitlines()
    metadata: dict[str, str] = {}
    i = 0
    while i < len(lines) and (lines[i].lstrip().startswith("#") or not lines[i].strip()):
        m = _META.match(lines[i].strip())
        if m:
            metadata[m.group(1)] = m.group(2)
        i += 1
    if i >= len(lines):
        raise LogFormatError(f"{path}: no header row (expected t, q1..qn, tau1..taun)")
    header_line = i + 1
    rows = list(csv.reader(lines[i:]))
    header = [h.strip() for h in rows[0]]
    where = f"{path}:{header_line}"
    seen = set()
    for h in header:
        if not h:
            raise LogFormatError(f"{where}: empty column name in the header")
        if h in seen:
            raise LogFormatError(f"{where}: column {h!r} appears twice")
        seen.add(h)
    for group, names in mapping.items():
        absent = [n for n in names if n not in seen]
        if absent:
            raise LogFormatError(f"{where}: columns {group}={','.join(names)}: no column(s) {absent}; the header has {header}")
    t_name = mapping.get("t", ("t",))[0]
    if t_name not in header:
        raise LogFormatError(f"{where}: missing required column 't' (time, s); name another with columns='t=NAME' (CLI --columns t=NAME,q=...,tau=...)")
    if "q" in mapping:
        dof = len(mapping["q"])
    else:
        qk = _joint_columns(header, "q")
        if not qk:
            raise LogFormatError(f"{where}: missing required columns q1..qn (joint positions, rad); name others with columns='q=NAME1:N'")
        dof = max(qk)
    if robot is not None and dof != robot.dof:
        raise LogFormatError(
            f"{where}: the log has {dof} joint position columns but robot {robot.name!r} has {robot.dof} joints; "
            f"use the matching robot or columns q1..q{robot.dof}"
        )
    cols: dict[str, list[int]] = {}
    for prefix in _GROUPS:
        if prefix in mapping:
            names = mapping[prefix]
            if len(names) != dof:
                raise LogFormatError(f"{where}: columns {prefix}= names {len(names)} columns but the log has {dof} joints")
            cols[prefix] = [header.index(n) for n in names]
            continue
        present = _joint_columns(header, prefix)
        if prefix in ("q", "tau") or present:
            want = list(range(1, dof + 1))
            missing = [f"{prefix}{k}" for k in want if k not in present]
            extra = [f"{prefix}{k}" for k in present if k > dof]
            if missing:
                kind = "required" if prefix in ("q", "tau") else "optional group (all or none)"
                raise LogFormatError(f"{where}: missing column(s) {missing} ({kind}; the log has {dof} joints); name others with columns='{prefix}=NAME1:{dof}'")
            if extra:
                raise LogFormatError(f"{where}: column(s) {extra} exceed the {dof} joints given by q1..q{dof}")
            cols[prefix] = [header.index(f"{prefix}{k}") for k in want]
    body = []
    line_of = []
    for k, row in enumerate(rows[1:]):
        line = header_line + 1 + k
        if not row or all(not c.strip() for c in row):
            continue  # blank lines (e.g. a trailing newline) carry no sample
        if row[0].lstrip().startswith("#"):
            raise LogFormatError(f"{path}:{line}: comment lines are allowed only before the header")
        if len(row) != len(header):
            raise LogFormatError(f"{path}:{line}: {len(row)} cells but the header has {len(header)} columns")
        body.append(row)
        line_of.append(line)
    if len(body) < _MIN_SAMPLES:
        raise LogFormatError(f"{path}: {len(body)} samples; a log needs at least {_MIN_SAMPLES}")
    data = np.empty((len(body), len(header)))
    for k, row in enumerate(body):
        for c, cell in enumerate(row):
            try:
                data[k, c] = float(cell)
            except ValueError:
                raise LogFormatError(f"{path}:{line_of[k]}: column {header[c]!r} holds {cell.strip()!r}, not a number") from None
    bad = ~np.isfinite(data)
    if np.any(bad):
        k, c = np.argwhere(bad)[0]
        raise LogFormatError(f"{path}:{line_of[k]}: column {header[c]!r} is {data[k, c]} (NaN/inf are not allowed)")
    # A logger that wrote a sample twice: the copy carries nothing; drop it and say so.
    dup = np.flatnonzero(np.all(data[1:] == data[:-1], axis=1)) + 1
    duplicates = tuple(line_of[k] for k in dup)
    if dup.size:
        keep = np.ones(len(body), bool)
        keep[dup] = False
        data = data[keep]
        line_of = [ln for ln, kp in zip(line_of, keep) if kp]
    t = data[:, header.index(t_name)]
    steps = np.diff(t)
    if np.any(steps <= 0):
        k = int(np.argmax(steps <= 0))
        raise LogFormatError(
            f"{path}:{line_of[k + 1]}: time must be strictly increasing; t = {t[k + 1]} after t = {t[k]} (line {line_of[k]})"
        )
    used = {header.index(t_name)} | {c for v in cols.values() for c in v}
    extra = {header[c]: data[:, c].copy() for c in range(len(header)) if c not in used}
    name = metadata.get("robot")
    if robot is not None and name and name != robot.name:
        if not force:
            raise LogFormatError(f"{path}: the log says '# robot: {name}' but the model is {robot.name!r}; use the matching model, or force=True (CLI --force) to compare anyway")
        logger.warning("%s: log says robot %r, comparing with model %r (forced)", path, name, robot.name)
    tau, spikes = _spikes(data[:, cols["tau"]])
    med = float(np.median(steps))
    gaps = tuple((float(t[k]), float(t[k + 1])) for k in np.flatnonzero(steps > GAP_FACTOR * med))
    cleaning = LogCleaning(
        columns={"t": (t_name,), **{p: tuple(header[c] for c in v) for p, v in cols.items()}},
        duplicates=duplicates,
        spikes=spikes,
        gaps=gaps,
        max_step=float(np.max(steps) / med),
    )
    for line in cleaning.summary():
        logger.info("%s: %s", path, line)
    return MeasurementLog(
        t=t,
        q=data[:, cols["q"]],
        tau=tau,
        qd=data[:, cols["dq"]] if "dq" in cols else None,
        qdd=data[:, cols["ddq"]] if "ddq" in cols else None,
        extra=extra,
        metadata=metadata,
        source=str(path),
        cleaning=cleaning,
    )


def write_log(path, t, q, tau, *, qd=None, qdd=None, extra: dict | None = None, metadata: dict | None = None) -> pathlib.Path:
    """Write a measurement log in the documented CSV format (atomically).

    Parameters
    ----------
    path : str or path-like
    t : (N,) array, s
    q : (N, dof) array, rad
    tau : (N, dof) array, N m
    qd, qdd : (N, dof) arrays, optional
        Written as ``dq1..dqn`` / ``ddq1..ddqn``.
    extra : dict of str -> (N,) array, optional
        Further columns.
    metadata : dict of str -> str, optional
        Written as leading ``# key: value`` lines.

    Returns
    -------
    pathlib.Path
    """
    mlog = MeasurementLog(t=t, q=q, tau=tau, qd=qd, qdd=qdd, extra=extra or {}, metadata=metadata or {})
    return _write(path, mlog)


def _write(path, mlog: MeasurementLog) -> pathlib.Path:
    path = pathlib.Path(path)
    n = mlog.dof
    cols = ["t"] + [f"q{i + 1}" for i in range(n)] + [f"tau{i + 1}" for i in range(n)]
    data = [mlog.t[:, None], mlog.q, mlog.tau]
    for prefix, arr in (("dq", mlog.qd), ("ddq", mlog.qdd)):
        if arr is not None:
            cols += [f"{prefix}{i + 1}" for i in range(n)]
            data.append(arr)
    for k, v in mlog.extra.items():
        v = np.asarray(v, dtype=float)
        if v.shape != mlog.t.shape:
            raise LogFormatError(f"extra column {k!r} must have {mlog.t.size} values, got {v.shape}")
        cols.append(k)
        data.append(v[:, None])
    for k, v in mlog.metadata.items():
        if "\n" in str(v) or not _META.match(f"# {k}: {v}"):
            raise LogFormatError(f"metadata {k!r}: {v!r} cannot be written as a '# key: value' line")
    header = "".join(f"# {k}: {v}\n" for k, v in mlog.metadata.items())
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", encoding="utf-8", newline="") as fh:
        fh.write(header + ",".join(cols) + "\n")
        # 12 significant digits keep encoder steps (~1e-5 rad) and microsecond time stamps exact.
        np.savetxt(fh, np.hstack(data), delimiter=",", fmt="%.12g")
    tmp.replace(path)
    return path


# ------------------------------------------------------------------------------------------------
# derivatives
# ------------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class DerivativeEstimate:
    """Joint velocities and accelerations used to evaluate the model on a log.

    Attributes
    ----------
    qd : (N, dof) array, rad/s
    qdd : (N, dof) array, rad/s^2
    qd_logged, qdd_logged : bool
        Whether the values come from the log (True) or were estimated from ``q``.
    half_width : (dof,) int array
        Savitzky–Golay half-width ``m`` per joint (window ``2m + 1`` samples).
    window : (dof,) array, s
        Window length ``2 m dt``.
    position_noise : (dof,) array, rad
        Estimated standard deviation of the position noise (quantisation included).
    """

    qd: np.ndarray
    qdd: np.ndarray
    qd_logged: bool
    qdd_logged: bool
    half_width: np.ndarray
    window: np.ndarray
    position_noise: np.ndarray


def position_noise(t: np.ndarray, q: np.ndarray, uniform: bool = True) -> np.ndarray:
    """Standard deviation (rad) of the position noise per joint, quantisation included (module docstring)."""
    if uniform:
        # 70 = sum of squared binomial(4, k) weights: var(Delta^4 e) = 70 var(e) for white e.  The
        # RMS, not a median: quantisation makes Delta^4 mostly zero at low speed, yet its error is there.
        d4 = np.diff(q, n=4, axis=0)
        return np.sqrt(np.mean(d4**2, axis=0) / 70.0)
    # Jittered time stamps: the residual of a local quintic over 17 samples (its bias on smooth
    # motion is negligible), corrected for the fit's degrees of freedom.
    m = _NOISE_HALF
    res = np.stack([q[:, j] - _local_poly(t, q[:, j], m, 0) for j in range(q.shape[1])], axis=1)[m:-m]
    return np.sqrt(np.mean(res**2, axis=0) / (1.0 - (POLYORDER + 1) / (2 * m + 1)))


def position_spectrum(q_col: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray, float]:
    """``(f, S, S_n)``: the periodogram of one joint's position (module docstring) and its noise level."""
    # The spectrum of q spans ~12 decades from the motion to the encoder noise, more than any
    # taper's side lobes; that of Delta^2 q (the acceleration) does not.  Dividing by the second
    # difference's gain |2 - 2 cos(w dt)|^2 gives back the spectrum of q.
    d2 = np.diff(q_col, n=2)
    spec = np.abs(np.fft.rfft((d2 - d2.mean()) * np.hanning(d2.size))) ** 2
    f = np.fft.rfftfreq(d2.size, dt)
    gain = (2.0 - 2.0 * np.cos(2 * np.pi * f * dt)) ** 2
    spec[1:] /= gain[1:]
    spec[0] = 0.0
    # Periodogram bins of white noise are exponential: mean = median / ln 2, P(> 20 mean) = 2e-9.
    noise = float(np.median(spec[f > 0.25 / dt])) / np.log(2.0)  # the top half holds only noise
    return f, spec, noise


def _choose_half_width(q_col: np.ndarray, dt: float) -> int:
    n = q_col.size
    max_half = int(max(_MIN_HALF, min((n - 1) // 4, round(_MAX_HALF_SECONDS / dt))))
    f, spec, noise = position_spectrum(q_col, dt)
    above = spec > 20.0 * noise
    # The motion's band ends at the first 5 bins in a row below the threshold (isolated tones
    # above it, e.g. from quantisation, are noise, not motion).
    run = np.convolve(~above, np.ones(5, dtype=int), mode="full")[4:]
    stop = int(np.argmax(run[1:] == 5)) + 1 if np.any(run[1:] == 5) else f.size
    sig = np.flatnonzero(above[:stop])
    sig = sig[sig > 0]
    w = 2 * np.pi * f[sig]
    power = spec[sig] - noise
    best, best_cost = _MIN_HALF, np.inf
    for m in range(_MIN_HALF, max_half + 1):
        c = savgol_coeffs(2 * m + 1, POLYORDER, deriv=2, delta=dt, use="dot")
        k = np.arange(-m, m + 1) * dt
        err = np.cos(np.outer(w, k)) @ c + w * w  # filter's qdd gain on cos(w t) minus the ideal -w^2
        bias = float(np.sum(err**2 * power))
        var = noise * (n / 2) * float(np.dot(c, c))
        cost = _BIAS_WEIGHT**2 * bias + var
        if cost < best_cost:
            best, best_cost = m, cost
    return best


def _local_poly(t: np.ndarray, y: np.ndarray, m: int, deriv: int) -> np.ndarray:
    """Derivative ``deriv`` of a local cubic LS fit over the ``2m + 1`` nearest samples (actual times)."""
    n = t.size
    centre = np.clip(np.arange(n), m, n - 1 - m)
    idx = centre[:, None] + np.arange(-m, m + 1)[None, :]
    scale = float(np.median(np.diff(t))) * max(m, 1)
    tau = (t[idx] - t[:, None]) / scale  # each row: the window around sample i, relative to t_i
    A = tau[..., None] ** np.arange(POLYORDER + 1)
    AtA = np.einsum("nkp,nkr->npr", A, A)
    Aty = np.einsum("nkp,nk->np", A, y[idx])
    coef = np.linalg.solve(AtA, Aty[..., None])[..., 0]
    return coef[:, deriv] * math.factorial(deriv) / scale**deriv


def derivative_windows(mlog: MeasurementLog, half_width=None, *, quick: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """``(half_width, position_noise)`` per joint: the Savitzky-Golay half-widths (samples) and ``sigma_q`` (rad).

    ``half_width``: an int forces it for every joint, a (dof,) array gives it per joint (already
    chosen), ``None`` chooses it.  ``quick``: ``sigma_q`` of a jittered log from fourth
    differences of its cubic-spline resampling to the median period (cheaper than the local fits;
    for a first look).
    """
    if half_width is not None and np.ndim(half_width) == 1:
        return np.asarray(half_width, int), position_noise(mlog.t, mlog.q, mlog.uniform)
    dt = mlog.sample_period
    q_grid = mlog.q
    if not mlog.uniform and (quick or half_width is None):  # the spectrum needs a uniform grid: a cubic spline puts q on one
        from scipy.interpolate import CubicSpline

        q_grid = CubicSpline(mlog.t, mlog.q, axis=0)(mlog.t[0] + dt * np.arange(mlog.n_samples))
    sigma = position_noise(mlog.t, q_grid, True) if quick else position_noise(mlog.t, mlog.q, mlog.uniform)
    if half_width is not None:
        if int(half_width) < 2 or 2 * int(half_width) + 1 > mlog.n_samples:
            raise LogFormatError(f"half_width must be in [2, {(mlog.n_samples - 1) // 2}] samples, got {half_width}")
        return np.full(mlog.dof, int(half_width)), sigma
    return np.array([_choose_half_width(q_grid[:, j], dt) for j in range(mlog.dof)]), sigma


def estimate_derivatives(mlog: MeasurementLog, *, half_width=None) -> DerivativeEstimate:
    """Velocities and accelerations of a log: logged values where present, else estimated.

    Parameters
    ----------
    mlog : MeasurementLog
    half_width : int or (dof,) int array, optional
        Force the Savitzky–Golay half-width (samples); default: chosen per joint from the sample
        period and the position noise (module docstring).

    Returns
    -------
    DerivativeEstimate
    """
    dt = mlog.sample_period
    dof = mlog.dof
    halves, sigma = derivative_windows(mlog, half_width)
    qd = np.empty_like(mlog.q)
    qdd = np.empty_like(mlog.q)
    uniform = mlog.uniform
    for j in range(dof):
        m = int(halves[j])
        if uniform:
            qd[:, j] = savgol_filter(mlog.q[:, j], 2 * m + 1, POLYORDER, deriv=1, delta=dt, mode="interp")
            qdd[:, j] = savgol_filter(mlog.q[:, j], 2 * m + 1, POLYORDER, deriv=2, delta=dt, mode="interp")
        else:
            qd[:, j] = _local_poly(mlog.t, mlog.q[:, j], m, 1)
            qdd[:, j] = _local_poly(mlog.t, mlog.q[:, j], m, 2)
    logger.debug("derivative windows %s samples, position noise %s rad", halves.tolist(), sigma.tolist())
    return DerivativeEstimate(
        qd=mlog.qd if mlog.qd is not None else qd,
        qdd=mlog.qdd if mlog.qdd is not None else qdd,
        qd_logged=mlog.qd is not None,
        qdd_logged=mlog.qdd is not None,
        half_width=halves,
        window=2 * halves * dt,
        position_noise=sigma,
    )
