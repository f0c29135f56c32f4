"""The continuous labyrinth as an ICRL backend: JAX PPO on MuJoCo, certified by MuJoCo rollouts.

`BallBackend` declares no capability: there is no tabular model, no sigma*,
and entry regions are discs of a continuous state space that are sampled
(not `FINITE_ENTRY`).  So the loop plans with working estimates, and a run
is `satisfied` only by the end-to-end certificate: fresh rollouts of the
composed system in MuJoCo, from the task's initial distribution, with their
confidence accounted (`vcrl.verify.certify`).  What each number covers:

- `estimate` (per subsystem): rollouts from entry states drawn uniformly
  from the entry condition (position in the disc, speed in [0, entry speed],
  direction uniform), stratified with equal allocation over `Strata`; the
  bound is the Clopper-Pearson bound on the pooled count.  A stratified count
  is a sum of binomials with mean n p (p the success under the entry
  distribution), and Hoeffding (1956, Theorem 4) bounds its upper tail
  beyond the mean by the binomial's, so the bound holds for p at its
  confidence.  It covers that *distribution*: no Lipschitz argument extends
  it to entry states that were not tried, so the HLM bound built from these
  estimates is conditional on the entry distributions.
- `composite_rollouts`: episodes from the initial distribution (the entry
  condition around the start point); at each exit point the meta-policy
  picks the next subsystem of that point's HLM class, which continues from
  the ball's exact state.

The executed policy is the Gaussian's mean, clipped to [-1, 1]^2 (kind
"greedy"); an untrained subsystem acts uniformly at random.

With observation `local` (a ball file whose layout is a rooms labyrinth,
task transfer), each subsystem trains and is estimated in its room's local
model (`vcrl.envs.ball_local`), and its policy sees room-relative features
wherever it runs, so that its bound carries over to any labyrinth where the
room has the same fingerprint; composite rollouts and the end-to-end
certificate run in the labyrinth itself.
"""

from __future__ import annotations

import os

from vcrl.jaxsetup import jax_defaults

os.environ.update(jax_defaults())  # before JAX is imported: the CPU, and the compilation cache

from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass
from functools import cache, cached_property
from pathlib import Path
from typing import Any

import numpy as np

from vcrl.backends.trainers import JaxPPOTrainer
from vcrl.envs.ball import BallLabyrinth
from vcrl.envs.ball_local import BallLocalModel, ball_local_models
from vcrl.envs.ball_sim import BallSim, Strata, features, outcome, sample_entries
from vcrl.hlm.model import HLM
from vcrl.hlm.planning import MetaPolicy
from vcrl.icrl.backend import CompositeRollouts
from vcrl.learn import OnUpdate
from vcrl.verify.estimate import Estimate, estimate_from_counts

MAX_DECISIONS = 1000  # meta-policy decisions per composite episode (as vcrl.verify.montecarlo)
DEFAULTS = Path(__file__).resolve().parent.parent / "data" / "ball-defaults.yaml"


def ball_defaults() -> dict:
    """The settings of a continuous-labyrinth run where the user sets none (vcrl/data/ball-defaults.yaml)."""
    from vcrl import yamlio

    return dict(yamlio.load(DEFAULTS.read_text()))


