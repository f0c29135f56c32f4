"""The run directory: crash-safe, versioned records of an ICRL run, and resuming from them.

    config.yaml        the fully resolved configuration (seed, versions, layout)
    state.json         the checkpoint: loop state after the last complete iteration
    iterations.jsonl   one JSON line per iteration
    train.csv          the learner's diagnostics, one row per update (PPO: losses, approx_kl, ...)
    policies/          policy checkpoints, <subsystem>-<steps>.npz
    summary.json       the outcome
    plots/, report.html

config.yaml, state.json, every line of iterations.jsonl and summary.json
carry `schema_version` (RUN_SCHEMA_VERSION; their JSON Schemas are in
docs/schemas/).  A record of another version, or one written before records
were versioned, is refused with one line (RunDirError), never misread.

Every write goes to a temporary file that is then renamed, so a crash at any
moment (SIGKILL included) leaves the previous complete iteration intact.
Policy files are named by step count and written before the checkpoint that
refers to them, so a checkpoint never points at a half-written policy;
train.csv rows of an iteration whose checkpoint was never committed are
dropped on resume.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
from pathlib import Path
from typing import Any

import yaml

from vcrl import __version__, jsonio, yamlio
from vcrl.atomic import write_atomic

#: The version of the run records' layout; bumped on any change a reader must know about.
RUN_SCHEMA_VERSION = 2


class RunDirError(ValueError):
    """The directory is not a run, cannot hold a new one, or holds records this vcrl cannot read."""


def stamp(record: dict) -> dict:
    """`record` with the run schema version as its first key."""
    return {"schema_version": RUN_SCHEMA_VERSION, **{k: v for k, v in record.items() if k != "schema_version"}}


def check_version(record: Any, where: Path | str) -> dict:
    """Return `record` without its schema_version, or raise RunDirError if it is not of this version."""
    if not isinstance(record, dict):
        raise RunDirError(f"{where} is not a vcrl run record")
    version = record.get("schema_version", 1)  # records before versioning had no field: version 1
    if version != RUN_SCHEMA_VERSION:
        raise RunDirError(
            f"{where} has run schema version {version}"
            + (" (written before run records were versioned)" if "schema_version" not in record else "")
            + f"; this vcrl {__version__} reads version {RUN_SCHEMA_VERSION}: rerun it, or use the vcrl that wrote it"
        )
    return {k: v for k, v in record.items() if k != "schema_version"}


class RunDir:
    """A run's directory; `create` a new one or `open` an existing one to resume."""

    def __init__(self, path: str | Path):
        self.path = Path(path)

    @property
    def policy_dir(self) -> Path:
        return self.path / "policies"

    @classmethod
    def check_new(cls, path: str | Path) -> None:
        """Raise RunDirError unless `path` can hold a new run (so a caller can check before it prints)."""
        path = Path(path)
        if (path / "state.json").exists() or (path / "config.yaml").exists():
            raise RunDirError(f"{path} already holds a run: resume it with --resume, or choose another --out")
        if path.exists() and not path.is_dir():
            raise RunDirError(f"{path} exists and is not a directory")
        above = next((a for a in path.absolute().parents if a.exists()), None)
        if above is not None and not above.is_dir():
            raise RunDirError(f"cannot create the run directory {path}: {above} is not a directory")

    @classmethod
    def create(cls, path: str | Path, config: dict) -> RunDir:
        run = cls(path)
        cls.check_new(run.path)
        try:
            run.policy_dir.mkdir(parents=True, exist_ok=True)
            (run.path / "plots").mkdir(exist_ok=True)
            write_atomic(run.path / "config.yaml", yaml.safe_dump(stamp(config), sort_keys=False))
        except OSError as exc:
            raise RunDirError(f"cannot create the run directory {run.path}: {exc.strerror or exc}") from None
        return run

    @classmethod
    def open(cls, path: str | Path) -> RunDir:
        run = cls(path)
        if not (run.path / "config.yaml").is_file():
            raise RunDirError(f"{run.path} is not a vcrl run directory (no config.yaml)")
        return run

    # -- reading ---------------------------------------------------------------------------

    def _text(self, name: str) -> str:
        p = self.path / name
        try:
            return p.read_text()
        except (OSError, UnicodeDecodeError) as exc:
            raise RunDirError(f"cannot read {p}: {type(exc).__name__}") from None

    def config(self) -> dict:
        p = self.path / "config.yaml"
        try:
            data = yamlio.load(self._text("config.yaml"))
        except yaml.YAMLError as exc:
            raise RunDirError(f"cannot read {p}: not valid YAML at {yamlio.describe(exc)}") from None
        if not isinstance(data, dict):
            raise RunDirError(f"{p} is not a run configuration")
        return check_version(data, p)

    def _json(self, name: str) -> Any:
        try:
            return json.loads(self._text(name))
        except json.JSONDecodeError as exc:
            raise RunDirError(f"cannot read {self.path / name}: {type(exc).__name__}") from None

    def state(self) -> dict | None:
        """The last checkpoint, or None if the run never finished an iteration."""
        if not (self.path / "state.json").exists():
            return None
        return check_version(self._json("state.json"), self.path / "state.json")

    def summary(self) -> dict | None:
        """summary.json, or None if the run has not written one."""
        if not (self.path / "summary.json").exists():
            return None
        return check_version(self._json("summary.json"), self.path / "summary.json")

    def iterations(self) -> list[dict]:
        """The records of iterations.jsonl, in order (empty before the first iteration)."""
        p = self.path / "iterations.jsonl"
        if not p.exists():
            return []
        out = []
        for i, line in enumerate(self._text("iterations.jsonl").splitlines(), 1):
            if not line.strip():
                continue
            try:
                out.append(check_version(json.loads(line), f"{p}:{i}"))
            except json.JSONDecodeError as exc:
                raise RunDirError(f"cannot read {p}, line {i}: {type(exc).__name__}") from None
        return out

    def train_log(self) -> list[dict]:
        """train.csv as rows of strings (empty when the learner logs nothing)."""
        p = self.path / "train.csv"
        return list(csv.DictReader(io.StringIO(self._text("train.csv")))) if p.exists() else []

    # -- writing ---------------------------------------------------------------------------

    def checkpoint(self, state, policies: dict, backend, train_rows: list[dict] | None = None) -> None:
        """Save changed policies and diagnostics, then the loop state (the commit point), then the derived files."""
        for name, policy in policies.items():
            rec = state.subsystems[name]
            fname = f"{name}-{rec.steps:010d}.npz"
            backend.save(name, policy, self.policy_dir / fname, {"iteration": state.iteration})
            rec.policy_file = fname
            rec.policy_sha256 = hashlib.sha256((self.policy_dir / fname).read_bytes()).hexdigest()
        if train_rows:
            self._append_train_rows(train_rows)
        write_atomic(self.path / "state.json", jsonio.dumps(stamp(state.to_dict())))
        write_atomic(self.path / "iterations.jsonl", "".join(jsonio.dumps(stamp(r)) + "\n" for r in state.history))
        keep = {r.policy_file for r in state.subsystems.values()}
        for f in self.policy_dir.glob("*.npz"):
            if f.name not in keep:
                f.unlink(missing_ok=True)

    def _append_train_rows(self, rows: list[dict]) -> None:
        p = self.path / "train.csv"
        old = self._text("train.csv") if p.exists() else ""
        columns = next(csv.reader(io.StringIO(old)), None) if old else None
        columns = columns or list(rows[0])
        buf = io.StringIO()
        writer = csv.DictWriter(buf, columns, extrasaction="ignore", lineterminator="\n")
        if not old:
            writer.writeheader()
        writer.writerows(rows)
        write_atomic(p, old + buf.getvalue())

    def trim_train_log(self, iteration: int) -> None:
        """Drop train.csv rows of iterations after `iteration` (written before a crash, never committed)."""
        p = self.path / "train.csv"
        if not p.exists():
            return
        text = self._text("train.csv")
        rows = list(csv.DictReader(io.StringIO(text)))
        keep = [r for r in rows if r.get("iteration", "").isdigit() and int(r["iteration"]) <= iteration]
        if len(keep) == len(rows):
            return
        columns = next(csv.reader(io.StringIO(text)))
        buf = io.StringIO()
        writer = csv.DictWriter(buf, columns, lineterminator="\n")
        writer.writeheader()
        writer.writerows(keep)
        write_atomic(p, buf.getvalue())

    def load_policies(self, state, backend) -> dict:
        """Every checkpointed policy, each checked against its checksum in state.json before it is loaded."""
        out = {}
        for name, rec in state.subsystems.items():
            if rec.policy_file is None:
                continue
            path = self.policy_dir / rec.policy_file
            try:
                digest = hashlib.sha256(path.read_bytes()).hexdigest()
            except OSError as exc:
                raise RunDirError(f"cannot read {path}: {exc.strerror or type(exc).__name__}") from None
            if rec.policy_sha256 is not None and digest != rec.policy_sha256:
                raise RunDirError(f"{path} does not match its checksum in state.json: the file is corrupt")
            out[name] = backend.load(name, path)
        return out

    def write_json(self, name: str, obj) -> Path:
        """Write a versioned JSON record (summary.json) atomically."""
        p = self.path / name
        write_atomic(p, jsonio.dumps(stamp(obj), indent=2) + "\n")
        return p
