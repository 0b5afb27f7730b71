"""Execute notebooks/02_offline_library.ipynb headless (nbclient, kernel python3, Agg backend)."""

from __future__ import annotations

import pathlib
import subprocess
import sys


import nbformat  # noqa: E402  (a test dependency: a missing one must fail, not skip)
import nbclient  # noqa: E402

NOTEBOOK = pathlib.Path(__file__).resolve().parents[1] / "notebooks" / "02_offline_library.ipynb"


def test_notebook_02_executes_without_errors():
    nb = nbformat.read(NOTEBOOK, as_version=4)
    client = nbclient.NotebookClient(
        nb, timeout=90, kernel_name="python3", resources={"metadata": {"path": str(NOTEBOOK.parent)}}
    )
    client.execute()
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs if o.output_type == "error"]
    assert not errors, errors
    text = "".join(o.get("text", "") for c in nb.cells if c.cell_type == "code" for o in c.outputs)
    assert text.count("CONVERGED") >= 7  # four costs and three path resolutions
    images = sum("image/png" in o.get("data", {}) for c in nb.cells if c.cell_type == "code" for o in c.outputs)
    assert images >= 5


def test_collocation_and_library_never_import_matplotlib():
    code = "import sys, deformopt.collocation, deformopt.library; sys.exit('matplotlib' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code], check=False).returncode == 0
