"""Exact verification over tabular models: subtask success, optimal caps and the composed system."""

from vcrl.verify.exact import (
    CompositeResult,
    InducedDTMC,
    SubtaskResult,
    composite_success,
    composite_success_batch,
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
    "InducedDTMC",
    "SubtaskResult",
    "composite_success",
    "composite_success_batch",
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
