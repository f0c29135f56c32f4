"""The README's Python API example runs as written and means what it says."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
import yaml

README = Path(__file__).resolve().parent.parent / "README.md"


def test_python_api_example_runs():
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), re.S)
    assert len(blocks) == 1
    scope: dict = {}
    exec(compile(blocks[0], str(README), "exec"), scope)
    result, plan, mdp = scope["result"], scope["plan"], scope["mdp"]
    assert result.feasible and tuple(result.path) == ("c0", "c4", "c5", "c9")  # the paper's first plan
    assert plan.value == pytest.approx(0.95, abs=1e-9)  # the requirements exactly meet 1 - delta
    # every non-wall cell of the bundled map, in each of 4 directions (lava included, as absorbing
    # states), counted from the layout file with PyYAML, not vcrl: 266 cells, 1064 states
    layout = yaml.safe_load((README.parent / "vcrl" / "envs" / "layouts" / "labyrinth.yaml").read_text())
    cells = sum(ch != "#" for row in layout["map"].splitlines() for ch in row)
    assert mdp.n_states == 4 * cells == 1064


def test_two_setup_commands():
    text = README.read_text()
    assert "make run" in text and "make test" in text
