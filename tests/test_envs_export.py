"""Exports of the tabular model: JSON for `vcrl env export-mdp`, PRISM checked by building it with stormpy."""

from __future__ import annotations

import json
from collections import defaultdict
from dataclasses import replace

import numpy as np
import pytest
import stormpy

from vcrl.envs.export import export_mdp, export_prism, layout_labels, mdp_to_json, mdp_to_prism
from vcrl.envs.layout import LayoutError, load_layout
from vcrl.envs.tabular import ACTIONS, tabular_model

LAB = load_layout("labyrinth")


def test_tabular_model_shape():
    mdp = tabular_model(LAB)
    assert mdp.actions == ACTIONS == ("left", "right", "forward")
    assert mdp.n_states == 1064 == len(LAB.states)
    assert mdp.absorbing.sum() == 4 * len(LAB.lava)
    i = mdp.index[(1, 1, 3)]  # facing the north wall
    assert {mdp.states[j] for j in mdp.next_states[i, 2]} == {(1, 1, 3), (1, 1, 2), (1, 1, 0)}
    assert mdp.next_states[i, 2, 2] == i and mdp.probs[i, 2, 2] == 0.9


def test_json_export():
    data = export_mdp("labyrinth")
    assert json.loads(json.dumps(data)) == data  # plain JSON data, and lossless
    assert set(data) == {"states", "actions", "transitions", "absorbing"}
    assert data["actions"] == ["left", "right", "forward"]
    assert [tuple(s) for s in data["states"]] == list(LAB.states)
    lava = {(x, y, d) for x, y in LAB.lava for d in range(4)}
    assert lava <= {tuple(s) for s in data["states"]}
    assert {tuple(data["states"][i]) for i in data["absorbing"]} == lava
    total = defaultdict(float)
    for i, a, j, p in data["transitions"]:
        assert isinstance(i, int) and isinstance(j, int) and 0 < p <= 1
        total[i, a] += p
    assert len(total) == 3 * len(data["states"])
    assert max(abs(v - 1) for v in total.values()) < 1e-12
    for i in data["absorbing"]:
        assert all(j == i for k, _, j, _ in data["transitions"] if k == i)
    assert data == mdp_to_json(tabular_model(LAB))
    with pytest.raises(LayoutError):
        export_mdp("no-such-layout")


def test_prism_builds_with_stormpy_and_matches(tmp_path):
    mdp = tabular_model(LAB)
    path = tmp_path / "labyrinth.prism"
    path.write_text(export_prism(LAB))
    program = stormpy.parse_prism_program(str(path))
    opts = stormpy.BuilderOptions()
    opts.set_build_state_valuations(True)
    opts.set_build_choice_labels(True)
    opts.set_build_all_labels()
    model = stormpy.build_model(program, options=opts)
    assert "MDP" in str(model.model_type)
    assert model.nr_states == mdp.n_states
    assert model.nr_choices == 3 * mdp.n_states
    assert model.nr_transitions == len(mdp.transitions())
    var = program.get_module("env").get_integer_variable("s").expression_variable
    index = {sid: model.state_valuations.get_value(sid, var) for sid in range(model.nr_states)}
    got = []
    matrix = model.transition_matrix
    for state in model.states:
        start = matrix.get_row_group_start(state.id)
        for action in state.actions:
            (label,) = model.choice_labeling.get_labels_of_choice(start + action.id)
            a = ACTIONS.index(label)
            got += [(index[state.id], a, index[t.column], t.value) for t in action.transitions]
    got, want = sorted(got), mdp.transitions()
    assert [g[:3] for g in got] == [w[:3] for w in want]
    assert max(abs(g[3] - w[3]) for g, w in zip(got, want, strict=True)) <= 1e-15
    labels = model.labeling
    for name, states in layout_labels(LAB).items():
        marked = {index[s] for s in labels.get_states(name)}
        assert marked == {mdp.index[s] for s in states}, name
    assert {index[s] for s in labels.get_states("absorbing")} == set(np.flatnonzero(mdp.absorbing))


def test_prism_with_an_initial_state_builds_the_reachable_part(tmp_path):
    mdp = tabular_model(LAB)
    path = tmp_path / "init.prism"
    path.write_text(mdp_to_prism(mdp, initial=LAB.initial_state))
    model = stormpy.build_model(stormpy.parse_prism_program(str(path)))
    seen, todo = {mdp.index[LAB.initial_state]}, [mdp.index[LAB.initial_state]]
    while todo:
        i = todo.pop()
        for j in set(mdp.next_states[i].ravel()) - seen:
            seen.add(j)
            todo.append(j)
    assert model.nr_states == len(seen)
    assert len(model.initial_states) == 1


def test_prism_probabilities_are_exact_fractions_when_faithful():
    uniform = tabular_model(replace(LAB, convention="uniform", slip=0.3))
    text = mdp_to_prism(uniform)
    assert "[left] s=0 -> 1/10:(s'=1) + 4/5:(s'=3) + 1/10:(s'=60);" in text
    i = uniform.index[(2, 7, 0)]  # lava
    assert f"[forward] s={i} -> 1:(s'={i});" in text
    odd = mdp_to_prism(tabular_model(replace(LAB, slip=0.123456789012)))
    assert "0.876543210988:(s'=3)" in odd


def test_prism_rejects_bad_names():
    mdp = tabular_model(LAB)
    with pytest.raises(ValueError, match="not a PRISM identifier"):
        mdp_to_prism(mdp, labels={"bad label": [LAB.initial_state]})
