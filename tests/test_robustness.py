"""The error contract in every command (issue 13): corrupted run files, and Ctrl-C.

Fuzz.  Three small finished runs of tests/data/two-rooms.yaml (the oracle
trainer with the exact estimator, the oracle in rollouts mode with a
certification attempt, and a tiny PPO run, the one with a train.csv) are
copied afresh for every case; one file is truncated (empty, at line ends and
zip records, at random offsets) or has one byte replaced (a random XOR, a
digit by another digit, a letter by another letter: the last two mostly keep
the file parseable), with seeds fixed per file; then `report`, `verify` or
`run --resume --no-report` (the report is `report`'s own case) runs on it in
this process through `vcrl.cli.main`, cycling through the commands that read
the file.  Every case must:

- exit 0 or 2 (`verify` also 1: the records read and agree, but a value
  differs from its recomputation; it says "the run does not verify" and
  changes nothing), with no exception escaping and no "Traceback" on stderr;
- on exit 2: print nothing on stdout and exactly one line on stderr,
  `vcrl: error: ...`, that names the corrupted file (its file name); and
  change nothing on disk (every file's sha256 before and after, and no file
  added);
- on exit 0: change only what the command writes.  `verify` writes
  nothing; `report` only report.html and plots/; `run --resume` of a finished
  run rewrites the files derived from the checkpoint (summary.json,
  iterations.jsonl, and state.json with the same JSON content) and the report,
  and never touches config.yaml, train.csv or a policy file.  A resume does
  not read the derived files: with one of them corrupted it must exit 0, and
  summary.json and iterations.jsonl are again exactly the original run's.

When a case may exit 0 is decided here from the documented formats alone,
never from vcrl's code: a corrupted file that no longer decodes as UTF-8,
parses (strict JSON, no NaN, no repeated key; YAML with YAML 1.2's exponent
floats, as docs say vcrl reads YAML) or validates against its JSON Schema in
docs/schemas (with jsonschema, a test dependency only) must exit 2 in every
command that reads it; so must any change at all to a policy file (its sha256
is in state.json) in `verify` and `run --resume`.  A change that keeps the
file valid, a digit of a float in summary.json say, may pass (exit 0) or be
refused (exit 2, with the rules above): vcrl also checks the records against
each other (steps that add up, subsystem names of the layout, summary
against iterations), which catches most changed integers and names, but a
changed float digit is as valid as the original.  train.csv has no schema:
a row with another number of fields than the header, an iteration or update
that is not a positive integer, a subsystem the layout does not have, or a
file that is empty or ends inside a row must exit 2 in `run --resume`, and a
resume that passes must leave train.csv byte for byte as it was (a finished
run has no uncommitted rows to drop, so nothing may be lost).  Commands are
not stopped by files they do not read: `report` by state.json, a policy file
or train.csv, `verify` by train.csv (verify reads every other record, and
checks them against each other and against its recomputation).  A
separate test holds the readers' field lists against docs/schemas, so that a
field added to a schema and not to the readers (or back) fails at once.

Ctrl-C.  SIGINT at seeded random moments of real processes (`python -m
vcrl`): `run`, `verify`, `report`, `plan`, `baseline monolithic` and `env
export-mdp` must exit 130 with "vcrl: interrupted" as the last line of
stderr, no traceback and no segmentation fault (a signal that comes as the
process exits, its work done and all its output printed, may leave exit 0:
nothing was left to interrupt); an interrupted `run` leaves
every file parseable and no temporary file, and `run --resume` afterwards
ends exactly as the uninterrupted run (summary.json, every iteration line,
state.json and the policies, wall times aside).  The heavier variant, 30
moments per command, is benchmarks/bench_robustness.py.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import random
import re
import shutil
import signal
import subprocess
import sys
import time
import traceback
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import yaml
from test_icrl_common import (
    REPO,
    TWO_ROOMS,
    assert_same_run,
    cli_env,
    jax_cache,  # noqa: F401  (fixture)
    main_inprocess,
    strip_times,
    validate,
    write_yaml,
)

LOOP = {"n_train": 1000, "n_max": 5000, "rollouts": 20, "estimate_rollouts": 20}
# A tiny PPO run in rollouts mode: 3 iterations of 2 updates each (4 x 16 steps per update), rows in train.csv.
PPO = {"n_envs": 4, "n_steps": 16, "minibatch_size": 32, "n_epochs": 1, "hidden": [8]}
PPO_LOOP = {
    "n_train": 128,
    "n_max": 256,
    "budget": 384,
    "rollouts": 10,
    "estimate_rollouts": 10,
    "estimator": "rollouts",
    "max_certifications": 1,
}
RUNS = {
    "exact": ("optimal", {"loop": LOOP}),
    "rollouts": ("optimal", {"loop": {**LOOP, "estimator": "rollouts"}}),
    "ppo": ("ppo", {"ppo": PPO, "loop": PPO_LOOP}),
}
SUBSYSTEMS = {str(s["name"]) for s in yaml.safe_load(TWO_ROOMS.read_text())["subsystems"]}

# (truncations, byte replacements) per file of each run; "policies" is per policy file
PLAN = {
    "exact": {
        "config.yaml": (10, 20),
        "state.json": (12, 24),
        "iterations.jsonl": (10, 20),
        "summary.json": (10, 20),
        "policies": (4, 8),
    },
    "rollouts": {
        "config.yaml": (3, 5),
        "state.json": (6, 14),
        "iterations.jsonl": (6, 14),
        "summary.json": (4, 10),
        "policies": (2, 4),
    },
    "ppo": {"train.csv": (5, 10), "policies": (1, 2)},
}
# the commands that read each file (resume reads config.yaml, state.json, train.csv and the policies, and
# rewrites summary.json and iterations.jsonl from the checkpoint); and those that must not be stopped by it
READERS = {
    "config.yaml": ("report", "verify", "resume"),
    "state.json": ("verify", "resume"),
    "iterations.jsonl": ("report", "verify", "resume"),
    "summary.json": ("report", "verify", "resume"),
    "train.csv": ("resume",),
    "policy": ("verify", "resume"),
}
BYSTANDERS = {
    "state.json": ("report",),
    "policy": ("report",),
    "train.csv": ("report", "verify"),
}
SCHEMA = {"config.yaml": "config", "state.json": "state", "summary.json": "summary"}
DERIVED = {"summary.json", "iterations.jsonl"}  # rewritten from state.json by run --resume


def args_of(command: str, run: Path) -> list:
    return {"report": ["report", run], "verify": ["verify", run], "resume": ["run", "--resume", run, "--no-report"]}[
        command
    ]


def kind(rel: str) -> str:
    return "policy" if rel.startswith("policies/") else rel


# ---------------------------------------------------------------- the runs


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict[str, Path]:
    tmp = tmp_path_factory.mktemp("robust")
    out = {}
    for name, (trainer, config) in RUNS.items():
        cfg = write_yaml(tmp / f"{name}.yaml", config)
        run = tmp / name
        rc, _, err = main_inprocess("run", TWO_ROOMS, "--trainer", trainer, "--config", cfg, "--out", run)
        assert rc == 0, err
        out[name] = run
    assert (out["ppo"] / "train.csv").exists() and not (out["exact"] / "train.csv").exists()
    assert any(json.loads(x)["certifications"] for x in (out["rollouts"] / "iterations.jsonl").read_text().splitlines())
    return out


# ---------------------------------------------------------------- corruptions


def truncations(data: bytes, rng: random.Random, n: int) -> list[tuple[str, bytes]]:
    """Cut at the start (empty file), at line ends and zip records, just before the end, and at random."""
    meaningful = {m.end() for m in re.finditer(rb"\n", data)}
    meaningful |= {m.start() for m in re.finditer(rb"PK\x01\x02|PK\x03\x04|PK\x05\x06", data)}
    meaningful = sorted((meaningful | {len(data) // 2, len(data) - 1}) - {0, len(data)})
    cuts = [0] + rng.sample(meaningful, min(len(meaningful), (2 * n) // 3))
    while len(cuts) < n:
        cuts.append(rng.randrange(1, len(data)))
    return [(f"truncated to {k} of {len(data)} bytes", data[:k]) for k in dict.fromkeys(cuts)]


def replacements(data: bytes, rng: random.Random, n: int) -> list[tuple[str, bytes]]:
    """One byte replaced: by a random XOR, a digit by another digit, a letter by another letter."""
    digits = [i for i, b in enumerate(data) if 0x30 <= b <= 0x39]
    letters = [i for i, b in enumerate(data) if 0x61 <= b <= 0x7A or 0x41 <= b <= 0x5A]
    out = []
    for k in range(n):
        pool = [digits, letters][k % 3 - 1] if k % 3 else []
        p = rng.choice(pool) if pool else rng.randrange(len(data))
        old = data[p]
        if k % 3 == 1 and pool:
            new = rng.choice([b for b in b"0123456789" if b != old])
        elif k % 3 == 2 and pool:
            new = rng.choice([b for b in bytes(range(0x61, 0x7B)) + bytes(range(0x41, 0x5B)) if b != old])
        else:
            new = old ^ rng.randrange(1, 256)
        out.append((f"byte {p} {old:#04x} -> {new:#04x}", data[:p] + bytes([new]) + data[p + 1 :]))
    return out


@dataclass(frozen=True)
class Case:
    run: str
    file: str  # relative to the run directory
    how: str
    data: bytes
    command: str
    bystander: bool = False

    def __str__(self) -> str:
        return f"{self.run}/{self.file} {self.how}, vcrl {self.command}"


def cases(runs: dict[str, Path]) -> list[Case]:
    out = []
    for run, plan in PLAN.items():
        base = runs[run]
        for name, (n_trunc, n_flip) in plan.items():
            files = sorted(p.name for p in (base / "policies").glob("*")) if name == "policies" else [name]
            for f in files:
                rel = f"policies/{f}" if name == "policies" else f
                data = (base / rel).read_bytes()
                rng = random.Random(f"{run}/{rel}")  # str seeds are hashed with sha512: the same in every process
                readers = READERS[kind(rel)]
                variants = truncations(data, rng, n_trunc) + replacements(data, rng, n_flip)
                for k, (how, new) in enumerate(variants):
                    out.append(Case(run, rel, how, new, readers[k % len(readers)]))
                for command in BYSTANDERS.get(kind(rel), ()):
                    out.append(Case(run, rel, "truncated to 0 bytes", b"", command, bystander=True))
    return out


# ---------------------------------------------------------------- the oracle: the documented formats alone


class _Yaml12Loader(yaml.SafeLoader):
    """YAML with YAML 1.2's exponent floats (1e-3), as vcrl's documentation says it reads YAML."""


_Yaml12Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float", re.compile(r"^[-+]?[0-9][0-9_]*(\.[0-9_]*)?[eE][-+]?[0-9]+$"), list("-+0123456789")
)


def _strict_json(text: str):
    def pairs(items):
        keys = [k for k, _ in items]
        if len(set(keys)) != len(keys):
            raise ValueError("a repeated key")
        return dict(items)

    def constant(name):
        raise ValueError(name)

    return json.loads(text, object_pairs_hook=pairs, parse_constant=constant)


def still_valid(rel: str, data: bytes, original: bytes) -> bool:
    """Whether the corrupted file is still a valid record of its kind by the documented formats alone."""
    if kind(rel) == "policy":
        return data == original
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        return False
    if rel == "train.csv":
        return train_csv_valid(text)
    try:
        if rel == "config.yaml":
            records = [(yaml.load(text, Loader=_Yaml12Loader), "config")]
        elif rel == "iterations.jsonl":
            records = [(_strict_json(line), "iteration") for line in text.split("\n") if line.strip()]
        else:
            records = [(_strict_json(text), SCHEMA[rel])]
        for record, schema in records:
            validate(record, schema)
    except Exception:  # unparseable, or refused by its JSON Schema
        return False
    return True


def train_csv_valid(text: str) -> bool:
    if not text.endswith("\n"):  # empty, or cut inside a row: every row the run writes ends in a newline
        return False
    try:
        table = list(csv.reader(io.StringIO(text, newline="")))
    except csv.Error:
        return False
    header, rows = table[0], table[1:]
    for row in rows:
        if len(row) != len(header):
            return False
        rec = dict(zip(header, row))
        for key in ("iteration", "update"):
            if not re.fullmatch(r"[1-9][0-9]*", rec.get(key, "")):
                return False
        if rec.get("subsystem") not in SUBSYSTEMS:
            return False
    return True


# ---------------------------------------------------------------- running a case


def hashes(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def may_change(command: str, rel: str) -> bool:
    """Whether a command that exits 0 may write the file `rel` of a finished run."""
    report = rel == "report.html" or rel.startswith("plots/")
    if command == "report":
        return report
    if command == "resume":
        return report or rel in DERIVED or rel == "state.json"
    return False


def must_refuse(case: Case, original: bytes) -> bool:
    """Whether the case must exit 2: its command reads the file (resume writes summary.json and iterations.jsonl
    afresh from the checkpoint, without reading them), and the file is no longer valid."""
    reads = case.command in READERS[kind(case.file)] and not (case.command == "resume" and case.file in DERIVED)
    return reads and not still_valid(case.file, case.data, original)


def check_case(case: Case, base: Path, work: Path) -> tuple[int | None, list[str]]:
    """Run one case; return its exit status and what went wrong (empty: the contract held)."""
    run = work / case.run
    if run.exists():
        shutil.rmtree(run)
    shutil.copytree(base, run)
    (run / case.file).write_bytes(case.data)
    before = hashes(run)
    state_before = (run / "state.json").read_bytes()
    try:
        rc, out, err = main_inprocess(*args_of(case.command, run))
    except KeyboardInterrupt:
        raise
    except BaseException as exc:
        tail = "".join(traceback.format_exception(exc)[-3:]).strip().replace("\n", " | ")
        return None, [f"an exception escaped: {tail}"]
    problems = []
    after = hashes(run)
    lines = err.splitlines()
    name = Path(case.file).name
    if rc not in ((0, 1, 2) if case.command == "verify" else (0, 2)):
        problems.append(f"exit {rc}")
    if "Traceback" in err:
        problems.append("a traceback on stderr")
    if rc == 2:
        if out:
            problems.append(f"stdout is not empty: {out[:80]!r}")
        if len(lines) != 1 or not lines[0].startswith("vcrl: error: "):
            problems.append(f"not one error line: {err[:300]!r}")
        elif name not in lines[0]:
            problems.append(f"the error does not name {name}: {lines[0]!r}")
        if after != before:
            problems.append(f"files changed on exit 2: {sorted(set(after.items()) ^ set(before.items()))[:4]}")
        if case.bystander or (case.command == "resume" and case.file in DERIVED):
            problems.append(f"a file that {case.command} does not read stopped it: {lines[:1]}")
        return rc, problems
    if rc == 1:  # verify: the records are readable and agree, but a value differs from its recomputation
        if "the run does not verify" not in out:
            problems.append(f"exit 1 without saying the run does not verify: {out[-200:]!r}")
        if after != before:
            problems.append("files changed on exit 1")
        return rc, problems
    if rc != 0:
        return rc, problems
    original = base / case.file
    if must_refuse(case, original.read_bytes()):
        problems.append(f"exit 0 on an invalid file; stderr {err[:200]!r}")
    for rel in sorted(set(before) | set(after)):
        if before.get(rel) != after.get(rel) and not may_change(case.command, rel):
            problems.append(f"{rel} changed on exit 0")
    if case.command == "resume":
        state_after = (run / "state.json").read_bytes()
        if state_after != state_before and json.loads(state_after) != json.loads(state_before):
            problems.append("resume changed the content of state.json")
        if case.file not in ("config.yaml", "state.json"):  # a derived file is restored from the checkpoint
            for rel in DERIVED:
                if strip_times(_records(run / rel)) != strip_times(_records(base / rel)):
                    problems.append(f"{rel} is not the original run's after the resume")
    return rc, problems


def _records(path: Path) -> list:
    """A JSON file, or the lines of a JSON lines file, parsed (a file that does not parse fails the test)."""
    if not path.exists():
        return []
    text = path.read_text()
    return [json.loads(x) for x in text.split("\n") if x.strip()] if path.suffix == ".jsonl" else [json.loads(text)]


# ---------------------------------------------------------------- the fuzz test


def test_corrupted_run_files_give_one_line_and_change_nothing(runs, tmp_path):
    """At least 200 corruptions of every file of three runs against report, verify and run --resume (see the
    module docstring for the rules); every failure is listed, not just the first."""
    work = tmp_path / "work"
    work.mkdir()
    # the clean runs pass every command: whatever fails below, fails because of the corruption
    for run, base in runs.items():
        for command in ("report", "verify", "resume"):
            clean = work / "clean"
            shutil.copytree(base, clean)
            rc, _, err = main_inprocess(*args_of(command, clean))
            assert rc == 0, (run, command, err)
            shutil.rmtree(clean)
    all_cases = cases(runs)
    assert sum(not c.bystander for c in all_cases) >= 200
    assert {c.file for c in all_cases} >= {"config.yaml", "state.json", "iterations.jsonl", "summary.json", "train.csv"}
    assert sum(c.file.startswith("policies/") for c in all_cases) >= 7 * 3
    failures, exits = [], {0: 0, 2: 0}
    invalid = 0
    for case in all_cases:
        rc, problems = check_case(case, runs[case.run], work)
        failures += [f"{case}: {p}" for p in problems]
        if not case.bystander and rc in exits:
            exits[rc] += 1
            invalid += must_refuse(case, (runs[case.run] / case.file).read_bytes())
    assert not failures, f"{len(failures)} of {len(all_cases)} cases broke the contract:\n" + "\n".join(failures[:40])
    # the fuzz reaches both outcomes: most corruptions are refused, and some valid changes pass
    assert invalid >= 120 and exits[2] >= invalid and exits[0] >= 10, (invalid, exits)


# ---------------------------------------------------------------- the readers know the schemas

SCHEMAS = REPO / "docs" / "schemas"


def _schema(name: str) -> dict:
    return json.loads((SCHEMAS / name).read_text())


def schema_drift(schema: dict, shape, file: str, where: str = "") -> list[str]:
    """Where a reader's shape (vcrl.rundir) and a record's JSON Schema disagree on the fields of an object:
    every object of the schema with properties, followed through $ref, oneOf/anyOf, items and
    additionalProperties (schema_version is checked apart, by check_version)."""
    from vcrl import rundir

    def deref(node: dict, file: str) -> tuple[dict, str]:
        while "$ref" in node:
            target, _, pointer = node["$ref"].partition("#")
            file = target or file
            node = _schema(file)
            for part in filter(None, pointer.split("/")):
                node = node[part]
        return node, file

    node, file = deref(schema, file)
    alternatives = [deref(a, file) for a in node.get("oneOf", node.get("anyOf", []))]
    objects = [(a, f) for a, f in alternatives if a.get("type") != "null" and "enum" not in a]
    if len(objects) == 1:
        node, file = objects[0]
    while isinstance(shape, rundir._OrNull):
        shape = shape.inner
    out = []
    if "properties" in node:
        if not isinstance(shape, rundir._Fields):
            return [f"{file} {where or '/'}: the schema lists fields, the reader takes {type(shape).__name__}"]
        fields, required = set(node["properties"]) - {"schema_version"}, set(node.get("required", ()))
        if fields != set(shape.known):
            out.append(f"{file} {where or '/'}: fields {sorted(fields ^ set(shape.known))} are in one only")
        if required - {"schema_version"} != set(shape.required):
            out.append(
                f"{file} {where or '/'}: required {sorted((required - {'schema_version'}) ^ set(shape.required))}"
            )
        for k in sorted(fields & set(shape.known)):
            out += schema_drift(node["properties"][k], shape.known[k], file, f"{where}/{k}")
    elif isinstance(node.get("items"), dict) and isinstance(shape, rundir._List):
        out += schema_drift(node["items"], shape.inner, file, f"{where}[]")
    elif isinstance(node.get("additionalProperties"), dict) and isinstance(shape, rundir._Mapping):
        if shape.inner is not None:
            out += schema_drift(node["additionalProperties"], shape.inner, file, f"{where}/*")
    return out


def test_the_readers_check_the_fields_the_schemas_document():
    """The readers' shapes (plain Python: jsonschema is no runtime dependency) and docs/schemas list the same
    fields, required and optional, in every object of every record; a field added to one only fails here."""
    from vcrl import rundir

    shapes = {
        "config.schema.json": rundir._CONFIG,
        "state.schema.json": rundir._STATE,
        "iteration.schema.json": rundir._ITERATION,
        "summary.schema.json": rundir._SUMMARY,
    }
    assert sorted(shapes) == sorted(p.name for p in SCHEMAS.glob("*.schema.json") if p.name != "policy.schema.json")
    drift = [d for name, shape in shapes.items() for d in schema_drift(_schema(name), shape, name)]
    assert not drift, drift
    # negative controls: a field the schema has and the reader not, and the other way round
    summary = _schema("summary.schema.json")
    summary["properties"]["subsystems"]["additionalProperties"]["properties"]["bogus"] = {"type": "number"}
    assert schema_drift(summary, rundir._SUMMARY, "summary.schema.json") == [
        "summary.schema.json /subsystems/*: fields ['bogus'] are in one only"
    ]
    state = _schema("state.schema.json")
    del state["properties"]["self_check"]["properties"]["violations"]
    state["properties"]["self_check"]["required"].remove("violations")
    assert schema_drift(state, rundir._STATE, "state.schema.json") == [
        "state.schema.json /self_check: fields ['violations'] are in one only",
        "state.schema.json /self_check: required ['violations']",
    ]


# ---------------------------------------------------------------- Ctrl-C

VCRL = [sys.executable, "-m", "vcrl"]
EARLIEST = 0.3  # s: Python starts and reaches vcrl.cli.main within 0.1 s here; before that a Ctrl-C is Python's own
CRASH = ("Traceback", "Fatal Python error", "Segmentation fault", "Exception ignored")


def complete_output(stdout: str) -> bool:
    """Whether a command's stdout is all of its output (every command here prints JSON, or report's path)."""
    if stdout.rstrip().endswith("report.html"):
        return True
    try:
        json.loads(stdout)
    except ValueError:
        return False
    return True


@dataclass
class Interrupted:
    """One SIGINT sent to a vcrl process: whether it was still running, its exit status and output."""

    running: bool
    returncode: int
    stdout: str
    stderr: str

    @property
    def too_late(self) -> bool:
        """The signal came as the process ended, its work done: exit 0 with all of its output is right then."""
        return self.returncode == 0 and complete_output(self.stdout) and "interrupted" not in self.stderr

    def problems(self) -> list[str]:
        """What breaks the contract (a process that had already ended is not judged)."""
        if not self.running:
            return []
        out = []
        if self.returncode != 130 and not self.too_late:
            out.append(f"exit {self.returncode}" + (" (a segmentation fault)" if self.returncode in (-11, 139) else ""))
        if any(c in self.stderr for c in CRASH):
            out.append(f"a crash or traceback on stderr: {self.stderr[-300:]!r}")
        elif self.returncode == 130 and self.stderr.splitlines()[-1:] != ["vcrl: interrupted"]:
            out.append(f"stderr does not end with 'vcrl: interrupted': {self.stderr[-200:]!r}")
        return out


def interrupt(args: list, when: float, env: dict, ready=None, timeout: float = 300) -> Interrupted:
    """Start `python -m vcrl ARGS`, wait until `ready()` (if given) then `when` seconds, send SIGINT, wait."""
    proc = subprocess.Popen(
        [*VCRL, *map(str, args)], cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    if ready is not None:
        deadline = time.monotonic() + timeout
        while not ready() and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.005)
    time.sleep(when)
    running = proc.poll() is None
    if running:
        proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=timeout)
    return Interrupted(running, proc.returncode, out, err)


def unparseable(root: Path) -> list[str]:
    """The files under `root` that are not whole (temporary files left, records that do not parse)."""
    bad = []
    for p in sorted(root.rglob("*")):
        if p.is_dir():
            continue
        rel = str(p.relative_to(root))
        try:
            if p.name.startswith(".") or p.suffix == ".tmp":
                raise ValueError("a temporary file was left")
            data = p.read_bytes()
            if p.suffix == ".json":
                _strict_json(data.decode())
            elif p.suffix == ".jsonl":
                for line in data.decode().split("\n"):
                    if line.strip():
                        _strict_json(line)
                if data and not data.endswith(b"\n"):
                    raise ValueError("ends inside a line")
            elif p.suffix == ".yaml":
                yaml.safe_load(data.decode())
            elif p.suffix == ".csv":
                if not train_csv_valid(data.decode()):
                    raise ValueError("not a whole training log")
            elif p.suffix == ".npz":
                with np.load(io.BytesIO(data), allow_pickle=False) as z:
                    for k in z.files:
                        z[k]
            elif p.suffix == ".png" and not (data.startswith(b"\x89PNG") and data.endswith(b"IEND\xaeB`\x82")):
                raise ValueError("not a whole PNG")
            elif p.suffix in (".html", ".svg") and not data.rstrip().endswith((b"</html>", b"</svg>")):
                raise ValueError("cut short")
        except Exception as exc:
            bad.append(f"{rel}: {exc}")
    return bad


def same_run(a: Path, b: Path) -> str | None:
    """None if the runs ended identically (assert_same_run: summary, iterations, state, policies; times aside)."""
    try:
        assert_same_run(a, b)
    except AssertionError as exc:
        return str(exc)[:300] or "differs"
    return None


def interrupted_run(ref: Path, out: Path, phase: str, when: float, env: dict) -> tuple[Interrupted, list[str], bool]:
    """`vcrl run labyrinth --trainer optimal` interrupted `when` seconds after its start (`phase` "start") or
    after its run directory appeared ("loop"), then finished with `run --resume` (or afresh if the Ctrl-C came
    before the run directory held a config.yaml): the interruption, what went wrong, and whether the finished
    run is the uninterrupted one."""
    args = ["run", "labyrinth", "--trainer", "optimal", "--out", out, "--no-report", "--json"]
    ready = (out / "config.yaml").exists if phase == "loop" else None
    cut = interrupt(args, when, env, ready=ready)
    problems = cut.problems()
    problems += [f"after the interruption: {x}" for x in unparseable(out)] if out.exists() else []
    again = ["run", "--resume", out, "--no-report", "--json"] if (out / "config.yaml").exists() else args
    done = subprocess.run([*VCRL, *map(str, again)], cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    differs = same_run(ref, out) if done.returncode == 0 else f"exit {done.returncode}: {done.stderr[-300:]!r}"
    if differs:
        problems.append(f"{' '.join(map(str, again[:2]))} afterwards: {differs}")
    return cut, problems, differs is None


@pytest.fixture(scope="module")
def labyrinth_reference(tmp_path_factory) -> Path:
    """The uninterrupted run (the oracle is deterministic: a run with the same seed ends the same)."""
    out = tmp_path_factory.mktemp("labyrinth") / "reference"
    rc, _, err = main_inprocess("run", "labyrinth", "--trainer", "optimal", "--out", out, "--no-report")
    assert rc == 0, err
    return out


def test_ctrl_c_during_run_exits_130_and_resume_ends_as_uninterrupted(labyrinth_reference, tmp_path):
    """Once while Python imports and builds, once while the loop checkpoints (its loop takes about 0.6 s)."""
    rng = random.Random(130)
    env = cli_env()
    moments = [("start", rng.uniform(EARLIEST, 1.5)), ("loop", rng.uniform(0.0, 0.5))]
    problems = []
    for k, (phase, when) in enumerate(moments):
        cut, found, _ = interrupted_run(labyrinth_reference, tmp_path / f"cut{k}", phase, when, env)
        assert cut.running, f"the run had ended before the Ctrl-C at {when:.2f} s ({phase})"
        problems += [f"{phase} + {when:.2f} s: {p}" for p in found]
    assert not problems, problems


# A command replaced by one that gets its Ctrl-C where Python does not let a KeyboardInterrupt through as such
# (signal.raise_signal: the handler runs at once, in the code that is running).
_PATCHED = """
import pathlib, signal, sys, tempfile, time
import vcrl.cli

