"""`vcrl.load_run(DIR)`: a finished (or interrupted) run directory as Python objects.

A run's policies come back as the policies that were certified: on a
tabular layout, the (S, A) action distribution over the model's states that
exact verification and vcrl's rollouts used (`Policy.table`).  Calling a
`Policy` samples from that distribution; for the `optimal` trainer the
rows are one-hot, so sampling is the greedy action.  A network's own
`argmax` would be a different policy, not covered by the certificate.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from vcrl.spec import State


@dataclass(frozen=True)
class Policy:
    """One subsystem's certified policy: observation -> action.

    `observation` is a model state (the labyrinth's (x, y, d), as the MiniGrid
    env gives with `observation="state"`; a toy-text env's integer), or the
    state's index in `states` (`observation="index"`).
    """

    subsystem: str
    kind: str  # "sampling" or "greedy" (vcrl.trainer_names.POLICY_KINDS)
    trained: bool  # False: the loop's untrained policy, uniform over actions
    steps: int
    table: np.ndarray  # (S, A) action probabilities over `states`
    states: tuple[State, ...]  # the model state of each row of `table`
    rng: np.random.Generator = field(default_factory=lambda: np.random.default_rng(0), repr=False, compare=False)
    _index: dict = field(default_factory=dict, repr=False, compare=False)

    def __post_init__(self) -> None:
        self._index.update({s: i for i, s in enumerate(self.states)})

    def state_index(self, observation: Any) -> int:
        """The row of `table` for an observation (a state index, or (x, y, d))."""
        obs = np.asarray(observation)
        key = int(obs) if obs.ndim == 0 else tuple(int(v) for v in obs.reshape(-1))
        if key in self._index:
            return self._index[key]
        if isinstance(key, int) and 0 <= key < len(self.states):
            return key  # a state index (the two coincide where states are the integers 0..S-1)
        raise ValueError(f"{key} is neither a state of the model nor a state index")

    def probabilities(self, observation: Any) -> np.ndarray:
        """The action distribution at an observation."""
        return self.table[self.state_index(observation)]

    def __call__(self, observation: Any, rng: np.random.Generator | None = None) -> int:
        """An action drawn from the certified distribution (`rng`, or the policy's own seeded generator)."""
        p = self.probabilities(observation)
        return int((rng or self.rng).choice(len(p), p=p))


@dataclass(frozen=True)
class Run:
    """A run directory's records: `summary` is None while the run is going or was interrupted."""

    path: Path
    config: dict
    summary: dict | None
    iterations: list[dict]
    policies: Mapping[str, Policy]

    @property
    def finished(self) -> bool:
        return self.summary is not None


def load_run(path: str | Path) -> Run:
    """Read a run directory: its configuration, summary, iteration records and every subsystem's policy.

    Policy files are checked against their checksums in state.json.  Raises
    `vcrl.rundir.RunDirError` (one line, naming the file) on a directory that
    is not a vcrl run, or is corrupt or of another schema version.
    """
    from vcrl.experiment import loop_state, rebuild
    from vcrl.icrl.backend import exact_backend
    from vcrl.rundir import RunDir, RunDirError

    rundir = RunDir.open(path)
    config = rundir.config()
    backend, _ = rebuild(rundir)
    exact = exact_backend(backend)
    if exact is None:  # every built-in backend is tabular; others get their own policy wrapper
        raise RunDirError(f"{rundir.path}: load_run needs a tabular backend, this run's has no tabular model")
    state = loop_state(rundir)
    from vcrl.experiment import load_policies

    trained = load_policies(rundir, state, backend) if state is not None else {}
    kind = backend.policy["kind"]  # the trainer's own word on what it certifies
    states = tuple(exact.mdp.states)
    policies = {
        c.name: Policy(
            subsystem=c.name,
            kind=kind,
            trained=c.name in trained,
            steps=state.subsystems[c.name].steps if state is not None else 0,
            table=np.asarray(exact.table(c.name, trained.get(c.name)), dtype=np.float64),
            states=states,
        )
        for c in backend.spec.subsystems
    }
    return Run(rundir.path, config, rundir.summary(), rundir.iterations(), policies)
