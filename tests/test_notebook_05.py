"""Execute notebooks/05_model_vs_measurements.ipynb headless (nbclient, kernel python3, Agg backend)."""

from __future__ import annotations

import pathlib


import nbformat  # noqa: E402  (a test dependency: a missing one must fail, not skip)
import nbclient  # noqa: E402

NOTEBOOK = pathlib.Path(__file__).resolve().parents[1] / "notebooks" / "05_model_vs_measurements.ipynb"


def test_notebook_05_executes_and_the_error_falls():
    nb = nbformat.read(NOTEBOOK, as_version=4)
    client = nbclient.NotebookClient(nb, timeout=120, kernel_name="python3", resources={"metadata": {"path": str(NOTEBOOK.parent)}})
    client.execute()
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs if o.output_type == "error"]
    assert not errors, errors
    text = "".join(o.get("text", "") for c in nb.cells if c.cell_type == "code" for o in c.outputs)
    assert "verdict 'payload'" in text
    assert "status: at the noise floor" in text
    assert "diagnosis of the fitted model: none" in text
    assert "retarget pipeline, nominal model, measured delta: rejected" in text
    assert "one segment: TORQUE_LIMIT" in text and "one segment: ACCEPTED" in text
