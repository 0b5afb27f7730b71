"""Every notebook in ``notebooks/`` executes headless as a Jupyter user runs it (nbclient, kernel
python3 on this interpreter, the inline backend), shows every figure it draws, is stored with those
figures, and is stored as its generator writes it; the algorithm modules never import matplotlib.

The rules are generic (``notebooks/_nb.py`` states them for authors): a new ``NN_name.ipynb`` with
its ``_make_NN.py`` is covered without editing this file; ``CLAIMS`` adds texts a notebook's
outputs must contain.
"""

from __future__ import annotations

import pathlib
import subprocess
import sys

import nbformat
import pytest

NOTEBOOKS = pathlib.Path(__file__).resolve().parents[1] / "notebooks"
sys.path.insert(0, str(NOTEBOOKS))
import _nb  # noqa: E402  (the notebooks' own builder and checker: one definition of the rules)

STORED = sorted(p.stem for p in NOTEBOOKS.glob("[0-9][0-9]_*.ipynb"))

# notebook -> texts its executed outputs must contain (a text listed n times must occur n times)
CLAIMS = {
    "01_quickstart": ["inside the bounds: True", "qd2 = -6.05 rad/s", "duration 2.5: ACCEPTED"],
    # four costs and three path resolutions converge
    "02_offline_library": ["CONVERGED"] * 7,
    "03_deformation": ["INFEASIBLE", "SOLVED"],
    "04_feasibility": ["TORQUE_LIMIT", "ACCEPTED", "FEASIBLE", "simulated torque ever above the bound: False", "closed loop at the tuned gains above the bound: False"],
    "05_model_vs_measurements": [
        "verdict 'payload'",
        "status: at the noise floor",
        "diagnosis of the fitted model: none",
        "retarget pipeline, nominal model, measured delta: rejected",
        "retarget pipeline, fitted model, measured delta: accepted",
        "fitted model, measured delta:  entry",
    ],
    # the real double pendulum: far above the floor, friction found, the error falls on the other run
    "06_real_robot": ["status: above the noise floor", "verdict 'coulomb_friction", "the error falls on the other run: True"],
}


def _text(nb) -> str:
    outputs = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs]
    return "".join(o.get("text", "") for o in outputs) + "".join(o.get("data", {}).get("text/plain", "") for o in outputs)


def test_every_notebook_has_its_generator():
    generators = sorted(p.stem.removeprefix("_make_") for p in NOTEBOOKS.glob("_make_[0-9][0-9]*.py"))
    assert [s[:2] for s in STORED] == generators
    assert set(CLAIMS) <= set(STORED)


@pytest.mark.parametrize("name", STORED)
def test_stored_notebook_is_current_and_shows_its_figures(name):
    """The stored file holds the generator's cells and, for every cell that draws, its images."""
    check = subprocess.run([sys.executable, f"_make_{name[:2]}.py", "--check"], cwd=NOTEBOOKS, capture_output=True, text=True, check=False)
    assert check.returncode == 0, check.stdout + check.stderr
    stored = nbformat.read(NOTEBOOKS / f"{name}.ipynb", as_version=4)
    assert _nb.check_images(stored) == []


@pytest.mark.parametrize("name", STORED)
def test_notebook_executes_and_shows_its_claims(name):
    stored = nbformat.read(NOTEBOOKS / f"{name}.ipynb", as_version=4)
    nb = nbformat.from_dict(stored)
    for cell in nb.cells:
        if cell.cell_type == "code":
            cell.outputs, cell.execution_count = [], None
    _nb.execute(nb)
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs if o.output_type == "error"]
    assert not errors, errors
    text = _text(nb)
    texts = CLAIMS.get(name, [])
    for t in set(texts):
        assert text.count(t) >= texts.count(t), f"{name}: expected {texts.count(t)} x {t!r} in the outputs"
    assert _nb.check_images(nb) == []
    # the stored outputs are what the notebook shows today: the same images, cell by cell
    assert _nb.cell_images(nb) == _nb.cell_images(stored)


def test_the_image_check_catches_hidden_figures():
    """A closed figure, a figure made without pyplot and not displayed, a pyplot figure displayed
    twice and a non-inline backend each fail the check; a shown figure passes."""
    nb = nbformat.v4.new_notebook(
        cells=[
            nbformat.v4.new_code_cell("import matplotlib.pyplot as plt\nfig, ax = plt.subplots(figsize=(2, 2))\nax.plot([0, 1], [0, 1])"),
            nbformat.v4.new_code_cell("fig, ax = plt.subplots(figsize=(2, 2))\nplt.close(fig)"),
            nbformat.v4.new_code_cell("from matplotlib.figure import Figure\nf = Figure(figsize=(2, 2))\nf.subplots().plot([0, 1])"),
            nbformat.v4.new_code_cell("g = Figure(figsize=(2, 2))\ng.subplots().plot([0, 1])\ndisplay(g)"),
            nbformat.v4.new_code_cell("fig, ax = plt.subplots(figsize=(2, 2))\ndisplay(fig)"),
            nbformat.v4.new_code_cell("import matplotlib\nmatplotlib.use('Agg')"),
            nbformat.v4.new_code_cell("fig = plt.figure(figsize=(2, 2))"),
        ],
        metadata={"kernelspec": {"name": "python3", "display_name": "Python 3", "language": "python"}},
    )
    _nb.execute(nb, timeout=60)
    assert _nb.figure_sites(nb) == [1, 1, 1, 1, 1, 0, 1]
    # the inline backend shows a pyplot figure at the end of its cell, and a displayed Figure
    assert _nb.cell_images(nb)[0] == 1 and _nb.cell_images(nb)[3] == 1
    problems = _nb.check_images(nb)
    assert [p.split(" ")[1] for p in problems] == ["5", "1", "2", "6", "4"], problems


def test_algorithm_modules_never_import_matplotlib():
    mods = "deformopt.models, deformopt.simulate, deformopt.collocation, deformopt.library, deformopt.lte, deformopt.bernstein, deformopt.feasibility, deformopt.tuning, deformopt.retarget, deformopt.validation"
    code = f"import sys, {mods}; sys.exit('matplotlib' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code], check=False).returncode == 0
