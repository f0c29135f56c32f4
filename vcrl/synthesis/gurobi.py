"""The optional `gurobi` backend: the paper's solver for (10)-(17), used only when gurobipy is installed.

gurobipy's pip licence caps the model size (about 2,000 variables and
constraints); larger models raise Gurobi's own licence error.
"""

from __future__ import annotations

import time

import numpy as np

from vcrl.hlm.model import HLM
from vcrl.properties import Reach
from vcrl.synthesis.program import bilinear_program, result_from_solution
from vcrl.synthesis.result import Decomposition


def available() -> bool:
    try:
        import gurobipy  # noqa: F401
    except ImportError:
        return False
    return True


class GurobiSolver:
    """Gurobi's nonconvex quadratic solver (NonConvex=2) on the same program as the SCIP backend."""

    name = "gurobi"

    def __init__(self, time_limit: float | None = None, gap: float = 1e-9):
        self.time_limit = time_limit
        self.gap = gap

    def solve(self, hlm: HLM, task: Reach) -> Decomposition:
        try:
            import gurobipy as gp
        except ImportError:
            raise RuntimeError("the gurobi solver needs gurobipy: pip install 'vcrl[gurobi]'") from None
        t0 = time.perf_counter()
        prog = bilinear_program(hlm, task)
        env = gp.Env(params={"OutputFlag": 0})
        with env, gp.Model("vcrl-decomposition", env=env) as m:
            m.Params.NonConvex = 2
            m.Params.MIPGap = self.gap
            m.Params.FeasibilityTol = 1e-9
            if self.time_limit is not None:
                m.Params.TimeLimit = float(self.time_limit)
            p = m.addVars(hlm.n_subsystems, lb=prog.lower.tolist(), ub=prog.upper.tolist(), name="p")
            x = m.addVars(len(prog.pairs), lb=0.0, ub=1.0, name="x")  # x <= 1: see the SCIP backend
            for s, outs in prog.outflow.items():  # eq. (11)
                inflow = gp.quicksum(x[j] * p[prog.pairs[j][1]] for j in prog.inflow.get(s, ()))
                m.addConstr(gp.quicksum(x[j] for j in outs) == (1.0 if s == prog.initial else 0.0) + inflow)
            m.addConstr(
                gp.quicksum(x[j] * p[prog.pairs[j][1]] for j in prog.inflow.get(prog.goal, ())) >= prog.required
            )
            m.setObjective(p.sum() - float(prog.lower.sum()), gp.GRB.MINIMIZE)
            m.optimize()
            if m.Status == gp.GRB.INFEASIBLE:
                return result_from_solution(hlm, prog, self.name, t0, "infeasible")
            if m.Status != gp.GRB.OPTIMAL:
                raise RuntimeError(f"Gurobi stopped with status {m.Status} before proving optimality")
            pv = np.array([p[k].X for k in range(hlm.n_subsystems)])
            xv = np.array([x[j].X for j in range(len(prog.pairs))])
        return result_from_solution(hlm, prog, self.name, t0, "optimal", pv, xv)
