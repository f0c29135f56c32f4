"""`vcrl plan` as a subprocess: human output, --json, --delta, --prism, exit codes and error lines."""

from __future__ import annotations

import json
import sys

import pytest
from conftest import (
    LABYRINTH_YAML,
    LEFT,
    RIGHT,
    brute_decomposition,
    labyrinth_dict,
    run_cli,
    spec_dict,
    storm_pmax,
    sub,
    write,
)

# Hand derivation of the labyrinth's first plan (all estimates 0, delta = 0.05): on a route of n subsystems
# the program is min sum p_c s.t. prod p_c >= 0.95, whose optimum (AM-GM) is p_c = 0.95 ** (1 / n) for
# all n, objective n * 0.95 ** (1 / n).  The only simple routes to the target are LEFT (n = 4, objective
# 3.94903...) and RIGHT (n = 5, 4.94871...; c2 leads into the c6/c7 cycle), so LEFT wins.  The tests
# below also check the objective against conftest's brute_decomposition (route enumeration + SLSQP).
LEFT_P = 0.95 ** (1 / 4)
RIGHT_P = 0.95 ** (1 / 5)


def brute_objective(spec_path, delta=None) -> float:
    """The decomposition's optimal objective by the independent oracle in conftest."""
    from vcrl.hlm import build_hlm
    from vcrl.spec import load_spec

    status, objective = brute_decomposition(build_hlm(load_spec(spec_path, delta=delta)))
    assert status == "optimal"
    return objective


def table_rows(stdout: str) -> dict[str, list[str]]:
    """The requirements table of `vcrl plan`'s human output: subsystem -> its other cells."""
    rows = {}
    for line in stdout.splitlines():
        cells = [c.strip() for c in line.split("\u2502")]  # the table's vertical bar
        if len(cells) > 2 and cells[1].startswith("c") and cells[1][1:].isdigit():
            rows[cells[1]] = cells[2:-1]
    return rows


def plan_json(*args):
    r = run_cli("plan", *args, "--json")
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)  # the whole of stdout is one JSON object


def assert_one_line_error(r):
    assert r.returncode == 2, (r.returncode, r.stdout, r.stderr)
    lines = r.stderr.splitlines()
    assert len(lines) == 1, r.stderr
    assert "Traceback" not in r.stderr
    assert lines[0].strip()
    assert r.stdout == ""
    return lines[0]


# ---------------------------------------------------------------- success paths


def test_json_labyrinth():
    out = plan_json(str(LABYRINTH_YAML))
    assert {"status", "objective", "requirements", "path", "predicted_success"} <= set(out)
    assert out["status"] == "optimal"
    assert out["path"] == list(LEFT)
    assert out["objective"] == pytest.approx(4 * LEFT_P, abs=1e-9)
    assert out["objective"] == pytest.approx(brute_objective(LABYRINTH_YAML), abs=1e-6)
    assert set(out["requirements"]) == {f"c{k}" for k in range(12)}
    for n, v in out["requirements"].items():
        assert v == pytest.approx(LEFT_P if n in LEFT else 0.0, abs=1e-9)
    assert out["predicted_success"] == 0.0


