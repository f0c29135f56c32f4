"""The labyrinth as an ICRL backend: any layout file, a trainer, and exact verification on its tabular model.

This is the shell that wires a layout to the loop (`vcrl.icrl.backend`): it
owns the tabular model, the trainer (`vcrl.backends.trainers`) and the
rollouts, and declares `Capability.EXACT` and `Capability.CAPABILITY_BOUNDS`
since the layout's model is known exactly.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from vcrl.backends.trainers import OBSERVATIONS, OracleTrainer, PPOTrainer, uniform_table
from vcrl.envs.layout import Layout, load_layout
from vcrl.envs.tabular import tabular_model
from vcrl.hlm.model import HLM
from vcrl.hlm.planning import MetaPolicy
from vcrl.icrl.backend import Capability, CompositeRollouts
from vcrl.learn import OnUpdate, TabularTrainer
from vcrl.spec import Spec
from vcrl.verify import optimal_subsystem_success
from vcrl.verify.estimate import Estimate, estimate_from_counts, split_rollouts
from vcrl.verify.montecarlo import simulate_composite, simulate_subtask

TRAINERS = ("ppo", "optimal")


class LabyrinthBackend:
    """ICRL's view of a layout: trainer `ppo` (JAX PPO, default) or `optimal` (value iteration oracle)."""

    capabilities = frozenset({Capability.EXACT, Capability.CAPABILITY_BOUNDS, Capability.FINITE_ENTRY})

    def __init__(
        self,
        layout: Layout | str | Path,
        trainer: str = "ppo",
        ppo: dict | None = None,
        observation: str = "index",
        pixels: dict | None = None,
    ):
        self.layout = load_layout(layout)
        if trainer not in TRAINERS:
            raise ValueError(f"unknown trainer '{trainer}': choose one of {', '.join(TRAINERS)}")
        if observation not in OBSERVATIONS:
            raise ValueError(f"unknown observation '{observation}': choose one of {', '.join(OBSERVATIONS)}")
        ppo = dict(ppo or {})
        pixel_config = None
        if observation == "pixels":
            from vcrl.envs.pixels import PixelConfig

            pixel_config = PixelConfig.from_dict(pixels)
            pixels = pixel_config.to_dict()
            ppo = {"network": "cnn", **ppo}
            if ppo["network"] != "cnn":
                raise ValueError("image observations need the CNN: set ppo network to 'cnn'")
            pixel_config.check_cnn()
        elif pixels is not None:
            raise ValueError("pixels settings need observation 'pixels'")
        self.observation, self.pixels = observation, pixels
        self.mdp = tabular_model(self.layout)
        self.spec: Spec = self.layout.spec()
        self.ppo = ppo
        self.trainer: TabularTrainer = (
            OracleTrainer(self.mdp, self.spec)
            if trainer == "optimal"
            else PPOTrainer(self.layout, self.mdp, ppo, observation, pixel_config)
        )
        self._tables: dict[str, tuple[Any, np.ndarray]] = {}  # the last table per subsystem, by policy state

    # -- training ---------------------------------------------------------------------

    def train(self, name: str, state, n_steps: int, seed: int, on_update: OnUpdate | None = None):
        return self.trainer.train(name, state, n_steps, seed, on_update)

    def steps(self, state) -> int:
        return 0 if state is None else self.trainer.steps(state)

    def table(self, name: str, state) -> np.ndarray:
        """The policy as an (S, A) table over the tabular states (uniform when untrained)."""
        if state is None:
            return uniform_table(self.mdp)
        cached = self._tables.get(name)
        if cached is not None and cached[0] is state:
            return cached[1]
        table = self.trainer.table(name, state)
        self._tables[name] = (state, table)
        return table

    # -- verification -----------------------------------------------------------------

    def capability_bounds(self) -> dict[str, float]:
        """inf_s sigma*_c(s) per subsystem: no policy can exceed it (a sound hard upper bound on p_c)."""
        return {c.name: optimal_subsystem_success(self.mdp, c).infimum for c in self.spec.subsystems}

    def estimate(self, name: str, state, n_rollouts: int, confidence: float, seed: int) -> Estimate:
        """Rollouts from each entry state, with a Clopper-Pearson lower bound on the worst one."""
        c = self.spec.subsystem(name)
        starts = np.array(sorted(c.entry), dtype=np.int32)
        per = split_rollouts(n_rollouts, len(starts))
        if state is None:
            succ, steps = simulate_subtask(
                self.mdp, uniform_table(self.mdp), starts, c.exit, c.horizon, per, np.random.default_rng(seed)
            )
        else:
            succ, steps = self.trainer.rollouts(name, state, starts, per, c.horizon, seed)
        return estimate_from_counts(succ, np.full(len(starts), per), confidence, steps)

    def composite_rollouts(
        self, hlm: HLM, meta_policy: MetaPolicy, states: Mapping[str, Any], n_rollouts: int, seed: int
    ) -> CompositeRollouts:
        """Monte Carlo episodes of the composition in the tabular model (the executed policy tables)."""
        tables = {n: self.table(n, states.get(n)) for n in hlm.names}
        succ, steps = simulate_composite(self.mdp, hlm, meta_policy, tables, n_rollouts, np.random.default_rng(seed))
        return CompositeRollouts(int(succ), int(n_rollouts), int(steps))

    # -- persistence and records -------------------------------------------------------

    def save(self, name: str, state, path: Path, extra: dict) -> None:
        c = self.spec.subsystem(name)
        header = {
            "name": c.name,
            "entry": sorted(map(list, c.entry)),
            "exit": sorted(map(list, c.exit)),
            "horizon": c.horizon,
        }
        self.trainer.save(name, state, path, header, extra)

    def load(self, name: str, path: Path):
        return self.trainer.load(name, path)

    def config(self) -> dict:
        return {
            "trainer": self.trainer.name,
            "observation": self.observation,
            "pixels": self.pixels,
            "ppo": self.trainer.config(),
        }
