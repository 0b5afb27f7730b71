"""Execute notebooks/03_deformation.ipynb headless (nbclient, kernel python3, Agg backend)."""

from __future__ import annotations

import pathlib
import subprocess
import sys


import nbformat  # noqa: E402  (a test dependency: a missing one must fail, not skip)
import nbclient  # noqa: E402

NOTEBOOK = pathlib.Path(__file__).resolve().parents[1] / "notebooks" / "03_deformation.ipynb"


def test_notebook_03_executes_without_errors():
    nb = nbformat.read(NOTEBOOK, as_version=4)
    # jupyter_client replaces a kernelspec's bare "python" by sys.executable, so the kernel
    # runs on this interpreter (the venv with deformopt installed).
    client = nbclient.NotebookClient(
        nb, timeout=60, kernel_name="python3", resources={"metadata": {"path": str(NOTEBOOK.parent)}}
    )
    client.execute()
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs if o.output_type == "error"]
    assert not errors, errors
    text = "".join(o.get("text", "") for c in nb.cells if c.cell_type == "code" for o in c.outputs)
    assert "INFEASIBLE" in text and "SOLVED" in text


def test_algorithm_modules_never_import_matplotlib():
    code = "import sys, deformopt.lte, deformopt.bernstein; sys.exit('matplotlib' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code], check=False).returncode == 0
