"""The labyrinth's trainers (`vcrl.learn.TabularTrainer`): JAX PPO on the layout's JAX env, any
Stable-Baselines3 algorithm on the real MiniGrid env, and an oracle.

`PPOTrainer` trains one PPO policy per subsystem on the functional JAX
environment of the layout (`vcrl.envs.jax_env`), with the network input
chosen by `observation`; its policy table applies the network to every
tabular state's input (float32 probabilities, renormalised in float64).  That
table is the certified policy: every rollout that estimates or certifies it
samples the table on the tabular model in float64 (`vcrl.verify.montecarlo`,
as vcrl.load_run's policies do), never the JAX environment's float32 slip
CDF and float32 action sampler, which only train (README, "What exact
covers").  `OracleTrainer` (`--trainer optimal`) charges the
steps it is asked for and returns a deterministic policy greedy in the
finite-horizon value iteration of the tabular model (`vcrl.verify`).
`SB3LabyrinthTrainer` (`--trainer sb3:PPO`, `sb3:A2C`, `sb3:DQN`, ...) trains
with `vcrl.learn.sb3` on `vcrl.envs.minigrid_env.LabyrinthEnv`.

Every trainer names the policy it certifies (`kind`, as `vcrl.trainer_names.POLICY_KINDS`):
"sampling" (the table is the distribution actions are drawn from) or
"greedy" (one-hot rows), and the suffix of its policy files (`policy_suffix`).
"""

from __future__ import annotations

import functools
import os

from vcrl.jaxsetup import jax_defaults

os.environ.update(jax_defaults())  # before JAX is imported: the CPU, and the compilation cache

from collections.abc import Mapping
from dataclasses import asdict, dataclass
from functools import cached_property, lru_cache
from pathlib import Path
from typing import Any

import numpy as np

from vcrl.envs.layout import Layout
from vcrl.learn import OnUpdate
from vcrl.learn.io import load_policy, save_policy
from vcrl.mdp import TabularMDP
from vcrl.spec import Spec
from vcrl.verify import greedy_optimal_table
from vcrl.verify.montecarlo import simulate_subtask

# Fully observable network inputs: the one-hot of the tabular state (what SB3 feeds an MLP for a
# Discrete observation space), or one-hot x, y and d concatenated.  With the factored "xyd" input
# PPO plateaus on c1 at ~0.95 exact success; with "index" it reaches 1.0 within 50k steps (both
# measured with SB3's value-head gain 1.0, before vcrl's default became 0.0).
# "pixels": the agent's egocentric RGB view rendered by MiniGrid (vcrl.envs.pixels; the paper's Section 6.2),
# looked up per state, with the Nature CNN; the policy table applies the CNN to every state's image.
# "local": a rooms labyrinth's subsystems each train in their room's local model (vcrl.envs.rooms) and observe
# the local state index, so that a policy runs unchanged wherever its room is placed (task transfer).
OBSERVATIONS = ("index", "xyd", "pixels", "local")


def uniform_table(mdp: TabularMDP) -> np.ndarray:
    """The untrained policy: every action equally likely in every state."""
    return np.full((mdp.n_states, mdp.n_actions), 1.0 / mdp.n_actions)


# -- the oracle ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class OracleState:
    """The `optimal` trainer's policy: a deterministic table, and the steps it was charged."""

    table: np.ndarray
    steps: int


