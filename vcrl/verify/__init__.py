"""Verification over tabular models: exact subtask success, optimal caps, the composed system, estimates.

Modules, one idea each:

* `tables`: subsystem policies as validated (S, A) tables;
* `successors`: the MDP compressed to distinct successors, and a policy's chain;
* `subtask`: sigma_c(s) = P^s(<>_{<=T_c} F_c | pi_c) exactly (Section 3.2);
* `optimal`: sigma*_c by finite-horizon value iteration, its Q-values and greedy table;
* `composite`: the composed system's exact success P^{s_0}(<> F_targ) (Section 3.3);
* `dtmc`: the composed system as an explicit Markov chain; `storm` model-checks it;
* `montecarlo` and `sampling`: rollouts of a subsystem or of the composition;
* `estimate`: Clopper-Pearson bounds from rollout counts;
* `policies`: softmax and goal-directed policies for exercising all of the above.

This package works on `vcrl.mdp.TabularMDP` and `vcrl.spec` alone; it imports no
environment, learner or front-end code.
"""

from vcrl.verify.composite import ComposedSystem, CompositeResult, compose, composite_success, verify_composite
from vcrl.verify.dtmc import InducedDTMC, induced_dtmc
from vcrl.verify.estimate import (
    Estimate,
    clopper_pearson_lower,
    clopper_pearson_upper,
    estimate_from_counts,
    split_rollouts,
    subsystem_confidence,
)
from vcrl.verify.montecarlo import simulate_composite, simulate_subtask
from vcrl.verify.optimal import (
    greedy_optimal_table,
    greedy_stage_actions,
    optimal_q_values,
    optimal_subsystem_success,
    optimal_subtask_success,
    optimal_upper_bounds,
)
from vcrl.verify.policies import reach_q_values, softmax_policies
from vcrl.verify.sampling import sample_categorical
from vcrl.verify.storm import storm_reach_probability, to_stormpy
from vcrl.verify.subtask import SubtaskResult, subsystem_success, subtask_success, subtask_success_batch
from vcrl.verify.tables import PolicyLike, policy_table

__all__ = [
    "ComposedSystem",
    "CompositeResult",
    "Estimate",
    "InducedDTMC",
    "PolicyLike",
    "SubtaskResult",
    "clopper_pearson_lower",
    "clopper_pearson_upper",
    "compose",
    "composite_success",
    "estimate_from_counts",
    "greedy_optimal_table",
    "greedy_stage_actions",
    "induced_dtmc",
    "optimal_q_values",
    "optimal_subsystem_success",
    "optimal_subtask_success",
    "optimal_upper_bounds",
    "policy_table",
    "reach_q_values",
    "sample_categorical",
    "simulate_composite",
    "simulate_subtask",
    "softmax_policies",
    "split_rollouts",
    "storm_reach_probability",
    "subsystem_confidence",
    "subsystem_success",
    "subtask_success",
    "subtask_success_batch",
    "to_stormpy",
    "verify_composite",
]
