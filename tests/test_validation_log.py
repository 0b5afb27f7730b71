"""The measurement-log CSV: round trip, every bad-input path, derivative estimation."""

from __future__ import annotations

import numpy as np
import pytest

from deformopt import LogFormatError, load_robot
from deformopt.validation import MeasurementLog, TorqueHold, estimate_derivatives, read_log, write_log


def _signal(t, dof):
    """A band-limited joint motion with exact derivatives."""
    w = 2 * np.pi * np.array([0.5, 0.8, 1.1])[:dof]
    q = 0.5 * np.sin(w * t[:, None]) + 0.2 * np.cos(2 * w * t[:, None])
    qd = 0.5 * w * np.cos(w * t[:, None]) - 0.4 * w * np.sin(2 * w * t[:, None])
    qdd = -0.5 * w**2 * np.sin(w * t[:, None]) - 0.8 * w**2 * np.cos(2 * w * t[:, None])
    return q, qd, qdd


def _csv(tmp_path, text, name="log.csv"):
    p = tmp_path / name
    p.write_text(text, encoding="utf-8")
    return p


def _good_rows(n=20, dof=2, dq=False):
    cols = ["t"] + [f"q{i + 1}" for i in range(dof)] + [f"tau{i + 1}" for i in range(dof)] + ([f"dq{i + 1}" for i in range(dof)] if dq else [])
    rows = [",".join(cols)]
    for k in range(n):
        rows.append(",".join(["%g" % (0.001 * k)] + ["%g" % (0.01 * k)] * (len(cols) - 1)))
    return rows


@pytest.mark.parametrize("robot_name", ["scara", "planar3dof"])
def test_round_trip_keeps_every_column_and_metadata(tmp_path, robot_name):
    robot = load_robot(robot_name)
    rng = np.random.default_rng(1)
    t = np.cumsum(rng.uniform(0.5e-3, 1.5e-3, 200))
    q, qd, qdd = _signal(t, robot.dof)
    tau = rng.normal(size=q.shape)
    path = write_log(tmp_path / "a.csv", t, q, tau, qd=qd, qdd=qdd, extra={"temperature": np.full(t.size, 31.5)}, metadata={"robot": robot_name, "units": "SI"})
    back = read_log(path, robot)
    np.testing.assert_allclose(back.t, t, rtol=1e-11)
    for name in ("q", "tau", "qd", "qdd"):
        np.testing.assert_allclose(getattr(back, name), locals()[name], rtol=1e-10, atol=1e-12)
    assert back.extra["temperature"].tolist() == [31.5] * t.size
    assert back.metadata == {"robot": robot_name, "units": "SI"}
    assert back.dof == robot.dof and not back.uniform


def test_optional_groups_and_torque_hold(tmp_path):
    path = _csv(tmp_path, "# robot: scara\n# free comment without a colon-value\n# torque_hold: sample\n" + "\n".join(_good_rows()) + "\n\n")
    mlog = read_log(path)
    assert mlog.qd is None and mlog.qdd is None
    assert mlog.torque_hold is TorqueHold.SAMPLE
    assert mlog.n_samples == 20


