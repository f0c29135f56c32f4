"""Task transfer (vcrl.transfer): the example sequence end to end, reuse refused where a room changed, the
library's robustness, resuming, and the command line.

One real run of examples/transfer/sequence.yaml (seed 0, JAX PPO, no mocks) is shared by the module.  Its
numbers are checked against independent oracles: the exact success of each policy table on the full labyrinth
by the brute-force dynamic programme of tests/reach_oracle.py, the library's local bounds on the local model
rebuilt from the room files by hand (tests/test_rooms.py's `oracle_local_layout`), and every route product by
plain arithmetic (each route is a chain of single-state entry and exit sets, so the HLM value of a route is
the product of its subsystems' values).  Which subsystems each labyrinth trains or reuses is read from the
labyrinth files' own comments.
"""

from __future__ import annotations

import hashlib
import json
import math
import shutil
from dataclasses import replace
from functools import cache
from pathlib import Path

import numpy as np
import pytest
import yaml
from reach_oracle import subsystem_infimum
from test_cli_run import assert_one_line_error as one_line_error
from test_icrl_common import main_inprocess
from test_rooms import oracle_local_layout, oracle_optimum, set_cell

import vcrl
from vcrl import __version__
from vcrl.backends.labyrinth import LabyrinthBackend
from vcrl.envs.layout import load_layout
from vcrl.transfer import Library, LibraryError, TransferError, load_sequence, open_record, run_transfer

REPO = Path(__file__).resolve().parent.parent
TRANSFER = REPO / "examples" / "transfer"
SEQUENCE = TRANSFER / "sequence.yaml"
LABYRINTHS = [TRANSFER / f"labyrinth-{k}.yaml" for k in range(1, 5)]
NAMES = [yaml.safe_load(p.read_text())["name"] for p in LABYRINTHS]  # transfer-1 .. transfer-4

# From the labyrinth files' comments: what each one trains and where every library subsystem comes from.
TRAINED = {
    1: {"start.start-e", "hall.w-s", "goal.n-goal"},
    2: {"lava.w-s"},
    3: {"pillars.w-e", "maze.w-s"},
    4: set(),
}
ROUTE_4 = ["start.start-e", "pillars.w-e", "lava.w-s", "goal.n-goal"]
LIBRARY_KEYS = {
    "start/start-e": "transfer-1",
    "hall/w-s": "transfer-1",
    "goal/n-goal": "transfer-1",
    "lava/w-s": "transfer-2",
    "pillars/w-e": "transfer-3",
    "maze/w-s": "transfer-3",
}


def name_of(key: str) -> str:
    """'lava/w-s' -> 'lava.w-s' (the subsystem's name in a labyrinth)."""
    return key.replace("/", ".")


def snapshot(root: Path) -> dict:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def transfer(tmp_path_factory):
    """The example sequence, run once for real (seed 0): (transfer directory, transfer.json as returned, events)."""
    out = tmp_path_factory.mktemp("transfer") / "out"
    events: list[dict] = []
    record = run_transfer(load_sequence(SEQUENCE), out, seed=0, on_event=events.append)
    return out, record, events


@cache
def layout(k: int):
    return load_layout(LABYRINTHS[k - 1])


@cache
def backend(k: int, ppo: str):
    """A local-observation PPO backend of labyrinth k, to load and tabulate policy files."""
    return LabyrinthBackend(LABYRINTHS[k - 1], trainer="ppo", observation="local", ppo=json.loads(ppo))


def library_policy(lib: Library, key: str, k: int):
    """The library's policy of `key`, loaded into labyrinth k's backend: (backend, policy)."""
    entry = lib.get(key)
    be = backend(k, json.dumps(dict(entry.trainer["ppo"]), sort_keys=True))
    return be, be.load(name_of(key), lib.policy_path(entry))


def local_oracle_value(be, name: str, policy, k: int) -> float:
    """The policy's success on the local model rebuilt from the room file (brute force, no vcrl.verify)."""
    m = be.trainer.local[name]
    oracle, to_local = oracle_local_layout(LABYRINTHS[k - 1], name)
    table = np.asarray(be.trainer.local_table(name, policy), np.float64)
    return subsystem_infimum(oracle, table[[m.mdp.index[to_local(s)] for s in oracle.states]], name)


