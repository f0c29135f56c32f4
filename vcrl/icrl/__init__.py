"""ICRL (Algorithm 1): the loop, its configuration and checkpoint, and the backend seam it runs over."""

from vcrl.icrl.backend import (
    Backend,
    Capability,
    CapabilityBoundedBackend,
    CompositeRollouts,
    ExactBackend,
    PolicyState,
)
from vcrl.icrl.config import ICRLConfig
from vcrl.icrl.loop import (
    ICRL,
    STATUSES,
    Recorder,
    certificate_value,
    certified_values,
    derive_seed,
    planned,
    planning_spec,
)
from vcrl.icrl.state import LoopState, SubsystemRecord
from vcrl.icrl.summary import summary

__all__ = [
    "Backend",
    "Capability",
    "CapabilityBoundedBackend",
    "CompositeRollouts",
    "ExactBackend",
    "ICRL",
    "ICRLConfig",
    "LoopState",
    "PolicyState",
    "Recorder",
    "STATUSES",
    "SubsystemRecord",
    "certificate_value",
    "certified_values",
    "derive_seed",
    "planned",
    "planning_spec",
    "summary",
]
