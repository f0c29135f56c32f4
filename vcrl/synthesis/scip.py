"""The `scip` backend: the bilinear program (10)-(17) solved to global optimality by SCIP."""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from vcrl.hlm.model import HLM
from vcrl.properties import Reach
from vcrl.synthesis.program import bilinear_program, result_from_solution
from vcrl.synthesis.result import Decomposition


class ScipSolver:
    """Spatial branch-and-bound on the nonconvex quadratic program, via pyscipopt."""

    name = "scip"

    def __init__(self, time_limit: float | None = None, gap: float = 1e-9, feastol: float = 1e-9):
        self.time_limit = time_limit
        self.gap = gap
        self.feastol = feastol

    def solve(self, hlm: HLM, task: Reach) -> Decomposition:
        from pyscipopt import Model, quicksum

        t0 = time.perf_counter()
        prog = bilinear_program(hlm, task)
        m = Model("vcrl-decomposition")
        m.hideOutput()
        m.setParam("limits/gap", self.gap)
        m.setParam("numerics/feastol", self.feastol)
        if self.time_limit is not None:
            m.setParam("limits/time", float(self.time_limit))
        p = [
            m.addVar(f"p_{n}", lb=float(lo), ub=float(hi))
            for n, lo, hi in zip(hlm.names, prog.lower, prog.upper, strict=True)
        ]
        # x <= 1 loses nothing (an optimal meta-policy follows a simple path, so it runs each
        # (class, subsystem) pair at most once) and stops SCIP from exploiting its feasibility
        # tolerance: with p_c = 1 on a self-loop an unbounded x(s, c) ~ 1e9 times a bound
        # violation of 1e-9 created probability mass out of nothing.
        x = [m.addVar(f"x_{s}_{hlm.names[k]}", lb=0.0, ub=1.0) for s, k in prog.pairs]
        for s, outs in prog.outflow.items():  # eq. (11)
            inflow = quicksum(x[j] * p[prog.pairs[j][1]] for j in prog.inflow.get(s, ()))
            m.addCons(quicksum(x[j] for j in outs) == (1.0 if s == prog.initial else 0.0) + inflow)
        m.addCons(  # eq. (14)
            quicksum(x[j] * p[prog.pairs[j][1]] for j in prog.inflow.get(prog.goal, ())) >= prog.required
        )
        m.setObjective(quicksum(p) - float(prog.lower.sum()), "minimize")  # eq. (15)
        m.optimize()
        status = m.getStatus()
        stats: dict[str, Any] = {"scip_status": status, "nodes": m.getNNodes()}
        if status == "infeasible":
            return result_from_solution(hlm, prog, self.name, t0, "infeasible", **stats)
        if status != "optimal":
            raise RuntimeError(f"SCIP stopped with status '{status}' before proving optimality")
        sol = m.getBestSol()
        pv = np.array([m.getSolVal(sol, v) for v in p])
        xv = np.array([m.getSolVal(sol, v) for v in x])
        return result_from_solution(hlm, prog, self.name, t0, "optimal", pv, xv, **stats)
