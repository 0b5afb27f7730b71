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
