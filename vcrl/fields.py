"""Checking the keys of user data against the fields a section or dataclass accepts (one copy)."""

from __future__ import annotations

import dataclasses
import difflib
from collections.abc import Collection, Mapping
from typing import Any, TypeVar

T = TypeVar("T")


def check_keys(data: Mapping, known: Collection[str], what: str) -> None:
    """Raise ValueError naming the unknown keys of `data` (with the nearest known key where one is close)."""
    unknown = sorted(map(str, set(data) - set(known)))
    if not unknown:
        return
    hints = []
    for key in unknown:
        near = difflib.get_close_matches(key, list(known), n=1)
        hints.append(f"{key} (did you mean {near[0]}?)" if near else key)
    raise ValueError(f"unknown {what}: {', '.join(hints)}; known: {', '.join(sorted(known))}")


def from_mapping(cls: type[T], data: Mapping[str, Any] | None, what: str) -> T:
    """Build the dataclass `cls` from a mapping, refusing keys that are not its fields."""
    if data is None:
        return cls()
    if not isinstance(data, Mapping):
        raise ValueError(f"the {what} must be a mapping, got {data!r}")
    check_keys(data, [f.name for f in dataclasses.fields(cls)], what)  # type: ignore[arg-type]
    return cls(**data)
