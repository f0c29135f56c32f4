"""Task specifications: loading (YAML and JSON), states as tuples, and every validation error."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import yaml
from conftest import LABYRINTH_YAML, labyrinth_dict, spec_dict, sub, write

from vcrl.spec import (
    CompositionError,
    DeltaError,
    InitialStateError,
    Spec,
    SpecError,
    SpecFormatError,
    Subsystem,
    SubsystemError,
    TargetError,
    Task,
    load_spec,
    spec_from_dict,
    validate,
)


def chain(**over) -> dict:
    """s0 -a-> m -b-> g: a small valid spec; keyword arguments override subsystem b's fields."""
    return spec_dict([sub("a", ["s0"], ["m"]), sub("b", ["m"], ["g"], **over)])


# ---------------------------------------------------------------- loading


def test_valid_chain_loads_with_defaults():
    spec = spec_from_dict(chain())
    assert spec.names == ("a", "b")
    a = spec.subsystem("a")
    assert a.entry == frozenset({"s0"}) and a.exit == frozenset({"m"})
    assert a.horizon == 10
    assert a.estimate == 0.0 and a.converged is False
    assert spec.task.initial_state == "s0"
    assert spec.task.target == frozenset({"g"})
    assert spec.task.delta == 0.05


def test_default_delta_when_absent():
    d = chain()
    del d["delta"]
    assert spec_from_dict(d).task.delta == 0.05


def test_delta_argument_overrides_file():
    assert spec_from_dict(chain(), delta=0.2).task.delta == 0.2
    assert spec_from_dict(chain(), delta=0.0).task.delta == 0.0


def test_lists_become_tuples_recursively():
    d = spec_dict(
        [sub("a", [[1, 2, 0]], [[[1, 2], [3]]]), sub("b", [[[1, 2], [3]]], [[9, 9]])],
        initial=[1, 2, 0],
        target=[[9, 9]],
    )
    spec = spec_from_dict(d)
    # a list never equals a tuple in Python ([1, 2, 0] != (1, 2, 0)), so these equalities pin the types
    # at every depth, (1, 2) and (3,) inside the nested state included
    assert spec.task.initial_state == (1, 2, 0)
    assert spec.task.target == frozenset({(9, 9)})
    assert spec.subsystem("a").entry == frozenset({(1, 2, 0)})
    assert spec.subsystem("a").exit == frozenset({((1, 2), (3,))})
    assert spec.subsystem("b").entry == frozenset({((1, 2), (3,))})
    assert spec.subsystem("b").exit == frozenset({(9, 9)})
    # and hashable: states are looked up in sets and dicts
    assert {spec.task.initial_state: 1}[(1, 2, 0)] == 1


def test_labyrinth_yaml_loads(labyrinth):
    assert labyrinth.names == tuple(f"c{k}" for k in range(12))
    assert labyrinth.task.initial_state == (1, 1, 0)
    assert labyrinth.task.target == frozenset({(1, 18, d) for d in range(4)})
    assert labyrinth.task.delta == 0.05
    assert all(c.horizon == 100 and c.estimate == 0.0 and not c.converged for c in labyrinth.subsystems)


def test_builtin_name_loads_the_same_spec(labyrinth):
    assert load_spec("labyrinth") == labyrinth


@pytest.mark.parametrize("indent", [None, 2, "\t"])
def test_json_spec_loads_like_yaml(tmp_path, labyrinth, indent):
    p = tmp_path / "spec.json"
    p.write_text(json.dumps(labyrinth_dict(), indent=indent))
    spec = load_spec(p)
    assert spec == labyrinth
    assert spec.task.initial_state == (1, 1, 0)


def test_json_numbers_with_exponents_load(tmp_path):
    """JSON written by Python writes 1e-05; PyYAML alone would read that as a string."""
    d = labyrinth_dict()
    d["delta"] = 0.00005
    d["subsystems"][0]["estimate"] = 0.00001
    d["subsystems"][1]["estimate"] = 1e-300
    p = tmp_path / "spec.json"
    p.write_text(json.dumps(d))
    assert "e-05" in p.read_text()
    spec = load_spec(p)
    assert spec.task.delta == 5e-05
    assert spec.subsystem("c0").estimate == 1e-05
    assert spec.subsystem("c1").estimate == 1e-300


