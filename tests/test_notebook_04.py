"""Execute notebooks/04_feasibility.ipynb headless (nbclient, kernel python3, Agg backend)."""

from __future__ import annotations

import pathlib
import subprocess
import sys


import nbformat  # noqa: E402  (a test dependency: a missing one must fail, not skip)
import nbclient  # noqa: E402

NOTEBOOK = pathlib.Path(__file__).resolve().parents[1] / "notebooks" / "04_feasibility.ipynb"


def test_notebook_04_executes_and_shows_a_sound_accept():
    nb = nbformat.read(NOTEBOOK, as_version=4)
    client = nbclient.NotebookClient(
        nb, timeout=60, kernel_name="python3", resources={"metadata": {"path": str(NOTEBOOK.parent)}}
    )
    client.execute()
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs if o.output_type == "error"]
    assert not errors, errors
    text = "".join(o.get("text", "") for c in nb.cells if c.cell_type == "code" for o in c.outputs)
    assert "TORQUE_LIMIT" in text and "ACCEPTED" in text and "FEASIBLE" in text
    assert "simulated torque ever above the bound: False" in text
    assert "closed loop at the tuned gains above the bound: False" in text


def test_feasibility_modules_never_import_matplotlib():
    code = "import sys, deformopt.feasibility, deformopt.tuning; sys.exit('matplotlib' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code], check=False).returncode == 0
