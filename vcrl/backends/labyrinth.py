"""The labyrinth as an ICRL backend: any layout file, a trainer, and exact verification on its tabular model.

This is the shell that wires a layout to the loop (`vcrl.icrl.backend`): it
builds the layout's tabular model and its trainer (`vcrl.backends.trainers`:
`ppo`, `optimal`, or `sb3:ALGORITHM` for any Stable-Baselines3 algorithm with
a discrete-action policy; `vcrl.backends.model_based`: `model-based`);
everything else, exact verification included, is
`vcrl.backends.tabular.TabularBackend`'s, since the layout's model is known
exactly.
"""

from __future__ import annotations

from pathlib import Path

from vcrl.backends.model_based import ModelBasedTrainer
from vcrl.backends.tabular import TabularBackend
from vcrl.backends.trainers import (
    OBSERVATIONS,
    SB3_PREFIX,
    LocalOracleTrainer,
    LocalPPOTrainer,
    OracleTrainer,
    PPOTrainer,
    SB3LabyrinthTrainer,
    sb3_algorithm,
)
from vcrl.envs.layout import Layout, load_layout
from vcrl.envs.tabular import tabular_model
from vcrl.learn import TabularTrainer
from vcrl.trainer_names import BUILTIN_TRAINERS

TRAINERS = BUILTIN_TRAINERS  # and sb3:ALGORITHM (SB3_PREFIX)


class LabyrinthBackend(TabularBackend):
    """ICRL's view of a layout: trainer `ppo` (JAX PPO, default), `optimal` (value iteration oracle),
    `model-based` (model-based RL, settings `model_based`) or `sb3:ALGORITHM` (Stable-Baselines3 on the
    MiniGrid env, hyperparameters `sb3` in RL Zoo's style).

    Verification, sigma* bounds, rollouts and persistence are `TabularBackend`'s, on the layout's model."""

    def __init__(
        self,
        layout: Layout | str | Path,
        trainer: str = "ppo",
        ppo: dict | None = None,
        observation: str = "index",
        pixels: dict | None = None,
        sb3: dict | None = None,
        model_based: dict | None = None,
    ):
        self.layout = load_layout(layout)
        algorithm = sb3_algorithm(trainer)
        if trainer not in TRAINERS and algorithm is None:
            raise ValueError(
                f"unknown trainer '{trainer}': choose one of {', '.join(TRAINERS)} or {SB3_PREFIX}ALGORITHM"
            )
        if sb3 is not None and algorithm is None:
            raise ValueError(f"sb3 settings need an {SB3_PREFIX}ALGORITHM trainer, not {trainer!r}")
        if model_based is not None and trainer != "model-based":
            raise ValueError(f"model_based settings need trainer model-based, not {trainer!r}")
        if trainer == "model-based" and observation != "index":
            raise ValueError(
                f"trainer model-based learns a table over the model's states: observation index, not {observation}"
            )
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
        if observation == "local" and trainer not in ("ppo", "optimal"):
            raise ValueError(
                f"observation local trains with trainer ppo or optimal (in each room's local model), not {trainer}"
            )
        self.observation, self.pixels = observation, pixels
        mdp, spec = tabular_model(self.layout), self.layout.spec()
        self.ppo = ppo
        chosen: TabularTrainer
        if algorithm is not None:
            chosen = SB3LabyrinthTrainer(self.layout, mdp, spec, algorithm, sb3, observation)
        elif trainer == "model-based":
            chosen = ModelBasedTrainer(mdp, spec, model_based)
        elif trainer == "optimal" and observation == "local":
            chosen = LocalOracleTrainer(self.layout, mdp, spec)
        elif trainer == "optimal":
            chosen = OracleTrainer(mdp, spec)
        elif observation == "local":
            chosen = LocalPPOTrainer(self.layout, mdp, ppo)
        else:
            chosen = PPOTrainer(self.layout, mdp, ppo, observation, pixel_config)
        super().__init__(mdp, spec, chosen)

    def local_model(self, name: str):
        """Subsystem `name`'s room-local model (`vcrl.envs.rooms.LocalModel`; observation local only)."""
        if not isinstance(self.trainer, LocalPPOTrainer | LocalOracleTrainer):
            raise ValueError(f"subsystem {name} has no local model: observation local trains in them")
        return self.trainer.local[name]

    def config(self) -> dict:
        section = (
            "sb3"
            if isinstance(self.trainer, SB3LabyrinthTrainer)
            else "model_based"
            if isinstance(self.trainer, ModelBasedTrainer)
            else "ppo"
        )
        return {
            "trainer": self.trainer.name,
            "observation": self.observation,
            "pixels": self.pixels,
            section: self.trainer.config(),
            "policy": self.policy,
        }