def test_yaml_exponent_floats_without_a_dot_are_numbers(tmp_path):
    """YAML 1.2 numbers: `delta: 1e-3` is 0.001, in specs, run configs and layouts alike (PyYAML alone: a string)."""
    from vcrl import experiment
    from vcrl.envs.layout import load_layout

    assert yaml.safe_load("x: 1e-3")["x"] == "1e-3"  # the YAML 1.1 behaviour this guards against
    text = yaml.safe_dump(labyrinth_dict(), sort_keys=False).replace("delta: 0.05", "delta: 5e-2")
    assert "delta: 5e-2" in text
    p = tmp_path / "spec.yaml"
    p.write_text(text)
    assert load_spec(p).task.delta == 0.05
    cfg = tmp_path / "run.yaml"
    cfg.write_text("ppo: {learning_rate: 3E-4}\nloop: {delta: 1e-2, confidence: 9.9e-1}\n")
    example = Path(__file__).resolve().parent.parent / "examples" / "two-rooms.yaml"
    resolved = experiment.resolve(str(example), experiment.load_config(cfg), 0, None)
    assert resolved["ppo"]["learning_rate"] == 3e-4 and resolved["loop"]["delta"] == 0.01
    assert resolved["loop"]["confidence"] == 0.99
    lay = tmp_path / "lay.yaml"
    lay.write_text(example.read_text().replace("probability: 0.1", "probability: 1e-1"))
    assert load_layout(lay).slip == 0.1
    from vcrl import yamlio

    assert yamlio.load("names: [c1e2, 1e5x, e5]")["names"] == ["c1e2", "1e5x", "e5"]  # names are untouched
    assert yamlio.load("x: 1e5")["x"] == 1e5 and isinstance(yamlio.load("n: 10")["n"], int)


def test_load_spec_delta_override(tmp_path):
    p = write(tmp_path, chain())
    assert load_spec(p, delta=0.3).task.delta == 0.3


def test_to_dict_round_trip(labyrinth):
    d = labyrinth.to_dict()
    assert json.loads(json.dumps(d)) == d  # plain data: survives JSON unchanged (tuples would become lists)
    assert spec_from_dict(d) == labyrinth
    # negative control: the equality sees a one-field change
    d["subsystems"][4]["horizon"] = 99
    assert spec_from_dict(d) != labyrinth


def test_estimates_and_converged_read(tmp_path):
    spec = spec_from_dict(chain(estimate=0.7, converged=True))
    b = spec.subsystem("b")
    assert b.estimate == 0.7 and b.converged is True
    assert b.lower == 0.7 and b.upper == 0.7
    a = spec.subsystem("a")
    assert a.lower == 0.0 and a.upper == 1.0


def test_extra_top_level_keys_are_metadata():
    d = chain()
    d["name"] = "demo"
    spec = spec_from_dict(d)
    assert spec.metadata == {"name": "demo"}


# ---------------------------------------------------------------- composability


def test_composability_subset_and_disjoint_are_accepted():
    # F_a = {m1} is a strict subset of I_b = {m1, m2}; F_a is disjoint from I_a.
    d = spec_dict([sub("a", ["s0"], ["m1"]), sub("b", ["m1", "m2"], ["g"])])
    assert spec_from_dict(d).names == ("a", "b")


def test_composability_violation_names_the_pair():
    # F_a = {m1, m2} meets I_b = {m1} without lying inside it.
    d = spec_dict([sub("a", ["s0"], ["m1", "m2"]), sub("b", ["m1"], ["g"])])
    with pytest.raises(CompositionError) as e:
        spec_from_dict(d)
    msg = str(e.value)
    assert "'a'" in msg and "'b'" in msg


def test_composability_violation_between_later_pair():
    d = spec_dict(
        [
            sub("first", ["s0"], ["x"]),
            sub("second", ["x"], ["y1", "y2"]),
            sub("third", ["y2", "z"], ["g"]),
            sub("fourth", ["y1", "y2"], ["g"]),
        ]
    )
    with pytest.raises(CompositionError) as e:
        spec_from_dict(d)
    msg = str(e.value)
    assert "'second'" in msg and "'third'" in msg
    assert "'first'" not in msg and "'fourth'" not in msg


def test_composability_with_itself():
    # F_a = {s0, m} meets I_a = {s0} partially.
    d = spec_dict([sub("loop", ["s0"], ["s0", "m"]), sub("b", ["m"], ["g"])])
    with pytest.raises(CompositionError, match="'loop'"):
        spec_from_dict(d)


