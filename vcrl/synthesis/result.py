"""Results of decomposition and refinement (Sections 4.3 and 5.2)."""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass(frozen=True)
class Route:
    """A simple route of subsystems from the initial class to the goal, with its best reach under the caps."""

    path: tuple[str, ...]
    max_success: float  # product of the upper bounds along the route
    blocking: tuple[str, ...]  # subsystems on the route capped below 1


@dataclass(frozen=True)
class Infeasibility:
    """Why no meta-policy can reach 1 - delta: the best reach the upper bounds allow, route by route."""

    best_success: float
    required: float
    routes: tuple[Route, ...]

    def __str__(self) -> str:
        if not self.routes:
            return f"no route reaches the goal (required {self.required:.10g})"
        parts = [
            f"{'-'.join(r.path)} at most {r.max_success:.10g}"
            + (f" (capped by {', '.join(r.blocking)})" if r.blocking else "")
            for r in self.routes
        ]
        return f"the upper bounds allow at most {self.best_success:.10g} < {self.required:.10g}: " + "; ".join(parts)


@dataclass(frozen=True)
class Decomposition:
    """Subtask requirements p_c from solving (10)-(14), or its refinement (15)-(17).

    `requirements` maps every subsystem to its p_c (None when infeasible);
    `path` is the route the meta-policy runs from the initial class;
    `plan_success` is that route's reach probability under the requirements;
    `predicted_success` is the maximal reach probability with p = estimates.
    """

    status: str  # "optimal" (proven), "feasible" (a valid decomposition whose optimality is not proven) or "infeasible"
    objective: float | None
    requirements: dict[str, float] | None
    path: tuple[str, ...]
    plan_success: float | None
    predicted_success: float
    required_success: float
    solver: str
    wall_time_s: float
    reason: Infeasibility | None = None
    stats: dict = field(default_factory=dict, compare=False)

    @property
    def feasible(self) -> bool:
        return self.status in ("optimal", "feasible")

    @property
    def proven(self) -> bool:
        """True when the requirements are proven optimal (or infeasibility proven), not only found."""
        return self.status != "feasible"

    def to_dict(self) -> dict:
        out = {
            "status": self.status,
            "proven": self.proven,
            "objective": self.objective,
            "requirements": self.requirements,
            "path": list(self.path),
            "plan_success": self.plan_success,
            "predicted_success": self.predicted_success,
            "required_success": self.required_success,
            "solver": self.solver,
            "wall_time_s": self.wall_time_s,
        }
        if self.reason is not None:
            out["reason"] = {
                "message": str(self.reason),
                "best_success": self.reason.best_success,
                "routes": [
                    {"path": list(r.path), "max_success": r.max_success, "blocking": list(r.blocking)}
                    for r in self.reason.routes
                ],
            }
        return out
