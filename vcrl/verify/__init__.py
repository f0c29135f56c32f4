"""Exact verification over tabular models: subtask success, optimal caps and the composed system."""

from vcrl.verify.exact import (
    CompositeResult,
    ComposedSystem,
    InducedDTMC,
    SubtaskResult,
    compose,
    composite_success,
    induced_dtmc,
    optimal_subsystem_success,
    optimal_subtask_success,
    optimal_upper_bounds,
    policy_table,
    subsystem_success,
    subtask_success,
    subtask_success_batch,
    verify_composite,
)

__all__ = [
    "CompositeResult",
    "ComposedSystem",
    "InducedDTMC",
    "SubtaskResult",
    "compose",
    "composite_success",
    "induced_dtmc",
    "optimal_subsystem_success",
    "optimal_subtask_success",
    "optimal_upper_bounds",
    "policy_table",
    "subsystem_success",
    "subtask_success",
    "subtask_success_batch",
    "verify_composite",
]