BAD = {
    "no header": ("# robot: scara\n", "no header"),
    "missing t": ("x,q1,q2,tau1,tau2\n", "'t'"),
    "missing q": ("t,tau1,tau2\n", "q1..qn"),
    "missing tau2": ("t,q1,q2,tau1\n", "tau2"),
    "duplicate": ("t,q1,q2,tau1,tau2,q1\n", "twice"),
    "partial dq": ("t,q1,q2,tau1,tau2,dq1\n", "dq2"),
    "too many tau": ("t,q1,q2,tau1,tau2,tau3\n", "tau3"),
    "empty name": ("t,q1,,q2,tau1,tau2\n", "empty column"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_headers_name_the_column(tmp_path, case):
    header, expect = BAD[case]
    body = "" if case == "no header" else "\n".join(",".join(["0"] * header.count(",") + ["0"]) for _ in range(20))
    with pytest.raises(LogFormatError, match=expect):
        read_log(_csv(tmp_path, header + body))


@pytest.mark.parametrize(
    "row, cell, expect",
    [
        (5, "abc", r":8: column 'q2' holds 'abc'"),
        (5, "", r":8: column 'q2' holds ''"),
        (5, "nan", r":8: column 'q2' is nan"),
        (5, "inf", r":8: column 'q2' is inf"),
    ],
)
def test_bad_cells_name_line_and_column(tmp_path, row, cell, expect):
    rows = _good_rows()
    parts = rows[row + 1].split(",")
    parts[2] = cell
    rows[row + 1] = ",".join(parts)
    with pytest.raises(LogFormatError, match=expect):
        read_log(_csv(tmp_path, "# robot: scara\n" + "\n".join(rows)))


def test_ragged_row_comment_after_header_and_time_order(tmp_path):
    rows = _good_rows()
    ragged = rows.copy()
    ragged[4] += ",1"
    with pytest.raises(LogFormatError, match=r":5: 6 cells but the header has 5"):
        read_log(_csv(tmp_path, "\n".join(ragged)))
    comment = rows.copy()
    comment.insert(3, "# late comment")
    with pytest.raises(LogFormatError, match="only before the header"):
        read_log(_csv(tmp_path, "\n".join(comment)))
    for bad_t in ("0.004", "0.003"):  # repeated and decreasing time
        back = rows.copy()
        parts = back[6].split(",")
        parts[0] = bad_t
        back[6] = ",".join(parts)
        with pytest.raises(LogFormatError, match=r":7: time must be strictly increasing"):
            read_log(_csv(tmp_path, "\n".join(back)))


def test_dof_mismatch_missing_file_short_log_and_encoding(tmp_path):
    path = _csv(tmp_path, "\n".join(_good_rows(dof=3)))
    with pytest.raises(LogFormatError, match="robot 'scara' has 2 joints"):
        read_log(path, load_robot("scara"))
    with pytest.raises(LogFormatError, match="no such log file"):
        read_log(tmp_path / "absent.csv")
    with pytest.raises(LogFormatError, match="at least 16"):
        read_log(_csv(tmp_path, "\n".join(_good_rows(n=5))))
    (tmp_path / "latin.csv").write_bytes("# robot: caf\xe9\n".encode("latin-1") + "\n".join(_good_rows()).encode())
    with pytest.raises(LogFormatError, match="not UTF-8"):
        read_log(tmp_path / "latin.csv")
    with pytest.raises(LogFormatError, match="torque_hold"):
        read_log(_csv(tmp_path, "# torque_hold: sometimes\n" + "\n".join(_good_rows()))).torque_hold


def test_in_memory_log_is_validated():
    t = np.arange(20) * 1e-3
    q = np.zeros((20, 2))
    with pytest.raises(LogFormatError, match="tau must have shape"):
        MeasurementLog(t=t, q=q, tau=np.zeros((19, 2)))
    with pytest.raises(LogFormatError, match="strictly increasing"):
        MeasurementLog(t=t[::-1], q=q, tau=q)
    bad = q.copy()
    bad[3, 1] = np.nan
    with pytest.raises(LogFormatError, match="qd contains NaN"):
        MeasurementLog(t=t, q=q, tau=q, qd=bad)


@pytest.mark.parametrize("uniform", [True, False])
def test_derivatives_from_quantised_positions(uniform):
    """Estimated qd, qdd of a quantised band-limited motion: errors near the noise-limited level."""
    rng = np.random.default_rng(3)
    dt = 1e-3
    t = np.arange(4000) * dt if uniform else np.cumsum(rng.uniform(0.8 * dt, 1.2 * dt, 4000))
    q, qd, qdd = _signal(t, 2)
    res = 2 * np.pi / 2**17
    mlog = MeasurementLog(t=t, q=np.round(q / res) * res, tau=np.zeros_like(q))
    est = estimate_derivatives(mlog)
    m = int(est.half_width.max())
    inner = slice(m, -m)
    np.testing.assert_allclose(est.position_noise, res / np.sqrt(12), rtol=0.15)
    assert not est.qd_logged and not est.qdd_logged
    # relative to the motion's own scale: 0.1 % in velocity, 1 % in acceleration
    assert np.sqrt(np.mean((est.qd[inner] - qd[inner]) ** 2)) < 1e-3 * np.sqrt(np.mean(qd**2))
    assert np.sqrt(np.mean((est.qdd[inner] - qdd[inner]) ** 2)) < 1e-2 * np.sqrt(np.mean(qdd**2))


def test_window_grows_with_noise():
    rng = np.random.default_rng(4)
    t = np.arange(4000) * 1e-3
    q, _, _ = _signal(t, 2)
    halves = []
    for sigma in (1e-7, 1e-6, 1e-5):
        noisy = q + sigma * rng.standard_normal(q.shape)
        est = estimate_derivatives(MeasurementLog(t=t, q=noisy, tau=np.zeros_like(q)))
        np.testing.assert_allclose(est.position_noise, sigma, rtol=0.1)
        halves.append(int(est.half_width[0]))
    assert halves[0] < halves[1] < halves[2]


# ------------------------------------------------------------------------------------------------
# real logs as they come (issue 14, issue 18 item 4)
# ------------------------------------------------------------------------------------------------
def _real_style_csv(n=400, dt=0.002, seed=0):
    """A log with another robot's column names: (header, rows as arrays)."""
    rng = np.random.default_rng(seed)
    t = dt * np.arange(n)
    q, _, _ = _signal(t, 2)
    tau = np.sin(t[:, None] * [3.0, 5.0]) + 0.01 * rng.standard_normal((n, 2))
    return ["time", "pos_meas1", "pos_meas2", "tau_meas1", "tau_meas2", "temp"], np.column_stack([t, q, tau, np.full(n, 30.0)])


def _write(path, header, data, prefix="", gz=False, bom=False):
    import gzip

    text = prefix + ",".join(header) + "\n" + "\n".join(",".join("%.17g" % v for v in row) for row in data) + "\n"
    raw = (b"\xef\xbb\xbf" if bom else b"") + text.encode("utf-8")
    path.write_bytes(gzip.compress(raw) if gz else raw)
    return path


@pytest.mark.parametrize("gz, bom", [(False, True), (True, False), (True, True)])
def test_column_mapping_gzip_and_byte_order_mark(tmp_path, gz, bom):
    header, data = _real_style_csv()
    path = _write(tmp_path / ("a.csv.gz" if gz else "a.csv"), header, data, gz=gz, bom=bom)
    for columns in ("t=time,q=pos_meas1:2,tau=tau_meas1:2", {"t": "time", "q": ["pos_meas1", "pos_meas2"], "tau": "tau_meas1;tau_meas2"}):
        mlog = read_log(path, columns=columns)
        np.testing.assert_array_equal(mlog.t, data[:, 0])
        np.testing.assert_array_equal(mlog.q, data[:, 1:3])
        np.testing.assert_array_equal(mlog.tau, data[:, 3:5])
        assert list(mlog.extra) == ["temp"] and mlog.cleaning.columns["tau"] == ("tau_meas1", "tau_meas2")
    # the BOM is not part of the first column's name (issue 18: "missing column 't'")
    std = _write(tmp_path / "std.csv", ["t", "q1", "q2", "tau1", "tau2"], data[:, :5], bom=True)
    assert read_log(std).n_samples == data.shape[0]
    with pytest.raises(LogFormatError, match=r"no column\(s\) \['pos_x1'"):
        read_log(path, columns="t=time,q=pos_x1:2,tau=tau_meas1:2")
    with pytest.raises(LogFormatError, match="unknown group 'qq'"):
        read_log(path, columns="qq=pos_meas1:2")
    with pytest.raises(LogFormatError, match="missing required column 't'"):
        read_log(path)


def test_duplicate_rows_are_dropped_and_said_but_conflicting_ones_refused(tmp_path):
    header, data = _real_style_csv()
    dup = np.insert(data, [10, 200, 200], data[[9, 199, 199]], axis=0)
    mlog = read_log(_write(tmp_path / "d.csv", header, dup), columns="t=time,q=pos_meas1:2,tau=tau_meas1:2")
    np.testing.assert_array_equal(mlog.t, data[:, 0])
    assert len(mlog.cleaning.duplicates) == 3 and any("duplicate" in s for s in mlog.cleaning.summary())
    bad = dup.copy()
    bad[10, 3] += 1.0  # same time stamp, another torque: which one is right cannot be known
    with pytest.raises(LogFormatError, match="strictly increasing"):
        read_log(_write(tmp_path / "b.csv", header, bad), columns="t=time,q=pos_meas1:2,tau=tau_meas1:2")


def test_torque_spikes_are_replaced_and_kept_in_the_report(tmp_path):
    header, data = _real_style_csv()
    spiked = data.copy()
    spiked[[50, 51], 3] += 40.0  # a two-sample glitch
    spiked[300, 4] -= 25.0
    spiked[120:140, 3] += 3.0  # a sustained excursion is torque, not a spike
    mlog = read_log(_write(tmp_path / "s.csv", header, spiked), columns="t=time,q=pos_meas1:2,tau=tau_meas1:2")
    assert [(k, j) for k, j, _, _ in mlog.cleaning.spikes] == [(50, 1), (51, 1), (300, 2)]
    assert [orig for _, _, orig, _ in mlog.cleaning.spikes] == [spiked[50, 3], spiked[51, 3], spiked[300, 4]]
    np.testing.assert_allclose(mlog.tau[[50, 51, 300]], data[[50, 51, 300], 3:5], atol=0.1)
    np.testing.assert_array_equal(mlog.tau[120:140, 0], spiked[120:140, 3])
    clean = read_log(_write(tmp_path / "c.csv", header, data), columns="t=time,q=pos_meas1:2,tau=tau_meas1:2")
    assert clean.cleaning.spikes == ()


def test_gaps_segment_the_log(tmp_path):
    header, data = _real_style_csv(n=3000)
    gapped = data.copy()
    gapped[1500:, 0] += 1.0  # a logger pause of 1 s
    mlog = read_log(_write(tmp_path / "g.csv", header, gapped), columns="t=time,q=pos_meas1:2,tau=tau_meas1:2")
    assert mlog.segments() == [(0, 1500), (1500, 3000)]
    assert len(mlog.cleaning.gaps) == 1 and "2 separate segments" in " ".join(mlog.cleaning.summary())


def test_robot_metadata_mismatch_is_an_error_unless_forced(tmp_path):
    path = _csv(tmp_path, "# robot: scara\n" + "\n".join(_good_rows(dof=3)))
    planar = load_robot("planar3dof")
    with pytest.raises(LogFormatError, match="force=True"):
        read_log(path, planar)
    assert read_log(path, planar, force=True).metadata["robot"] == "scara"
