"""The loop's checkpoint: what ICRL knows about each subsystem, and the run so far (state.json)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field


@dataclass
class SubsystemRecord:
    """What the loop knows about one subsystem (JSON-serialisable)."""

    steps: int = 0
    capped: bool = False
    lower_bound: float = 0.0  # certified: exact inf sigma, or a Clopper-Pearson bound
    estimate: float = 0.0  # point estimate (rollout mean from uniform entry states, as the paper)
    exact: float | None = None  # exact inf_s sigma_c(s) where the backend is exact
    exact_mean: float | None = None
    optimal: float | None = None  # inf_s sigma*_c(s) where the backend knows it
    policy_file: str | None = None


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

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> LoopState:
        d = dict(d)
        d["subsystems"] = {k: SubsystemRecord(**v) for k, v in d["subsystems"].items()}
        return cls(**d)
