"""PRISM export: Storm's Pmax on the exported model equals vcrl's max_reach (and the brute-force oracle)."""

from __future__ import annotations

import numpy as np
import pytest
import stormpy  # noqa: F401  (a required test dependency: fail, never skip, without it)
from conftest import brute_max_reach, n_deterministic_policies, spec_dict, storm_pmax, sub

from vcrl.hlm import build_hlm, max_reach
from vcrl.hlm.generate import random_spec
from vcrl.hlm.prism import to_prism
from vcrl.spec import spec_from_dict


def random_p(rng, n):
    p = rng.random(n)
    r = rng.random(n)
    p[r < 0.1] = 0.0
    p[(r >= 0.1) & (r < 0.2)] = 1.0
    return p


def test_labyrinth_export(labyrinth):
    h = build_hlm(labyrinth)
    p = np.full(12, 0.95**0.25)
    text = to_prism(h, p)
    assert "mdp" in text.splitlines()
    assert 'label "goal"' in text and 'label "fail"' in text
    v = storm_pmax(text)
    assert v == pytest.approx(max_reach(h, p).value, abs=1e-9)
    assert v == pytest.approx(0.95, abs=1e-9)


def test_labyrinth_export_right_route(labyrinth):
    h = build_hlm(labyrinth)
    p = {n: 0.99 for n in h.names} | {"c4": 0.5, "c2": 1.0, "c6": 1.0, "c7": 1.0}
    v = storm_pmax(to_prism(h, p))
    assert v == pytest.approx(0.99**5, abs=1e-12)


@pytest.mark.parametrize("seed", range(25))
def test_storm_equals_max_reach_on_random_hlms(seed):
    rng = np.random.default_rng(seed)
    spec = random_spec(int(rng.integers(2, 16)), seed=7000 + seed, p_back=0.3, p_dead=0.2, p_shared=0.3)
    h = build_hlm(spec)
    p = random_p(rng, h.n_subsystems)
    v = storm_pmax(to_prism(h, p))
    assert v == pytest.approx(max_reach(h, p).value, abs=1e-9)
    if n_deterministic_policies(h) <= 3000:
        assert v == pytest.approx(brute_max_reach(h, p)[h.initial], abs=1e-9)


def test_slow_cycle_is_exact():
    """A near-certain cycle: value iteration with Storm's default precision would be off by ~1e-7."""
    d = spec_dict([sub("there", ["s0"], ["m"]), sub("back", ["m"], ["s0"]), sub("out", ["m"], ["g"])])
    h = build_hlm(spec_from_dict(d))
    p = [0.999, 0.999, 0.001]
    v = storm_pmax(to_prism(h, p))
    assert v == pytest.approx(max_reach(h, p).value, abs=1e-9)
    assert v == pytest.approx(0.999 * 0.001, abs=1e-12)


def test_dead_end_and_extreme_parameters():
    d = spec_dict(
        [
            sub("pit", ["s0"], ["lava"]),
            sub("sure", ["s0"], ["m"]),
            sub("never", ["m"], ["g"]),
            sub("tiny", ["m"], ["g"]),
        ]
    )
    h = build_hlm(spec_from_dict(d))
    for p in ([0.7, 1.0, 0.0, 1e-05], [1.0, 0.0, 1.0, 1.0], [0.0, 1.0, 1.0, 0.0], [0.3, 0.6, 1e-300, 0.5]):
        v = storm_pmax(to_prism(h, p))
        assert v == pytest.approx(max_reach(h, p).value, abs=1e-12)
        assert v == pytest.approx(brute_max_reach(h, np.array(p))[h.initial], abs=1e-12)


def test_awkward_names_give_valid_identifiers():
    names = ["café", "c-1", "c_1", "c 1", "c_1_2", "1st", "multi\nline", "π"]
    subs = [sub(n, ["s0"], ["g"]) for n in names]
    h = build_hlm(spec_from_dict(spec_dict(subs)))
    p = np.linspace(0.1, 0.8, len(names))
    text = to_prism(h, p)
    v = storm_pmax(text)
    assert v == pytest.approx(0.8, abs=1e-12)


def test_initial_class_is_goal():
    h = build_hlm(spec_from_dict(spec_dict([sub("a", ["g"], ["g"])], initial="g")))
    assert storm_pmax(to_prism(h, [0.0])) == 1.0


# ---------------------------------------------------------------- every branch, so edits mean what they say