# ---------------------------------------------------------------- 5. end to end


def test_every_labyrinth_is_satisfied_and_the_last_one_needs_no_training(transfer):
    out, record, events = transfer
    on_disk = json.loads((out / "transfer.json").read_text())
    assert on_disk["schema_version"] >= 1 and on_disk["seed"] == 0 and on_disk["sequence"] == "paper-transfer"
    assert open_record(out)["labyrinths"] == on_disk["labyrinths"] == record["labyrinths"]
    rows = record["labyrinths"]
    assert [r["labyrinth"] for r in rows] == NAMES
    assert [r["status"] for r in rows] == ["satisfied"] * 4
    for k, row in enumerate(rows, 1):
        assert set(row["trained"]) == TRAINED[k], k
        assert (out / row["run"] / "summary.json").is_file()
    four = rows[3]
    assert four["training_steps"] == 0 and four["trained"] == [] and four["library_added"] == []
    assert four["planned_before_steps"]["value"] >= 0.95
    assert four["planned_before_steps"]["environment_steps"] == 0
    assert four["route"] == four["planned_before_steps"]["route"] == four["reused"] == ROUTE_4
    assert four["refused"] == {}
    assert four["trained_in"] == {n: LIBRARY_KEYS[n.replace(".", "/", 1)] for n in ROUTE_4}
    # labyrinth 1 has nothing to reuse and plans 0 before its first step
    assert rows[0]["reused_available"] == {} and rows[0]["planned_before_steps"]["value"] == 0.0
    # the training budget: three 50,176-step runs would be 150,528; the whole sequence stays well below 400,000
    assert sum(r["training_steps"] for r in rows) <= 400_000
    assert rows[0]["training_steps"] > 0 and rows[1]["training_steps"] < rows[0]["training_steps"]
    # the labyrinth-4 policies hold exactly the steps of their library entries: none were trained further
    run4 = vcrl.load_run(out / four["run"])
    lib = Library.open(out / "library")
    for n in ROUTE_4:
        assert run4.policies[n].trained and run4.policies[n].steps == lib.get(n.replace(".", "/", 1)).steps > 0
    kinds = [e["event"] for e in events]
    assert kinds.count("transfer_start") == 4 and kinds.count("transfer_done") == 4


def test_theorem_1_and_exact_success_by_the_brute_force_oracle(transfer):
    """Per labyrinth: the route's exact success, recomputed from the run's policy tables by tests/reach_oracle.py
    as a product over the route, is the recorded exact success, and the guarantee does not exceed it."""
    out, record, _ = transfer
    for k, row in enumerate(record["labyrinths"], 1):
        lay = layout(k)
        run = vcrl.load_run(out / row["run"])
        route = row["route"]
        # the route is a chain from the initial state to the target (each exit set is the next entry set)
        assert lay.subsystem(route[0]).entry == {lay.initial_state}
        for a, b in zip(route, route[1:], strict=False):
            assert lay.subsystem(a).exit == lay.subsystem(b).entry and len(lay.subsystem(b).entry) == 1
        assert lay.subsystem(route[-1]).exit == lay.target
        values = {}
        for n in route:
            policy = run.policies[n]
            assert tuple(policy.states) == tuple(lay.states)
            values[n] = subsystem_infimum(lay, policy.table, n)
        product = math.prod(values.values())
        assert row["exact_success"] == pytest.approx(product, abs=1e-9), k
        assert row["guaranteed_success"] <= product + 1e-12, k  # Theorem 1
        assert row["guaranteed_success"] <= row["exact_success"] + 1e-12, k
        assert row["guaranteed_success"] >= 1 - yaml.safe_load(LABYRINTHS[k - 1].read_text())["delta"]
        # what each reused subsystem was re-verified at, before any step
        for n, info in row["reused_available"].items():
            if n in values:
                assert info["exact_here"] == pytest.approx(values[n], abs=1e-9), (k, n)
        if k == 4:  # every route subsystem reused: planned before any step = the oracle's product
            assert row["planned_before_steps"]["value"] == pytest.approx(product, abs=1e-9)
            assert row["planned_before_steps"]["value"] == pytest.approx(row["guaranteed_success"], abs=1e-12)


