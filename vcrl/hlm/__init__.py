"""The high-level model: construction, planning and export (Section 4)."""

from vcrl.hlm.model import FAIL, GOAL, HLM, HLMState, build_hlm
from vcrl.hlm.planning import MetaPolicy, Plan, evaluate, max_reach, success_probability

__all__ = [
    "FAIL",
    "GOAL",
    "HLM",
    "HLMState",
    "MetaPolicy",
    "Plan",
    "build_hlm",
    "evaluate",
    "max_reach",
    "success_probability",
]