class OracleTrainer:
    """Value iteration instead of learning: the stationary policy greedy with T_c steps to go.

    sigma* itself needs a policy that depends on the steps left; a stationary
    policy cannot always match it (c4: 0.9755 against 0.9877).
    """

    name = "optimal"
    kind = "greedy"
    policy_suffix = ".npz"

    def __init__(self, mdp: TabularMDP, spec: Spec):
        self.mdp, self.spec = mdp, spec

    def train(
        self, subsystem: str, state: OracleState | None, n_steps: int, seed: int, on_update: OnUpdate | None = None
    ) -> OracleState:
        if state is None:
            c = self.spec.subsystem(subsystem)
            return OracleState(greedy_optimal_table(self.mdp, c.exit, c.horizon), int(n_steps))
        return OracleState(state.table, state.steps + int(n_steps))

    def steps(self, state: OracleState) -> int:
        return int(state.steps)

    def table(self, subsystem: str, state: OracleState) -> np.ndarray:
        return state.table

    def rollouts(
        self, subsystem: str, state: OracleState, starts: np.ndarray, n_per_start: int, horizon: int, seed: int
    ) -> tuple[np.ndarray, int]:
        exit_states = self.spec.subsystem(subsystem).exit
        rng = np.random.default_rng(seed)
        return simulate_subtask(self.mdp, state.table, starts, exit_states, horizon, n_per_start, rng)

    def save(self, subsystem: str, state: OracleState, path: Path, header: dict, extra: dict) -> None:
        save_policy(
            path,
            {"table": state.table},
            subsystem=header,
            steps=state.steps,
            algorithm=self.name,
            config={},
            extra=extra,
        )

    def load(self, subsystem: str, path: Path) -> OracleState:
        template = {"table": np.zeros((self.mdp.n_states, self.mdp.n_actions))}
        tree, meta = load_policy(path, template)
        return OracleState(np.asarray(tree["table"]), int(meta["steps"]))

    def config(self) -> dict:
        return {}


# -- PPO on the JAX environment --------------------------------------------------------------------


class JaxPPOTrainer:
    """vcrl's JAX PPO (`vcrl.learn.ppo`) on a functional JAX environment, one policy per subsystem.

    Subclasses give the algorithm (`algo`: the `PPO` of their `FunctionalEnv`), each subsystem's
    environment arrays (`env_params`), the policy table and rollouts; training, step counts, the
    configuration and policy files are the same for all."""

    name = "ppo"
    kind = "sampling"
    policy_suffix = ".npz"
    ppo: dict
    algo: Any  # the PPO of the subclass's FunctionalEnv

    @property
    def env_params(self) -> dict[str, Any]:
        """Subsystem -> that subsystem's environment arrays (the subclass's)."""
        raise NotImplementedError

    def config(self) -> dict:
        from vcrl.learn.ppo import PPOConfig

        return asdict(PPOConfig(**self.ppo))

    def train(self, subsystem: str, state, n_steps: int, seed: int, on_update: OnUpdate | None = None):
        import jax

        params = self.env_params[subsystem]
        if state is None:
            state = self.algo.init(params, seed)
        updates: list = []
        state = self.algo.train(state, params, n_steps, lambda i, n, st, metrics: updates.append(metrics))
        # JAX dispatches asynchronously: wait, so that the loop's train time (steps/s) is the real one;
        # the diagnostics are fetched once, after the last update, so the updates still pipeline
        state = jax.block_until_ready(state)
        if on_update is not None:
            for metrics in jax.device_get(updates):
                on_update({k: float(v) for k, v in metrics.items()})
        return state

    def steps(self, state) -> int:
        return int(state.steps)

    def save(self, subsystem: str, state, path: Path, header: dict, extra: dict) -> None:
        save_policy(
            path,
            state,
            subsystem=header,
            steps=int(state.steps),
            algorithm=self.name,
            config=self.config(),
            extra=extra,
        )

    def load(self, subsystem: str, path: Path):
        state, _ = load_policy(path, self.algo.init(self.env_params[subsystem], 0))
        return state


