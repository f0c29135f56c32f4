"""Versioned run records: real outputs validate against docs/schemas, and other versions are refused cleanly.

config.yaml, state.json, every line of iterations.jsonl, summary.json and
the policy files carry `schema_version`; a run directory of another version,
including a real one written by vcrl 0.1.0 before records were versioned
(tests/data/run-schema1), gives one line and exit 2 in every command, and
nothing on disk changes.  train.csv holds the learner's diagnostics.
"""

from __future__ import annotations

import csv
import json
import math
import shutil

import numpy as np
import pytest
import yaml
from test_cli_run import assert_one_line_error, snapshot
from test_icrl_common import (
    DATA,
    TWO_ROOMS,
    main_inprocess,
    read_iterations,
    read_state,
    read_summary,
    validate,
    write_yaml,
)

OLD_RUN = DATA / "run-schema1"
SMALL_LOOP = {"n_train": 1000, "n_max": 5000, "rollouts": 20, "estimate_rollouts": 20}


def policy_meta(path) -> dict:
    with np.load(path) as z:
        return json.loads(bytes(z["__meta__"]).decode())


@pytest.fixture(scope="module")
def optimal_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("records")
    cfg = write_yaml(tmp / "c.yaml", {"loop": SMALL_LOOP})
    out = tmp / "run"
    rc, stdout, stderr = main_inprocess(
        "run", TWO_ROOMS, "--trainer", "optimal", "--out", out, "--config", cfg, "--json", "--no-report"
    )
    assert rc == 0, stderr
    return out, json.loads(stdout)


def test_every_record_validates_against_its_schema(optimal_run):
    out, printed = optimal_run
    config = yaml.safe_load((out / "config.yaml").read_text())
    validate(config, "config")
    assert config["schema_version"] == 2
    summary = read_summary(out)  # validated against summary.schema.json
    validate(summary, "summary")
    assert summary == printed and summary["schema_version"] == 2
    state = read_state(out)
    assert state["schema_version"] == 2
    lines = read_iterations(out)
    assert len(lines) == summary["iterations"] >= 1
    files = sorted((out / "policies").glob("*.npz"))
    assert files
    for f in files:
        meta = policy_meta(f)
        validate(meta, "policy")
        assert meta["schema_version"] == 2 and meta["algorithm"] == "optimal"


def test_schemas_reject_what_they_should():
    """Negative controls: a record of another version, or with a misspelt field, fails validation."""
    import jsonschema

    summary = json.loads((OLD_RUN / "summary.json").read_text())  # version 1: no schema_version
    with pytest.raises(jsonschema.ValidationError, match="schema_version"):
        validate(summary, "summary")
    with pytest.raises(jsonschema.ValidationError):
        validate({**summary, "schema_version": 2, "statuss": "satisfied"}, "summary")
    with pytest.raises(jsonschema.ValidationError):
        validate({**summary, "schema_version": 3}, "summary")


def test_config_records_every_resolved_value(optimal_run):
    out, _ = optimal_run
    loop = yaml.safe_load((out / "config.yaml").read_text())["loop"]
    assert {k: loop[k] for k in SMALL_LOOP} == SMALL_LOOP
    assert loop["seed"] == 0 and loop["estimator"] == "exact"


@pytest.mark.parametrize("command", ["verify", "report", "resume"])
def test_a_run_written_before_versioning_is_refused(tmp_path, command):
    run = tmp_path / "old"
    shutil.copytree(OLD_RUN, run)
    before = snapshot(run)
    args = {"verify": ["verify", run], "report": ["report", run], "resume": ["run", "--resume", run]}[command]
    rc, out, err = main_inprocess(*args)
    line = assert_one_line_error(rc, out, err, "schema version 1", "before run records were versioned")
    assert str(run) in line
    assert snapshot(run) == before


@pytest.mark.parametrize("record", ["config.yaml", "state.json", "summary.json", "iterations.jsonl"])
def test_a_record_of_a_newer_version_is_refused(optimal_run, tmp_path, record):
    src, _ = optimal_run
    run = tmp_path / "new"
    shutil.copytree(src, run)
    p = run / record
    p.write_text(
        p.read_text()
        .replace('"schema_version": 2', '"schema_version": 7')
        .replace("schema_version: 2", "schema_version: 7")
    )
    before = snapshot(run)
    command = ["report", run] if record in ("summary.json", "iterations.jsonl") else ["verify", run]
    rc, out, err = main_inprocess(*command)
    assert_one_line_error(rc, out, err, "schema version 7", record)
    assert snapshot(run) == before


def test_a_policy_file_of_another_version_is_refused(optimal_run, tmp_path):
    src, _ = optimal_run
    run = tmp_path / "pol"
    shutil.copytree(src, run)
    f = sorted((run / "policies").glob("*.npz"))[0]
    with np.load(f) as z:
        arrays = {k: z[k] for k in z.files}
    meta = json.loads(bytes(arrays["__meta__"]).decode())
    arrays["__meta__"] = np.frombuffer(json.dumps({**meta, "schema_version": 5}).encode(), dtype=np.uint8)
    np.savez(f, **arrays)
    # a consistent directory of another version: its checksum in state.json is that of the rewritten file
    import hashlib

    state = json.loads((run / "state.json").read_text())
    for rec in state["subsystems"].values():
        if rec["policy_file"] == f.name:
            rec["policy_sha256"] = hashlib.sha256(f.read_bytes()).hexdigest()
    (run / "state.json").write_text(json.dumps(state))
    before = snapshot(run)
    rc, out, err = main_inprocess("verify", run)
    assert_one_line_error(rc, out, err, "schema version 5", f.name)
    assert snapshot(run) == before


