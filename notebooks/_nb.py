"""The one notebook builder the ``_make_NN.py`` generators share (run a generator to rewrite its notebook)."""

from __future__ import annotations

import pathlib

import nbformat as nbf


class Notebook:
    """Collects markdown and code cells and writes them as a python3-kernel notebook."""

    def __init__(self):
        self.cells = []

    def md(self, text: str) -> None:
        self.cells.append(nbf.v4.new_markdown_cell(text.strip()))

    def code(self, text: str) -> None:
        self.cells.append(nbf.v4.new_code_cell(text.strip()))

    def write(self, name: str) -> pathlib.Path:
        nb = nbf.v4.new_notebook(cells=self.cells, metadata={"kernelspec": {"name": "python3", "display_name": "Python 3", "language": "python"}})
        path = pathlib.Path(__file__).resolve().with_name(name)
        nbf.write(nb, path)
        print("wrote", path)
        return path
