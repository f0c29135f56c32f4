"""Export the HLM, with its parameters fixed, as a PRISM MDP (for Storm, PRISM and stormpy)."""

from __future__ import annotations

import re

from vcrl.hlm.model import HLM


def _identifiers(names: tuple[str, ...]) -> list[str]:
    """PRISM identifiers for subsystem names: letters, digits and '_', unique, prefixed by 'c_'."""
    out, used = [], set()
    for n in names:
        base = "c_" + re.sub(r"[^A-Za-z0-9_]", "_", n)
        ident, k = base, 1
        while ident in used:
            k += 1
            ident = f"{base}_{k}"
        used.add(ident)
        out.append(ident)
    return out


def _comment(text: str) -> str:
    """Text safe inside a one-line PRISM comment: no line breaks."""
    return re.sub(r"[\r\n\x0b\x0c\x1c-\x1e\x85\u2028\u2029]", " ", text)


def to_prism(hlm: HLM, p=None, *, parametric: bool = False, note: str | None = None) -> str:
    """The HLM as a PRISM `mdp`; labels "goal" and "fail"; check `Pmax=? [F "goal"]`.

    Each subsystem is an action label; its command moves to succ(c) with p_c
    and to the failure state with 1 - p_c (Section 4.1).  Both branches are
    always written, even when p_c is 0 or 1, so that editing a constant in
    the file gives the model of the edited value.  With `parametric` the
    constants are left undefined (`const double p_c;`), for Storm's
    parametric engine or for `-const` on the command line; `p` is then unused.
    `note` is written as a comment under the header (e.g. what the p_c rest on).
    """
    idents = _identifiers(hlm.names)
    values = None if parametric else hlm.params(p)
    n = hlm.n_states
    lines = [
        "// High-level model exported by vcrl; states are HLM classes, actions are subsystems.",
        *([f"// {_comment(note)}"] if note else []),
        "mdp",
        "",
    ]
    for k, (ident, name) in enumerate(zip(idents, hlm.names, strict=True)):
        value = "" if values is None else f" = {float(values[k])!r}"
        lines.append(f"const double p_{ident}{value}; // {_comment(name)}")
    lines += ["", "module hlm", f"  s : [0..{n - 1}] init {hlm.initial};"]
    for s, k, t in hlm.edges():
        ident = idents[k]
        update = f"p_{ident} : (s'={t}) + (1 - p_{ident}) : (s'={hlm.fail})"
        lines.append(f"  [{ident}] s={s} -> {update}; // {_comment(hlm.states[s].label)}")
    lines += [
        f"  [] s={hlm.goal} -> (s'={hlm.goal});",
        f"  [] s={hlm.fail} -> (s'={hlm.fail});",
        "endmodule",
        "",
        f'label "goal" = s={hlm.goal};',
        f'label "fail" = s={hlm.fail};',
        "",
    ]
    return "\n".join(lines)