# ---------------------------------------------------------------- target


def test_target_not_an_exit_set():
    d = spec_dict([sub("a", ["s0"], ["m"]), sub("b", ["m"], ["g"])], target=["g", "h"])
    with pytest.raises(TargetError, match="target"):
        spec_from_dict(d)


def test_exit_overlapping_target_names_the_subsystem():
    d = spec_dict(
        [sub("a", ["s0"], ["m"]), sub("b", ["m"], ["g1", "g2"]), sub("leaky", ["m"], ["g1", "z"])],
        target=["g1", "g2"],
    )
    with pytest.raises(TargetError) as e:
        spec_from_dict(d)
    assert "'leaky'" in str(e.value)
    assert "'a'" not in str(e.value) and "'b'" not in str(e.value)


def test_exit_strictly_inside_target_is_rejected():
    d = spec_dict([sub("a", ["s0"], ["g1", "g2"]), sub("half", ["s0"], ["g1"])], target=["g1", "g2"])
    with pytest.raises(TargetError, match="'half'"):
        spec_from_dict(d)


def test_empty_target():
    d = spec_dict([sub("a", ["s0"], ["g"])], target=[])
    with pytest.raises(TargetError):
        spec_from_dict(d)


# ---------------------------------------------------------------- initial state


def test_initial_state_in_no_entry_set():
    d = spec_dict([sub("a", ["s0"], ["g"])], initial="nowhere")
    with pytest.raises(InitialStateError) as e:
        spec_from_dict(d)
    assert "nowhere" in str(e.value)


def test_initial_state_only_in_an_exit_set_is_rejected():
    d = spec_dict([sub("a", ["s0"], ["m"]), sub("b", ["s0"], ["g"])], initial="m")
    with pytest.raises(InitialStateError, match="'m'"):
        spec_from_dict(d)


# ---------------------------------------------------------------- delta


@pytest.mark.parametrize("delta", [-0.01, 1.0000001, 2, math.nan, math.inf, -math.inf, "0.05", True, None, [0.1]])
def test_bad_delta(delta):
    d = chain()
    d["delta"] = delta
    with pytest.raises(DeltaError):
        spec_from_dict(d)


@pytest.mark.parametrize("delta", [-0.5, 1.5, math.nan])
def test_bad_delta_override(delta):
    with pytest.raises(DeltaError):
        spec_from_dict(chain(), delta=delta)


@pytest.mark.parametrize("delta", [0, 0.0, 1, 1.0, 0.5])
def test_delta_edges_accepted(delta):
    d = chain()
    d["delta"] = delta
    assert spec_from_dict(d).task.delta == delta


# ---------------------------------------------------------------- per-subsystem checks


def test_empty_entry_set_names_subsystem():
    d = spec_dict([sub("a", ["s0"], ["m"]), sub("hollow", [], ["g"]), sub("b", ["s0"], ["g"])])
    with pytest.raises(SubsystemError) as e:
        spec_from_dict(d)
    assert "'hollow'" in str(e.value) and "entry" in str(e.value)


def test_empty_exit_set_names_subsystem():
    d = spec_dict([sub("a", ["s0"], ["g"]), sub("hollow", ["s0"], [])])
    with pytest.raises(SubsystemError) as e:
        spec_from_dict(d)
    assert "'hollow'" in str(e.value) and "exit" in str(e.value)


def test_no_subsystems():
    with pytest.raises(SubsystemError):
        spec_from_dict(spec_dict([]))


@pytest.mark.parametrize("horizon", [0, -1, -100, 1.5, 100.0, "100", True, False, None, [10]])
def test_bad_horizon_names_subsystem(horizon):
    with pytest.raises(SubsystemError) as e:
        spec_from_dict(chain(horizon=horizon))
    assert "'b'" in str(e.value)
    assert "horizon" in str(e.value)


@pytest.mark.parametrize("horizon", [1, 7, 10**9])
def test_good_horizons(horizon):
    assert spec_from_dict(chain(horizon=horizon)).subsystem("b").horizon == horizon


def test_duplicate_names():
    d = spec_dict([sub("twin", ["s0"], ["m"]), sub("twin", ["m"], ["g"])])
    with pytest.raises(SubsystemError) as e:
        spec_from_dict(d)
    assert "'twin'" in str(e.value)