def test_the_library_bounds_are_sound_where_they_are_reused(transfer):
    out, record, _ = transfer
    lib = Library.open(out / "library")
    assert {k: e.trained_in for k, e in lib.entries.items()} == LIBRARY_KEYS
    index = json.loads((out / "library" / "library.json").read_text())
    assert index["vcrl_version"] == __version__ and set(index["entries"]) == set(LIBRARY_KEYS)
    for key, entry in lib.entries.items():
        data = (out / "library" / "policies" / entry.policy_file).read_bytes()
        assert hashlib.sha256(data).hexdigest() == entry.policy_sha256
        assert entry.basis == "exact" and entry.alpha == 0.0
        trained_k = NAMES.index(entry.trained_in) + 1
        assert entry.trained_order == trained_k
        be, policy = library_policy(lib, key, trained_k)
        assert be.steps(policy) == entry.steps > 0
        # the bound is the exact local success, by the room-file oracle; the capability is sigma* there
        assert entry.bound == pytest.approx(local_oracle_value(be, name_of(key), policy, trained_k), abs=1e-9)
        oracle, _ = oracle_local_layout(LABYRINTHS[trained_k - 1], name_of(key))
        assert entry.capability == pytest.approx(oracle_optimum(oracle, name_of(key)), abs=1e-9)
        assert entry.bound <= entry.capability + 1e-12
    # every reuse: the library bound is at most the exact success of the same policy in the new labyrinth
    reuses = 0
    for k, row in enumerate(record["labyrinths"], 1):
        lay = layout(k)
        run = vcrl.load_run(out / row["run"])
        for n in row["reused"]:
            key = n.replace(".", "/", 1)
            be, policy = library_policy(lib, key, k)
            table = np.asarray(be.table(n, policy), np.float64)
            np.testing.assert_allclose(table, run.policies[n].table, atol=1e-12)  # the run used the library's
            exact_here = subsystem_infimum(lay, table, n)
            assert lib.get(key).bound <= exact_here + 1e-12, (k, n)
            reuses += 1
    assert reuses == 2 + 2 + 4  # start and goal in labyrinths 2 and 3, the whole route in 4


# ---------------------------------------------------------------- 6. a changed room is not reused


def edited_examples(tmp: Path) -> Path:
    """A copy of examples/transfer whose lava room has one more lava cell, at (5, 1) (reachable from the west
    door within T_c = 40: 5 steps east, a turn, 2 north)."""
    root = tmp / "edited"
    shutil.copytree(TRANSFER, root)
    set_cell(root / "rooms" / "lava.yaml", (5, 1), "L")
    assert yaml.safe_load((root / "rooms" / "lava.yaml").read_text())["map"].split("\n")[1] == "#....L#"
    return root


def test_library_check_refuses_the_changed_room_only(transfer, tmp_path):
    out, _, _ = transfer
    lib_dir = out / "library"
    before = snapshot(lib_dir)
    # the unchanged labyrinth 4: its whole route is reusable
    rc, stdout, err = main_inprocess("library", "check", lib_dir, LABYRINTHS[3], "--json")
    assert rc == 0, err
    rows = json.loads(stdout)
    assert {n for n, r in rows.items() if r["reusable"]} == set(ROUTE_4)
    # the edited one: lava.w-s is refused, with the reason and the cell, the other three still reusable
    root = edited_examples(tmp_path)
    rc, stdout, err = main_inprocess("library", "check", lib_dir, root / "labyrinth-4.yaml", "--json")
    assert rc == 0, err
    rows = json.loads(stdout)
    assert {n for n, r in rows.items() if r["reusable"]} == set(ROUTE_4) - {"lava.w-s"}
    reason = rows["lava.w-s"]["reason"]
    assert "local dynamics differ" in reason and "transfer-2" in reason and "local state (5, 1, " in reason
    lib = Library.open(lib_dir)
    for n in set(ROUTE_4) - {"lava.w-s"}:
        assert rows[n]["bound"] == lib.get(n.replace(".", "/", 1)).bound
    for n in ("start.start-s", "maze.n-e", "hall.w-e", "goal.w-goal"):  # never trained: not in the library
        assert rows[n]["reusable"] is False and "not in the library" in rows[n]["reason"]
    # the human output says the same in one line per subsystem
    rc, stdout, err = main_inprocess("library", "check", lib_dir, root / "labyrinth-4.yaml")
    assert rc == 0 and "lava.w-s: not reusable: the room's local dynamics differ" in stdout
    assert "pillars.w-e: reusable" in stdout
    assert snapshot(lib_dir) == before


