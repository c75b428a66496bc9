"""The notebooks are kept without outputs and read no file the repository does not make
(nbmake executes them as part of the suite: see pyproject's testpaths)."""

import json
import pathlib

import pytest

NOTEBOOKS = sorted((pathlib.Path(__file__).resolve().parents[1] / "notebooks").glob("*.ipynb"))


def test_the_five_notebooks_exist():
    assert [p.name for p in NOTEBOOKS] == ["01_reproduce_paper.ipynb", "02_monte_carlo.ipynb", "03_gradient_tuning.ipynb", "04_real_loop.ipynb",
                                          "05_your_robot.ipynb"]


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_outputs_are_stripped_and_nothing_is_installed(path):
    nb = json.loads(path.read_text())
    for cell in nb["cells"]:
        if cell["cell_type"] == "code":
            assert cell.get("outputs", []) == [] and cell.get("execution_count") is None, f"{path.name}: strip outputs"
            src = "".join(cell["source"])
            assert "pip install" not in src and "open(" not in src