class PPOTrainer(JaxPPOTrainer):
    """vcrl's JAX PPO on the layout's JAX environment (`vcrl.envs.jax_env`), with the network input `observation`."""

    def __init__(
        self, layout: Layout, mdp: TabularMDP, ppo: dict, observation: str = "index", pixel_config: Any = None
    ):
        self.layout, self.mdp, self.ppo = layout, mdp, dict(ppo)
        self.observation = observation
        self.pixel_config = pixel_config

    @cached_property
    def algo(self):
        import jax.numpy as jnp

        from vcrl.envs import jax_env as je
        from vcrl.learn.ppo import PPO, FunctionalEnv, PPOConfig

        if self.observation == "pixels":
            return PPO(pixel_functional_env(), PPOConfig(**self.ppo))
        index = self.observation == "index"
        env = FunctionalEnv(
            je.reset,
            je.step,
            je.state_index if index else je.onehot,
            lambda row, p: je.EnvState(row[0], row[1], row[2], jnp.zeros((), jnp.int32)),
            n_actions=3,
            n_categories=self.mdp.n_states if index else 0,
        )
        return PPO(env, PPOConfig(**self.ppo))

    @cached_property
    def env_params(self) -> dict[str, Any]:
        from vcrl.envs import jax_env as je

        if self.observation == "pixels":
            from vcrl.envs.pixels import PixelParams

            images = self.features  # one table, shared by every subsystem
            return {c.name: PixelParams(je.make_params(self.layout, c.name), images) for c in self.layout.subsystems}
        return {c.name: je.make_params(self.layout, c.name) for c in self.layout.subsystems}

    @cached_property
    def features(self):
        """Network inputs of every tabular state, for turning a network into a policy table."""
        import jax.numpy as jnp

        from vcrl.envs import jax_env as je

        if self.observation == "index":
            return jnp.arange(self.mdp.n_states, dtype=jnp.int32)
        if self.observation == "pixels":  # every state's egocentric image, rendered by MiniGrid
            from vcrl.envs.pixels import pixel_table

            return jnp.asarray(pixel_table(self.layout, self.pixel_config))
        st = np.asarray(self.mdp.states, dtype=np.int32)
        p = next(iter(self.env_params.values()))
        return je.onehot(je.EnvState(*(jnp.asarray(st[:, i]) for i in range(3)), jnp.zeros(len(st), jnp.int32)), p)

    def table(self, subsystem: str, state) -> np.ndarray:
        if self.observation == "pixels":  # the CNN on every state's image, in fixed-size batches
            return batched_action_probs(self.algo, state.params, self.features)
        return self.algo.action_probs(state.params, self.features)

    def rollouts(
        self, subsystem: str, state, starts: np.ndarray, n_per_start: int, horizon: int, seed: int
    ) -> tuple[np.ndarray, int]:
        """Episodes of the policy's table on the tabular model, sampled in float64: the certified policy itself
        (the JAX environment's float32 sampling trains, it certifies nothing)."""
        exit_states = self.layout.subsystem(subsystem).exit
        table = self.table(subsystem, state)
        return simulate_subtask(self.mdp, table, starts, exit_states, horizon, n_per_start, np.random.default_rng(seed))