@pytest.mark.parametrize("estimate", [-0.001, 1.001, 5, math.nan, math.inf, "0.5", True, None])
def test_bad_estimate_names_subsystem(estimate):
    with pytest.raises(SubsystemError) as e:
        spec_from_dict(chain(estimate=estimate))
    assert "'b'" in str(e.value)
    assert "estimate" in str(e.value)


@pytest.mark.parametrize("estimate", [0, 0.0, 1, 1.0, 0.3])
def test_estimate_edges_accepted(estimate):
    assert spec_from_dict(chain(estimate=estimate)).subsystem("b").estimate == estimate


def test_upper_bound_below_estimate():
    with pytest.raises(SubsystemError, match="'b'"):
        spec_from_dict(chain(estimate=0.6, upper_bound=0.5))


def test_upper_bound_outside_unit_interval():
    with pytest.raises(SubsystemError, match="'b'"):
        spec_from_dict(chain(upper_bound=1.5))


def test_upper_bound_caps_upper():
    b = spec_from_dict(chain(estimate=0.2, upper_bound=0.7)).subsystem("b")
    assert b.upper == 0.7 and b.lower == 0.2
    b = spec_from_dict(chain(estimate=0.2, upper_bound=0.7, converged=True)).subsystem("b")
    assert b.upper == 0.2


# ---------------------------------------------------------------- validate() on Spec objects


def _spec(subs, initial="s0", target=("g",), delta=0.05):
    return Spec(Task(initial, frozenset(target), delta), tuple(subs))


def S(name, entry, exit, horizon=5, estimate=0.0, converged=False):
    return Subsystem(name, frozenset(entry), frozenset(exit), horizon, estimate, converged)


def test_validate_returns_the_spec():
    spec = _spec([S("a", ["s0"], ["g"])])
    assert validate(spec) is spec


@pytest.mark.parametrize(
    "subs, initial, target, delta, exc, names",
    [
        ([S("a", ["s0"], ["m", "n"]), S("b", ["m"], ["g"])], "s0", ["g"], 0.05, CompositionError, ["a", "b"]),
        ([S("a", ["s0"], ["g"]), S("b", ["s0"], ["g", "h"])], "s0", ["g"], 0.05, TargetError, ["b"]),
        ([S("a", ["s0"], ["m"])], "s0", ["g"], 0.05, TargetError, []),
        ([S("a", ["s0"], ["g"])], "x", ["g"], 0.05, InitialStateError, []),
        ([S("a", ["s0"], ["g"])], "s0", ["g"], 1.5, DeltaError, []),
        ([S("a", [], ["g"])], "s0", ["g"], 0.05, SubsystemError, ["a"]),
        ([S("a", ["s0"], [])], "s0", ["g"], 0.05, SubsystemError, ["a"]),
        ([S("a", ["s0"], ["g"], horizon=0)], "s0", ["g"], 0.05, SubsystemError, ["a"]),
        ([S("a", ["s0"], ["g"], horizon=2.0)], "s0", ["g"], 0.05, SubsystemError, ["a"]),
        ([S("a", ["s0"], ["g"], estimate=1.2)], "s0", ["g"], 0.05, SubsystemError, ["a"]),
        ([S("a", ["s0"], ["g"]), S("a", ["s0"], ["g"])], "s0", ["g"], 0.05, SubsystemError, ["a"]),
        ([S("", ["s0"], ["g"])], "s0", ["g"], 0.05, SubsystemError, []),
    ],
)
def test_validate_errors(subs, initial, target, delta, exc, names):
    with pytest.raises(exc) as e:
        validate(_spec(subs, initial, target, delta))
    for n in names:
        assert f"'{n}'" in str(e.value)


def test_every_error_is_a_value_error_and_spec_error():
    for exc in (SpecFormatError, SubsystemError, CompositionError, TargetError, InitialStateError, DeltaError):
        assert issubclass(exc, SpecError) and issubclass(exc, ValueError)


# ---------------------------------------------------------------- malformed files


def test_missing_file(tmp_path):
    with pytest.raises(SpecFormatError, match="not found"):
        load_spec(tmp_path / "nope.yaml")


def test_directory_is_unreadable(tmp_path):
    with pytest.raises(SpecFormatError):
        load_spec(tmp_path)


def test_binary_file(tmp_path):
    p = tmp_path / "spec.yaml"
    p.write_bytes(b"\xff\xfe\x00\x81binary\x00")
    with pytest.raises(SpecFormatError):
        load_spec(p)


