"""YAML reading with YAML 1.2's numbers: `1e-3` is a float.

PyYAML implements YAML 1.1, whose float pattern needs a dot, so `delta: 1e-3`
would arrive as the string "1e-3".  Specs, layouts and configs are read with
this loader instead of `yaml.safe_load`.
"""

from __future__ import annotations

import re

import yaml


class Loader(yaml.SafeLoader):
    """yaml.SafeLoader that also resolves exponent floats without a dot (1e-3, 2E+5) to float."""


Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:[0-9][0-9_]*)(?:\.[0-9_]*)?[eE][-+]?[0-9]+$"),
    list("-+0123456789"),
)


def describe(exc: yaml.YAMLError) -> str:
    """Where and what a YAML error is, for a one-line message: "line 3, column 1: found character '\\t' ..."."""
    mark = getattr(exc, "problem_mark", None)
    if mark is None:  # a ReaderError (bytes that are not text): its own message says where
        return " ".join(str(exc).split())
    problem = getattr(exc, "problem", None) or type(exc).__name__
    return f"line {mark.line + 1}, column {mark.column + 1}: {problem}"


def load(text: str):
    """Parse YAML text safely (as yaml.safe_load), with YAML 1.2's exponent floats."""
    return yaml.load(text, Loader=Loader)