def test_builtin_name_works_from_any_directory(tmp_path):
    r = run_cli("plan", "labyrinth", "--json", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["path"] == list(LEFT)


def test_human_output():
    r = run_cli("plan", LABYRINTH_YAML)
    assert r.returncode == 0, r.stderr
    out = r.stdout
    assert "c0 -> c4 -> c5 -> c9" in out
    assert f"objective: {4 * LEFT_P:.6f}" in out  # 4 * 0.95 ** 0.25 = 3.949034
    assert f"route success under requirements: {LEFT_P**4:.6f}" in out  # 0.950000
    assert "predicted success (estimates): 0.000000" in out  # every estimate is 0
    # one table row per subsystem: estimate 0, requirement 0.95 ** (1/4) = 0.9873 on the route, else 0
    rows = table_rows(out)
    assert sorted(rows) == sorted(f"c{k}" for k in range(12))
    for name, cells in rows.items():
        want = f"{LEFT_P:.4f}" if name in LEFT else "0.0000"
        assert cells[:2] == ["0.0000", want], (name, cells)


def test_delta_overrides_file():
    out = plan_json(LABYRINTH_YAML, "--delta", "0.1")
    assert out["objective"] == pytest.approx(4 * 0.9**0.25, abs=1e-9)  # the same derivation with 0.9
    assert out["objective"] == pytest.approx(brute_objective(LABYRINTH_YAML, delta=0.1), abs=1e-6)
    assert out["delta"] == 0.1 and out["required_success"] == pytest.approx(0.9)
    for n in LEFT:
        assert out["requirements"][n] == pytest.approx(0.9**0.25, abs=1e-9)


def test_refined_spec_moves_right(tmp_path):
    d = labyrinth_dict()
    c4 = next(c for c in d["subsystems"] if c["name"] == "c4")
    c4.update(estimate=0.88, converged=True)
    path = write(tmp_path, d)
    out = plan_json(path)
    # c4 <= 0.88 caps LEFT at 0.88 < 0.95, so only RIGHT is feasible: 5 * 0.95 ** (1/5) as derived above
    assert out["path"] == list(RIGHT)
    assert out["objective"] == pytest.approx(5 * RIGHT_P, abs=1e-9)
    assert out["objective"] == pytest.approx(brute_objective(path), abs=1e-6)
    assert out["requirements"]["c4"] == pytest.approx(0.88)


def test_json_spec_file(tmp_path):
    d = labyrinth_dict()
    d["subsystems"][0]["estimate"] = 1e-05  # written by json as 1e-05
    p = write(tmp_path, d, name="spec.json", fmt="json")
    out = plan_json(p)
    assert out["status"] == "optimal" and out["path"] == list(LEFT)


def test_scip_solver_flag():
    out = plan_json(LABYRINTH_YAML, "--solver", "scip")
    assert out["status"] == "optimal"
    assert out["objective"] == pytest.approx(4 * LEFT_P, abs=1e-5)


def infeasible_spec(tmp_path):
    d = labyrinth_dict()
    for c in d["subsystems"]:
        if c["name"] in ("c4", "c8"):
            c.update(estimate=0.5, converged=True)
    return write(tmp_path, d, name="infeasible.yaml")


def test_infeasible_exits_zero_json(tmp_path):
    out = plan_json(infeasible_spec(tmp_path))
    assert out["status"] == "infeasible"
    assert out["predicted_success"] == 0.0
    msg = out["reason"]["message"]
    assert "c4" in msg and "c8" in msg
    # by hand: LEFT runs c4 and RIGHT runs c8, each capped at 0.5, every other upper bound is 1; so each
    # route allows at most 0.5 and the best is 0.5 < 0.95
    routes = {tuple(r["path"]): (r["max_success"], r["blocking"]) for r in out["reason"]["routes"]}
    assert routes == {LEFT: (pytest.approx(0.5), ["c4"]), RIGHT: (pytest.approx(0.5), ["c8"])}
    assert out["reason"]["best_success"] == pytest.approx(0.5)


def test_infeasible_exits_zero_human(tmp_path):
    r = run_cli("plan", infeasible_spec(tmp_path))
    assert r.returncode == 0, r.stderr
    assert "infeasible" in r.stdout
    assert "c4" in r.stdout and "c8" in r.stdout


# ---------------------------------------------------------------- --prism


def test_prism_matches_vcrl(tmp_path):
    prism = tmp_path / "hlm.prism"
    out = plan_json(LABYRINTH_YAML, "--prism", prism)
    assert prism.exists()
    v = storm_pmax(prism.read_text())
    assert v == pytest.approx(out["plan_success"], abs=1e-9)
    assert v == pytest.approx(0.95, abs=1e-9)


def test_prism_refined_matches_vcrl(tmp_path):
    d = labyrinth_dict()
    for c in d["subsystems"]:
        c["estimate"] = {"c0": 0.99, "c4": 0.88, "c5": 0.9, "c8": 0.7}.get(c["name"], 0.0)
        c["converged"] = c["name"] == "c4"
    prism, path = tmp_path / "hlm.prism", write(tmp_path, d)
    out = plan_json(path, "--prism", prism)
    assert out["status"] == "optimal"
    v = storm_pmax(prism.read_text())
    assert v == pytest.approx(out["plan_success"], abs=1e-9)
    assert v >= 0.95 - 1e-9
    assert out["objective"] == pytest.approx(brute_objective(path), abs=1e-6)


def test_prism_infeasible_uses_estimates(tmp_path):
    d = labyrinth_dict()
    for c in d["subsystems"]:
        c["estimate"] = 0.9
        c["converged"] = True
    prism = tmp_path / "hlm.prism"
    out = plan_json(write(tmp_path, d), "--prism", prism)
    assert out["status"] == "infeasible"
    v = storm_pmax(prism.read_text())
    assert v == pytest.approx(out["predicted_success"], abs=1e-9)
    assert v == pytest.approx(0.9**4, abs=1e-9)


def test_prism_overwrites_on_success(tmp_path):
    prism = tmp_path / "hlm.prism"
    prism.write_text("old contents")
    plan_json(LABYRINTH_YAML, "--prism", prism)
    text = prism.read_text()
    assert "old contents" not in text and "\nmdp\n" in text
    assert storm_pmax(text) == pytest.approx(0.95, abs=1e-9)  # the whole model, not a fragment


# ---------------------------------------------------------------- bad input: exit 2, one line


def _bad_inputs(tmp_path):
    """(description, argv) pairs for every kind of bad input."""
    good = labyrinth_dict()

    def spec_with(mutate, name):
        d = json.loads(json.dumps(good))
        mutate(d)
        return write(tmp_path, d, name=name)

    (tmp_path / "binary.yaml").write_bytes(b"\xff\xfe\x00\x81")
    (tmp_path / "broken.yaml").write_text("initial_state: [1, 2\ntarget: [")
    (tmp_path / "scalar.yaml").write_text("42\n")
    (tmp_path / "empty.yaml").write_text("")
    (tmp_path / "broken.json").write_text('{"initial_state": [1, 1, 0], ')
    cases = [
        ("missing file", [tmp_path / "nope.yaml"]),
        ("directory", [tmp_path]),
        ("binary", [tmp_path / "binary.yaml"]),
        ("not yaml", [tmp_path / "broken.yaml"]),
        ("not json", [tmp_path / "broken.json"]),
        ("scalar", [tmp_path / "scalar.yaml"]),
        ("empty", [tmp_path / "empty.yaml"]),
        ("missing target", [spec_with(lambda d: d.pop("target"), "m1.yaml")]),
        ("missing horizon", [spec_with(lambda d: d["subsystems"][3].pop("horizon"), "m2.yaml")]),
        ("entry not a list", [spec_with(lambda d: d["subsystems"][3].update(entry=7), "m3.yaml")]),
        ("composability", [spec_with(lambda d: d["subsystems"][0].update(exit=[[3, 5, 0], [9, 9, 9]]), "v1.yaml")]),
        ("target not an exit", [spec_with(lambda d: d.update(target=[[1, 18, 0]]), "v2.yaml")]),
        ("exit overlaps target", [spec_with(lambda d: d["subsystems"][2].update(exit=[[1, 18, 0]]), "v3.yaml")]),
        ("initial nowhere", [spec_with(lambda d: d.update(initial_state=[0, 0, 0]), "v4.yaml")]),
        ("delta in file", [spec_with(lambda d: d.update(delta=1.5), "v5.yaml")]),
        ("empty entry", [spec_with(lambda d: d["subsystems"][5].update(entry=[]), "v6.yaml")]),
        ("zero horizon", [spec_with(lambda d: d["subsystems"][5].update(horizon=0), "v7.yaml")]),
        ("float horizon", [spec_with(lambda d: d["subsystems"][5].update(horizon=2.5), "v8.yaml")]),
        ("duplicate name", [spec_with(lambda d: d["subsystems"][5].update(name="c4"), "v9.yaml")]),
        ("estimate > 1", [spec_with(lambda d: d["subsystems"][5].update(estimate=1.2), "v10.yaml")]),
        ("estimate string", [spec_with(lambda d: d["subsystems"][5].update(estimate="high"), "v11.yaml")]),
        ("unknown field", [spec_with(lambda d: d["subsystems"][5].update(colour="red"), "v12.yaml")]),
        ("--delta > 1", [LABYRINTH_YAML, "--delta", "1.5"]),
        ("--delta < 0", [LABYRINTH_YAML, "--delta", "-0.1"]),
        ("--delta nan", [LABYRINTH_YAML, "--delta", "nan"]),
        ("--delta text", [LABYRINTH_YAML, "--delta", "abc"]),
        ("bad solver", [LABYRINTH_YAML, "--solver", "cplex"]),
        ("unknown option", [LABYRINTH_YAML, "--frobnicate"]),
        ("no spec", []),
        ("prism dir missing", [LABYRINTH_YAML, "--prism", tmp_path / "no" / "such" / "dir.prism"]),
        ("prism is a directory", [LABYRINTH_YAML, "--prism", tmp_path]),
    ]
    return cases


def test_every_bad_input_exits_2_with_one_line(tmp_path, capsys):
    """In-process (fast): main() must return 2 and print one line; an escaping exception fails the test."""
    from vcrl.cli import main

    failures = []
    for what, argv in _bad_inputs(tmp_path):
        capsys.readouterr()
        try:
            rc = main(["plan", *map(str, argv)])
        except SystemExit as exc:  # argparse must not exit on its own
            rc = f"SystemExit({exc.code})"
        except Exception as exc:  # a traceback in the real command
            failures.append(f"{what}: raised {type(exc).__name__}: {exc}")
            continue
        out, err = capsys.readouterr()
        lines = err.splitlines()
        if rc != 2 or len(lines) != 1 or out or "error" not in err.lower():
            failures.append(f"{what}: rc={rc} stdout={out!r} stderr={err!r}")
    assert not failures, "\n".join(failures)
    # control: the same harness passes good input (rc 0, nothing on stderr), so it tells the two apart
    capsys.readouterr()
    assert main(["plan", str(LABYRINTH_YAML)]) == 0
    assert capsys.readouterr().err == ""


@pytest.mark.parametrize(
    "which", ["missing file", "not yaml", "composability", "--delta text", "no spec", "prism is a directory"]
)
def test_bad_input_as_a_process(tmp_path, which):
    argv = dict(_bad_inputs(tmp_path))[which]
    assert_one_line_error(run_cli("plan", *argv))


def test_bad_input_json_mode_also_exits_2(tmp_path):
    (tmp_path / "broken.yaml").write_text("initial_state: [1, 2\n")
    assert_one_line_error(run_cli("plan", tmp_path / "broken.yaml", "--json"))


def test_error_names_the_offending_subsystems(tmp_path):
    d = labyrinth_dict()
    d["subsystems"][0]["exit"] = [[3, 5, 0], [9, 9, 9]]  # c0's exit meets c4's entry partially
    line = assert_one_line_error(run_cli("plan", write(tmp_path, d)))
    assert "c0" in line and "c4" in line
    d = labyrinth_dict()
    d["subsystems"][7]["estimate"] = -0.5
    line = assert_one_line_error(run_cli("plan", write(tmp_path, d)))
    assert "c7" in line


def test_no_command():
    assert_one_line_error(run_cli())


def test_gurobi_missing_is_a_clean_error(tmp_path):
    """gurobipy made unimportable whether or not it is installed: a stub on PYTHONPATH that raises ImportError."""
    (tmp_path / "gurobipy.py").write_text("raise ImportError('gurobipy hidden by the test')\n")
    line = assert_one_line_error(
        run_cli("plan", LABYRINTH_YAML, "--solver", "gurobi", env={"PYTHONPATH": str(tmp_path)})
    )
    assert "gurobipy" in line


def test_gurobi_missing_in_process(monkeypatch, capsys):
    from vcrl.cli import main

    monkeypatch.setitem(sys.modules, "gurobipy", None)  # `import gurobipy` now raises ImportError
    assert main(["plan", str(LABYRINTH_YAML), "--solver", "gurobi"]) == 2
    out, err = capsys.readouterr()
    assert out == "" and len(err.splitlines()) == 1 and "gurobipy" in err


def test_gurobi_installed_plans_the_left_route():
    pytest.importorskip("gurobipy")
    out = plan_json(LABYRINTH_YAML, "--solver", "gurobi")
    assert out["path"] == list(LEFT)
    assert out["objective"] == pytest.approx(4 * LEFT_P, abs=1e-5)


def test_failed_run_keeps_existing_prism_file(tmp_path):
    prism = tmp_path / "keep.prism"
    prism.write_text("precious\n")
    (tmp_path / "broken.yaml").write_text("initial_state: [1, 2\n")
    d = labyrinth_dict()
    d["delta"] = 2.0
    bad_delta = write(tmp_path, d, name="bad.yaml")
    for argv in (
        [tmp_path / "broken.yaml", "--prism", prism],
        [bad_delta, "--prism", prism],
        [LABYRINTH_YAML, "--prism", prism, "--delta", "7"],
        [tmp_path / "missing.yaml", "--prism", prism],
    ):
        assert_one_line_error(run_cli("plan", *argv))
        assert prism.read_text() == "precious\n"
    # and no temporary files are left beside it
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(["keep.prism", "broken.yaml", "bad.yaml"])


def test_json_stdout_is_only_json_even_for_infeasible(tmp_path):
    r = run_cli("plan", infeasible_spec(tmp_path), "--json")
    assert r.returncode == 0
    obj = json.loads(r.stdout)
    assert obj["status"] == "infeasible"
    assert r.stdout.strip().startswith("{") and r.stdout.strip().endswith("}")


def test_small_spec_via_cli(tmp_path):
    d = spec_dict([sub("a", ["s0"], ["m"], estimate=0.5), sub("b", ["m"], ["g"], estimate=0.5)], delta=0.19)
    path = write(tmp_path, d)
    out = plan_json(path)
    # min (p_a - 0.5) + (p_b - 0.5) s.t. p_a p_b >= 0.81: by symmetry and AM-GM p_a = p_b = sqrt(0.81) = 0.9,
    # objective 2 * (0.9 - 0.5) = 0.8; predicted success 0.5 * 0.5 = 0.25
    assert out["objective"] == pytest.approx(0.8, abs=1e-9)
    assert out["objective"] == pytest.approx(brute_objective(path), abs=1e-6)
    assert out["requirements"] == pytest.approx({"a": 0.9, "b": 0.9}, abs=1e-9)
    assert out["path"] == ["a", "b"]
    assert out["predicted_success"] == pytest.approx(0.25)