def test_adopt_refuses_the_changed_room_and_loads_the_rest(transfer, tmp_path):
    from vcrl import experiment
    from vcrl.icrl import ICRL
    from vcrl.transfer.sequence import adopt

    out, _, _ = transfer
    lib_dir = out / "library"
    before = snapshot(lib_dir)
    root = edited_examples(tmp_path)
    user = experiment.load_config(root / "config.yaml")
    config = experiment.resolve(str(root / "labyrinth-4.yaml"), user, 0, None)
    be, icrl_cfg = experiment.build(config)
    loop = ICRL(be, icrl_cfg, None)
    state = loop.initial_state()
    reused, refused, policies = adopt(Library.open(lib_dir), be, loop, state)
    assert set(refused) == {"lava.w-s"}
    assert "local dynamics differ" in refused["lava.w-s"] and "local state (5, 1, " in refused["lava.w-s"]
    assert set(reused) == set(policies) == set(ROUTE_4) - {"lava.w-s"}
    assert "lava.w-s" not in loop.policies and state.subsystems["lava.w-s"].steps == 0
    lay = load_layout(root / "labyrinth-4.yaml")
    assert set(lay.lava) == set(layout(4).lava) | {(12 + 5, 1)}  # the edited room sits at grid [2, 0]
    for n in reused:
        assert state.subsystems[n].steps == reused[n]["steps"] > 0
        exact = subsystem_infimum(lay, np.asarray(be.table(n, policies[n]), np.float64), n)
        assert reused[n]["exact_here"] == pytest.approx(exact, abs=1e-9)
        assert reused[n]["library_bound"] <= exact + 1e-12
    assert snapshot(lib_dir) == before


# ---------------------------------------------------------------- 7. library robustness


def copy_library(transfer, tmp: Path) -> Path:
    dst = tmp / "library"
    shutil.copytree(transfer[0] / "library", dst)
    return dst


@pytest.mark.parametrize(
    ("field", "value", "needle"),
    [("vcrl_version", "0.0.1-elsewhere", "vcrl 0.0.1-elsewhere"), ("schema_version", 99, "schema version 99")],
)
def test_an_index_of_another_version_is_refused(transfer, tmp_path, field, value, needle):
    lib = copy_library(transfer, tmp_path)
    index = json.loads((lib / "library.json").read_text())
    index[field] = value
    (lib / "library.json").write_text(json.dumps(index))
    for args in (("library", "list", lib), ("library", "list", lib, "--json")):
        line = one_line_error(*main_inprocess(*args), needle)
        assert __version__ in line
    with pytest.raises(LibraryError, match=needle):
        Library.open(lib)


def test_an_entry_of_another_version_is_refused(transfer, tmp_path):
    lib = copy_library(transfer, tmp_path)
    index = json.loads((lib / "library.json").read_text())
    index["entries"]["lava/w-s"]["vcrl_version"] = "0.0.2"
    (lib / "library.json").write_text(json.dumps(index))
    one_line_error(*main_inprocess("library", "list", lib), "lava/w-s", "0.0.2")


@pytest.mark.parametrize(("field", "value"), [("bound", "high"), ("bound", None), ("steps", "many")])
def test_an_entry_with_a_malformed_field_is_one_line(transfer, tmp_path, field, value):
    lib = copy_library(transfer, tmp_path)
    index = json.loads((lib / "library.json").read_text())
    index["entries"]["lava/w-s"][field] = value
    (lib / "library.json").write_text(json.dumps(index))
    one_line_error(*main_inprocess("library", "list", lib), "lava/w-s")


