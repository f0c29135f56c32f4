"""HLM construction (Section 4.1) on the labyrinth and on small hand-written specs.

Expected classes and successors come from the table in
shared/labyrinths/discrete-labyrinth.md, written out by hand below.
"""

from __future__ import annotations

import pytest
from conftest import spec_dict, sub

from vcrl.hlm import build_hlm
from vcrl.spec import spec_from_dict

TARGET = frozenset({(1, 18, d) for d in range(4)})

# The labyrinth table: subsystem -> (entry state, exit state or "target").
TABLE = {
    "c0": ((1, 1, 0), (3, 5, 0)),
    "c1": ((1, 1, 0), (5, 2, 1)),
    "c2": ((5, 2, 1), (10, 5, 1)),
    "c3": ((5, 2, 1), (14, 5, 1)),
    "c4": ((3, 5, 0), (5, 10, 1)),
    "c5": ((5, 10, 1), (3, 15, 1)),
    "c6": ((10, 5, 1), (10, 13, 1)),
    "c7": ((10, 13, 1), (10, 5, 1)),
    "c8": ((14, 5, 1), (16, 15, 1)),
    "c9": ((3, 15, 1), "target"),
    "c10": ((16, 15, 1), (10, 17, 2)),
    "c11": ((10, 17, 2), "target"),
}

# Classes by the subsystems available in them (written out by hand from the table).
CLASSES = {
    (1, 1, 0): {"c0", "c1"},
    (5, 2, 1): {"c2", "c3"},
    (3, 5, 0): {"c4"},
    (5, 10, 1): {"c5"},
    (10, 5, 1): {"c6"},
    (10, 13, 1): {"c7"},
    (14, 5, 1): {"c8"},
    (3, 15, 1): {"c9"},
    (16, 15, 1): {"c10"},
    (10, 17, 2): {"c11"},
}


@pytest.fixture
def lab(labyrinth):
    return build_hlm(labyrinth)


def test_labyrinth_spec_matches_the_table(labyrinth):
    for name, (entry, exit_) in TABLE.items():
        c = labyrinth.subsystem(name)
        assert c.entry == frozenset({entry})
        assert c.exit == (TARGET if exit_ == "target" else frozenset({exit_}))


def test_labyrinth_state_count(lab):
    assert lab.n_states == 12
    kinds = [s.kind for s in lab.states]
    assert kinds.count("class") == 10
    assert kinds.count("goal") == 1 and kinds.count("fail") == 1
    assert lab.n_subsystems == 12


def test_labyrinth_goal_and_fail(lab):
    assert lab.states[lab.goal].kind == "goal"
    assert lab.states[lab.fail].kind == "fail"
    assert lab.states[lab.goal].states == TARGET
    assert lab.actions[lab.goal] == () and lab.actions[lab.fail] == ()
    # Every mentioned labyrinth state lies in some entry set or the target: the failure class holds none.
    assert lab.states[lab.fail].states == frozenset()
    for d in range(4):
        assert lab.class_of((1, 18, d)) == lab.goal
    assert lab.class_of((0, 0, 0)) == lab.fail  # a wall cell: in no entry set


def test_labyrinth_classes_and_available_subsystems(lab):
    seen = set()
    for state, avail in CLASSES.items():
        s = lab.class_of(state)
        assert lab.states[s].kind == "class"
        assert set(lab.states[s].available) == avail
        assert {lab.names[k] for k in lab.actions[s]} == avail
        assert state in lab.states[s].states
        seen.add(s)
    assert len(seen) == 10
    # the ten classes, the goal and the failure class are all of the HLM's states, each once
    assert sorted(seen | {lab.goal, lab.fail}) == list(range(lab.n_states))
    assert lab.initial == lab.class_of((1, 1, 0))


def test_labyrinth_succ_per_table(lab):
    for name, (entry, exit_) in TABLE.items():
        k = lab.index[name]
        expected = lab.goal if exit_ == "target" else lab.class_of(exit_)
        assert int(lab.succ[k]) == expected, name
        assert lab.sources[k] == (lab.class_of(entry),)


def test_labyrinth_successor_availability(lab):
    """succ written as 'which subsystems are available after running c'."""
    after = {
        "c0": {"c4"},
        "c1": {"c2", "c3"},
        "c2": {"c6"},
        "c3": {"c8"},
        "c4": {"c5"},
        "c5": {"c9"},
        "c6": {"c7"},
        "c7": {"c6"},
        "c8": {"c10"},
        "c10": {"c11"},
    }
    for name, avail in after.items():
        t = int(lab.succ[lab.index[name]])
        assert set(lab.states[t].available) == avail, name
    assert int(lab.succ[lab.index["c9"]]) == lab.goal
    assert int(lab.succ[lab.index["c11"]]) == lab.goal


def test_labyrinth_c6_c7_cycle(lab):
    c6, c7 = lab.index["c6"], lab.index["c7"]
    assert int(lab.succ[c6]) in lab.sources[c7]
    assert int(lab.succ[c7]) in lab.sources[c6]
    cycles = [sorted(c) for c in lab.cycles()]
    assert cycles == [["c6", "c7"]]


def test_labyrinth_edges(lab):
    edges = {(lab.names[k], s, t) for s, k, t in lab.edges()}
    assert len(edges) == 12
    for name, (entry, _) in TABLE.items():
        k = lab.index[name]
        assert (name, lab.class_of(entry), int(lab.succ[k])) in edges