def command(args):
    {body}
    time.sleep(3)  # a Ctrl-C that is lost lets this finish
    print("finished")
    return 0

vcrl.cli.cmd_plan = command
sys.argv = ["vcrl", "plan", "labyrinth"]
sys.exit(vcrl.cli.main())
"""
# where -> (the command's body, what it prints before the Ctrl-C takes effect)
AWKWARD = {
    # Python discards an exception raised in __del__ (as in JAX's gc callback): "Exception ignored in ..."
    "in __del__": (
        "class Finalised:\n        def __del__(self):\n            signal.raise_signal(signal.SIGINT)\n    Finalised()",
        "",
    ),
    # and turns one raised in __set_name__, while a class is made, into RuntimeError (seen importing scipy)
    "in __set_name__": (
        "class Field:\n"
        "        def __set_name__(self, owner, name):\n"
        "            signal.raise_signal(signal.SIGINT)\n"
        "    class Owner:\n"
        "        field = Field()",
        "",
    ),
    # a module's code (jaxlib's C++ extension aborted when interrupted there): the import is let finish first
    "in an import": (
        "home = pathlib.Path(tempfile.mkdtemp())\n"
        "    (home / 'interrupted_module.py').write_text(\n"
        "        'import signal\\nsignal.raise_signal(signal.SIGINT)\\nprint(\"imported\", flush=True)\\n')\n"
        "    sys.path.insert(0, str(home))\n"
        "    import interrupted_module",
        "imported\n",
    ),
}


@pytest.mark.parametrize("where", list(AWKWARD))
def test_a_ctrl_c_where_python_would_lose_or_rewrap_it_still_exits_130(where):
    """Regression tests of the ways a Ctrl-C went wrong: the command went on to the end and exited 0 (after
    printing "Exception ignored ... KeyboardInterrupt"), died of a RuntimeError with a traceback, or broke an
    import halfway (jaxlib's: an abort)."""
    body, printed = AWKWARD[where]
    r = subprocess.run(
        [sys.executable, "-c", _PATCHED.format(body=body)], cwd=REPO, env=cli_env(), capture_output=True, text=True
    )
    cut = Interrupted(True, r.returncode, r.stdout, r.stderr)
    assert cut.problems() == [] and r.returncode == 130, (r.returncode, r.stderr)
    # interrupted, not run to its end: `vcrl plan` prints its table on stdout when it finishes (no wall-clock
    # bound here: under load the interpreter's start alone can take seconds)
    assert r.stdout == printed


def test_a_ctrl_c_inside_an_atomic_write_leaves_no_temporary_file(tmp_path, monkeypatch):
    """A KeyboardInterrupt just after the temporary file is made (the benchmark once found a .tmp left by a
    Ctrl-C inside tempfile.mkstemp) leaves the old file and nothing else; so does one before the rename."""
    import os

    from vcrl.atomic import write_atomic

    target = tmp_path / "state.json"
    write_atomic(target, "old")
    real_open = os.open

    def open_then_interrupt(*args, **kwargs):
        real_open(*args, **kwargs)
        raise KeyboardInterrupt

    def interrupt_replace(*args, **kwargs):
        raise KeyboardInterrupt

    for name, fake in (("open", open_then_interrupt), ("replace", interrupt_replace)):
        with monkeypatch.context() as m:
            m.setattr(os, name, fake)
            with pytest.raises(KeyboardInterrupt):
                write_atomic(target, "new")
        assert sorted(p.name for p in tmp_path.iterdir()) == ["state.json"] and target.read_text() == "old", name


def _report_copy(runs: dict[str, Path], tmp: Path) -> Path:
    copy = tmp / "report-run"
    if not copy.exists():
        shutil.copytree(runs["exact"], copy)
    return copy


# command name -> its arguments (the runs of the fuzz test, a directory for its outputs)
COMMANDS = {
    "verify": lambda runs, tmp: ["verify", runs["ppo"], "--json"],  # a PPO run: XLA compiles while it loads
    "report": lambda runs, tmp: ["report", _report_copy(runs, tmp)],
    "plan": lambda runs, tmp: ["plan", "labyrinth", "--json", "--prism", tmp / "plan.prism"],
    "baseline": lambda runs, tmp: [
        "baseline",
        "monolithic",
        TWO_ROOMS,
        "--max-steps",
        "512",
        "--config",
        write_yaml(tmp / "mono.yaml", {"ppo": PPO, "loop": {"n_train": 128}}),
        "--json",
    ],
    "export-mdp": lambda runs, tmp: ["env", "export-mdp", "labyrinth", "--json", "--prism", tmp / "labyrinth.prism"],
}


def check_interrupted_command(
    command: str, args: list, moments: list[float], env: dict, watch: Path | None
) -> list[tuple[Interrupted, list[str]]]:
    """Interrupt `args` at each moment: each interruption and what went wrong.  `watch`: a run directory the
    command must leave whole (`report` may rewrite report.html and plots/, nothing else may change)."""
    before = hashes(watch) if watch is not None else {}
    out = []
    for when in moments:
        cut = interrupt(args, when, env)
        problems = cut.problems()
        if watch is not None:
            problems += unparseable(watch)
            after = hashes(watch)
            changed = sorted(r for r in set(before) | set(after) if before.get(r) != after.get(r))
            problems += [f"{r} changed" for r in changed if not may_change(command, r)]
        out.append((cut, [f"{command} at {when:.2f} s: {p}" for p in problems]))
    return out


@pytest.mark.parametrize("command", list(COMMANDS))
def test_ctrl_c_exits_130_without_a_crash(command, runs, tmp_path, jax_cache):  # noqa: F811
    """Two seeded moments within the command's own duration (measured by running it once to the end).

    `verify` of a PPO run ended in a segmentation fault when the Ctrl-C came while XLA compiled its policy
    network, and exited 0 after "Exception ignored ... KeyboardInterrupt" when it came in JAX's gc callback."""
    env = cli_env(jax_cache if command == "baseline" else None)  # the other commands compile afresh every time
    args = COMMANDS[command](runs, tmp_path)
    t0 = time.monotonic()
    whole = subprocess.run([*VCRL, *map(str, args)], cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    duration = time.monotonic() - t0
    assert whole.returncode == 0, whole.stderr
    rng = random.Random(f"ctrl-c {command}")
    moments = [rng.uniform(EARLIEST, max(EARLIEST, 0.9 * duration)) for _ in range(2)]
    watch = args[1] if command in ("verify", "report") else None
    results = check_interrupted_command(command, args, moments, env, watch)
    assert any(cut.running and not cut.too_late for cut, _ in results), "the command had ended before every Ctrl-C"
    problems = [p for _, found in results for p in found]
    assert not problems, problems