def test_a_corrupt_policy_file_fails_its_checksum(transfer, tmp_path):
    lib_dir = copy_library(transfer, tmp_path)
    lib = Library.open(lib_dir)
    entry = lib.get("pillars/w-e")
    path = lib_dir / "policies" / entry.policy_file
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x01
    path.write_bytes(bytes(data))
    with pytest.raises(LibraryError, match="checksum") as info:
        Library.open(lib_dir).policy_path(entry)
    assert entry.policy_file in str(info.value) and "\n" not in str(info.value)
    # the others are intact
    for key in set(LIBRARY_KEYS) - {"pillars/w-e"}:
        assert lib.policy_path(lib.get(key)).is_file()
    # a missing file is named too
    path.unlink()
    with pytest.raises(LibraryError, match=entry.policy_file):
        lib.policy_path(entry)


def test_a_failed_add_leaves_the_index_unchanged(transfer, tmp_path):
    lib_dir = copy_library(transfer, tmp_path)
    before = (lib_dir / "library.json").read_bytes()
    files = {p.name for p in (lib_dir / "policies").iterdir() if not p.name.startswith(".")}
    lib = Library.open(lib_dir)
    new = replace(lib.get("hall/w-s"), key="hall/n-e", entry="n", exit="e")

    def half_written(path: Path) -> None:
        path.write_bytes(b"PK\x03\x04 a partial policy")
        raise OSError("No space left on device")

    with pytest.raises(OSError, match="No space left"):
        lib.add(new, half_written)
    assert (lib_dir / "library.json").read_bytes() == before
    assert "hall/n-e" not in lib.entries
    assert set(Library.open(lib_dir).entries) == set(LIBRARY_KEYS)
    assert {p.name for p in (lib_dir / "policies").iterdir() if not p.name.startswith(".")} == files
    # and a successful add is committed: the new entry with the file's real checksum
    lib.add(new, lambda path: path.write_bytes(b"policy bytes"))
    again = Library.open(lib_dir)
    assert set(again.entries) == set(LIBRARY_KEYS) | {"hall/n-e"}
    assert again.get("hall/n-e").policy_sha256 == hashlib.sha256(b"policy bytes").hexdigest()
    assert again.policy_path(again.get("hall/n-e")).read_bytes() == b"policy bytes"


# ---------------------------------------------------------------- 8. resume


ROW_KEYS = ("status", "route", "trained", "reused", "training_steps", "guaranteed_success", "exact_success")


def test_resume_after_the_run_finished_but_before_its_row(transfer, tmp_path):
    out, record, _ = transfer
    copy = tmp_path / "out"
    shutil.copytree(out, copy)
    lib_before = snapshot(copy / "library")
    data = json.loads((copy / "transfer.json").read_text())
    data["labyrinths"][3]["status"] = None
    (copy / "transfer.json").write_text(json.dumps(data))
    events: list[dict] = []
    again = run_transfer(load_sequence(SEQUENCE), copy, seed=0, on_event=events.append)
    kinds = [e["event"] for e in events]
    assert kinds.count("transfer_skip") == 3 and kinds.count("transfer_resume") == 1
    old, new = record["labyrinths"][3], again["labyrinths"][3]
    assert {k: new[k] for k in ROW_KEYS} == {k: old[k] for k in ROW_KEYS}
    assert new["planned_before_steps"] == old["planned_before_steps"]
    assert again["labyrinths"][:3] == record["labyrinths"][:3]
    assert snapshot(copy / "library") == lib_before
    assert open_record(copy)["labyrinths"][3]["status"] == "satisfied"


def copy_without_row_4(transfer, tmp_path) -> tuple[Path, dict]:
    """A copy of the fixture's transfer directory whose transfer.json has lost its last row (labyrinth 4)."""
    out, record, _ = transfer
    copy = tmp_path / "out"
    shutil.copytree(out, copy)
    data = json.loads((copy / "transfer.json").read_text())
    del data["labyrinths"][3]
    (copy / "transfer.json").write_text(json.dumps(data))
    return copy, record