# ---------------------------------------------------------------- small hand-written specs


def test_multi_state_entry_sets_split_into_classes():
    # I_a = {x, y}, I_b = {y}: x is in {a}, y in {a, b}; a is available in both classes.
    d = spec_dict(
        [sub("a", ["x", "y"], ["g"]), sub("b", ["y"], ["g"]), sub("start", ["s0"], ["y"])],
    )
    h = build_hlm(spec_from_dict(d))
    cx, cy, c0 = h.class_of("x"), h.class_of("y"), h.class_of("s0")
    assert len({cx, cy, c0}) == 3
    assert set(h.states[cx].available) == {"a"}
    assert set(h.states[cy].available) == {"a", "b"}
    assert set(h.states[c0].available) == {"start"}
    assert set(h.sources[h.index["a"]]) == {cx, cy}
    assert h.sources[h.index["b"]] == (cy,)
    assert int(h.succ[h.index["start"]]) == cy
    assert h.n_states == 3 + 2


def test_states_with_equal_entry_membership_share_a_class():
    d = spec_dict(
        [sub("a", ["s0", "x", "y"], ["m1", "m2"]), sub("b", ["s0", "x", "y"], ["g"]), sub("c", ["m1", "m2"], ["g"])]
    )
    h = build_hlm(spec_from_dict(d))
    assert h.class_of("s0") == h.class_of("x") == h.class_of("y")
    assert h.class_of("m1") == h.class_of("m2") != h.class_of("s0")
    assert h.states[h.class_of("x")].states == frozenset({"s0", "x", "y"})
    assert h.n_states == 2 + 2
    assert int(h.succ[h.index["a"]]) == h.class_of("m1")


def test_exit_into_failure_class():
    d = spec_dict(
        [
            sub("a", ["s0"], ["pit"]),
            sub("b", ["s0"], ["m"]),
            sub("c", ["m"], ["g"]),
            sub("d", ["m"], ["lava1", "lava2"]),
        ]
    )
    h = build_hlm(spec_from_dict(d))
    assert int(h.succ[h.index["a"]]) == h.fail
    assert int(h.succ[h.index["d"]]) == h.fail
    assert h.class_of("pit") == h.fail
    assert h.states[h.fail].states == frozenset({"pit", "lava1", "lava2"})
    assert int(h.succ[h.index["c"]]) == h.goal
    assert h.n_states == 2 + 2


def test_self_loop_and_longer_cycle():
    d = spec_dict(
        [
            sub("spin", ["s0"], ["s0"]),
            sub("ab", ["s0"], ["m"]),
            sub("ba", ["m"], ["s0"]),
            sub("out", ["m"], ["g"]),
        ]
    )
    h = build_hlm(spec_from_dict(d))
    assert int(h.succ[h.index["spin"]]) == h.initial
    assert int(h.succ[h.index["ba"]]) == h.initial
    assert sorted(sorted(c) for c in h.cycles()) == [["ab", "ba"], ["spin"]]


def test_target_states_in_an_entry_set_still_form_the_goal():
    d = spec_dict([sub("a", ["s0"], ["g"]), sub("after", ["g"], ["s0"])])
    h = build_hlm(spec_from_dict(d))
    assert h.class_of("g") == h.goal
    assert int(h.succ[h.index["a"]]) == h.goal
    assert h.sources[h.index["after"]] == ()


def test_initial_state_in_target():
    d = spec_dict([sub("a", ["g"], ["g"])], initial="g")
    h = build_hlm(spec_from_dict(d))
    assert h.initial == h.goal


def test_bounds_arrays():
    d = spec_dict(
        [
            sub("a", ["s0"], ["m"], estimate=0.3),
            sub("b", ["m"], ["g"], estimate=0.6, converged=True),
            sub("c", ["m"], ["g"], estimate=0.2, upper_bound=0.9),
        ]
    )
    h = build_hlm(spec_from_dict(d))
    assert list(h.lower) == [0.3, 0.6, 0.2]
    assert list(h.upper) == [1.0, 0.6, 0.9]
    assert list(h.estimates) == [0.3, 0.6, 0.2]


def test_params_from_mapping_and_errors(lab):
    # distinct values, so that a permuted mapping would show: c<k> -> k / 100, in the table's order
    p = {n: int(n[1:]) / 100 for n in lab.names}
    assert list(lab.params(p)) == [int(n[1:]) / 100 for n in TABLE]
    assert [lab.params(p)[lab.index[n]] for n in TABLE] == [k / 100 for k in range(12)]
    assert list(lab.params([0.5] * 12)) == [0.5] * 12  # a sequence is taken as is
    del p["c3"]
    with pytest.raises(KeyError, match="c3"):
        lab.params(p)
    with pytest.raises(ValueError):
        lab.params([0.5] * 11)


def test_build_hlm_validates():
    from vcrl.spec import CompositionError, Spec, Subsystem, Task

    bad = Spec(
        Task("s0", frozenset({"g"})),
        (
            Subsystem("a", frozenset({"s0"}), frozenset({"m", "n"}), 3),
            Subsystem("b", frozenset({"m"}), frozenset({"g"}), 3),
        ),
    )
    with pytest.raises(CompositionError):
        build_hlm(bad)