class BallPPOTrainer(JaxPPOTrainer):
    """vcrl's JAX PPO on `vcrl.envs.ball_jax` (MuJoCo through a callback), one policy per subsystem; subsystem
    `name` trains in world `worlds[where[name]]` (the labyrinth, or its room's local model)."""

    def __init__(self, worlds: Sequence[BallLabyrinth], ppo: dict, sims: Sequence[BallSim], where: Mapping[str, int]):
        self.worlds, self.ppo, self.sims, self.where = list(worlds), dict(ppo), list(sims), dict(where)

    @cached_property
    def algo(self):
        from vcrl.envs.ball_jax import functional_env
        from vcrl.learn.ppo import PPO, FunctionalEnv, PPOConfig

        reset, step, feats = functional_env(self.worlds, self.sims)
        return PPO(FunctionalEnv(reset, step, feats, action_dim=2), PPOConfig(**self.ppo))

    @cached_property
    def env_params(self) -> dict[str, Any]:
        from vcrl.envs.ball_jax import BallParams

        return {name: BallParams.of(self.worlds[w], name, w) for name, w in self.where.items()}

    def mean_actions(self, state, obs: np.ndarray) -> np.ndarray:
        """The policy's mean action for each observation, clipped to [-1, 1]^2 (batches padded to powers of 2,
        so that few shapes compile)."""
        n = obs.shape[0]
        size = max(8, 1 << (n - 1).bit_length())
        padded = np.zeros((size, obs.shape[1]), np.float32)
        padded[:n] = obs
        return np.asarray(_mean_fn(self.algo)(state.params, padded), dtype=np.float64)[:n]


@cache
def _mean_fn(algo):
    import jax
    import jax.numpy as jnp

    net = algo.network
    return jax.jit(lambda params, x: jnp.clip(net.apply(params, x)[0][0], -1.0, 1.0))


@dataclass(frozen=True, eq=False)
class _World:
    """Where episodes roll: a labyrinth, its simulator, and per subsystem index the labyrinth its policy's
    features are computed in with the offset of that frame (global = frame position + offset)."""

    lab: BallLabyrinth
    sim: BallSim
    frames: tuple[tuple[BallLabyrinth, np.ndarray], ...]


OBSERVATIONS = ("state", "local")


