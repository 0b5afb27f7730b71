"""The command line: robots and info (other stages test their own subcommands)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys

from deformopt.cli import main


def test_robots_lists_both(capsys):
    assert main(["robots"]) == 0
    out = capsys.readouterr().out
    assert "planar3dof" in out and "scara" in out


def test_info_prints_parameters_and_limits(capsys):
    assert main(["info", "scara"]) == 0
    out = capsys.readouterr().out
    assert "h11=37.9687" in out and "speed dependent" in out and "984.987" in out


def test_info_json_round_trips(capsys):
    assert main(["info", "planar3dof", "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["dof"] == 3 and data["effects"]["armature"]["inertia"] == [0.3, 0.2, 0.05]
    assert len(data["fingerprint"]) == 64


def test_bad_robot_is_a_one_line_error(capsys):
    assert main(["info", "no_such_robot"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("deformopt info: error: unknown robot") and err.count("\n") == 1


def test_console_script_is_installed():
    exe = shutil.which("deformopt", path=os.pathsep.join([os.path.dirname(sys.executable), os.environ.get("PATH", "")]))
    assert exe, "the console script 'deformopt' is not on PATH: install the project as the README says"
    out = subprocess.run([exe, "robots"], capture_output=True, text=True, check=True).stdout
    assert "scara" in out
    out = subprocess.run([sys.executable, "-m", "deformopt", "robots"], capture_output=True, text=True, check=True).stdout
    assert "scara" in out


# ---- exit codes and one-line errors on every failure path (issue 18) ---------------------------
import pathlib  # noqa: E402

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from deformopt import cli  # noqa: E402
from deformopt import library as L  # noqa: E402


def _library_with(tmp_path: pathlib.Path, edit) -> pathlib.Path:
    """A copy of the shipped SCARA library (entries and extras) with an edited manifest."""
    src = L.load("scara").path
    d = tmp_path / "lib"
    shutil.copytree(src, d, ignore=shutil.ignore_patterns("manifest.json"))
    man = json.loads((src / "manifest.json").read_text())
    edit(man)
    (d / "manifest.json").write_text(json.dumps(man))
    return d


def _folder(tmp: pathlib.Path) -> str:
    (tmp / "a_folder").mkdir(exist_ok=True)
    return str(tmp / "a_folder")


def _file(tmp: pathlib.Path, name: str, text: str) -> str:
    (tmp / name).write_text(text)
    return str(tmp / name)


SPEC = 'robot = "planar3dof"\nN = 8\n[[group]]\nname = "g"\nstarts = [[0.0, 0.3, 0.785]]\ngoals = [[0.1, 0.45, 0.785]]\n'
GOAL = "-0.23,0.56,0.64"

# Every failure path of the CLI that can be reached without a long computation: name -> argv(tmp).
FAILURES = {
    "retarget a folder as robot": lambda t: ["retarget", _folder(t), "--goal", GOAL],
    "retarget a missing robot": lambda t: ["retarget", "no_such_robot", "--goal", GOAL],
    "retarget bad duration": lambda t: ["retarget", "planar3dof", "--goal", GOAL, "--duration", "soon"],
    "retarget no goal": lambda t: ["retarget", "planar3dof"],
    "retarget unknown option": lambda t: ["retarget", "planar3dof", "--goal", GOAL, "--frobnicate"],
    "retarget a folder as library": lambda t: ["retarget", "planar3dof", "--goal", GOAL, "--library", _folder(t)],
    "diagnose a folder as data": lambda t: ["diagnose", "planar3dof", "--data", _folder(t)],
    "compare a folder as data": lambda t: ["compare", "planar3dof", "--data", _folder(t)],
    "compare a missing log": lambda t: ["compare", "planar3dof", "--data", str(t / "missing.csv")],
    "compare an empty log": lambda t: ["compare", "planar3dof", "--data", _file(t, "empty.csv", "")],
    "compare a malformed log": lambda t: ["compare", "planar3dof", "--data", _file(t, "bad.csv", "t,q1\n0,zero\n")],
    "fit a folder as data": lambda t: ["fit", "planar3dof", "--data", _folder(t), "--add", "payload", "--out", str(t / "f.toml")],
    "simulate an unknown effect": lambda t: ["simulate", "planar3dof", "--hidden", "warp:speed=9", "--out", str(t / "log.csv")],
    "info a folder": lambda t: ["info", _folder(t)],
    "library-info unknown status": lambda t: ["library-info", str(_library_with(t, lambda m: m["entries"][0].update(status="exploded")))],
    "library-info no robot_name": lambda t: ["library-info", str(_library_with(t, lambda m: m.pop("robot_name")))],
    "library-info robot_name not a string": lambda t: ["library-info", str(_library_with(t, lambda m: m.update(robot_name=7)))],
    "library-info entries not a list": lambda t: ["library-info", str(_library_with(t, lambda m: m.update(entries={})))],
    "library-info manifest a list": lambda t: ["library-info", str(pathlib.Path(_file(t, "manifest.json", "[]")).parent)],
    "library-info unreadable manifest": lambda t: ["library-info", str(pathlib.Path(_file(t, "manifest.json", "{")).parent)],
    "library-info no library": lambda t: ["library-info", _folder(t)],
    "library-stamp no library": lambda t: ["library-stamp", _folder(t)],
    "constants no library": lambda t: ["constants", "planar3dof", "--library", _folder(t)],
    "build-library a folder as spec": lambda t: ["build-library", "planar3dof", "--spec", _folder(t), "--out", str(t / "o")],
    "build-library a missing spec": lambda t: ["build-library", "planar3dof", "--spec", str(t / "nope.toml"), "--out", str(t / "o")],
    "build-library a file as out": lambda t: ["build-library", "planar3dof", "--spec", _file(t, "s.toml", SPEC), "--out", _file(t, "x", "x")],
    "build-library bad workers": lambda t: ["build-library", "planar3dof", "--spec", _file(t, "s.toml", SPEC), "--out", str(t / "o"), "--workers", "0"],
    "solve bad numbers": lambda t: ["solve", "planar3dof", "--start", "a,b,c", "--goal", GOAL],
    "no command": lambda t: [],
    "unknown command": lambda t: ["frobnicate"],
}


@pytest.mark.parametrize("case", sorted(FAILURES))
def test_every_cli_failure_exits_2_with_one_line_and_no_traceback(case, tmp_path, capsys):
    assert cli.main(FAILURES[case](tmp_path)) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("deformopt") and "error" in lines[0], err


def test_library_info_names_the_bad_entry_and_field(tmp_path, capsys):
    lib = _library_with(tmp_path / "a", lambda m: m["entries"][3].update(status="exploded"))
    key = json.loads((lib / "manifest.json").read_text())["entries"][3]["key"]
    assert cli.main(["library-info", str(lib)]) == 2
    err = capsys.readouterr().err
    assert key in err and "'exploded'" in err and "converged" in err
    lib = _library_with(tmp_path / "b", lambda m: m.pop("robot_name"))
    assert cli.main(["library-info", str(lib)]) == 2
    assert "lacks 'robot_name'" in capsys.readouterr().err


def test_a_bug_exits_2_not_1_and_debug_shows_the_traceback(monkeypatch, capsys):
    from deformopt.cli import robots

    def broken():
        raise TypeError("something deep")

    def interrupted():
        raise KeyboardInterrupt

    monkeypatch.setattr(robots, "shipped_robots", broken)  # what `deformopt robots` calls first
    assert cli.main(["robots"]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and err.count("\n") == 1 and "internal error: TypeError: something deep" in err
    assert cli.main(["robots", "--debug"]) == 2
    err = capsys.readouterr().err
    assert "Traceback" in err and "TypeError: something deep" in err
    monkeypatch.setattr(robots, "shipped_robots", interrupted)
    assert cli.main(["robots"]) == 130
    assert capsys.readouterr().err == "deformopt robots: interrupted\n"


@pytest.mark.parametrize("value, numbers", [
    ("-2.3E-1,0.56,0.64", [-0.23, 0.56, 0.64]),
    ("-inf,0.5,0.6", [-np.inf, 0.5, 0.6]),
    ("-Infinity,-1e+2,+.5", [-np.inf, -100.0, 0.5]),
    ("-.5", [-0.5]),
    ("-7", [-7.0]),
    ("-1.5e3,-nan", [-1500.0, np.nan]),
])
def test_negative_numbers_follow_an_option_directly(value, numbers):
    args = cli.build_parser().parse_args(cli._glue_negative_vectors(["retarget", "planar3dof", "--goal", value, "--goal-vel", value]))
    for text in (args.goal, args.goal_vel):
        np.testing.assert_array_equal([float(v) for v in text.split(",")], numbers)
    args = cli.build_parser().parse_args(cli._glue_negative_vectors(["retarget", "planar3dof", "--goal", "0,0.5,0.6", "--duration", value.split(",")[0]]))
    np.testing.assert_array_equal(args.duration, numbers[0])


def test_options_and_words_are_not_glued():
    glue = cli._glue_negative_vectors
    assert glue(["retarget", "x", "--goal", "-v"]) == ["retarget", "x", "--goal", "-v"]  # an option, not a number
    assert glue(["retarget", "x", "--goal", "-info"]) == ["retarget", "x", "--goal", "-info"]
    assert glue(["retarget", "x", "--goal", "-1,a"]) == ["retarget", "x", "--goal", "-1,a"]
    assert glue(["--", "--goal", "-1"]) == ["--", "--goal", "-1"]


def test_retarget_subprocess_on_a_folder_exits_2_without_traceback(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "deformopt", "retarget", str(tmp_path), "--goal", "-2.3E-1,0.56,0.64"],
                          capture_output=True, text=True)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr and proc.stderr.count("\n") == 1, proc.stderr