def _set_constants(text: str, h, p) -> str:
    """Edit the exported file as a user would: change each `const double p_... = v;` to a new value."""
    import re

    for ident, v in zip(_idents(h), p, strict=True):
        text, n = re.subn(rf"const double p_{ident}( = [^;]*)?;", f"const double p_{ident} = {float(v)!r};", text)
        assert n == 1, ident
    return text


def _idents(h):
    from vcrl.hlm.prism import _identifiers

    return _identifiers(h.names)


def test_storm_agrees_on_exported_and_edited_files_of_random_hlms():
    """200 random HLMs, p with 0s and 1s: Storm on the export equals max_reach, and so does Storm on the file
    after its constants are edited to other values (0s and 1s included)."""
    rng = np.random.default_rng(2024)
    for seed in range(200):
        spec = random_spec(int(rng.integers(2, 12)), seed=9000 + seed, p_back=0.3, p_dead=0.2, p_shared=0.3)
        h = build_hlm(spec)
        p, q = random_p(rng, h.n_subsystems), random_p(rng, h.n_subsystems)
        text = to_prism(h, p)
        assert storm_pmax(text) == pytest.approx(max_reach(h, p).value, abs=1e-9), seed
        assert storm_pmax(_set_constants(text, h, q)) == pytest.approx(max_reach(h, q).value, abs=1e-9), seed


def test_the_issue_example_edit_c4(labyrinth):
    """Exported with c0 = 0 and everything else 1, then edited to c4 = 0.5 and the rest 0.99: the right route
    (0.99^5 = 0.951) must be in the file; dropping 0/1 branches used to leave Storm at 0.485."""
    h = build_hlm(labyrinth)
    text = to_prism(h, {n: 1.0 for n in h.names} | {"c0": 0.0})
    q = [0.5 if n == "c4" else 0.99 for n in h.names]
    assert storm_pmax(_set_constants(text, h, q)) == pytest.approx(0.99**5, abs=1e-12)


def test_parametric_export_leaves_the_constants_open(labyrinth):
    h = build_hlm(labyrinth)
    text = to_prism(h, parametric=True)
    import re

    assert len(re.findall(r"^const double p_\w+;", text, re.M)) == h.n_subsystems
    assert " = " not in "".join(line for line in text.splitlines() if line.startswith("const"))
    q = np.linspace(0.9, 0.99, h.n_subsystems)
    assert storm_pmax(_set_constants(text, h, q)) == pytest.approx(max_reach(h, q).value, abs=1e-12)


# ---------------------------------------------------------------- a run's certified HLM (report, verify)


@pytest.mark.parametrize("estimator", ["exact", "rollouts"])
def test_a_runs_certified_hlm_gives_its_guarantee_in_storm(tmp_path, estimator):
    """`vcrl report --prism` and `vcrl verify --prism` export the HLM with the p_c the guarantee rests on:
    Storm's Pmax on either file is the run's guaranteed success; `--parametric` leaves the p_c open."""
    import json
    import re

    from test_icrl_common import TWO_ROOMS, main_inprocess, write_yaml

    cfg = write_yaml(tmp_path / "cfg.yaml", {"loop": {"estimator": estimator}})
    out = tmp_path / "run"
    rc, _, err = main_inprocess("run", TWO_ROOMS, "--trainer", "optimal", "--config", cfg, "--out", out, "--no-report")
    assert rc == 0, err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "satisfied" and summary["guaranteed_success"] > 0.9
    rc, _, err = main_inprocess("report", out, "--prism", tmp_path / "report.prism")
    assert rc == 0, err
    assert storm_pmax((tmp_path / "report.prism").read_text()) == pytest.approx(summary["guaranteed_success"], abs=1e-9)
    rc, text, err = main_inprocess("verify", out, "--prism", tmp_path / "verify.prism", "--json")
    assert rc == 0, err
    verified = json.loads(text)
    assert storm_pmax((tmp_path / "verify.prism").read_text()) == pytest.approx(
        verified["guaranteed_success"], abs=1e-9
    )
    rc, _, err = main_inprocess("verify", out, "--prism", tmp_path / "open.prism", "--parametric", "--json")
    assert rc == 0, err
    assert re.findall(r"^const double p_\w+;", (tmp_path / "open.prism").read_text(), re.M)
    rc, _, err = main_inprocess("report", out, "--parametric")
    assert rc == 2 and "--parametric needs --prism" in err