class LocalPPOTrainer(JaxPPOTrainer):
    """vcrl's JAX PPO on each room subsystem's local model (`vcrl.envs.rooms.local_model`, run by
    `vcrl.envs.tabular_jax`), with the local state index as input (`observation: local`).

    A subsystem trains in its room alone: an episode fails when it leaves the
    room or steps on another door, which is where the full labyrinth first
    differs from the room.  The policy table over the labyrinth's states
    applies the network to each state's local index (outside the room, a
    fixed failure-ring input), so exact verification on the full model
    checks the policy that runs, and the same policy file runs in any
    labyrinth that places the room.  Every room of one size shares one
    input size, hence one compilation.
    """

    def __init__(self, layout: Layout, mdp: TabularMDP, ppo: dict):
        from vcrl.envs.rooms import local_models

        self.layout, self.mdp, self.ppo = layout, mdp, dict(ppo)
        self.local = local_models(layout)
        sizes = {m.mdp.n_states for m in self.local.values()}
        if len(sizes) != 1:
            raise ValueError("observation local needs every room of the labyrinth to have one size")

    @cached_property
    def algo(self):
        from vcrl.envs import tabular_jax as tj
        from vcrl.learn.ppo import PPO, FunctionalEnv, PPOConfig

        n = next(iter(self.local.values())).mdp.n_states
        env = FunctionalEnv(tj.reset, tj.step, tj.state_index, tj.start, n_actions=3, n_categories=n)
        return PPO(env, PPOConfig(**self.ppo))

    @cached_property
    def env_params(self) -> dict[str, Any]:
        from vcrl.envs import tabular_jax as tj

        e = max(len(m.entry) for m in self.local.values())
        return {n: tj.make_params(m.mdp, m.entry, m.exit, m.horizon, e) for n, m in self.local.items()}

    @cached_property
    def features(self) -> dict[str, np.ndarray]:
        """Per subsystem, the local state index of every state of the labyrinth's model."""
        return {n: m.features(self.mdp.states) for n, m in self.local.items()}

    def table(self, subsystem: str, state) -> np.ndarray:
        import jax.numpy as jnp

        return self.algo.action_probs(state.params, jnp.asarray(self.features[subsystem]))

    def local_table(self, subsystem: str, state) -> np.ndarray:
        """The policy as a table over the local model's states."""
        import jax.numpy as jnp

        n = self.local[subsystem].mdp.n_states
        return self.algo.action_probs(state.params, jnp.arange(n, dtype=jnp.int32))

    def rollouts(
        self, subsystem: str, state, starts: np.ndarray, n_per_start: int, horizon: int, seed: int
    ) -> tuple[np.ndarray, int]:
        """Episodes of the policy's local table in the room's local model from the local states of `starts`
        (labyrinth states), sampled in float64 like every certificate's rollouts."""
        m = self.local[subsystem]
        rng = np.random.default_rng(seed)
        return simulate_subtask(
            m.mdp, self.local_table(subsystem, state), m.local_starts(starts), m.exit, horizon, n_per_start, rng
        )


class LocalOracleTrainer(OracleTrainer):
    """The `optimal` trainer on each room subsystem's local model (`observation: local`): the stationary policy
    greedy in the local model's finite-horizon value iteration, as a table over local states, run in any
    labyrinth that places the room.  It charges the steps it is asked for, so task transfer and its statistical
    certificates can be exercised, and their coverage measured, with a policy whose exact success is known."""

    def __init__(self, layout: Layout, mdp: TabularMDP, spec: Spec):
        from vcrl.envs.rooms import local_models

        super().__init__(mdp, spec)
        self.local = local_models(layout)
        self.features = {n: m.features(mdp.states) for n, m in self.local.items()}

    def train(
        self, subsystem: str, state: OracleState | None, n_steps: int, seed: int, on_update: OnUpdate | None = None
    ) -> OracleState:
        if state is None:
            m = self.local[subsystem]
            return OracleState(greedy_optimal_table(m.mdp, m.exit, m.horizon), int(n_steps))
        return OracleState(state.table, state.steps + int(n_steps))

    def table(self, subsystem: str, state: OracleState) -> np.ndarray:
        return state.table[self.features[subsystem]]

    def local_table(self, subsystem: str, state: OracleState) -> np.ndarray:
        return state.table

    def rollouts(
        self, subsystem: str, state: OracleState, starts: np.ndarray, n_per_start: int, horizon: int, seed: int
    ) -> tuple[np.ndarray, int]:
        """Episodes in the room's local model from the local states of `starts` (labyrinth states)."""
        m = self.local[subsystem]
        rng = np.random.default_rng(seed)
        return simulate_subtask(m.mdp, state.table, m.local_starts(starts), m.exit, horizon, n_per_start, rng)

    def load(self, subsystem: str, path: Path) -> OracleState:
        template = {"table": np.zeros((self.local[subsystem].mdp.n_states, self.mdp.n_actions))}
        tree, meta = load_policy(path, template)
        return OracleState(np.asarray(tree["table"]), int(meta["steps"]))


# -- any Stable-Baselines3 algorithm on the MiniGrid env -------------------------------------------

