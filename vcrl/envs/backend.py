"""The labyrinth as an ICRL backend: JAX PPO (or an optimal oracle) on the layout, exact verification.

This is the shell that wires a layout to the core stages: it owns the JAX
environment, the trainer and the tabular model, and answers the questions
the ICRL loop asks (train, estimate, verify, evaluate the composition).
"""

from __future__ import annotations

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")

from dataclasses import asdict, dataclass, field  # noqa: E402
from functools import cached_property  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402

from vcrl.envs.layout import Layout, load_layout  # noqa: E402
from vcrl.envs.tabular import tabular_model  # noqa: E402
from vcrl.hlm.model import HLM  # noqa: E402
from vcrl.hlm.planning import MetaPolicy  # noqa: E402
from vcrl.spec import Spec  # noqa: E402
from vcrl.verify.estimate import Estimate, estimate_from_counts, split_rollouts  # noqa: E402

TRAINERS = ("ppo", "optimal")
# Fully observable network inputs: the one-hot of the tabular state (what SB3 feeds an MLP for a
# Discrete observation space), or one-hot x, y and d concatenated.  With the factored "xyd" input
# PPO plateaus on c1 at ~0.95 exact success; with "index" it reaches 1.0 within 50k steps (both
# measured with SB3's value-head gain 1.0, before vcrl's default became 0.0).
# "pixels": the agent's egocentric RGB view rendered by MiniGrid (vcrl.envs.pixels; the paper's Section 6.2),
# looked up per state, with the Nature CNN; the policy table applies the CNN to every state's image.
OBSERVATIONS = ("index", "xyd", "pixels")


@dataclass(frozen=True)
class OracleState:
    """The `optimal` trainer's policy: a deterministic table, and the steps it was charged."""

    table: np.ndarray
    steps: int


