"""Every notebook executes headless (nbclient, kernel python3 on this interpreter, Agg backend)
and shows what it claims; the algorithm modules never import matplotlib."""

from __future__ import annotations

import pathlib
import subprocess
import sys

import nbclient
import nbformat
import pytest

NOTEBOOKS = pathlib.Path(__file__).resolve().parents[1] / "notebooks"

# notebook -> (timeout per cell in s, texts its outputs must contain, minimum number of figures)
EXPECTED = {
    "01_quickstart": (180, ["inside the bounds: True", "qd2 = -6.05 rad/s", "duration 2.5: ACCEPTED"], 2),
    # four costs and three path resolutions converge
    "02_offline_library": (90, ["CONVERGED"] * 7, 5),
    "03_deformation": (60, ["INFEASIBLE", "SOLVED"], 0),
    "04_feasibility": (
        60,
        ["TORQUE_LIMIT", "ACCEPTED", "FEASIBLE", "simulated torque ever above the bound: False", "closed loop at the tuned gains above the bound: False"],
        0,
    ),
    "05_model_vs_measurements": (
        120,
        [
            "verdict 'payload'",
            "status: at the noise floor",
            "diagnosis of the fitted model: none",
            "retarget pipeline, nominal model, measured delta: rejected",
            "retarget pipeline, fitted model, measured delta: accepted",
            "fitted model, measured delta:  entry",
        ],
        0,
    ),
    # the real double pendulum: far above the floor, friction found, the error falls on the other run
    "06_real_robot": (180, ["status: above the noise floor", "verdict 'coulomb_friction", "the error falls on the other run: True"], 4),
}


def test_every_notebook_is_tested():
    assert sorted(p.stem for p in NOTEBOOKS.glob("*.ipynb")) == sorted(EXPECTED)


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_notebook_executes_and_shows_its_claims(name):
    timeout, texts, figures = EXPECTED[name]
    path = NOTEBOOKS / f"{name}.ipynb"
    nb = nbformat.read(path, as_version=4)
    # jupyter_client replaces a kernelspec's bare "python" by sys.executable, so the kernel runs
    # on this interpreter (the venv with deformopt installed).
    nbclient.NotebookClient(nb, timeout=timeout, kernel_name="python3", resources={"metadata": {"path": str(NOTEBOOKS)}}).execute()
    outputs = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs]
    errors = [o for o in outputs if o.output_type == "error"]
    assert not errors, errors
    text = "".join(o.get("text", "") for o in outputs) + "".join(o.get("data", {}).get("text/plain", "") for o in outputs)
    for t in set(texts):
        assert text.count(t) >= texts.count(t), f"{name}: expected {texts.count(t)} x {t!r} in the outputs"
    assert sum("image/png" in o.get("data", {}) for o in outputs) >= figures


def test_algorithm_modules_never_import_matplotlib():
    mods = "deformopt.models, deformopt.simulate, deformopt.collocation, deformopt.library, deformopt.lte, deformopt.bernstein, deformopt.feasibility, deformopt.tuning, deformopt.retarget, deformopt.validation"
    code = f"import sys, {mods}; sys.exit('matplotlib' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code], check=False).returncode == 0
