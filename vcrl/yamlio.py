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


def load(text: str):
    """Parse YAML text safely (as yaml.safe_load), with YAML 1.2's exponent floats."""
    return yaml.load(text, Loader=Loader)