@dataclass
class LabyrinthBackend:
    """ICRL's view of a layout: trainer `ppo` (JAX PPO, default) or `optimal` (value iteration oracle)."""

    layout: Layout
    trainer: str = "ppo"
    ppo: dict = field(default_factory=dict)  # PPOConfig overrides
    observation: str = "index"  # network input: "index" (one-hot of the state) or "xyd" (one-hot x, y, d)
    pixels: dict | None = None  # observation "pixels": PixelConfig settings (tile_size, view_size, see_through_walls)

    def __post_init__(self):
        self.layout = load_layout(self.layout)
        if self.trainer not in TRAINERS:
            raise ValueError(f"unknown trainer '{self.trainer}': choose one of {', '.join(TRAINERS)}")
        if self.observation not in OBSERVATIONS:
            raise ValueError(f"unknown observation '{self.observation}': choose one of {', '.join(OBSERVATIONS)}")
        if self.observation == "pixels":
            from vcrl.envs.pixels import PixelConfig

            self.pixel_config = PixelConfig.from_dict(self.pixels)
            self.pixels = self.pixel_config.to_dict()
            self.ppo = {"network": "cnn", **self.ppo}
            if self.ppo["network"] != "cnn":
                raise ValueError("image observations need the CNN: set ppo network to 'cnn'")
            self.pixel_config.check_cnn()
        elif self.pixels is not None:
            raise ValueError("pixels settings need observation 'pixels'")
        self.mdp = tabular_model(self.layout)
        self.spec: Spec = self.layout.spec()
        self.tabular = True

    # -- the trainer -----------------------------------------------------------------

    @cached_property
    def algo(self):
        import jax.numpy as jnp

        from vcrl.envs import jax_env as je
        from vcrl.learn.ppo import PPO, FunctionalEnv, PPOConfig

        if self.observation == "pixels":
            from vcrl.envs.pixels import pixel_functional_env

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

    def config(self) -> dict:
        from vcrl.learn.ppo import PPOConfig

        return {"trainer": self.trainer, "observation": self.observation, "pixels": self.pixels, "ppo": asdict(PPOConfig(**self.ppo))}

    def train(self, name: str, state, n_steps: int, seed: int):
        if self.trainer == "optimal":
            return self._oracle(name, state, n_steps)
        params = self.env_params[name]
        if state is None:
            state = self.algo.init(params, seed)
        import jax

        # JAX dispatches asynchronously: wait, so that the loop's train time (steps/s) is the real one
        return jax.block_until_ready(self.algo.train(state, params, n_steps))

    def _oracle(self, name: str, state, n_steps: int) -> OracleState:
        """Finite-horizon value iteration; the stationary policy greedy with T_c steps to go.

        sigma* itself needs a policy that depends on the steps left; a
        stationary policy cannot always match it (c4: 0.9755 against 0.9877).
        """
        if state is None:
            mdp, c = self.mdp, self.spec.subsystem(name)
            goal = np.zeros(mdp.n_states, bool)
            goal[mdp.indices(c.exit)] = True
            goal &= ~mdp.absorbing
            free = ~goal & ~mdp.absorbing
            value = goal.astype(float)
            for _ in range(c.horizon - 1):
                value = np.where(free, (mdp.probs * value[mdp.next_states]).sum(axis=2).max(axis=1), value)
            q = (mdp.probs * value[mdp.next_states]).sum(axis=2)
            # many actions tie at success ~1 with T_c steps to go; break ties towards the exit
            # (discounted reach), or a tied policy may turn on the spot forever
            from vcrl.verify.policies import reach_q_values

            fast = reach_q_values(mdp, c.exit, discount=0.99, iterations=4 * c.horizon)
            score = np.where(q >= q.max(axis=1, keepdims=True) - 1e-12, fast, -np.inf)
            table = np.zeros_like(q)
            table[np.arange(len(q)), score.argmax(axis=1)] = 1.0
            return OracleState(table, int(n_steps))
        return OracleState(state.table, state.steps + int(n_steps))

    def steps(self, state) -> int:
        return 0 if state is None else int(state.steps)

    def table(self, name: str, state) -> np.ndarray:
        """The policy as an (S, A) table over the tabular states (uniform when untrained)."""
        if state is None:
            return np.full((self.mdp.n_states, self.mdp.n_actions), 1.0 / self.mdp.n_actions)
        if isinstance(state, OracleState):
            return state.table
        if self.observation == "pixels":  # the CNN on every state's image, in fixed-size batches
            from vcrl.envs.pixels import batched_action_probs

            return batched_action_probs(self.algo, state.params, self.features)
        return self.algo.action_probs(state.params, self.features)

    # -- verification ----------------------------------------------------------------

    def exact(self, name: str, state):
        """sigma_c(s) at every entry state, exactly (a SubtaskResult)."""
        from vcrl.verify.exact import subsystem_success

        return subsystem_success(self.mdp, self.spec.subsystem(name), self.table(name, state))

    def capability_bounds(self) -> dict[str, float]:
        """inf_s sigma*_c(s) per subsystem: no policy can exceed it (a sound hard upper bound on p_c)."""
        from vcrl.verify.exact import optimal_subsystem_success

        return {c.name: optimal_subsystem_success(self.mdp, c).infimum for c in self.spec.subsystems}

    def estimate(self, name: str, state, n_rollouts: int, confidence: float, seed: int) -> Estimate:
        """Rollout estimate from each entry state (JAX batched), with a Clopper-Pearson lower bound."""
        c = self.spec.subsystem(name)
        starts = np.array(sorted(c.entry), dtype=np.int32)
        per = split_rollouts(n_rollouts, len(starts))
        if self.trainer == "optimal" or state is None:
            succ, steps = self._table_rollouts(self.table(name, state), c, starts, per, seed)
        else:
            from vcrl.learn.rollout import rollout_counts

            succ, steps = rollout_counts(self.algo, state.params, self.env_params[name], starts, per, c.horizon, seed)
        return estimate_from_counts(succ, np.full(len(starts), per), confidence, steps)

    def _table_rollouts(self, table, c, starts, per, seed):
        """Rollouts of a policy table in the tabular model (for policies that are not networks)."""
        rng = np.random.default_rng(seed)
        mdp = self.mdp
        exit_mask = np.zeros(mdp.n_states, bool)
        exit_mask[mdp.indices(c.exit)] = True
        exit_mask &= ~mdp.absorbing
        succ = np.zeros(len(starts), np.int64)
        steps = 0
        for i, row in enumerate(starts):
            s = np.full(per, mdp.index[tuple(int(v) for v in row)])
            alive = ~exit_mask[s] & ~mdp.absorbing[s]
            won = exit_mask[s].copy()
            for _ in range(c.horizon):
                idx = np.flatnonzero(alive)
                if len(idx) == 0:
                    break
                a = (rng.random(len(idx))[:, None] >= np.cumsum(table[s[idx]], axis=1)).sum(1).clip(0, mdp.n_actions - 1)
                o = (rng.random(len(idx))[:, None] >= np.cumsum(mdp.probs[s[idx], a], axis=1)).sum(1).clip(0, mdp.probs.shape[2] - 1)
                s[idx] = mdp.next_states[s[idx], a, o]
                steps += len(idx)
                hit = exit_mask[s[idx]]
                won[idx[hit]] = True
                alive[idx[hit | mdp.absorbing[s[idx]]]] = False
            succ[i] = int(won.sum())
        return succ, steps

    def composite(self, hlm: HLM, meta_policy: MetaPolicy, states: dict, n_rollouts: int, seed: int) -> dict:
        """Exact composite success and Monte Carlo rollouts of the composition."""
        from vcrl.verify.exact import composite_success
        from vcrl.verify.montecarlo import simulate_composite

        tables = {n: self.table(n, states.get(n)) for n in hlm.names}
        exact = composite_success(self.mdp, hlm, meta_policy, tables)
        succ, steps = simulate_composite(self.mdp, hlm, meta_policy, tables, n_rollouts, np.random.default_rng(seed))
        return {"exact": float(exact), "successes": succ, "rollouts": n_rollouts, "steps": steps}

    # -- persistence -----------------------------------------------------------------

    def save(self, name: str, state, path: Path, extra: dict) -> None:
        from vcrl.learn.io import save_policy

        c = self.spec.subsystem(name)
        sub = {"name": c.name, "entry": sorted(map(list, c.entry)), "exit": sorted(map(list, c.exit)), "horizon": c.horizon}
        if isinstance(state, OracleState):
            save_policy(path, {"table": state.table}, subsystem=sub, steps=state.steps, algorithm="optimal", config={}, extra=extra)
        else:
            save_policy(path, state, subsystem=sub, steps=int(state.steps), algorithm="ppo", config=self.config()["ppo"], extra=extra)

    def load(self, name: str, path: Path):
        from vcrl.learn.io import load_policy

        if self.trainer == "optimal":
            template = {"table": np.zeros((self.mdp.n_states, self.mdp.n_actions))}
            tree, meta = load_policy(path, template)
            return OracleState(np.asarray(tree["table"]), int(meta["steps"]))
        state, _ = load_policy(path, self.algo.init(self.env_params[name], 0))
        return state
