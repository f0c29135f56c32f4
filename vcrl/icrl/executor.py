"""Where the loop's trainings and rollout estimates run: the executor seam, and the in-process executor.

ICRL's work is training and estimating subsystems that do not depend on
each other within an iteration (a batch, `loop.batch`).  The loop hands an
executor a list of tasks and gets their results back in the same order;
how and where they run is the executor's business:

- `LocalExecutor` (here): in this process, one after the other, on the
  loop's own backend;
- `vcrl.executors.process.ProcessExecutor`: a spawned process pool on this
  machine;
- `vcrl.executors.ray.RayExecutor`: Ray tasks on a cluster.

A task is a pure function of its fields (the policy state it continues from,
its step count or rollout count, and its seed), so where it runs cannot
change its result, and a task whose worker died can simply be run again.
Every executor runs a task through `run_train` / `run_estimate` below on a
backend built from the same resolved configuration.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

from vcrl.icrl.backend import Backend, PolicyState
from vcrl.verify.estimate import Estimate


@dataclass(frozen=True)
class TrainTask:
    """Train subsystem `name` for `n_steps` steps from `state` (None: a fresh policy from `seed`)."""

    name: str
    state: PolicyState | None
    n_steps: int
    seed: int


@dataclass(frozen=True)
class TrainResult:
    """A trained policy state, the trainer's per-update diagnostics, and where and how long it ran."""

    state: PolicyState
    updates: list[dict] = field(default_factory=list)
    seconds: float = 0.0  # wall time of the training itself, in the worker
    worker: str = "local"  # which worker ran it (host:pid), for the records of a benchmark
    peak_rss_mib: float | None = None  # the worker process's peak memory so far (process and ray executors)


@dataclass(frozen=True)
class EstimateTask:
    """Roll out the policy `state` of `name` from its entry states (`Backend.estimate`)."""

    name: str
    state: PolicyState | None
    n_rollouts: int
    confidence: float
    seed: int


@runtime_checkable
class Executor(Protocol):
    """Runs batches of tasks; results come back in the order of the tasks."""

    name: str  # local, process or ray
    workers: int  # how many tasks it runs at once

    def train(self, tasks: Sequence[TrainTask]) -> list[TrainResult]: ...

    def estimate(self, tasks: Sequence[EstimateTask]) -> list[Estimate]: ...

    def close(self) -> None:
        """Release the workers (idempotent)."""
        ...


def run_train(backend: Backend, task: TrainTask, worker: str = "local") -> TrainResult:
    """One training on `backend`: the one definition every executor runs."""
    updates: list[dict] = []
    t0 = time.perf_counter()
    state = backend.train(task.name, task.state, task.n_steps, task.seed, updates.append)
    return TrainResult(state, updates, time.perf_counter() - t0, worker)


def run_estimate(backend: Backend, task: EstimateTask) -> Estimate:
    """One rollout estimate on `backend`: the one definition every executor runs."""
    return backend.estimate(task.name, task.state, task.n_rollouts, task.confidence, task.seed)


class LocalExecutor:
    """The tasks in this process, one after the other, on the loop's backend (the default)."""

    name = "local"
    workers = 1

    def __init__(self, backend: Backend):
        self.backend = backend

    def train(self, tasks: Sequence[TrainTask]) -> list[TrainResult]:
        return [run_train(self.backend, t) for t in tasks]

    def estimate(self, tasks: Sequence[EstimateTask]) -> list[Estimate]:
        return [run_estimate(self.backend, t) for t in tasks]

    def close(self) -> None:
        pass
