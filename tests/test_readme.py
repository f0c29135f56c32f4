"""The README is true: its examples run as written, and its numbers, figures and command reference
are the ones `scripts/readme.py` renders from their sources (benchmark results, run records, the parser)."""

from __future__ import annotations

import importlib.util
import json
import re
from pathlib import Path

import pytest
import yaml
from test_icrl_common import main_inprocess

REPO = Path(__file__).resolve().parent.parent
README = REPO / "README.md"


def readme_script():
    spec = importlib.util.spec_from_file_location("readme_script", REPO / "scripts" / "readme.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def python_blocks() -> list[str]:
    return re.findall(r"```python\n(.*?)```", README.read_text(), re.S)


def test_python_api_example_runs():
    blocks = python_blocks()
    assert len(blocks) == 4
    scope: dict = {}
    exec(compile(blocks[0], str(README), "exec"), scope)
    result, plan, mdp, best = scope["result"], scope["plan"], scope["mdp"], scope["best"]
    assert result.feasible and tuple(result.path) == ("c0", "c4", "c5", "c9")  # the paper's first plan
    assert plan.value == pytest.approx(0.95, abs=1e-9)  # the requirements exactly meet 1 - delta
    # every non-wall cell of the bundled map, in each of 4 directions (lava included, as absorbing
    # states), counted from the layout file with PyYAML, not vcrl: 266 cells, 1064 states
    layout = yaml.safe_load((README.parent / "vcrl" / "envs" / "layouts" / "labyrinth.yaml").read_text())
    cells = sum(ch != "#" for row in layout["map"].splitlines() for ch in row)
    assert mdp.n_states == 4 * cells == 1064
    assert 0.98 < best.infimum < 1.0  # c4's lava room: slip makes 1 impossible within T_c


def test_load_run_example_runs(tmp_path, monkeypatch):
    """The second block on a real run directory at the path it names (the oracle, to be quick)."""
    monkeypatch.chdir(tmp_path)
    rc, _, err = main_inprocess("run", "labyrinth", "--trainer", "optimal", "--out", "runs/s3", "--no-report")
    assert rc == 0, err
    scope: dict = {}
    exec(compile(python_blocks()[1], str(README), "exec"), scope)
    summary = json.loads((tmp_path / "runs" / "s3" / "summary.json").read_text())
    assert summary.pop("schema_version") == 2 and scope["run"].summary == summary  # the reader checks the version
    assert scope["policy"].kind == "greedy" and scope["done"]


def test_transfer_example_runs(tmp_path, monkeypatch):
    """The third block, in a copy of examples/transfer at the path it names (real JAX PPO, about 25 s)."""
    import shutil

    shutil.copytree(REPO / "examples" / "transfer", tmp_path / "examples" / "transfer")
    monkeypatch.chdir(tmp_path)
    scope: dict = {}
    exec(compile(python_blocks()[2], str(README), "exec"), scope)
    rows = scope["record"]["labyrinths"]
    assert [len(r["trained"]) for r in rows] == [3, 1, 2, 0]  # from the labyrinth files' comments
    assert rows[-1]["training_steps"] == 0 and rows[-1]["planned_before_steps"]["value"] >= 0.95
    entry = scope["entry"]
    assert entry.basis == "exact" and entry.trained_in == "transfer-2"  # the lava room trains in labyrinth 2
    assert (tmp_path / "runs" / "tr" / "library" / "library.json").is_file()


def test_executor_example_runs(tmp_path, monkeypatch):
    """The fourth block, in a copy of examples/grid: a real batched run on the process executor, and the
    generated 30 x 30 grid's spec."""
    import shutil

    shutil.copytree(REPO / "examples" / "grid", tmp_path / "examples" / "grid")
    monkeypatch.chdir(tmp_path)
    scope: dict = {}
    exec(compile(python_blocks()[3], str(README), "exec"), scope)
    assert scope["summary"]["status"] == "satisfied"
    lines = [json.loads(x) for x in (tmp_path / "runs" / "g3" / "iterations.jsonl").read_text().splitlines()]
    assert any(len(r["batch"]) == 2 for r in lines)  # loop.batch 2 trained two at once
    assert len(scope["spec"].subsystems) == 12 * 28**2 + 24 * 28 + 8 == 10_088  # the comment's count, by hand


def test_two_setup_commands():
    text = README.read_text()
    assert "make run" in text and "make test" in text


def test_generated_blocks_are_current():
    """Every generated block equals what the script renders now from the committed sources (no drift)."""
    script = readme_script()
    text = README.read_text()
    names = [m["name"] for m in script.BLOCK.finditer(text)]
    assert set(names) == set(script.BLOCKS), "a generated block is missing from the README"
    assert script.render(text) == text, "README.md is stale: run python scripts/readme.py"


def test_figures_were_drawn_from_the_committed_records():
    script = readme_script()
    digest = script.records_digest()
    for name, path in script.FIGURES.items():
        assert script.figure_source(path) == digest, f"{path.name} is stale: run python scripts/readme.py"


def test_committed_records_are_the_benchmarks_seed_0():
    """The figure's run is seed 0 of the ICRL benchmark: same status, steps and guarantee as its table row."""
    script = readme_script()
    row = next(r for r in script.md_tables(script.RESULTS / "icrl-10-seeds.md")[0] if r["seed"] == "0")
    summary = json.loads((script.SEED0 / "summary.json").read_text())
    assert summary["status"] == row["status"]
    assert f"{summary['total_steps']:,}" == row["training steps"]
    guaranteed, exact = row["guaranteed / exact"].split(" / ")
    assert f"{summary['guaranteed_success']:.4f}" == guaranteed and f"{summary['exact_success']:.4f}" == exact


def test_every_command_and_flag_is_documented_with_an_example():
    """Read the parser independently of the script: every flag of every command is in the README's reference."""
    from vcrl.cli import build_parser

    text = README.read_text()
    reference = text[text.index("<!-- generated: commands") : text.index("<!-- end: commands -->")]

    def leaves(prefix, parser):
        subs = [a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction"]
        if not subs:
            yield prefix, parser
            return
        for name, child in subs[0].choices.items():
            yield from leaves(f"{prefix} {name}".strip(), child)

    count = 0
    for name, parser in leaves("", build_parser()):
        section = reference[reference.index(f"**`vcrl {name}`**") :].split("\n\n", 2)[1]
        for action in parser._actions:
            if "--help" in action.option_strings:
                continue
            flag = action.option_strings[-1] if action.option_strings else action.dest
            row = next((line for line in section.splitlines() if line.startswith(f"| `{flag}")), None)
            assert row is not None, f"vcrl {name} {flag} is not documented"
            assert row.rstrip().endswith("` |") and f"vcrl {name.split()[0]}" in row.split("|")[-2], row
            count += 1
    assert count >= 30
