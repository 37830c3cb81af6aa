"""The notebooks run against the current code (small sizes), so they cannot rot."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

NOTEBOOKS = sorted((Path(__file__).parent.parent / "notebooks").glob("*.ipynb"))
SMALL = {"SIZE": 160, "FRAMES": 4}
# What each notebook must show, checked on the variables it leaves behind.
EXPECTATIONS = {
    "geometry_and_unroll": lambda ns: ns["error_true"] < ns["error_axis"] / 3,
    "walkthrough": lambda ns: ns["result"].report_html.is_file()
    and set(ns["result"].seconds) == {"poses", "mosaic", "labels", "report"},
}


@pytest.mark.parametrize("notebook", NOTEBOOKS, ids=[n.stem for n in NOTEBOOKS])
def test_notebook_runs(notebook, tmp_path, monkeypatch):
    cells = [c for c in json.loads(notebook.read_text())["cells"] if c["cell_type"] == "code"]
    assert cells, f"{notebook.name} has no code"
    monkeypatch.chdir(tmp_path)
    namespace: dict = {}
    for index, cell in enumerate(cells):
        source = "".join(cell["source"])
        exec(compile(source, f"{notebook.name}[cell {index}]", "exec"), namespace)
        if index == 0:  # the parameter cell
            namespace.update(SMALL)
            namespace["OUT"] = str(tmp_path / "out")
    expectation = EXPECTATIONS.get(notebook.stem)
    assert expectation is None or expectation(namespace)


def test_there_is_a_notebook():
    assert NOTEBOOKS
