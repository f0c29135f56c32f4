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


class Dumper(yaml.SafeDumper):
    """yaml.SafeDumper that quotes what `Loader` would read as an exponent float: a string such as a hexadecimal
    digest "12e4567890123456" comes back as that string, not as the float 1.2e4567890123456 (inf)."""


_EXPONENT_FLOAT = re.compile(r"^[-+]?(?:[0-9][0-9_]*)(?:\.[0-9_]*)?[eE][-+]?[0-9]+$")
for _cls in (Loader, Dumper):
    _cls.add_implicit_resolver("tag:yaml.org,2002:float", _EXPONENT_FLOAT, list("-+0123456789"))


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


def dump(data, **options) -> str:
    """YAML text that `load` reads back as `data` (as yaml.safe_dump, quoting strings that look like exponent
    floats)."""
    return yaml.dump(data, Dumper=Dumper, **options)
