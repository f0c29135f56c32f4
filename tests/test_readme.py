"""The README's Python API example runs as written and means what it says."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

README = Path(__file__).resolve().parent.parent / "README.md"


def test_python_api_example_runs():
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), re.S)
    assert len(blocks) == 1
    scope: dict = {}
    exec(compile(blocks[0], str(README), "exec"), scope)  # noqa: S102 - our own README
    result, plan, mdp = scope["result"], scope["plan"], scope["mdp"]
    assert result.feasible and tuple(result.path) == ("c0", "c4", "c5", "c9")  # the paper's first plan
    assert plan.value == pytest.approx(0.95, abs=1e-9)  # the requirements exactly meet 1 - delta
    assert mdp.n_states == 1064


def test_two_setup_commands():
    text = README.read_text()
    assert "make run" in text and "make test" in text
