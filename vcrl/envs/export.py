"""Export a tabular MDP as JSON data or as a PRISM model (for stormpy, PRISM, Storm).

JSON: {"states": [[x, y, d], ...], "actions": ["left", "right", "forward"],
"transitions": [[i, a, j, p], ...], "absorbing": [i, ...]}, indices into
"states"; duplicate outcomes are merged and zero probabilities dropped.

PRISM: one variable `s` over state indices, one command per (state, action)
labelled with the action name, and labels for absorbing states and any given
state sets.  Probabilities are exact fractions where that is faithful.  By
default every state is initial (an `init true endinit` block) so that model
builders explore the whole state space.
"""

from __future__ import annotations

import re
from collections import defaultdict
from collections.abc import Iterable, Mapping
from fractions import Fraction
from pathlib import Path

from vcrl.envs.layout import Layout, load_layout
from vcrl.envs.tabular import tabular_model
from vcrl.mdp import TabularMDP
from vcrl.spec import State

_IDENT = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


def _json_state(s: State):
    return list(map(_json_state, s)) if isinstance(s, tuple) else s


def mdp_to_json(mdp: TabularMDP) -> dict:
    """The MDP as plain JSON data: states, actions, transitions [i, a, j, p] and absorbing indices."""
    return {
        "states": [_json_state(s) for s in mdp.states],
        "actions": list(mdp.actions),
        "transitions": [[i, a, j, p] for i, a, j, p in mdp.transitions()],
        "absorbing": [int(i) for i in mdp.absorbing.nonzero()[0]],
    }


def _row_text(row: list[tuple[int, float]]) -> str:
    """PRISM successors of one (state, action); probabilities as exact fractions when that is faithful.

    A probability is written as a fraction n/m when one lies within 1e-15 of it
    and the row's fractions sum to exactly 1 (so exact-arithmetic model
    checkers see a proper distribution); otherwise as the float itself.
    """
    fracs = [Fraction(p).limit_denominator(10**9) for _, p in row]
    if sum(fracs) == 1 and all(abs(float(f) - p) <= 1e-15 for f, (_, p) in zip(fracs, row, strict=True)):
        text = [str(f) for f in fracs]
    else:
        text = [repr(p) for _, p in row]
    return " + ".join(f"{t}:(s'={j})" for t, (j, _) in zip(text, row, strict=True))


def mdp_to_prism(
    mdp: TabularMDP,
    initial: State | None = None,
    labels: Mapping[str, Iterable[State]] | None = None,
) -> str:
    """The MDP in the PRISM language.

    `initial`: the initial state (default: every state is initial).  `labels`:
    name -> set of states, written as PRISM labels; "absorbing" is always added.
    Action names must be PRISM identifiers.
    """
    n = mdp.n_states
    for name in mdp.actions:
        if not _IDENT.match(name):
            raise ValueError(f"action name {name!r} is not a PRISM identifier")
    rows: dict[tuple[int, int], list[tuple[int, float]]] = defaultdict(list)
    for i, a, j, p in mdp.transitions():
        rows[i, a].append((j, p))
    lines = [
        "// Exported by vcrl.envs.export: s indexes the states below.",
        *(f"// s={i}: {_json_state(s)}" for i, s in enumerate(mdp.states)),
        "mdp",
        "",
        "module env",
    ]
    if initial is None:
        lines.append(f"  s : [0..{n - 1}];")
    else:
        lines.append(f"  s : [0..{n - 1}] init {mdp.index[initial]};")
    for i in range(n):
        for a, name in enumerate(mdp.actions):
            lines.append(f"  [{name}] s={i} -> {_row_text(rows[i, a])};")
    lines += ["endmodule", ""]
    if initial is None:
        lines += ["init true endinit", ""]
    all_labels = {"absorbing": [mdp.states[i] for i in mdp.absorbing.nonzero()[0]], **(labels or {})}
    for name, states in all_labels.items():
        if not _IDENT.match(name):
            raise ValueError(f"label name {name!r} is not a PRISM identifier")
        idx = sorted(mdp.index[s] for s in states)
        lines.append(f'label "{name}" = {" | ".join(f"s={i}" for i in idx) or "false"};')
    return "\n".join(lines) + "\n"


def layout_labels(layout: Layout) -> dict[str, frozenset]:
    """PRISM labels of a layout: target, initial state, and every subsystem's entry and exit sets."""
    out = {"target": layout.target, "initial": frozenset({layout.initial_state})}
    for c in layout.subsystems:
        if _IDENT.match(c.name):
            out[f"{c.name}_entry"], out[f"{c.name}_exit"] = c.entry, c.exit
    return out


def export_mdp(layout: Layout | str | Path) -> dict:
    """The JSON export of a layout's tabular model (for `vcrl env export-mdp LAYOUT --json`)."""
    return mdp_to_json(tabular_model(load_layout(layout)))


def export_prism(layout: Layout | str | Path) -> str:
    """The PRISM export of a layout's tabular model, with layout labels (for `--prism FILE`)."""
    lay = load_layout(layout)
    return mdp_to_prism(tabular_model(lay), labels=layout_labels(lay))