# ---------------------------------------------------------------- train.csv

SMALL_PPO = {"n_envs": 4, "n_steps": 32, "n_epochs": 2, "minibatch_size": 64}
DIAGNOSTICS = ("loss", "policy_loss", "value_loss", "entropy", "approx_kl", "clip_fraction", "explained_variance")


def test_train_csv_has_one_row_per_ppo_update(tmp_path):
    cfg = write_yaml(tmp_path / "c.yaml", {"ppo": SMALL_PPO, "loop": {**SMALL_LOOP, "n_train": 512, "n_max": 1024}})
    out = tmp_path / "ppo"
    rc, _, stderr = main_inprocess("run", TWO_ROOMS, "--out", out, "--config", cfg, "--no-report", "--json")
    assert rc == 0, stderr
    with open(out / "train.csv") as f:
        rows = list(csv.DictReader(f))
    lines = read_iterations(out)
    per_update = 4 * 32
    # every iteration's training appears as ceil(steps / rollout) rows, numbered 1..n, with its subsystem
    for line in lines:
        mine = [r for r in rows if int(r["iteration"]) == line["iteration"]]
        assert len(mine) == math.ceil(line["steps_trained"] / per_update)
        assert [int(r["update"]) for r in mine] == list(range(1, len(mine) + 1))
        assert {r["subsystem"] for r in mine} == {line["trained"]}
    assert len(rows) == sum(math.ceil(line["steps_trained"] / per_update) for line in lines)
    for r in rows:
        for k in DIAGNOSTICS:
            assert k in r, k
        assert 0.0 <= float(r["clip_fraction"]) <= 1.0
        assert float(r["entropy"]) <= math.log(3) + 1e-6  # three actions
        assert float(r["approx_kl"]) >= -1e-6  # (r - 1) - log r >= 0


def test_a_runs_config_yaml_is_accepted_by_config_and_reproduces_the_run(optimal_run, tmp_path):
    from test_icrl_common import assert_same_run

    src, _ = optimal_run
    loop = yaml.safe_load((src / "config.yaml").read_text())["loop"]
    assert loop["delta"] == 0.1 and loop["budget"] == 12 * SMALL_LOOP["n_max"]  # resolved, not null
    out = tmp_path / "again"
    rc, stdout, stderr = main_inprocess(
        "run", TWO_ROOMS, "--trainer", "optimal", "--out", out, "--config", src / "config.yaml", "--json", "--no-report"
    )
    assert rc == 0, stderr
    assert_same_run(src, out)


@pytest.mark.parametrize("command", ["verify", "resume"])
def test_a_checkpoint_whose_fields_do_not_fit_is_refused(optimal_run, tmp_path, command):
    src, _ = optimal_run
    run = tmp_path / "bad"
    shutil.copytree(src, run)
    state = json.loads((run / "state.json").read_text())
    state["iteratoin"] = state.pop("iteration")  # right version, wrong fields (a flipped byte in a key)
    state["status"] = None  # so that --resume has to use the checkpoint
    (run / "state.json").write_text(json.dumps(state))
    before = snapshot(run)
    args = ["verify", run] if command == "verify" else ["run", "--resume", run]
    rc, out, err = main_inprocess(*args)
    assert_one_line_error(rc, out, err, "state.json is not a valid checkpoint")
    assert snapshot(run) == before


def test_a_flipped_byte_in_a_policy_file_is_detected(optimal_run, tmp_path):
    src, _ = optimal_run
    run = tmp_path / "flip"
    shutil.copytree(src, run)
    f = sorted((run / "policies").glob("*.npz"))[0]
    data = bytearray(f.read_bytes())
    data[len(data) // 2] ^= 0x01  # one bit, in the middle of a table
    f.write_bytes(bytes(data))
    before = snapshot(run)
    rc, out, err = main_inprocess("verify", run)
    assert_one_line_error(rc, out, err, f.name, "does not match its checksum in state.json")
    assert snapshot(run) == before


def test_resume_drops_train_rows_of_an_uncommitted_iteration(optimal_run, tmp_path):
    """train.csv rows written before a crash, for an iteration whose checkpoint never committed, are dropped."""
    src, _ = optimal_run
    run = tmp_path / "trim"
    shutil.copytree(src, run)
    last = json.loads((run / "state.json").read_text())["iteration"]
    (run / "train.csv").write_text(
        f"iteration,subsystem,update,loss\n{last},a,1,0.5\n{last + 1},b,1,0.25\n{last + 1},b,2,0.125\n"
    )
    rc, _, err = main_inprocess("run", "--resume", run, "--no-report")
    assert rc == 0, err
    with open(run / "train.csv") as f:
        rows = list(csv.DictReader(f))
    assert [(r["iteration"], r["update"]) for r in rows] == [(str(last), "1")]
