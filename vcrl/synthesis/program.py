"""The bilinear program (10)-(17) as data, written once and handed to SCIP or Gurobi.

Variables: occupancy measures x(s, c) >= 0 for every class s and available
subsystem c, and the parameters l_c <= p_c <= u_c (eq. 13, LBConst 16, UBConst 17).
Constraints:
    sum_{c in C(s)} x(s, c) = [s = s0] + sum_{(s', c') in pred(s)} x(s', c') p_c'   (eq. 11)
    sum_{(s', c') in pred(goal)} x(s', c') p_c' >= 1 - delta                        (eq. 14)
Objective: minimise sum_c (p_c - l_c) (eq. 15; eq. 10 when every l_c = 0).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from vcrl.hlm.model import HLM
from vcrl.hlm.planning import max_reach
from vcrl.properties import Reach
from vcrl.synthesis.result import Decomposition


@dataclass(frozen=True)
class BilinearProgram:
    pairs: tuple[tuple[int, int], ...]  # (class, subsystem) of each occupancy variable
    outflow: dict[int, tuple[int, ...]]  # class -> its pairs
    inflow: dict[int, tuple[int, ...]]  # class (goal included) -> pairs whose subsystem leads there
    initial: int
    goal: int
    lower: np.ndarray
    upper: np.ndarray
    required: float


def bilinear_program(hlm: HLM, task: Reach) -> BilinearProgram:
    pairs = tuple((s, k) for s, k, _ in hlm.edges())
    outflow: dict[int, list[int]] = {}
    inflow: dict[int, list[int]] = {}
    for j, (s, k) in enumerate(pairs):
        outflow.setdefault(s, []).append(j)
        inflow.setdefault(int(hlm.succ[k]), []).append(j)
    return BilinearProgram(
        pairs=pairs,
        outflow={s: tuple(v) for s, v in outflow.items()},
        inflow={s: tuple(v) for s, v in inflow.items()},
        initial=hlm.initial,
        goal=hlm.goal,
        lower=hlm.lower,
        upper=hlm.upper,
        required=task.threshold,
    )


def path_from_occupancy(hlm: HLM, prog: BilinearProgram, x: np.ndarray) -> tuple[int, ...]:
    """The meta-policy's route: from each class, the subsystem with the largest occupancy (Section 4.3)."""
    s, seen, out = hlm.initial, set(), []
    while s != hlm.goal and s not in seen and s in prog.outflow:
        seen.add(s)
        j = max(prog.outflow[s], key=lambda j: x[j])
        if x[j] <= 1e-9:
            break
        k = prog.pairs[j][1]
        out.append(k)
        s = int(hlm.succ[k])
    return tuple(out)


def result_from_solution(
    hlm: HLM,
    prog: BilinearProgram,
    solver: str,
    t0: float,
    status: str,
    p: np.ndarray | None = None,
    x: np.ndarray | None = None,
    **stats,
) -> Decomposition:
    """Turn a backend's raw solution into a Decomposition; infeasible answers reuse the exact explanation."""
    from vcrl.synthesis.exact import explain_infeasible

    predicted = max_reach(hlm, hlm.lower).value
    if status != "optimal":
        reason = explain_infeasible(hlm, hlm.upper, prog.required)
        return Decomposition(
            "infeasible",
            None,
            None,
            reason.routes[0].path if reason.routes else (),
            None,
            predicted,
            prog.required,
            solver,
            time.perf_counter() - t0,
            reason,
            stats,
        )
    if p is None or x is None:
        raise ValueError("an optimal solution needs its p and x values")
    ks = path_from_occupancy(hlm, prog, x)
    p = np.clip(p, prog.lower, prog.upper)
    return Decomposition(
        status="optimal",
        objective=float((p - prog.lower).sum()),
        requirements={n: float(v) for n, v in zip(hlm.names, p, strict=True)},
        path=tuple(hlm.names[k] for k in ks),
        plan_success=float(math.prod(p[k] for k in ks)),
        predicted_success=predicted,
        required_success=prog.required,
        solver=solver,
        wall_time_s=time.perf_counter() - t0,
        stats=stats,
    )
