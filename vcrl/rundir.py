"""The run directory: crash-safe artifacts of an ICRL run, and resuming from them.

    config.yaml        the fully resolved configuration (seed, versions, layout)
    state.json         the checkpoint: loop state after the last complete iteration
    iterations.jsonl   one JSON line per iteration
    policies/          policy checkpoints, <subsystem>-<steps>.npz
    summary.json       the outcome
    plots/, report.html

Every write goes to a temporary file that is then renamed, so a crash at any
moment (SIGKILL included) leaves the previous complete iteration intact.
Policy files are named by step count and written before the checkpoint that
refers to them, so a checkpoint never points at a half-written policy.
"""

from __future__ import annotations

import json
from pathlib import Path

import yaml

from vcrl import yamlio
from vcrl.atomic import write_atomic


class RunDirError(ValueError):
    """The directory is not a run, or cannot hold a new one."""


def _json(obj) -> str:
    return json.dumps(obj, default=lambda x: x.item() if hasattr(x, "item") else list(x))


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
            write_atomic(run.path / "config.yaml", yaml.safe_dump(config, sort_keys=False))
        except OSError as exc:
            raise RunDirError(f"cannot create the run directory {run.path}: {exc.strerror or exc}") from None
        return run

    @classmethod
    def open(cls, path: str | Path) -> RunDir:
        run = cls(path)
        if not (run.path / "config.yaml").is_file():
            raise RunDirError(f"{run.path} is not a vcrl run directory (no config.yaml)")
        return run

    def config(self) -> dict:
        try:
            data = yamlio.load((self.path / "config.yaml").read_text())
        except (OSError, yaml.YAMLError) as exc:
            raise RunDirError(f"cannot read {self.path / 'config.yaml'}: {type(exc).__name__}") from None
        if not isinstance(data, dict):
            raise RunDirError(f"{self.path / 'config.yaml'} is not a run configuration")
        return data

    def state(self) -> dict | None:
        """The last checkpoint, or None if the run never finished an iteration."""
        p = self.path / "state.json"
        if not p.exists():
            return None
        try:
            return json.loads(p.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise RunDirError(f"cannot read {p}: {type(exc).__name__}") from None

    def checkpoint(self, state, policies: dict, backend) -> None:
        """Save changed policies, then the loop state (the commit point), then the derived files."""
        for name, policy in policies.items():
            rec = state.subsystems[name]
            fname = f"{name}-{rec.steps:010d}.npz"
            backend.save(name, policy, self.policy_dir / fname, {"iteration": state.iteration})
            rec.policy_file = fname
        write_atomic(self.path / "state.json", _json(state.to_dict()))
        write_atomic(self.path / "iterations.jsonl", "".join(_json(r) + "\n" for r in state.history))
        keep = {r.policy_file for r in state.subsystems.values()}
        for f in self.policy_dir.glob("*.npz"):
            if f.name not in keep:
                f.unlink(missing_ok=True)

    def load_policies(self, state, backend) -> dict:
        return {
            name: backend.load(name, self.policy_dir / rec.policy_file)
            for name, rec in state.subsystems.items()
            if rec.policy_file is not None
        }

    def write_json(self, name: str, obj) -> Path:
        p = self.path / name
        write_atomic(p, json.dumps(obj, indent=2, default=lambda x: x.item() if hasattr(x, "item") else list(x)) + "\n")
        return p
