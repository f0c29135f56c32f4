"""The loop's checkpoint: what ICRL knows about each subsystem, and the run so far (state.json)."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from typing import Any


@dataclass
class SubsystemRecord:
    """What the loop knows about one subsystem (JSON-serialisable)."""

    steps: int = 0
    capped: bool = False
    # the value the loop plans with: exact inf_s sigma_c(s) (estimator exact, a certified value), or the working
    # value (worst entry state's rollout mean - certify_margin; estimator rollouts, never itself a certificate)
    lower_bound: float = 0.0
    estimate: float = 0.0  # point estimate (rollout mean from uniform entry states, as the paper)
    exact: float | None = None  # exact inf_s sigma_c(s) where the backend is exact
    exact_mean: float | None = None
    optimal: float | None = None  # inf_s sigma*_c(s) where the backend knows it
    policy_file: str | None = None
    policy_sha256: str | None = None  # of the policy file: a flipped byte is detected before loading
    curve: list[float] = field(default_factory=list)  # lower_bound before the first training and after each one


@dataclass
class LoopState:
    """Everything needed to continue a run exactly (policies live in their own files)."""

    iteration: int = 0
    total_steps: int = 0
    estimation_steps: int = 0
    subsystems: dict[str, SubsystemRecord] = field(default_factory=dict)
    history: list[dict] = field(default_factory=list)
    status: str | None = None
    reason: str | None = None
    elapsed_s: float = 0.0
    # the alpha ledger of rollouts mode (vcrl.verify.certify): attempts made, alpha spent, their rollout steps
    attempts: int = 0
    alpha_spent: float = 0.0
    certification_steps: int = 0
    certified: float = 0.0  # the HLM value of the passing attempt's bounds (0 until one passes)
    pending: list[str] = field(default_factory=list)  # failed in the last attempt: train before the next
    self_check: dict[str, int] = field(default_factory=lambda: {"bounds": 0, "violations": 0})
    # task transfer: subsystems adopted from a library, name -> {key, steps, trained_in, basis, bound, alpha,
    # certificate}; a library bound applies while the subsystem still has `steps` steps (not trained again), and
    # its alpha is charged to this run whether or not the final route uses it (the route is chosen after)
    inherited: dict[str, dict] = field(default_factory=dict)

    @property
    def alpha_inherited(self) -> float:
        """The alpha of the library bounds this run may use (rollouts mode): part of its own alpha budget."""
        return float(sum(v["alpha"] for v in self.inherited.values()))

    def certifications(self) -> list[dict]:
        """Every certification attempt of the run, in order (each iteration record keeps its own)."""
        return [a for r in self.history for a in r.get("certifications", [])]

    def inherits(self, name: str) -> dict | None:
        """The library certificate `name` still stands on (None once it has been trained here)."""
        v = self.inherited.get(name)
        return v if v is not None and self.subsystems[name].steps == v["steps"] else None

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> LoopState:
        d = dict(d)
        d["subsystems"] = {k: SubsystemRecord(**v) for k, v in d["subsystems"].items()}
        return cls(**d)


def trained_in(record: Mapping[str, Any]) -> dict[str, int]:
    """The subsystems an iteration record trained, in training order, with the steps each was trained for: its
    `batch` (loop.batch > 1), else its one `trained` subsystem ({} for a plan-only record)."""
    if "batch" in record:
        return {str(n): int(k) for n, k in record["batch"].items()}
    return {record["trained"]: int(record["steps_trained"])} if record.get("trained") is not None else {}
