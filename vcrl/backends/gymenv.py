"""A statistical system as an ICRL backend: SB3 trains in the real environment, rollouts verify there.

`GymBackend` serves a system file without a model (`vcrl.envs.statistical`).
It declares no capability: there is no model to verify exactly, no sigma*
to cap p_c, and entry regions are sampled (not `FINITE_ENTRY`), so the loop
certifies end to end on fresh rollouts of the composed system, and reports
the HLM bound as conditional on the sampled entry distributions.

- `train`: `vcrl.learn.sb3.SB3Trainer` on `policy_env(system, c)`, the
  subsystem's episodes in the real environment.
- `estimate`: rollouts split evenly over the entry regions of c (each
  region a stratum, as entry states are in tabular systems), run in lockstep
  over a pool of environment copies; the bound is the smallest per-region
  Clopper-Pearson bound on the success under that region's entry sampler.
- `composite_rollouts`: the composed system from the environment's reset:
  the meta-policy picks a subsystem from the HLM class of the region reached,
  which runs until an exit region, a failure or T_c.

Outcomes are `SubsystemEnv`'s, where failure wins: a failure-region state
fails even inside an exit region or the target, reached or started on.

The policy that runs is the one certified: actions are drawn from SB3's
categorical distribution for PPO and A2C, and are DQN's greedy ones
(`action_probs`), with vcrl's own seeded generator; Box actions come from
SB3's `predict` (the policy's distribution, or its mean for greedy
algorithms) under a torch seed drawn from that generator.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from vcrl.envs.statistical import policy_env
from vcrl.hlm.model import HLM
from vcrl.hlm.planning import MetaPolicy
from vcrl.icrl.backend import CompositeRollouts
from vcrl.learn import OnUpdate
from vcrl.verify.estimate import Estimate, estimate_from_counts, split_rollouts
from vcrl.verify.sampling import sample_categorical

SB3_PREFIX = "sb3:"
POOL = 16  # environment copies run in lockstep by estimate and composite_rollouts
MAX_DECISIONS = 1000  # meta-policy decisions per composite episode (as vcrl.verify.montecarlo)


class GymBackend:
    """ICRL's view of a statistical system (see the module docstring)."""

    capabilities: frozenset = frozenset()
    policy_suffix = ".json"

    def __init__(self, system, algorithm: str, settings: Mapping | None = None):
        from vcrl.learn.sb3 import SB3Trainer, resolve_settings

        self.system, self.spec = system, system.spec
        try:
            self.settings = resolve_settings(algorithm, settings)
        except ImportError as exc:  # without the vcrl[sb3] extra: one line
            raise ValueError(str(exc)) from None
        self.adapter = SB3Trainer.from_settings(lambda c: policy_env(system, c)[0], algorithm, self.settings)
        self.name = SB3_PREFIX + self.adapter.algorithm_name
        self._pool: list[tuple[Any, Any]] = []

    def check(self) -> None:
        """Build the algorithm on the first subsystem (SB3's checks of spaces and settings; one ValueError line)."""
        try:
            self.adapter.check(self.spec.subsystems[0].name)
        except ValueError as exc:
            raise ValueError(f"trainer {self.name}, subsystem {self.spec.subsystems[0].name!r}: {exc}") from None

    # -- training ---------------------------------------------------------------------------

    def train(self, name: str, state, n_steps: int, seed: int, on_update: OnUpdate | None = None):
        return self.adapter.train(name, state, n_steps, seed, on_update=on_update)

    def steps(self, state) -> int:
        return 0 if state is None else self.adapter.steps(state)

    # -- acting ------------------------------------------------------------------------------

    def _envs(self, n: int) -> list[tuple[Any, Any]]:
        while len(self._pool) < n:
            self._pool.append(policy_env(self.system))
        return self._pool[:n]

    def _act(self, state, observations: list, action_space, rng: np.random.Generator) -> list:
        """One action per observation from the policy that is certified (uniform for an untrained policy)."""
        from gymnasium import spaces

        if state is None:
            action_space.seed(int(rng.integers(2**31)))
            return [action_space.sample() for _ in observations]
        if isinstance(action_space, spaces.Discrete):
            probs = self.adapter.action_probs(state, np.stack([np.asarray(o) for o in observations]))
            idx = sample_categorical(rng, np.cumsum(probs, axis=1))
            return [int(action_space.start + i) for i in idx]
        import torch

        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(int(rng.integers(2**63)))
            actions, _ = state.model.predict(np.stack(observations), deterministic=self.adapter.kind == "greedy")
        return list(actions)

    def _lockstep(
        self,
        n: int,
        seed: int,
        start: Callable[[Any, Any, int, int], Any],
        on_exit: Callable[[int, Any, str], Any],
        policy_of: Callable[[Any], Any],
    ) -> tuple[np.ndarray, int]:
        """Run `n` episodes over a pool of environments in lockstep; returns (success per episode, env steps).

        `start(env, inner, episode, seed)` begins an episode and `on_exit(episode, inner, region)` is called
        when the running subsystem reaches an exit region; each gives a bool (the episode ends: success or
        not) or the (obs, info) of the subsystem that runs next.  `policy_of(inner)` is the running policy."""
        rng = np.random.default_rng(seed)
        seeds = rng.integers(2**31, size=n)
        success = np.zeros(n, dtype=bool)
        slots: list[list] = []  # [episode, env, inner, obs]
        nxt, steps = 0, 0

        def follow(ep: int, inner, out) -> Any:
            """Follow exits until an episode ends (returns None) or a subsystem has to act (returns obs); a
            subsystem started on a failure state has failed at once (failure wins over its exit set)."""
            while not isinstance(out, bool):
                obs, info = out
                outcome = info.get("vcrl_outcome")
                if outcome == "failure":
                    out = False
                elif outcome != "exit":
                    return obs
                else:
                    out = on_exit(ep, inner, info["vcrl_region"])
            success[ep] = out
            return None

        def launch(env, inner) -> None:
            nonlocal nxt
            while nxt < n:
                ep, nxt = nxt, nxt + 1
                obs = follow(ep, inner, start(env, inner, ep, int(seeds[ep])))
                if obs is not None:
                    slots.append([ep, env, inner, obs])
                    return

        for env, inner in self._envs(min(n, POOL)):
            launch(env, inner)
        while slots:
            groups: dict[int, list[int]] = {}
            for i, slot in enumerate(slots):
                groups.setdefault(id(policy_of(slot[2])), []).append(i)
            actions: dict[int, Any] = {}
            for idx in groups.values():
                first = slots[idx[0]]
                acts = self._act(policy_of(first[2]), [slots[i][3] for i in idx], first[1].action_space, rng)
                actions.update(zip(idx, acts))
            done = []
            for i, slot in enumerate(slots):
                ep, env, inner, _ = slot
                obs, _, terminated, truncated, info = env.step(actions[i])
                steps += 1
                if info.get("vcrl_outcome") == "exit":
                    obs = follow(ep, inner, (obs, info))
                elif terminated or truncated:
                    obs = None
                if obs is None:
                    done.append(i)
                slot[3] = obs
            for i in reversed(done):
                _, env, inner, _ = slots.pop(i)
                launch(env, inner)
        return success, steps

    # -- verification --------------------------------------------------------------------------

    def estimate(self, name: str, state, n_rollouts: int, confidence: float, seed: int) -> Estimate:
        """Rollouts split evenly over the entry regions of `name`, with the smallest per-region bound."""
        c = self.system.task.subsystems[name]
        regions = sorted(c.entry)
        per = split_rollouts(n_rollouts, len(regions))
        succ, total = [], 0
        for k, region in enumerate(regions):

            def start(env, inner, ep, s, region=region):
                inner.subsystem = name
                return env.reset(seed=s, options={"vcrl_region": region})

            ok, steps = self._lockstep(per, seed + 7919 * k, start, lambda *_: True, lambda inner: state)
            succ.append(int(ok.sum()))
            total += steps
        return estimate_from_counts(succ, np.full(len(regions), per), confidence, total)

    def composite_rollouts(
        self, hlm: HLM, meta_policy: MetaPolicy, states: Mapping[str, Any], n_rollouts: int, seed: int
    ) -> CompositeRollouts:
        """Episodes of the composed system from the environment's own reset (the task's initial region): at
        each region reached the meta-policy picks a subsystem of its HLM class, which continues from there."""
        rng = np.random.default_rng([seed, 1])
        target = self.spec.task.target
        decisions: dict[int, int] = {}
        envs = {id(inner): env for env, inner in self._envs(min(n_rollouts, POOL))}

        def decide(ep: int, inner, region: str):
            if region in target:
                return True
            s = hlm.class_of(region)
            decisions[ep] = decisions.get(ep, 0) + 1
            if not meta_policy.rows[s] or decisions[ep] > MAX_DECISIONS:
                return False
            k = meta_policy.draw(s, rng.random())
            if k is None:
                return False
            inner.subsystem = hlm.names[k]
            return envs[id(inner)].reset(options={"vcrl_continue": True})

        def start(env, inner, ep, s):
            _, info = env.reset(seed=s, options={"vcrl_initial": True})
            if info.get("vcrl_outcome") == "failure":  # the initial state is a failure state: failed at once
                return False
            return decide(ep, inner, self.spec.task.initial_state)

        ok, steps = self._lockstep(n_rollouts, seed, start, decide, lambda inner: states.get(inner.subsystem))
        return CompositeRollouts(int(ok.sum()), int(n_rollouts), int(steps))

    # -- persistence ------------------------------------------------------------------------------

    def save(self, name: str, state, path: Path, extra: dict) -> None:
        c = self.system.task.subsystems[name]
        header = {"name": c.name, "entry": list(c.entry), "exit": list(c.exit), "horizon": c.horizon}
        self.adapter.save(path, state, extra={"spec": header, **extra})

    def load(self, name: str, path: Path):
        return self.adapter.load(path, name)

    @property
    def policy(self) -> dict:
        return {
            "trainer": self.name,
            "kind": self.adapter.kind,
            "executed": "SB3's policy as vcrl samples it (module docstring) in the real environment: every "
            "estimate, certificate and composite check runs exactly this",
        }

    def config(self) -> dict:
        return {"trainer": self.name, "sb3": dict(self.settings), "policy": self.policy}
