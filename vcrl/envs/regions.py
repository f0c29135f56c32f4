"""Named regions of an environment's state space: membership, sampling and geometry.

A region is a set of environment states, tested on the *state vector* that
`vcrl.envs.subsystem_env.StateAccess` reads from the environment (MiniGrid:
the agent's (x, y, direction); otherwise the observation, or a user function).
Data regions are checked and sampled by vcrl:

- `CellRegion`: grid cells [x, y], matched on the first two components;
- `BoxRegion`: low <= state[dims] <= high, componentwise (closed);
- `DiscRegion`: ||state[dims] - center|| <= radius (closed).

`PredicateRegion` wraps a user function `fn(state) -> bool`; vcrl can neither
sample it nor compare it with another region.  `overlaps(a, b)` decides
whether two data regions share a state: True or False where the geometry
says so, None where it cannot (a predicate, or different coordinates).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np


class RegionError(ValueError):
    """A region is malformed, or its predicate raised; the message is one line."""


def _vector(values, what: str) -> np.ndarray:
    try:
        out = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError):
        raise RegionError(f"{what} must be a list of numbers, got {values!r}") from None
    if out.ndim != 1 or out.size == 0 or not np.all(np.isfinite(out)):
        raise RegionError(f"{what} must be a non-empty list of finite numbers, got {values!r}")
    return out


def _dims(dims, n: int, what: str) -> tuple[int, ...]:
    if dims is None:
        return tuple(range(n))
    if not isinstance(dims, Sequence) or isinstance(dims, str) or len(dims) != n:
        raise RegionError(f"{what}: dims must list {n} state components, got {dims!r}")
    if any(isinstance(d, bool) or not isinstance(d, int) or d < 0 for d in dims) or len(set(dims)) != n:
        raise RegionError(f"{what}: dims must be distinct non-negative integers, got {dims!r}")
    return tuple(dims)


def _components(state, dims: tuple[int, ...]) -> np.ndarray:
    s = np.asarray(state, dtype=np.float64).reshape(-1)
    if max(dims) >= s.size:
        raise RegionError(f"the region reads state component {max(dims)}, but the state has {s.size}")
    return s[list(dims)]


@dataclass(frozen=True)
class CellRegion:
    """Grid cells, matched on the state's first two components (x, y)."""

    cells: frozenset[tuple[int, int]]
    dims: tuple[int, ...] = (0, 1)

    def contains(self, state) -> bool:
        x, y = _components(state, self.dims)
        return (int(round(x)), int(round(y))) in self.cells

    def sample(self, rng: np.random.Generator) -> np.ndarray:
        cells = sorted(self.cells)
        return np.asarray(cells[int(rng.integers(len(cells)))], dtype=np.float64)


@dataclass(frozen=True)
class BoxRegion:
    """The closed box low <= state[dims] <= high."""

    low: tuple[float, ...]
    high: tuple[float, ...]
    dims: tuple[int, ...]

    def contains(self, state) -> bool:
        s = _components(state, self.dims)
        return bool(np.all(s >= np.asarray(self.low)) and np.all(s <= np.asarray(self.high)))

    def sample(self, rng: np.random.Generator) -> np.ndarray:
        return rng.uniform(np.asarray(self.low), np.asarray(self.high))


@dataclass(frozen=True)
class DiscRegion:
    """The closed ball ||state[dims] - center|| <= radius (a disc in two dimensions)."""

    center: tuple[float, ...]
    radius: float
    dims: tuple[int, ...]

    def contains(self, state) -> bool:
        return bool(np.linalg.norm(_components(state, self.dims) - np.asarray(self.center)) <= self.radius)

    def sample(self, rng: np.random.Generator) -> np.ndarray:
        """Uniform in the ball: a uniform direction, and radius r U^(1/d)."""
        d = len(self.center)
        v = rng.normal(size=d)
        v /= np.linalg.norm(v) or 1.0
        return np.asarray(self.center) + v * self.radius * rng.random() ** (1.0 / d)


