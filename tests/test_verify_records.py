"""`vcrl verify` checks the records (issue 28, item 4): every edit of a run directory is caught, by name.

One run is made per module (the optimal trainer on a FrozenLake 4x4 system whose `mid` region is a predicate in a
module of its own: two subsystems, two iterations) and copied for every case.  Records that do not fit each other
or cannot be read exit 2 with one line naming the file and the difference; records that agree with each other but
not with what verify recomputes from the policies and counts exit 1, printing both values ("the run does not
verify"); a run whose records are untouched exits 0.  Every case also checks that nothing on disk changed.

The old verify read neither summary.json nor iterations.jsonl, and compared nothing: each edit below that it could
see at all, it printed and exited 0 ("Theorem 1 holds"), e.g. a summary.json guaranteed value of 0.999 (which the
report then rendered), or an edited predicate module (it rebuilt the regions from the edited predicate, printed a
recomputed value that was not the recorded one, and said "Theorem 1 holds").  The expected values here come from
the records the run wrote, from gymnasium's own FrozenLake transition table with a dynamic programme written in this
file, or from the edits themselves.
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import os
import shutil
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import yaml
from test_cli_run import assert_one_line_error, snapshot
from test_icrl_common import REPO, main_inprocess, run_vcrl, write_yaml

MODULE = "vcrl_test_verify_regions"  # a name no other test imports (in-process runs share sys.modules)
PREDICATE = "def mid(s):\n    return s == 10\n"
SYSTEM = f"""\
name: lake-two
env: {{id: FrozenLake-v1, kwargs: {{map_name: 4x4, is_slippery: true}}}}
model: toy-text
delta: 0.6
initial: start
target: goal
failure: holes
regions:
  start: {{states: [0]}}
  mid: {{predicate: "{MODULE}:mid"}}
  goal: {{states: [15]}}
  holes: {{states: [5, 7, 11, 12]}}
subsystems:
  - {{name: a, entry: start, exit: mid, horizon: 60}}
  - {{name: b, entry: mid, exit: goal, horizon: 60}}
"""


@pytest.fixture(scope="module")
def lake(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("verify-records")
    mods = tmp / "mods"
    mods.mkdir()
    (mods / f"{MODULE}.py").write_text(PREDICATE)
    system = tmp / "lake.yaml"
    system.write_text(SYSTEM)
    sys.path.insert(0, str(mods))
    try:
        run = tmp / "run"
        rc, out, err = main_inprocess("run", system, "--trainer", "optimal", "--out", run, "--no-report", "--json")
        assert rc == 0, err
        summary = json.loads(out)
        assert summary["status"] == "satisfied" and summary["iterations"] == 2  # one iteration per subsystem
        yield SimpleNamespace(run=run, mods=mods, system=system, summary=summary)
    finally:
        sys.path.remove(str(mods))
        sys.modules.pop(MODULE, None)


def copy(lake, tmp_path: Path) -> Path:
    dst = tmp_path / "run"
    shutil.copytree(lake.run, dst)
    return dst


def load(path: Path):
    return json.loads(path.read_text())


def dump(path: Path, obj) -> None:
    path.write_text(json.dumps(obj, indent=2) + "\n")


def lines(run: Path) -> list[dict]:
    return [json.loads(x) for x in (run / "iterations.jsonl").read_text().splitlines()]


def write_lines(run: Path, records: list[dict]) -> None:
    (run / "iterations.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))


def refused(run: Path, *needles: str, command: str = "verify") -> str:
    """`vcrl COMMAND RUN` (in this process) exits 2 with one line holding every needle, and changes nothing."""
    before = snapshot(run)
    args = {"verify": ["verify", run], "report": ["report", run], "resume": ["run", "--resume", run, "--no-report"]}
    rc, out, err = main_inprocess(*args[command])
    line = assert_one_line_error(rc, out, err, *needles)
    assert snapshot(run) == before
    return line


def test_an_untouched_run_verifies(lake):
    rc, out, err = main_inprocess("verify", lake.run, "--json")
    assert rc == 0, err
    v = json.loads(out)
    assert v["verified"] is True and v["mismatches"] == [] and v["theorem1_holds"]
    assert v["records"] == {"sealed": True, "modules": [MODULE]}
    assert v["guaranteed_success"] == pytest.approx(lake.summary["guaranteed_success"], abs=1e-12)
    rc, out, err = main_inprocess("verify", lake.run)
    assert rc == 0 and "the run verifies" in out and "Theorem 1 holds" in out


def test_the_dependencies_are_recorded(lake):
    config = yaml.safe_load((lake.run / "config.yaml").read_text())
    file = lake.mods / f"{MODULE}.py"
    assert config["dependencies"] == {
        "layout_sha256": hashlib.sha256(SYSTEM.encode()).hexdigest(),
        "modules": [{"module": MODULE, "file": str(file), "sha256": hashlib.sha256(PREDICATE.encode()).hexdigest()}],
    }
    assert config["layout"]["text"] == SYSTEM
    assert {"loop.n_train", "layout.text", "dependencies.modules"} <= set(config["seal"])


# ---------------------------------------------------------------- records that do not fit each other: exit 2


def test_summary_guaranteed_value_edited(lake, tmp_path):
    """The issue's repro: the old verify said "Theorem 1 holds" (exit 0) and the report rendered 0.999."""
    run = copy(lake, tmp_path)
    s = load(run / "summary.json")
    s["guaranteed_success"] = 0.999
    dump(run / "summary.json", s)
    for command in ("verify", "report"):
        refused(
            run, "summary.json", "guaranteed_success is 0.999", str(lake.summary["guaranteed_success"]), command=command
        )
    assert not (run / "report.html").exists()


