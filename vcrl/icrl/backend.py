"""What the ICRL loop needs from an environment backend: typed seams and declared capabilities.

A backend couples one environment family with one learner and answers the
loop's questions about subsystem policies: train a policy, count its steps,
estimate its success from rollouts, roll out the composed system, and save
and load policies.  The loop never probes attributes: optional abilities are
*declared* in `capabilities`, and a backend that declares one implements the
matching protocol below.

- `Capability.EXACT`: the environment exposes its tabular model (`mdp`) and
  every policy induces a table over its states (`table`), so sigma_c and the
  composite success are computed exactly by `vcrl.verify` (Section 5.1 with
  the infimum over I_c, Theorem 1 exact for the stated model and policy).
- `Capability.CAPABILITY_BOUNDS`: the backend knows sigma*_c(s), the best any
  policy can do within T_c from s, at every entry state: its infimum is a
  hard cap on p_c for the refinement (Theorem 1 needs p_c <= sigma_c(s) at
  every entry state), and its supremum bounds what any composed system can
  reach (docs/theorem1.md, Proposition 2: the only ground for a claim that no
  policy can reach 1 - delta).
- `Capability.FINITE_ENTRY`: every entry set in `spec` is the finite set of
  states the subsystem can be entered in, and `estimate` rolls out from each
  of them, so per-state bounds cover the infimum Theorem 1 needs.  Without it
  (entry regions that are sampled, such as discs in a continuous state space)
  per-subsystem samples bound an average over the sampled entry
  distribution, so a statistical `satisfied` rests on an end-to-end
  certificate from fresh rollouts of the composed system instead.
"""

from __future__ import annotations

import enum
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np

from vcrl.hlm.model import HLM
from vcrl.hlm.planning import MetaPolicy
from vcrl.learn import OnUpdate  # the trainer seam's callback type (vcrl.learn holds no learner code)
from vcrl.mdp import TabularMDP
from vcrl.spec import Spec
from vcrl.verify.estimate import Estimate

#: A trainer's policy state (network parameters, optimiser state, step count...); opaque to the loop.
PolicyState = Any


class Capability(enum.Enum):
    """Optional abilities a backend declares (see the module docstring)."""

    EXACT = "exact"
    CAPABILITY_BOUNDS = "capability_bounds"
    FINITE_ENTRY = "finite_entry"


@dataclass(frozen=True)
class CompositeRollouts:
    """Monte Carlo episodes of the composed system from the initial state."""

    successes: int
    rollouts: int
    steps: int  # environment steps taken by all episodes together


@runtime_checkable
class Backend(Protocol):
    """The seam between the ICRL loop and an environment + learner."""

    spec: Spec  # the subsystems (I_c, F_c, T_c), the initial state and the target
    capabilities: frozenset[Capability]
    policy_suffix: str  # the suffix of its policy files, <subsystem>-<steps><suffix> in the run directory
    policy: dict  # the certified policy, as summary.json names it: {"trainer": ..., "kind": "sampling" | "greedy"}

    def train(
        self, name: str, state: PolicyState | None, n_steps: int, seed: int, on_update: OnUpdate | None = None
    ) -> PolicyState:
        """Train subsystem `name` for at least `n_steps` environment steps, continuing from `state`
        (None: a fresh policy from `seed`); the returned state knows its total step count."""
        ...

    def steps(self, state: PolicyState | None) -> int:
        """Environment steps the policy state has been trained for (0 for None)."""
        ...

    def estimate(self, name: str, state: PolicyState | None, n_rollouts: int, confidence: float, seed: int) -> Estimate:
        """Rollouts of the policy from the entry states of `name` (split evenly over them when finite),
        with the point estimate and a lower bound at `confidence` on inf_s sigma_c(s)."""
        ...

    def composite_rollouts(
        self, hlm: HLM, meta_policy: MetaPolicy, states: Mapping[str, PolicyState], n_rollouts: int, seed: int
    ) -> CompositeRollouts:
        """`n_rollouts` episodes of the composed system: meta-policy over HLM classes, subsystem policies."""
        ...

    def save(self, name: str, state: PolicyState, path: Path, extra: dict) -> None:
        """Write the policy state of `name` to `path` (atomically), with `extra` in its header."""
        ...

    def load(self, name: str, path: Path) -> PolicyState:
        """Read a policy state written by `save` (raises vcrl.learn.io.PolicyFileError when it does not fit)."""
        ...

    def config(self) -> dict:
        """The backend's resolved settings (trainer, observation, hyperparameters), for the records."""
        ...


@runtime_checkable
class ExactBackend(Backend, Protocol):
    """A backend declaring `Capability.EXACT`: a tabular model and policies as tables over its states."""

    mdp: TabularMDP

    def table(self, name: str, state: PolicyState | None) -> np.ndarray:
        """The policy that is executed, as an (S, A) table of action probabilities over `mdp.states`
        (uniform for None)."""
        ...


@runtime_checkable
class CapabilityBoundedBackend(Backend, Protocol):
    """A backend declaring `Capability.CAPABILITY_BOUNDS`."""

    def capability_bounds(self) -> dict[str, float]:
        """inf over entry states of sigma*_c(s) per subsystem: no policy's certified p_c can exceed it."""
        ...

    def capability_ceilings(self) -> dict[str, float]:
        """sup over entry states of sigma*_c(s) per subsystem: no policy succeeds more often from any state the
        subsystem can be entered in."""
        ...


def exact_backend(backend: Backend) -> ExactBackend | None:
    """`backend` as an ExactBackend when it declares Capability.EXACT, else None."""
    if Capability.EXACT not in backend.capabilities:
        return None
    if not isinstance(backend, ExactBackend):
        raise TypeError(f"{type(backend).__name__} declares exact verification but has no mdp/table")
    return backend


def bounded_backend(backend: Backend) -> CapabilityBoundedBackend | None:
    """`backend` as a CapabilityBoundedBackend when it declares Capability.CAPABILITY_BOUNDS, else None."""
    if Capability.CAPABILITY_BOUNDS not in backend.capabilities:
        return None
    if not isinstance(backend, CapabilityBoundedBackend):
        raise TypeError(f"{type(backend).__name__} declares capability bounds but has no capability_bounds()")
    return backend