SB3_PREFIX = "sb3:"
#: vcrl's network inputs as LabyrinthEnv observations: the state index (a Discrete observation, which
#: SB3 one-hot encodes for an MLP, as vcrl's PPO does) or one-hot x, y and d concatenated.  Measured with
#: SB3's PPO on the two-room layout: "index" reached 0.996 exact success in 8k steps, "xyd" 0.935.
SB3_OBSERVATIONS = {"index": "index", "xyd": "onehot"}


def sb3_algorithm(trainer: str) -> str | None:
    """The algorithm named by an `sb3:NAME` trainer (None for any other trainer name)."""
    if isinstance(trainer, str) and trainer.startswith(SB3_PREFIX) and trainer[len(SB3_PREFIX) :]:
        return trainer[len(SB3_PREFIX) :]
    return None


def _minigrid_env(layout: Layout, observation: str, subsystem: str):
    from vcrl.envs.minigrid_env import LabyrinthEnv

    return LabyrinthEnv(layout, subsystem, observation=observation)


class SB3LabyrinthTrainer:
    """A Stable-Baselines3 algorithm with a discrete-action policy (`sb3:PPO`, `sb3:A2C`, `sb3:DQN`, ...).

    Trains with `vcrl.learn.sb3.SB3Trainer` on the real MiniGrid environment of
    each subsystem (`LabyrinthEnv(layout, subsystem, observation)`), with the
    RL Zoo-style `settings` of the config's `sb3` section.

    The policy that is certified is the policy that runs.  `table` applies
    SB3's policy to every tabular state's observation: for actor-critic
    algorithms (PPO, A2C) the *sampling* distribution (float32 probabilities,
    renormalised in float64; SB3's `predict(deterministic=False)` draws from
    it), for value methods (DQN) the *greedy* one-hot argmax-Q policy, SB3's
    `predict(deterministic=True)`; DQN's `predict` during training is
    epsilon-greedy, and that exploring policy is not the one certified.
    `rollouts` executes the same table in the tabular model (as
    `OracleTrainer` does), so what is verified exactly, estimated from
    rollouts and returned by `vcrl.load_run` is one policy.

    Policy files are the adapter's `NAME.zip` (SB3's format) and `NAME.json`
    sidecar.  `policy_suffix` is ".json": a run directory names the sidecar
    and records its checksum, and the sidecar holds the zip's, which loading
    checks; so state.json's checksum covers the model and its metadata.  A policy
    loaded on `--resume` continues from its parameters, optimiser and step
    count, but with fresh episodes and random streams (`vcrl.learn.sb3`), so
    a resumed run that trains such a policy again differs from one never
    interrupted.
    """

    policy_suffix = ".json"

    def __init__(
        self,
        layout: Layout,
        mdp: TabularMDP,
        spec: Spec,
        algorithm: str,
        settings: Mapping | None = None,
        observation: str = "index",
    ):
        from vcrl.learn.sb3 import SB3Trainer, resolve_settings

        if observation not in SB3_OBSERVATIONS:
            raise ValueError(
                f"the sb3 trainers take env observation {' or '.join(SB3_OBSERVATIONS)}, not {observation!r}"
            )
        self.layout, self.mdp, self.spec, self.observation = layout, mdp, spec, observation
        try:
            self.settings = resolve_settings(algorithm, settings)
        except ImportError as exc:  # without the vcrl[sb3] extra: one line wherever the trainer is built
            raise ValueError(str(exc)) from None
        make_env = functools.partial(_minigrid_env, layout, SB3_OBSERVATIONS[observation])
        self.adapter = SB3Trainer.from_settings(make_env, algorithm, self.settings)
        self.name = SB3_PREFIX + self.adapter.algorithm_name
        self.kind = self.adapter.kind

    def check(self) -> None:
        """Build the algorithm once on the first subsystem and take its policy table on a few states
        (ValueError, one line, if SB3 refuses the action space or the settings, or the policy has no table)."""
        try:
            self.adapter.check(self.spec.subsystems[0].name, self.features[:4])
        except ValueError as exc:
            hint = (
                "; the labyrinth's actions are Discrete(3): use an algorithm with a discrete-action policy "
                "(e.g. sb3:PPO, sb3:A2C, sb3:DQN)"
                if "action space" in str(exc)
                else ""
            )
            raise ValueError(f"trainer {self.name}: {exc}{hint}") from None

    @cached_property
    def features(self) -> np.ndarray:
        """The environment's observation of every tabular state, in the model's order."""
        env = _minigrid_env(self.layout, SB3_OBSERVATIONS[self.observation], self.spec.subsystems[0].name)
        out = []
        for s in self.mdp.states:
            env.set_state(s)
            out.append(env.gen_obs())
        return np.asarray(out)

    def config(self) -> dict:
        return dict(self.settings)

    def train(self, subsystem: str, state, n_steps: int, seed: int, on_update: OnUpdate | None = None):
        return self.adapter.train(subsystem, state, n_steps, seed, on_update=on_update)

    def steps(self, state) -> int:
        return self.adapter.steps(state)

    def table(self, subsystem: str, state) -> np.ndarray:
        return self.adapter.action_probs(state, self.features)

    def rollouts(
        self, subsystem: str, state, starts: np.ndarray, n_per_start: int, horizon: int, seed: int
    ) -> tuple[np.ndarray, int]:
        exit_states = self.spec.subsystem(subsystem).exit
        table = self.table(subsystem, state)
        return simulate_subtask(self.mdp, table, starts, exit_states, horizon, n_per_start, np.random.default_rng(seed))

    def save(self, subsystem: str, state, path: Path, header: dict, extra: dict) -> None:
        self.adapter.save(path, state, extra={"spec": header, **extra})

    def load(self, subsystem: str, path: Path):
        return self.adapter.load(path, subsystem)