def test_summary_exact_value_edited(lake, tmp_path):
    run = copy(lake, tmp_path)
    s = load(run / "summary.json")
    s["exact_success"] = 0.75
    dump(run / "summary.json", s)
    refused(run, "summary.json", "exact_success is 0.75")


@pytest.mark.parametrize(
    "how, needle",
    [
        ("truncated", "not valid JSON"),
        ("empty", "not valid JSON"),
        ("schema_version 999", "schema version 999"),
    ],
)
def test_summary_unreadable(lake, tmp_path, how, needle):
    run = copy(lake, tmp_path)
    p = run / "summary.json"
    text = p.read_text()
    new = {
        "truncated": text[: len(text) // 2],
        "empty": "",
        "schema_version 999": text.replace('"schema_version": 2', '"schema_version": 999'),
    }
    p.write_text(new[how])
    refused(run, "summary.json", needle)


def test_summary_missing_from_a_finished_run(lake, tmp_path):
    run = copy(lake, tmp_path)
    (run / "summary.json").unlink()
    refused(run, "summary.json is missing", "state.json records the run as satisfied", "--resume")
    rc, _, err = main_inprocess("run", "--resume", run, "--no-report")  # which writes it again, as it was
    assert rc == 0, err
    assert load(run / "summary.json") == load(lake.run / "summary.json")


def test_iterations_truncated_inside_a_line(lake, tmp_path):
    run = copy(lake, tmp_path)
    p = run / "iterations.jsonl"
    text = p.read_text()
    p.write_text(text[: len(text) - 40])
    refused(run, "iterations.jsonl", "line 2", "not valid JSON")


def test_iterations_missing_its_last_line(lake, tmp_path):
    run = copy(lake, tmp_path)
    write_lines(run, lines(run)[:1])  # every line whole: only the count tells
    refused(run, "iterations.jsonl holds 1 iterations, state.json's history 2")


@pytest.mark.parametrize("where", ["empty", "missing"])
def test_iterations_empty_or_missing(lake, tmp_path, where):
    run = copy(lake, tmp_path)
    if where == "empty":
        (run / "iterations.jsonl").write_text("")
        refused(run, "iterations.jsonl", "holds 0 iterations")
    else:
        (run / "iterations.jsonl").unlink()
        refused(run, "iterations.jsonl is missing")


def test_iterations_value_edited_in_an_earlier_line(lake, tmp_path):
    """An earlier line, which no summary value comes from: only state.json's history tells."""
    run = copy(lake, tmp_path)
    records = lines(run)
    old = records[0]["subsystems"]["a"]["exact"]
    records[0]["subsystems"]["a"]["exact"] = 0.5
    write_lines(run, records)
    refused(run, "iteration 1 of iterations.jsonl is not state.json's", "subsystems.a.exact", "0.5", str(old))


def test_last_iteration_value_edited(lake, tmp_path):
    run = copy(lake, tmp_path)
    records = lines(run)
    records[-1]["guaranteed_success"] = 0.999
    write_lines(run, records)
    line = refused(run, "guaranteed_success", "0.999")
    assert "summary.json" in line or "iterations.jsonl" in line
    refused(run, "summary.json", "guaranteed_success", command="report")  # nor can the report render it


def test_policy_byte_flipped(lake, tmp_path):
    run = copy(lake, tmp_path)
    f = run / "policies" / "a-0000050000.npz"
    data = bytearray(f.read_bytes())
    data[len(data) // 2] ^= 0x01
    f.write_bytes(bytes(data))
    for command in ("verify", "resume"):
        refused(run, f.name, "does not match its checksum", command=command)


def test_policy_replaced_by_another_valid_one(lake, tmp_path):
    """b's policy file in a's place: a valid policy file, of the same steps; its checksum is not a's."""
    run = copy(lake, tmp_path)
    shutil.copyfile(run / "policies" / "b-0000050000.npz", run / "policies" / "a-0000050000.npz")
    refused(run, "a-0000050000.npz", "does not match its checksum")


def _rewrite_policy_header(run: Path, name: str, edit) -> None:
    """Rewrite a policy file's header with `edit(meta)`, and its checksum in state.json, as a run recorded by
    another vcrl would have it (a valid file that the run's checkpoint vouches for)."""
    state = load(run / "state.json")
    path = run / "policies" / state["subsystems"][name]["policy_file"]
    with np.load(path, allow_pickle=False) as data:
        arrays = {k: data[k] for k in data.files}
    meta = json.loads(bytes(arrays["__meta__"]).decode())
    edit(meta)
    arrays["__meta__"] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    path.write_bytes(buf.getvalue())
    state["subsystems"][name]["policy_sha256"] = hashlib.sha256(path.read_bytes()).hexdigest()
    dump(run / "state.json", state)


def test_a_run_trained_for_other_entry_sets_is_refused(lake, tmp_path):
    """A run whose policies were trained and certified over other entry sets (as a vcrl before entry sets were
    cut to where subsystems are entered recorded them): verify and --resume refuse it in one line, naming the
    file and both entry sets.  Before, verify compared its p_c with infima over the new sets (a false mismatch,
    exit 1) and a resume went on with sigma* caps of the old sets."""
    run = copy(lake, tmp_path)
    _rewrite_policy_header(run, "b", lambda meta: meta["subsystem"].update(entry=[6, 10]))
    for command in ("verify", "resume"):
        refused(
            run,
            "b-0000050000.npz was trained for entry states 10, 6 of subsystem b",
            "enters it at 10",
            command=command,
        )


def test_a_checkpoint_with_other_sigma_star_caps_is_not_resumed(lake, tmp_path):
    """sigma* caps over other entry sets (or another model) would plan and judge a resumed run on wrong bounds."""
    run = copy(lake, tmp_path)
    state = load(run / "state.json")
    state["subsystems"]["b"]["optimal"] = 0.5
    state["history"][-1]["subsystems"]["b"]["optimal"] = 0.5
    dump(run / "state.json", state)
    write_lines(run, [{"schema_version": 2, **r} for r in state["history"]])
    refused(run, "subsystem b's sigma* cap is 0.5, this vcrl computes", command="resume")


def test_state_json_deleted(lake, tmp_path):
    """Item 6: resume named train.csv, the file the old code happened to read first (here a PPO-like training log
    of two iterations, as the checkpoint's absence leaves it)."""
    run = copy(lake, tmp_path)
    (run / "state.json").unlink()
    (run / "train.csv").write_text("iteration,subsystem,update,loss\n1,a,1,0.5\n2,b,1,0.4\n")
    for command in ("resume", "verify"):
        refused(run, "state.json is missing", "iterations.jsonl and summary.json", command=command)
    (run / "iterations.jsonl").unlink()
    (run / "summary.json").unlink()
    refused(run, "state.json is missing", "train.csv rows of iterations after the first", command="resume")
    # the old message: "train.csv is not a valid training log: row 3 belongs to iteration 2, but the checkpoint
    # is at iteration 0"; one row of the first iteration alone is what a crash before the first checkpoint leaves
    (run / "train.csv").write_text("iteration,subsystem,update,loss\n1,a,1,0.5\n")
    rc, _, err = main_inprocess("run", "--resume", run, "--no-report", "--json")
    assert rc == 0, err


# ---------------------------------------------------------------- config.yaml and what the run was built from


def test_config_loop_value_edited(lake, tmp_path):
    run = copy(lake, tmp_path)
    p = run / "config.yaml"
    p.write_text(p.read_text().replace("n_train: 50000", "n_train: 5000"))
    for command in ("resume", "verify", "report"):
        refused(run, "config.yaml has been edited", "loop.n_train is not the value it was sealed with", command=command)


def test_config_layout_text_edited(lake, tmp_path):
    run = copy(lake, tmp_path)
    p = run / "config.yaml"
    config = yaml.safe_load(p.read_text())
    config["layout"]["text"] = config["layout"]["text"].replace(
        "horizon: 60}\n  - {name: b", "horizon: 70}\n  - {name: b"
    )
    p.write_text(yaml.safe_dump(config, sort_keys=False))
    for command in ("verify", "resume"):
        refused(run, "config.yaml", "layout.text is not the value it was sealed with", command=command)
    # without the seal (deleted with it), the layout text's own sha256 still tells
    del config["seal"]
    p.write_text(yaml.safe_dump(config, sort_keys=False))
    refused(run, "layout.text is not the text the run was built from")


def test_a_runs_config_still_configures_a_new_run(lake, tmp_path):
    """`vcrl run FILE --config runs/X/config.yaml` reuses the settings, seal and dependencies left behind."""
    out = tmp_path / "again"
    rc, _, err = main_inprocess(
        "run", lake.system, "--config", lake.run / "config.yaml", "--out", out, "--no-report", "--json"
    )
    assert rc == 0, err
    old, new = (yaml.safe_load((d / "config.yaml").read_text()) for d in (lake.run, out))
    assert new["trainer"] == "optimal" and new["loop"] == old["loop"] and new["dependencies"] == old["dependencies"]


def test_an_edited_predicate_module_is_refused(lake, tmp_path):
    """In real processes, each with the module dir on PYTHONPATH: the run's module edited (here: a copy of the dir
    with mid's predicate changed) is refused by verify and --resume naming the file; the same bytes elsewhere pass.
    The old verify rebuilt the regions from the edited predicate and said "Theorem 1 holds" (exit 0)."""
    run = copy(lake, tmp_path)
    edited = tmp_path / "edited"
    edited.mkdir()
    (edited / f"{MODULE}.py").write_text(PREDICATE.replace("s == 10", "s in (10, 14)"))
    env = {"PYTHONPATH": f"{REPO}{os.pathsep}{edited}"}
    before = snapshot(run)
    for args in (["verify", run], ["run", "--resume", run, "--no-report"]):
        r = run_vcrl(*args, env=env)
        line = assert_one_line_error(r.returncode, r.stdout, r.stderr, str(edited / f"{MODULE}.py"), "has changed")
        assert str(lake.mods / f"{MODULE}.py") in line  # and the file the run was built with
    assert snapshot(run) == before
    moved = tmp_path / "moved"
    moved.mkdir()
    shutil.copyfile(lake.mods / f"{MODULE}.py", moved / f"{MODULE}.py")
    r = run_vcrl("verify", run, "--json", env={"PYTHONPATH": f"{REPO}{os.pathsep}{moved}"})
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["verified"] is True


# ---------------------------------------------------------------- records that agree, against the recomputation: exit 1


def consistent_edit(run: Path, edit) -> None:
    """Apply `edit(record)` to the last iteration record wherever the run keeps it (state.json's history and
    subsystems, iterations.jsonl, summary.json), so that the records agree with each other."""
    state = load(run / "state.json")
    edit(state["history"][-1], state["subsystems"])
    dump(run / "state.json", state)
    write_lines(run, [{"schema_version": 2, **r} for r in state["history"]])
    summary = load(run / "summary.json")
    edit(summary, summary["subsystems"])
    dump(run / "summary.json", summary)


def does_not_verify(run: Path) -> tuple[dict, str]:
    """verify --json exits 1 with the object (verified false), and the human output says so; nothing changes."""
    before = snapshot(run)
    rc, out, err = main_inprocess("verify", run, "--json")
    assert rc == 1, err
    v = json.loads(out)
    assert v["verified"] is False and v["mismatches"]
    rc, text, err = main_inprocess("verify", run)
    assert rc == 1 and "the run does not verify" in text, err
    assert snapshot(run) == before
    return v, text


def test_a_consistently_edited_guarantee_does_not_verify(lake, tmp_path):
    run = copy(lake, tmp_path)
    truth = lake.summary["guaranteed_success"]

    def edit(record, subsystems):
        record["guaranteed_success"] = 0.999

    consistent_edit(run, edit)
    v, text = does_not_verify(run)
    got = {(m["record"], m["field"]): (m["recorded"], m["recomputed"]) for m in v["mismatches"]}
    for record in ("iterations.jsonl line 2", "summary.json"):
        recorded, recomputed = got[(record, "guaranteed_success")]
        assert recorded == 0.999 and recomputed == pytest.approx(truth, abs=1e-12)
    assert "summary.json: guaranteed_success is 0.999" in text and f"{truth!r}"[:8] in text


@pytest.mark.parametrize(
    "field, value",
    [
        ("guarantee", "the composed system succeeds with probability at least 0.999"),
        ("reason", "certified by hand"),
        ("estimation_steps", 5),
        ("policy.kind", "sampling"),
        ("subsystems.b.lower_bound", 0.987654),
    ],
)
def test_a_summary_value_edited_alone_does_not_verify(lake, tmp_path, field, value):
    """Fields the summary copies from state.json (no other record holds them): verify writes the summary finish()
    would write from the checkpoint and compares it leaf by leaf.  Before, each of these verified (exit 0) and the
    report rendered the edited text or number."""
    run = copy(lake, tmp_path)
    summary = load(run / "summary.json")
    *path, key = field.split(".")
    node = summary
    for k in path:
        node = node[k]
    node[key] = value
    dump(run / "summary.json", summary)
    v, _ = does_not_verify(run)
    assert ("summary.json", field) in {(m["record"], m["field"]) for m in v["mismatches"]}, v["mismatches"]


def _planned_edit(field: str, value):
    def edit(record, subsystems):
        if field == "optimal":  # sigma* of b, wherever it is recorded
            for where in (subsystems, record.get("subsystems", {})):
                where["b"]["optimal"] = value
            if "optimality_ratio" in subsystems["b"]:
                subsystems["b"]["optimality_ratio"] = subsystems["b"]["exact"] / value
        elif field == "empirical_success.successes":
            record["empirical_success"]["successes"] = value
        else:
            record[field] = value

    return edit


@pytest.mark.parametrize(
    "field, value, where",
    [
        ("predicted_success", 0.99, "iterations.jsonl line 2"),
        ("planned_success", 0.99, "iterations.jsonl line 2"),
        ("empirical_success.successes", 100, "iterations.jsonl line 2"),
        ("optimal", 0.97, "state.json"),
    ],
)
def test_a_consistently_edited_planned_value_does_not_verify(lake, tmp_path, field, value, where):
    """Edited alike in state.json, iterations.jsonl and summary.json, so the records agree: the predicted and
    planned success are recomputed from the exact infima and means, the last composite check by its own seed,
    sigma* on the model.  Before, all four verified."""
    run = copy(lake, tmp_path)
    consistent_edit(run, _planned_edit(field, value))
    v, _ = does_not_verify(run)
    fields = {(m["record"], m["field"]) for m in v["mismatches"]}
    name = "subsystems.b.optimal" if field == "optimal" else field
    assert (where, name) in fields, v["mismatches"]


def test_a_consistently_edited_status_does_not_verify(lake, tmp_path):
    """A satisfied run recorded as budget_exhausted (state.json and summary.json): its budget is not spent."""
    run = copy(lake, tmp_path)
    for name in ("state.json", "summary.json"):
        record = load(run / name)
        record["status"] = "budget_exhausted"
        dump(run / name, record)
    v, _ = does_not_verify(run)
    assert ("state.json", "reason") in {(m["record"], m["field"]) for m in v["mismatches"]}


def test_a_consistently_edited_exact_infimum_does_not_verify(lake, tmp_path):
    run = copy(lake, tmp_path)
    truth = lake.summary["subsystems"]["a"]["exact"]

    def edit(record, subsystems):
        subs = record["subsystems"] if "subsystems" in record else subsystems
        for where in (subs, subsystems):
            where["a"]["exact"] = truth + 0.01
            if "optimality_ratio" in where["a"]:
                where["a"]["optimality_ratio"] = where["a"]["exact"] / where["a"]["optimal"]

    consistent_edit(run, edit)
    v, _ = does_not_verify(run)
    fields = {(m["record"], m["field"]) for m in v["mismatches"]}
    assert {("state.json", "subsystems.a.exact"), ("iterations.jsonl line 2", "subsystems.a.exact")} <= fields
    assert ("summary.json", "subsystems.a.exact") in fields
    assert all(
        m["recomputed"] == pytest.approx(truth, abs=1e-12)
        for m in v["mismatches"]
        if m["field"] == "subsystems.a.exact"
    )


def test_another_valid_policy_with_its_checksum_does_not_verify(lake, tmp_path):
    """b's policy table saved as a's, a's checksum in state.json updated: every file reads, the recomputed infimum
    of a is not the recorded one."""
    run = copy(lake, tmp_path)
    a, b = (run / "policies" / f"{n}-0000050000.npz" for n in "ab")
    with np.load(a) as za, np.load(b) as zb:
        arrays = {"leaf_00000": zb["leaf_00000"], "__meta__": za["__meta__"]}
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    a.write_bytes(buf.getvalue())
    state = load(run / "state.json")
    state["subsystems"]["a"]["policy_sha256"] = hashlib.sha256(a.read_bytes()).hexdigest()
    dump(run / "state.json", state)
    v, _ = does_not_verify(run)
    exact_a = [m for m in v["mismatches"] if m["field"] == "subsystems.a.exact"]
    assert {m["record"] for m in exact_a} == {"state.json", "iterations.jsonl line 2", "summary.json"}
    assert all(m["recorded"] == lake.summary["subsystems"]["a"]["exact"] for m in exact_a)
    assert all(m["recomputed"] < m["recorded"] - 0.1 for m in exact_a)  # b's policy walks a's way worse (0.68, 0.91)


# ---------------------------------------------------------------- rollouts mode: the passing attempt's own route

ROUTES = """\
name: open-lake
env: {id: FrozenLake-v1, kwargs: {desc: [SFFFFFFF, FFFFFFFF, FFFFFFFF, FFFFFFFF, FFFFFFFF, FFFFFFFF, FFFFFFFF, FFFFFFFG], is_slippery: true}}
model: toy-text
delta: 0.3
initial: start
target: goal
regions:
  start: {states: [0]}
  corner: {states: [7]}
  ring1: {states: [1, 8]}
  ring2: {states: [2, 9, 16]}
  goal: {states: [63]}
subsystems:
  - {name: a, entry: start, exit: corner, horizon: 70}
  - {name: b, entry: corner, exit: goal, horizon: 70}
  - {name: c, entry: start, exit: ring1, horizon: 2000}
  - {name: d, entry: ring1, exit: ring2, horizon: 2000}
  - {name: e, entry: ring2, exit: goal, horizon: 2000}
"""


def reach(P: dict, table: np.ndarray, exit: set[int], horizon: int) -> np.ndarray:
    """P(reach `exit` within `horizon` steps) from every state of a toy-text environment under `table`, by
    backward induction on gymnasium's own transition table (a terminal state other than an exit fails)."""
    n = len(P)
    terminal = {t for s in P for a in P[s] for p, t, _, done in P[s][a] if done and p > 0}
    v = np.array([1.0 if s in exit else 0.0 for s in range(n)])
    for _ in range(horizon):
        new = np.zeros(n)
        for s in range(n):
            if s in exit:
                new[s] = 1.0
            elif s not in terminal:
                new[s] = sum(table[s, a] * sum(p * v[t] for p, t, _, _ in P[s][a]) for a in P[s])
        v = new
    return v


@pytest.fixture(scope="module")
def open_lake(tmp_path_factory):
    """A rollouts-mode run on a tabular model: route a-b certified by one passing attempt; c, d, e never trained."""
    tmp = tmp_path_factory.mktemp("open-lake")
    system = tmp / "routes.yaml"
    system.write_text(ROUTES)
    cfg = write_yaml(tmp / "cfg.yaml", {"loop": {"estimator": "rollouts"}})
    out = tmp / "run"
    rc, stdout, err = main_inprocess(
        "run", system, "--trainer", "optimal", "--config", cfg, "--out", out, "--no-report", "--json"
    )
    assert rc == 0, err
    s = json.loads(stdout)
    passing = [a for r in lines(out) for a in r["certifications"] if a["passed"]]
    assert s["status"] == "satisfied" and len(passing) == 1 and passing[0]["route"] == ["a", "b"] == s["path"]
    return SimpleNamespace(run=out, summary=s, passing=passing[0])


def test_rollouts_verify_evaluates_the_passing_attempts_route(open_lake):
    """Route a-b (two subsystems) is planned first, trained and certified; c-d-e is never trained, but its uniform
    policies succeed almost surely (T = 2000 on an open lake).  The old verify replanned from exact infima of every
    subsystem, untrained ones included, and evaluated c-d-e: exact 0.9984 against a-b's certificate (see the negative
    control below).  Now the route and exact success are the passing attempt's."""
    import gymnasium

    out = open_lake.run
    rc, text, err = main_inprocess("verify", out, "--json")
    assert rc == 0, err
    v = json.loads(text)
    assert v["verified"] and v["route"] == ["a", "b"]
    assert v["guaranteed_success"] == open_lake.passing["value"]

    env = gymnasium.make("FrozenLake-v1", desc=yaml.safe_load(ROUTES)["env"]["kwargs"]["desc"], is_slippery=True)
    P = env.unwrapped.P
    tables = {}
    for n in "ab":
        with np.load(next((out / "policies").glob(f"{n}-*.npz"))) as z:
            tables[n] = np.asarray(z["leaf_00000"], dtype=np.float64)
    # a's only exit state is b's only entry state: the composite succeeds with sigma_a(0) * sigma_b(7)
    oracle = reach(P, tables["a"], {7}, 70)[0] * reach(P, tables["b"], {63}, 70)[7]
    assert v["exact_success"] == pytest.approx(oracle, abs=1e-9)
    assert v["theorem1_holds"] and oracle >= v["guaranteed_success"]
    # negative control: with uniform policies, c-d-e's infima multiply to more than a-b's exact success, so a
    # replan from exact infima (the old verify) chose c-d-e and reported its exact success instead
    uniform = np.full((64, 4), 0.25)
    cde = (
        reach(P, uniform, {1, 8}, 2000)[0]
        * min(reach(P, uniform, {2, 9, 16}, 2000)[[1, 8]])
        * min(reach(P, uniform, {63}, 2000)[[2, 9, 16]])
    )
    assert cde > oracle + 0.02


def test_a_certificate_forged_at_a_lower_confidence_does_not_verify(open_lake, tmp_path):
    """a's per-state confidence set to 0.5 in the passing attempt, its bound, the attempt's value and the guarantee
    recomputed to match, everywhere the run keeps them: every count adds up, but the alpha ledger does not (the
    attempt's alpha_1 = 0.05 * 6 / pi^2, shared by its two fresh subsystems, gives each 1 - alpha_1 / 2)."""
    from scipy.stats import beta

    run = tmp_path / "run"
    shutil.copytree(open_lake.run, run)
    state = load(run / "state.json")
    attempt = state["history"][-1]["certifications"][-1]
    a, b = attempt["subsystems"]["a"], attempt["subsystems"]["b"]
    a["confidence"] = 0.5
    a["bound"] = float(min(beta.ppf(0.5, k, n - k + 1) for k, n in zip(a["successes"], a["trials"])))
    attempt["value"] = a["bound"] * b["bound"]  # single-state entries in a chain: the HLM value is the product
    state["history"][-1]["guaranteed_success"] = state["certified"] = attempt["value"]
    dump(run / "state.json", state)
    write_lines(run, [{"schema_version": 2, **r} for r in state["history"]])
    summary = load(run / "summary.json")
    summary["guaranteed_success"] = attempt["value"]
    dump(run / "summary.json", summary)
    assert attempt["value"] > open_lake.passing["value"]  # the forgery claims more
    v, _ = does_not_verify(run)
    share = 0.05 * 6 / math.pi**2 / 2
    (m,) = [m for m in v["mismatches"] if m["field"] == "subsystems.a.confidence"]
    assert m["recorded"] == 0.5 and m["recomputed"] == pytest.approx(1 - share, abs=1e-12)
    assert m["record"] == f"iterations.jsonl line {len(state['history'])}, certification attempt 1"


@pytest.mark.parametrize("digest", ["12e4567890123456", "1234567890123456", "0e00000000000000", "9E99999999999999"])
def test_seal_digests_that_look_like_numbers_read_back_as_written(digest):
    """A sha256 prefix of digits and one e reads as an exponent float in YAML 1.2 (vcrl.yamlio), where PyYAML's
    safe_dump (YAML 1.1) leaves it unquoted: each sealed key has probability 14 (1/16) (10/16)^15 = 7.6e-4 of such
    a digest, so a layout run's config.yaml (56 keys) was refused about once in 25 runs ("seal.created must be
    16 hexadecimal digits, got inf").  vcrl's dumper quotes it."""
    from vcrl import yamlio
    from vcrl.rundir import config_text

    if "e" in digest.lower():  # the bug the dumper fixes: PyYAML's own dump reads back as a number
        assert not isinstance(yamlio.load(yaml.safe_dump({"k": digest}))["k"], str)
    assert yamlio.load(yamlio.dump({"k": digest})) == {"k": digest}
    text = config_text({"vcrl_version": "0", "a": {"b": digest}})
    assert yamlio.load(text)["a"]["b"] == digest
