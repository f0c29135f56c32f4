"""Decomposition of the task specification into subtask requirements, and its refinement.

`decompose(spec_or_hlm, task, solver="exact")` solves (10)-(14) when every
estimate is zero and the refinement (15)-(17) otherwise: the two are one
program, with hard lower bounds p_c >= estimate and hard upper bounds
p_c <= estimate for converged subsystems.
"""

from __future__ import annotations

from vcrl.hlm.model import HLM, build_hlm
from vcrl.properties import Reach
from vcrl.spec import Spec
from vcrl.synthesis.exact import ExactSolver, allocate
from vcrl.synthesis.gurobi import GurobiSolver
from vcrl.synthesis.result import Decomposition, Infeasibility, Route
from vcrl.synthesis.scip import ScipSolver

SOLVERS = {"exact": ExactSolver, "scip": ScipSolver, "gurobi": GurobiSolver}


def make_solver(name: str, **options):
    """A solver backend by name: 'exact' (default), 'scip' or 'gurobi'."""
    try:
        return SOLVERS[name](**options)
    except KeyError:
        raise ValueError(f"unknown solver '{name}': choose one of {', '.join(SOLVERS)}") from None


def decompose(model: Spec | HLM, task: Reach, solver: str = "exact", **options) -> Decomposition:
    """Minimal subtask requirements p_c such that some meta-policy satisfies `task` on the HLM of `model`."""
    if not isinstance(task, Reach):
        raise TypeError(f"the task property must be a vcrl.properties.Reach, got {type(task).__name__}")
    hlm = model if isinstance(model, HLM) else build_hlm(model)
    return make_solver(solver, **options).solve(hlm, task)


__all__ = [
    "Decomposition",
    "ExactSolver",
    "GurobiSolver",
    "Infeasibility",
    "Reach",
    "Route",
    "SOLVERS",
    "ScipSolver",
    "allocate",
    "decompose",
    "make_solver",
]