def resolve_sb3(layout: Layout, trainer: str, settings: Mapping | None, observation: str = "index") -> dict:
    """The `sb3` section of a run with trainer sb3:ALGORITHM: every setting written out, and checked by
    building the algorithm once.  ValueError (one line) when it does not fit, or without SB3."""
    from vcrl.envs.tabular import tabular_model

    algorithm = sb3_algorithm(trainer)
    if algorithm is None:
        raise ValueError(f"{trainer!r} is not an sb3:ALGORITHM trainer")
    try:
        t = SB3LabyrinthTrainer(layout, tabular_model(layout), layout.spec(), algorithm, settings, observation)
    except ValueError as exc:
        raise ValueError(f"trainer {trainer}: {exc}") from None
    t.check()
    return t.config()


# -- PPO on egocentric images --------------------------------------------------------------------------


@lru_cache(maxsize=1)
def pixel_functional_env():
    """The `FunctionalEnv` for vcrl's PPO: image features by table lookup (one object, so compiles are shared)."""
    from vcrl.envs.pixels import observe_pixels, pixel_reset, pixel_start, pixel_step
    from vcrl.learn.ppo import FunctionalEnv

    return FunctionalEnv(pixel_reset, pixel_step, observe_pixels, pixel_start, n_actions=3)


def batched_action_probs(algo, params, images, batch: int = 128) -> np.ndarray:
    """`algo.action_probs` over many images in fixed-size batches (the last one padded: one compile, bounded memory).

    Row i is pi(. | images[i]): with the image table this is the vision
    policy as a table over tabular states, the input of exact verification.
    """
    import jax.numpy as jnp

    images = jnp.asarray(images)
    n = images.shape[0]
    out = []
    for i in range(0, n, batch):
        chunk = images[i : i + batch]
        k = chunk.shape[0]
        if k < batch:
            chunk = jnp.concatenate([chunk, jnp.zeros((batch - k, *chunk.shape[1:]), chunk.dtype)])
        out.append(algo.action_probs(params, chunk)[:k])
    return np.concatenate(out) if out else np.zeros((0, algo.env.n_actions))