@pytest.mark.parametrize(
    "text",
    [
        "initial_state: [1, 2\ntarget: [",  # unterminated flow sequence
        "a: b: c",
        '{"initial_state": 1,',  # truncated JSON
        "- [unbalanced\n",
        "\t- x: : :\n",
    ],
)
def test_not_yaml(tmp_path, text):
    with pytest.raises(SpecFormatError):
        load_spec(write(tmp_path, text, fmt="raw"))


@pytest.mark.parametrize("text", ["", "just a string", "42", "- 1\n- 2\n", "null"])
def test_yaml_that_is_not_a_mapping(tmp_path, text):
    with pytest.raises(SpecFormatError):
        load_spec(write(tmp_path, text, fmt="raw"))


@pytest.mark.parametrize("key", ["initial_state", "target", "subsystems"])
def test_missing_top_level_field(tmp_path, key):
    d = chain()
    del d[key]
    with pytest.raises(SpecFormatError, match=key):
        load_spec(write(tmp_path, d))


@pytest.mark.parametrize("key", ["entry", "exit", "horizon"])
def test_missing_subsystem_field_names_subsystem(tmp_path, key):
    d = chain()
    del d["subsystems"][1][key]
    with pytest.raises(SpecFormatError) as e:
        load_spec(write(tmp_path, d))
    assert "'b'" in str(e.value) and key in str(e.value)


def test_missing_subsystem_name(tmp_path):
    d = chain()
    del d["subsystems"][1]["name"]
    with pytest.raises(SpecFormatError, match="name"):
        load_spec(write(tmp_path, d))


def test_unknown_subsystem_field_names_subsystem(tmp_path):
    with pytest.raises(SpecFormatError) as e:
        load_spec(write(tmp_path, chain(estimat=0.3)))
    assert "'b'" in str(e.value) and "estimat" in str(e.value)


@pytest.mark.parametrize(
    "mutate, names",
    [
        (lambda d: d.__setitem__("subsystems", {"a": 1}), []),
        (lambda d: d.__setitem__("subsystems", "c0"), []),
        (lambda d: d["subsystems"].__setitem__(1, ["m", "g"]), []),
        (lambda d: d["subsystems"][1].__setitem__("entry", "m"), ["b"]),
        (lambda d: d["subsystems"][1].__setitem__("entry", 5), ["b"]),
        (lambda d: d["subsystems"][1].__setitem__("exit", {"g": 1}), ["b"]),
        (lambda d: d["subsystems"][1].__setitem__("entry", [{"x": 1}]), []),
        (lambda d: d["subsystems"][1].__setitem__("converged", "maybe"), ["b"]),
        (lambda d: d["subsystems"][1].__setitem__("converged", 1), ["b"]),
        (lambda d: d["subsystems"][1].__setitem__("name", None), []),
        (lambda d: d["subsystems"][1].__setitem__("name", ["b"]), []),
        (lambda d: d.__setitem__("target", "g"), []),
        (lambda d: d.__setitem__("initial_state", {"x": 1}), []),
    ],
)
def test_wrong_types_are_format_errors(tmp_path, mutate, names):
    d = chain()
    mutate(d)
    with pytest.raises(SpecFormatError) as e:
        load_spec(write(tmp_path, d))
    for n in names:
        assert f"'{n}'" in str(e.value)


def test_errors_are_single_line(tmp_path):
    """The CLI prints the message as one line, so no message may contain a newline."""
    cases = [
        spec_dict([sub("a", ["s0"], ["m", "n"]), sub("b", ["m"], ["g"])]),
        spec_dict([sub("a", ["s0"], ["g"])], initial=[1, [2, 3]]),
        chain(estimate=7),
        chain(horizon=-3),
    ]
    for d in cases:
        with pytest.raises(SpecError) as e:
            spec_from_dict(d)
        assert "\n" not in str(e.value)


def test_yaml_and_file_agree(tmp_path):
    """A spec written out with PyYAML and read back equals the bundled one."""
    p = write(tmp_path, labyrinth_dict())
    assert p.read_text() != LABYRINTH_YAML.read_text()  # really another text (PyYAML's own layout)
    assert load_spec(p) == load_spec(LABYRINTH_YAML)
    # negative control: a different delta in an otherwise identical file is a different spec
    d = labyrinth_dict()
    d["delta"] = 0.1
    assert load_spec(write(tmp_path, d, name="other.yaml")) != load_spec(LABYRINTH_YAML)