@dataclass(frozen=True)
class PredicateRegion:
    """A user predicate `fn(state) -> bool`, named by its import path."""

    path: str
    fn: Callable = None  # type: ignore[assignment]

    def contains(self, state) -> bool:
        try:
            return bool(self.fn(state))
        except Exception as exc:
            raise RegionError(
                f"predicate {self.path!r} raised {type(exc).__name__} at state {state!r}: {exc}"
            ) from None

    def sample(self, rng: np.random.Generator) -> np.ndarray:
        raise RegionError(f"predicate region {self.path!r} cannot be sampled: give the region a reset function")


Region = CellRegion | BoxRegion | DiscRegion | PredicateRegion


def box(low, high, dims=None, what: str = "box") -> BoxRegion:
    lo, hi = _vector(low, f"{what} low"), _vector(high, f"{what} high")
    if lo.shape != hi.shape:
        raise RegionError(f"{what}: low and high must have the same length")
    if np.any(lo > hi):
        raise RegionError(f"{what}: low must not exceed high")
    return BoxRegion(tuple(lo), tuple(hi), _dims(dims, lo.size, what))


def disc(center, radius, dims=None, what: str = "disc") -> DiscRegion:
    c = _vector(center, f"{what} center")
    if isinstance(radius, bool) or not isinstance(radius, int | float) or not np.isfinite(radius) or radius <= 0:
        raise RegionError(f"{what}: radius must be a positive number, got {radius!r}")
    return DiscRegion(tuple(c), float(radius), _dims(dims, c.size, what))


def cells(values, what: str = "cells") -> CellRegion:
    out = set()
    for v in values if isinstance(values, list | tuple) else [None]:
        if not (isinstance(v, list | tuple) and len(v) == 2 and all(isinstance(x, int) for x in v)):
            raise RegionError(f"{what}: a cell is [x, y] with integer x and y, got {v!r}")
        out.add((int(v[0]), int(v[1])))
    if not out:
        raise RegionError(f"{what}: no cells")
    return CellRegion(frozenset(out))


def _box_of_cells(r: CellRegion) -> list[BoxRegion]:
    return [BoxRegion((float(x), float(y)), (float(x), float(y)), r.dims) for x, y in r.cells]


def overlaps(a: Region, b: Region) -> bool | None:
    """Whether two regions share a state: True/False from their geometry, None where it cannot be decided."""
    if isinstance(a, PredicateRegion) or isinstance(b, PredicateRegion):
        return None
    if isinstance(a, CellRegion) and isinstance(b, CellRegion):
        return bool(a.cells & b.cells) if a.dims == b.dims else None
    if isinstance(a, CellRegion) or isinstance(b, CellRegion):  # cells against a box or a disc: cell points
        c, other = (a, b) if isinstance(a, CellRegion) else (b, a)
        assert isinstance(c, CellRegion)
        if c.dims != other.dims:
            return None
        return any(overlaps(p, other) for p in _box_of_cells(c))
    if a.dims != b.dims:
        return None
    if isinstance(a, BoxRegion) and isinstance(b, BoxRegion):
        return bool(np.all(np.asarray(a.low) <= np.asarray(b.high)) and np.all(np.asarray(b.low) <= np.asarray(a.high)))
    if isinstance(a, DiscRegion) and isinstance(b, DiscRegion):
        return bool(np.linalg.norm(np.asarray(a.center) - np.asarray(b.center)) <= a.radius + b.radius)
    bx, d = (a, b) if isinstance(a, BoxRegion) else (b, a)
    assert isinstance(bx, BoxRegion) and isinstance(d, DiscRegion)
    nearest = np.clip(np.asarray(d.center), np.asarray(bx.low), np.asarray(bx.high))
    return bool(np.linalg.norm(nearest - np.asarray(d.center)) <= d.radius)