class BallBackend:
    """ICRL's view of the continuous labyrinth (see the module docstring)."""

    capabilities: frozenset = frozenset()
    policy_suffix = ".npz"

    def __init__(
        self,
        lab: BallLabyrinth,
        ppo: Mapping | None = None,
        strata: Strata | None = None,
        observation: str = "state",
    ):
        if observation not in OBSERVATIONS:
            raise ValueError(f"unknown observation {observation!r} for the continuous labyrinth: state or local")
        self.lab, self.spec, self.observation = lab, lab.spec(), observation
        self.sim = BallSim(lab)
        self.strata = strata or Strata()
        self.local: dict[str, BallLocalModel] = ball_local_models(lab) if observation == "local" else {}
        ppo = {**ball_defaults()["ppo"], **dict(ppo or {})}
        zero = np.zeros(2)
        if self.local:
            models = [self.local[c.name] for c in lab.subsystems]
            self._local_worlds = {m.name: _World(m.lab, BallSim(m.lab), ((m.lab, zero),)) for m in models}
            self._full = _World(lab, self.sim, tuple((m.lab, np.asarray(m.offset)) for m in models))
            worlds = [self._local_worlds[m.name] for m in models]
            self.trainer = BallPPOTrainer(
                [w.lab for w in worlds], ppo, [w.sim for w in worlds], {m.name: k for k, m in enumerate(models)}
            )
        else:
            self._local_worlds = {}
            self._full = _World(lab, self.sim, tuple((lab, zero) for _ in lab.subsystems))
            self.trainer = BallPPOTrainer([lab], ppo, [self.sim], {c.name: 0 for c in lab.subsystems})
        self._index = {c.name: k for k, c in enumerate(lab.subsystems)}

    @property
    def layout(self):
        """The discrete layout the labyrinth is built on (its rooms, for task transfer)."""
        return self.lab.layout

    def local_model(self, name: str) -> BallLocalModel:
        """Subsystem `name`'s room-local model (observation local only)."""
        return self.local[name]

    # -- training ---------------------------------------------------------------------------

    def train(self, name: str, state, n_steps: int, seed: int, on_update: OnUpdate | None = None):
        return self.trainer.train(name, state, n_steps, seed, on_update)

    def steps(self, state) -> int:
        return 0 if state is None else self.trainer.steps(state)

    # -- acting ------------------------------------------------------------------------------

    def run(
        self,
        pos: np.ndarray,
        vel: np.ndarray,
        first: np.ndarray,
        states: Mapping[str, Any],
        on_exit: Callable[[int, str], int | bool],
        rng: np.random.Generator,
        record: bool = False,
        world: _World | None = None,
    ) -> tuple[np.ndarray, int, list | None]:
        """Episodes in lockstep from (pos, vel), episode i running subsystem index `first[i]` (of `world`, by
        default the labyrinth itself).

        When the running subsystem reaches its exit point x, `on_exit(i, x)` gives the next subsystem's index,
        or True (success) / False (failure) to end the episode.  Lava and T_c end it as failures.  Returns
        (success per episode, decisions taken, and with `record` each episode's segments: lists of
        (subsystem name, positions) and its outcome)."""
        world = world or self._full
        lab, subs = world.lab, world.lab.subsystems
        n = len(pos)
        pos, vel = pos.astype(np.float64).copy(), vel.astype(np.float64).copy()
        cur = np.asarray(first, dtype=np.int64).copy()
        t = np.zeros(n, np.int64)
        active = np.ones(n, bool)
        success = np.zeros(n, bool)
        exits = np.array([lab.points[c.exit] for c in subs])
        horizon = np.array([c.horizon for c in subs])
        outcome_of = np.full(n, "timeout", dtype=object)
        segs: list | None = [[(subs[cur[i]].name, [pos[i].tolist()])] for i in range(n)] if record else None
        steps = 0
        while active.any():
            idx = np.flatnonzero(active)
            action = np.empty((len(idx), 2))
            for k in np.unique(cur[idx]):
                sel = cur[idx] == k
                st = states.get(subs[k].name)
                rows = idx[sel]
                if st is None:
                    action[sel] = rng.uniform(-1.0, 1.0, size=(len(rows), 2))
                else:
                    frame, off = world.frames[k]
                    obs = features(frame, pos[rows] - off, vel[rows], exits[k] - off)
                    action[sel] = self.trainer.mean_actions(st, obs)
            pos_k, vel_k = world.sim.advance(pos[idx], vel[idx], action)
            result = outcome(lab, pos_k, vel_k, exits[cur[idx]])  # counts only: no reward shaping here
            pos[idx], vel[idx] = pos_k[:, -1], vel_k[:, -1]
            t[idx] += 1
            steps += len(idx)
            if segs is not None:
                for j, i in enumerate(idx):
                    segs[i][-1][1].extend(pos_k[j].tolist())
            lava = idx[result == -1]
            active[lava], outcome_of[lava] = False, "lava"
            for i in idx[result == 1]:  # exits: the next subsystem, or the end of the episode
                nxt = on_exit(int(i), subs[cur[i]].exit)
                if isinstance(nxt, bool):
                    active[i], success[i] = False, nxt
                    outcome_of[i] = "success" if nxt else "stopped"
                else:
                    cur[i], t[i] = nxt, 0
                    if segs is not None:
                        segs[i].append((subs[nxt].name, [pos[i].tolist()]))
            running = idx[result == 0]
            active[running[t[running] >= horizon[cur[running]]]] = False  # T_c reached: a failure
        episodes = None
        if segs is not None:
            episodes = [
                {"outcome": outcome_of[i], "segments": [{"subsystem": s, "xy": xy} for s, xy in segs[i]]}
                for i in range(n)
            ]
        return success, steps, episodes

    def _entries(self, rng: np.random.Generator, n: int, xy, stratified: bool):
        c = self.lab.entry
        return sample_entries(rng, n, xy, c.radius, c.speed, self.strata if stratified else None)

    # -- verification --------------------------------------------------------------------------

    def estimate(self, name: str, state, n_rollouts: int, confidence: float, seed: int) -> Estimate:
        """Rollouts from the stratified entry distribution of `name` (`n_rollouts` rounded up to a multiple of the
        number of strata, so that every stratum gets as many); the bound covers that distribution.  With
        observation local they roll in the room's local model, whose success is at most the labyrinth's."""
        rng = np.random.default_rng([seed, 2])
        n = -(-max(int(n_rollouts), 1) // self.strata.n) * self.strata.n
        world = self._local_worlds.get(name) or self._full
        first = np.full(n, 0 if name in self._local_worlds else self._index[name])
        point = world.lab.subsystems[int(first[0])].entry
        pos, vel = self._entries(rng, n, world.lab.points[point], stratified=True)
        states = {name: state} if state is not None else {}
        ok, steps, _ = self.run(pos, vel, first, states, lambda *_: True, rng, world=world)
        return estimate_from_counts([int(ok.sum())], [n], confidence, steps)

    def _composite(
        self, hlm: HLM, meta_policy: MetaPolicy, states: Mapping[str, Any], n: int, seed: int, record: bool
    ) -> tuple[np.ndarray, int, list | None]:
        rng = np.random.default_rng([seed, 1])
        target = self.spec.task.target
        decisions = np.zeros(n, np.int64)

        def choose(i: int, point: str) -> int | bool:
            if point in target:
                return True
            s = hlm.class_of(point)
            decisions[i] += 1
            if not meta_policy.rows[s] or decisions[i] > MAX_DECISIONS:
                return False
            k = meta_policy.draw(s, rng.random())
            return False if k is None else self._index[hlm.names[k]]

        pos, vel = self._entries(rng, n, self.lab.points[self.lab.start], stratified=False)
        firsts = [choose(i, self.lab.start) for i in range(n)]
        live = np.array([not isinstance(f, bool) for f in firsts])
        success = np.array([f is True for f in firsts])
        episodes: list | None = [{"outcome": "stopped", "segments": []} for _ in range(n)] if record else None
        steps = 0
        if live.any():
            rows = np.flatnonzero(live)
            ok, steps, eps = self.run(
                pos[rows],
                vel[rows],
                np.array([firsts[i] for i in rows]),
                states,
                lambda j, point: choose(int(rows[j]), point),
                rng,
                record,
            )
            success[rows] = ok
            if episodes is not None and eps is not None:
                for j, i in enumerate(rows):
                    episodes[i] = eps[j]
        return success, steps, episodes

    def composite_rollouts(
        self, hlm: HLM, meta_policy: MetaPolicy, states: Mapping[str, Any], n_rollouts: int, seed: int
    ) -> CompositeRollouts:
        ok, steps, _ = self._composite(hlm, meta_policy, states, int(n_rollouts), seed, record=False)
        return CompositeRollouts(int(ok.sum()), int(n_rollouts), int(steps))

    def trajectories(
        self, hlm: HLM, meta_policy: MetaPolicy, states: Mapping[str, Any], n: int, seed: int
    ) -> list[dict]:
        """`n` recorded episodes of the composed system (for the report): segments coloured by subsystem."""
        return self._composite(hlm, meta_policy, states, n, seed, record=True)[2] or []

    # -- persistence ------------------------------------------------------------------------------

    def save(self, name: str, state, path: Path, extra: dict) -> None:
        c = self.lab.subsystem(name)
        header = {"name": c.name, "entry": c.entry, "exit": c.exit, "horizon": c.horizon}
        self.trainer.save(name, state, path, header, extra)

    def load(self, name: str, path: Path):
        return self.trainer.load(name, path)

    @property
    def policy(self) -> dict:
        return {
            "trainer": "ppo",
            "kind": "greedy",
            "executed": "the network's action in MuJoCo, as every certificate and composite check runs it",
        }

    def config(self) -> dict:
        return {
            "trainer": "ppo",
            "observation": self.observation,
            "ppo": self.trainer.config(),
            "strata": asdict(self.strata),
            "policy": self.policy,
        }
