"""The README is the product's manual: its sections are all there (a truncated write once cut
off half of it and nothing noticed), and the files it names exist."""

from __future__ import annotations

import pathlib
import re

ROOT = pathlib.Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text(encoding="utf-8")


def test_every_section_of_the_manual_is_there_in_order():
    heads = re.findall(r"^## (.+)$", README, flags=re.M)
    must = ["Quick start", "Retarget online", "Robots and models", "Torque feasibility", "Model against measurements", "CLI",
            "Guarantees", "Notebooks", "Benchmarks", "Development"]
    at = [next((k for k, h in enumerate(heads) if h.startswith(m)), None) for m in must]
    assert None not in at, [m for m, k in zip(must, at) if k is None]
    assert at == sorted(at), heads
    bench = README.split("\n## Benchmarks", 1)[1].split("\n## ", 1)[0]
    assert "python benchmarks/run.py" in bench and bench.count("\n|") > 10  # the results table and how to rerun it


def test_the_files_it_names_exist():
    named = set(re.findall(r"\b((?:benchmarks|notebooks|tests|robots|docs)/[\w./-]+\.(?:py|ipynb|toml|png|md))", README))
    assert len(named) > 10
    missing = sorted(p for p in named if not (ROOT / p).exists())
    assert not missing, missing