def test_resume_after_a_kill_before_the_last_labyrinth_started(transfer, tmp_path):
    copy, record = copy_without_row_4(transfer, tmp_path)
    lib_before = snapshot(copy / "library")
    shutil.rmtree(copy / record["labyrinths"][3]["run"])
    events: list[dict] = []
    again = run_transfer(load_sequence(SEQUENCE), copy, seed=0, on_event=events.append)
    starts = [e for e in events if e["event"] == "transfer_start"]
    assert [e["labyrinth"] for e in starts] == ["transfer-4"]
    assert set(starts[0]["row"]["reused_available"]) == set(ROUTE_4)
    old, new = record["labyrinths"][3], again["labyrinths"][3]
    assert new["training_steps"] == 0 and new["trained"] == []
    assert new["guaranteed_success"] == pytest.approx(old["guaranteed_success"], abs=1e-12)
    assert new["planned_before_steps"]["value"] == pytest.approx(old["planned_before_steps"]["value"], abs=1e-12)
    assert new["route"] == old["route"]
    assert snapshot(copy / "library") == lib_before
    assert (copy / old["run"] / "summary.json").is_file()


def test_resume_after_a_kill_right_after_the_last_run_directory_was_made(transfer, tmp_path):
    """Killed between RunDir.create (config.yaml, policies/ and plots/) and the row: nothing was committed, so the
    rerun starts that labyrinth afresh.  Before, the plots/ directory made it refuse ("holds a run that
    transfer.json does not record") on every rerun."""
    copy, record = copy_without_row_4(transfer, tmp_path)
    run = copy / record["labyrinths"][3]["run"]
    config = (run / "config.yaml").read_text()
    shutil.rmtree(run)
    for sub in ("policies", "plots"):  # what RunDir.create leaves before the first checkpoint
        (run / sub).mkdir(parents=True)
    (run / "config.yaml").write_text(config)
    again = run_transfer(load_sequence(SEQUENCE), copy, seed=0)
    assert again["labyrinths"][3]["status"] == "satisfied"
    assert again["labyrinths"][3]["route"] == record["labyrinths"][3]["route"]


def test_a_second_transfer_on_the_same_directory_is_refused(transfer, tmp_path):
    from vcrl.rundir import RunDirError, RunLock

    out, _, _ = transfer
    copy = tmp_path / "out"
    shutil.copytree(out, copy)
    with RunLock(copy), pytest.raises(RunDirError, match="in use by pid"):
        run_transfer(load_sequence(SEQUENCE), copy, seed=0)
    assert not (copy / "run.lock").exists()  # released with the holder


def test_a_run_directory_without_its_row_is_not_overwritten(transfer, tmp_path):
    """Row 4 gone but its finished run directory still there: that is not a state run_transfer leaves behind (the
    row is written before the run directory), so it refuses rather than deleting the run."""
    copy, record = copy_without_row_4(transfer, tmp_path)
    before = snapshot(copy / record["labyrinths"][3]["run"])
    with pytest.raises(TransferError, match="does not record"):
        run_transfer(load_sequence(SEQUENCE), copy, seed=0)
    assert snapshot(copy / record["labyrinths"][3]["run"]) == before


# ---------------------------------------------------------------- 9. the command line


def test_transfer_of_a_missing_sequence(tmp_path):
    one_line_error(*main_inprocess("transfer", tmp_path / "missing.yaml", "--out", tmp_path / "o"), "missing.yaml")
    assert not (tmp_path / "o").exists()


def test_transfer_with_a_missing_labyrinth(tmp_path):
    seq = tmp_path / "seq.yaml"
    seq.write_text("name: s\nlabyrinths: [nowhere.yaml]\n")
    one_line_error(*main_inprocess("transfer", seq, "--out", tmp_path / "o"), "nowhere.yaml", "does not exist")


def test_transfer_needs_the_local_observation(tmp_path):
    root = tmp_path / "examples"
    shutil.copytree(TRANSFER, root)
    (root / "config.yaml").write_text("loop: {n_train: 50000, n_max: 500000}\n")
    out = tmp_path / "o"
    one_line_error(*main_inprocess("transfer", root / "sequence.yaml", "--out", out, "--no-report"), "observation")
    assert not list(out.glob("1-*"))  # nothing trained


def test_transfer_into_a_directory_of_another_seed(transfer, tmp_path):
    copy = tmp_path / "out"
    shutil.copytree(transfer[0], copy)
    before = snapshot(copy)
    line = one_line_error(
        *main_inprocess("transfer", SEQUENCE, "--out", copy, "--seed", "1", "--no-report"), "seed 0", "--out"
    )
    assert "seed 1" in line
    assert snapshot(copy) == before


def test_library_list_names_every_entry(transfer):
    lib = transfer[0] / "library"
    rc, stdout, err = main_inprocess("library", "list", lib)
    assert rc == 0, err
    for key in LIBRARY_KEYS:
        assert key in stdout
    rc, stdout, err = main_inprocess("library", "list", lib, "--json")
    assert rc == 0, err
    listed = json.loads(stdout)
    assert {k: v["trained_in"] for k, v in listed.items()} == LIBRARY_KEYS
    one_line_error(*main_inprocess("library", "list", transfer[0]), "no library.json")


def test_a_transfer_killed_in_the_middle_of_a_labyrinth_resumes_to_the_uninterrupted_result(transfer, tmp_path):
    """SIGKILL while labyrinth 3 trains (a real process), then the same command again: every row ends as in the
    uninterrupted run of the fixture (JAX PPO resumes exactly), and the library holds the same six policies."""
    import os
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "vcrl.cli", "transfer", str(SEQUENCE), "--out", str(out), "--no-report", "--json"]
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env, cwd=REPO)
    deadline = time.monotonic() + 240
    try:
        while time.monotonic() < deadline:  # labyrinth 3 has committed its first training iteration
            p = out / "3-transfer-3" / "iterations.jsonl"
            if p.exists() and p.read_text().strip():
                break
            assert proc.poll() is None, "the transfer ended before it could be killed"
            time.sleep(0.05)
        else:
            raise AssertionError("labyrinth 3 did not start training in time")
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    killed = json.loads((out / "transfer.json").read_text())["labyrinths"]
    assert [r["status"] for r in killed] == ["satisfied", "satisfied", None]
    rc = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=REPO)
    assert rc.returncode == 0, rc.stderr[-2000:]
    resumed = json.loads(rc.stdout)["labyrinths"]
    _, expected, _ = transfer
    keys = ("status", "route", "trained", "reused", "training_steps", "guaranteed_success", "exact_success")
    for got, want in zip(resumed, expected["labyrinths"], strict=True):
        assert {k: got[k] for k in keys} == {k: want[k] for k in keys}, got["labyrinth"]
    a, b = Library.open(out / "library"), Library.open(transfer[0] / "library")
    assert {k: (e.steps, e.policy_sha256, e.bound) for k, e in a.entries.items()} == {
        k: (e.steps, e.policy_sha256, e.bound) for k, e in b.entries.items()
    }


def _bad_rows(record: dict) -> list[tuple[str, object]]:
    """transfer.json variants a reader must refuse: (what, the record)."""
    rows = record["labyrinths"]
    return [
        ("labyrinths is a number", {**record, "labyrinths": 5}),
        ("a row without its run", {**record, "labyrinths": [{k: v for k, v in rows[0].items() if k != "run"}]}),
        ("an unknown status", {**record, "labyrinths": [{**rows[0], "status": "great"}]}),
        ("a run outside the directory", {**record, "labyrinths": [{**rows[0], "run": "../elsewhere"}]}),
        ("a finished row with text steps", {**record, "labyrinths": [{**rows[0], "training_steps": "many"}]}),
        ("a finished row after an open one", {**record, "labyrinths": [{**rows[0], "status": None}, rows[1]]}),
        ("a text seed", {**record, "seed": "zero"}),
    ]


@pytest.mark.parametrize("case", range(7))
def test_a_corrupt_transfer_record_is_one_line_and_changes_nothing(transfer, tmp_path, case):
    copy = tmp_path / "out"
    shutil.copytree(transfer[0], copy)
    record = json.loads((copy / "transfer.json").read_text())
    what, bad = _bad_rows(record)[case]
    (copy / "transfer.json").write_text(json.dumps(bad))
    before = snapshot(copy)
    line = one_line_error(*main_inprocess("transfer", SEQUENCE, "--out", copy, "--no-report"), "transfer.json")
    assert "not a transfer record" in line, (what, line)
    assert snapshot(copy) == before, what
