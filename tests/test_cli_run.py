"""`vcrl run`, `vcrl verify` and `vcrl baseline` at the command line: bad input, --json, human output.

Bad input (configuration values, layouts, run directories) must exit with
status 2 and exactly one line on stderr, no traceback, nothing on stdout, and
lose nothing already on disk.  Most cases go through `vcrl.cli.main` in this
process (an escaping exception fails the test); a few run as real processes.
"""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
from test_icrl_common import (
    DATA,
    REPO,
    ROUTES,
    TWO_ROOMS,
    check_run,
    cli_env,
    main_inprocess,
    read_summary,
    run_vcrl,
    write_yaml,
)


def snapshot(root) -> dict:
    """Every file under `root` with its bytes (what must not be lost)."""
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def assert_one_line_error(rc: int, out: str, err: str, *needles: str) -> str:
    assert rc == 2, (rc, out, err)
    assert out == ""
    lines = err.splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("vcrl: error: ") and "Traceback" not in err
    for n in needles:
        assert n in lines[0], (n, lines[0])
    return lines[0]


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    """A finished run of the small layout with the optimal trainer (human output, report written)."""
    out = tmp_path_factory.mktemp("finished") / "run"
    rc, stdout, stderr = main_inprocess("run", TWO_ROOMS, "--trainer", "optimal", "--out", out)
    assert rc == 0, stderr
    return out, stdout, stderr


# ---------------------------------------------------------------- bad configuration values

BAD_CONFIGS = [
    ({"bogus": {"x": 1}}, "unknown config sections: bogus"),
    ({"loop": {"n_trian": 5000}}, "n_trian"),
    ({"ppo": {"lr": 0.1}}, "lr"),
    ({"env": {"colour": "red"}}, "colour"),
    ({"loop": {"n_train": -5}}, "n_train must be a positive integer"),
    ({"loop": {"n_max": 0}}, "n_max must be a positive integer"),
    ({"loop": {"n_train": "many"}}, "n_train"),
    ({"loop": {"n_train": 5000.0}}, "n_train"),
    ({"loop": {"rollouts": True}}, "rollouts"),
    ({"loop": {"budget": -1}}, "budget"),
    ({"loop": {"delta": 2.0}}, "delta"),
    ({"loop": {"confidence": 1.5}}, "confidence"),
    ({"loop": {"estimator": "bayes"}}, "estimator"),
    ({"loop": {"solver": "cplex"}}, "solver"),
    ({"loop": {"seed": -3}}, "seed"),
    ({"loop": {"seed": "zero"}}, "seed"),
    ({"loop": {"capability_bounds": 3}}, "capability_bounds"),
    ({"loop": [1, 2]}, "'loop' must be a mapping"),
    ({"ppo": "fast"}, "'ppo' must be a mapping"),
    ({"ppo": {"learning_rate": -1.0}}, "learning_rate"),
    ({"ppo": {"n_envs": 0}}, "n_envs"),
    ({"ppo": {"hidden": "big"}}, "ppo"),
    ({"ppo": {"minibatch_size": 100}}, "minibatch_size"),
    ({"trainer": "sac"}, "sac"),
    ({"env": {"observation": "telepathy"}}, "telepathy"),
    ([1, 2, 3], "must be a mapping"),
    ({"ppo": {"n_envs": 2.0}}, "n_envs"),
    ({"ppo": {"n_epochs": True}}, "n_epochs"),
]


@pytest.mark.parametrize(
    ("config", "needle"), BAD_CONFIGS, ids=lambda x: str(x)[:40] if not isinstance(x, str) else None
)
def test_bad_config_values(tmp_path, config, needle):
    cfg = write_yaml(tmp_path / "config.yaml", config)
    out = tmp_path / "run"
    # the oracle trainer, so that a value that wrongly passes costs a second, not a PPO run
    # (except where the trainer is what is tested: the trainer key, and PPO's own failure)
    ppo_only = isinstance(config, dict) and "trainer" in config
    trainer = [] if ppo_only else ["--trainer", "optimal"]
    rc, stdout, stderr = main_inprocess(
        "run", TWO_ROOMS, *trainer, "--config", cfg, "--out", out, "--json", "--no-report"
    )
    assert_one_line_error(rc, stdout, stderr, needle)
    assert not out.exists()  # nothing is written before the configuration is valid


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ("loop: {n_train: [", "not valid YAML at line 1, column 18"),
        ("\x00\x01binary", "unacceptable character #x0000"),
        (None, "config file not found"),
    ],
)
def test_unreadable_config_files(tmp_path, text, needle):
    cfg = tmp_path / "config.yaml"
    if text is not None:
        cfg.write_text(text)
    rc, stdout, stderr = main_inprocess("run", TWO_ROOMS, "--config", cfg, "--out", tmp_path / "run")
    assert_one_line_error(rc, stdout, stderr, needle)
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--seed", "-1"], "--seed: must be at least 0, got -1"),
        (["--seed", "abc"], "--seed: expected an integer, got 'abc'"),
        (["--delta", "1.5"], "delta"),
        (["--delta", "nan"], "delta"),
        (["--trainer", "sac"], "invalid choice"),
    ],
)
def test_bad_options(tmp_path, args, needle):
    rc, stdout, stderr = main_inprocess(
        "run", TWO_ROOMS, "--trainer", "optimal", *args, "--out", tmp_path / "run", "--no-report"
    )
    assert_one_line_error(rc, stdout, stderr, needle)
    assert not (tmp_path / "run").exists()


def test_empty_config_file_is_the_defaults(tmp_path):
    cfg = tmp_path / "empty.yaml"
    cfg.write_text("")
    out = tmp_path / "run"
    rc, stdout, stderr = main_inprocess(
        "run", TWO_ROOMS, "--trainer", "optimal", "--config", cfg, "--out", out, "--json", "--no-report"
    )
    assert rc == 0, stderr
    assert json.loads(stdout)["status"] == "satisfied"


# ---------------------------------------------------------------- unreadable and malformed layouts

GOOD = TWO_ROOMS.read_text()
BAD_LAYOUTS = [
    ("not: [valid", "not valid YAML"),
    ("", "must be a mapping"),
    ("- a\n- b\n", "must be a mapping"),
    (GOOD.replace("#S..#...#", "#S..#..#"), "ragged"),
    (GOOD.replace("#S..#...#", "#S..#.X.#"), "unknown map character"),
    (GOOD.replace("slip: 0.1", "slip: 0.1\ncolour: red"), "unknown layout fields: colour"),
    (GOOD.replace("exit: [[2, 4, 1]]", "exit: [[0, 0, 1]]"), "is on a wall"),
    (GOOD.replace("slip: 0.1", "slip: 1.5"), "slip probability"),
    (GOOD.replace("horizon: 30", "horizon: -1"), "horizon"),
]


@pytest.mark.parametrize(("text", "needle"), BAD_LAYOUTS, ids=[n for _, n in BAD_LAYOUTS])
def test_malformed_layouts(tmp_path, text, needle):
    lay = tmp_path / "layout.yaml"
    lay.write_text(text)
    rc, stdout, stderr = main_inprocess("run", lay, "--trainer", "optimal", "--out", tmp_path / "run")
    assert_one_line_error(rc, stdout, stderr, needle)
    assert not (tmp_path / "run").exists()


def test_unreadable_layouts(tmp_path):
    rc, out, err = main_inprocess("run", tmp_path / "missing.yaml", "--out", tmp_path / "run")
    assert_one_line_error(rc, out, err, "layout not found")
    rc, out, err = main_inprocess("run", tmp_path, "--out", tmp_path / "run")  # a directory
    assert_one_line_error(rc, out, err, "cannot read layout file")
    binary = tmp_path / "binary.yaml"
    binary.write_bytes(b"\xff\xfe\x00garbage")
    rc, out, err = main_inprocess("run", binary, "--out", tmp_path / "run")
    assert_one_line_error(rc, out, err, "cannot read layout file")
    assert not (tmp_path / "run").exists()


# ---------------------------------------------------------------- run directories


def test_existing_run_directory_as_out_loses_nothing(finished):
    run, _, _ = finished
    before = snapshot(run)
    rc, out, err = main_inprocess("run", TWO_ROOMS, "--trainer", "optimal", "--out", run)
    assert_one_line_error(rc, out, err, "already holds a run", "--resume")
    assert snapshot(run) == before


def test_out_is_a_file_or_under_a_file(tmp_path):
    f = tmp_path / "afile"
    f.write_text("precious")
    for out in (f, f / "sub"):
        rc, stdout, stderr = main_inprocess("run", TWO_ROOMS, "--trainer", "optimal", "--out", out)
        assert_one_line_error(rc, stdout, stderr, "not a directory")
    assert f.read_text() == "precious"


def test_out_in_an_existing_directory_without_a_run_keeps_its_files(tmp_path):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "notes.txt").write_text("keep me")
    rc, stdout, stderr = main_inprocess("run", TWO_ROOMS, "--trainer", "optimal", "--out", out, "--json", "--no-report")
    assert rc == 0, stderr
    assert (out / "notes.txt").read_text() == "keep me" and (out / "summary.json").exists()


def test_resume_errors(tmp_path, finished):
    run, _, _ = finished
    empty = tmp_path / "empty"
    empty.mkdir()
    rc, out, err = main_inprocess("run", "--resume", empty)
    assert_one_line_error(rc, out, err, "not a vcrl run directory")
    rc, out, err = main_inprocess("run", "--resume", tmp_path / "missing")
    assert_one_line_error(rc, out, err, "not a vcrl run directory")
    rc, out, err = main_inprocess("run", TWO_ROOMS, "--resume", run)
    assert_one_line_error(rc, out, err, "not both")
    rc, out, err = main_inprocess("run")
    assert_one_line_error(rc, out, err, "a layout is needed")
    assert not any(empty.iterdir())
    before = {p: p.read_bytes() for p in run.rglob("*") if p.is_file()}
    rc, out, err = main_inprocess("run", "--resume", run, "--seed", "3", "--delta", "0.1")
    assert_one_line_error(rc, out, err, "drop --seed, --delta")
    assert {p: p.read_bytes() for p in run.rglob("*") if p.is_file()} == before  # nothing on disk touched


def test_resume_with_a_corrupt_checkpoint(tmp_path, finished):
    import shutil

    run, _, _ = finished
    copy = tmp_path / "copy"
    shutil.copytree(run, copy)
    (copy / "state.json").write_text('{"iteration": 3, "tot')
    before = snapshot(copy)
    rc, out, err = main_inprocess("run", "--resume", copy)
    assert_one_line_error(rc, out, err, "cannot read", "state.json")
    assert snapshot(copy) == before
    (copy / "config.yaml").write_text("layout: [")
    rc, out, err = main_inprocess("run", "--resume", copy)
    assert_one_line_error(rc, out, err, "config.yaml")


def test_resume_of_a_finished_run_changes_nothing(tmp_path, finished):
    run, _, _ = finished
    before = read_summary(run)
    lines = (run / "iterations.jsonl").read_text()
    rc, out, err = main_inprocess("run", "--resume", run, "--json", "--no-report")
    assert rc == 0, err
    assert json.loads(out) == before == read_summary(run)
    assert (run / "iterations.jsonl").read_text() == lines


def test_verify_and_report_of_a_non_run(tmp_path):
    for cmd in (["verify", tmp_path], ["verify", tmp_path, "--json"], ["report", tmp_path]):
        rc, out, err = main_inprocess(*cmd)
        assert_one_line_error(rc, out, err, "not a vcrl run directory")


def test_verify_of_a_run_without_iterations(tmp_path):
    from vcrl import experiment
    from vcrl.rundir import RunDir

    out = tmp_path / "fresh"
    RunDir.create(out, experiment.resolve(str(TWO_ROOMS), {}, 0, None, "optimal"))  # killed before iteration 1
    rc, stdout, stderr = main_inprocess("verify", out)
    assert_one_line_error(rc, stdout, stderr, "no completed iteration")


# ---------------------------------------------------------------- real processes


def test_errors_in_real_processes(tmp_path, finished):
    run, _, _ = finished
    cfg = write_yaml(tmp_path / "bad.yaml", {"loop": {"n_train": -1}})
    before = snapshot(run)
    for args, needle in (
        (["run", TWO_ROOMS, "--config", cfg, "--out", tmp_path / "x"], "n_train must be a positive integer"),
        (["run", TWO_ROOMS, "--trainer", "optimal", "--out", run], "already holds a run"),
        (["run", "--resume", tmp_path], "not a vcrl run directory"),
    ):
        r = run_vcrl(*args)
        assert_one_line_error(r.returncode, r.stdout, r.stderr, needle)
    assert snapshot(run) == before and not (tmp_path / "x").exists()


# ---------------------------------------------------------------- output


def test_json_stdout_is_exactly_the_summary(tmp_path):
    out = tmp_path / "run"
    rc, stdout, stderr = main_inprocess("run", TWO_ROOMS, "--trainer", "optimal", "--out", out, "--json", "--no-report")
    assert rc == 0, stderr
    summary = json.loads(stdout)  # exactly one JSON object: json.loads rejects trailing data
    assert summary == read_summary(out)
    assert "iteration   1" in stderr and "vcrl run: two-rooms" in stderr  # progress on stderr
    check_run(out, routes=ROUTES["two-rooms"], n_train=50_000, n_max=500_000, rollouts=300)
    assert not (out / "report.html").exists()


def test_human_output_table_and_artifacts(finished):
    run, stdout, stderr = finished
    s = read_summary(run)
    assert f"ICRL: {s['status']} after {s['iterations']} iterations" in stdout
    assert "guaranteed success" in stdout and "predicted success" in stdout and "empirical success" in stdout
    assert f"artifacts: {run}/" in stdout
    for name in s["subsystems"]:
        assert name in stdout
    assert "iteration   1" in stderr and "iteration" not in stdout.replace("iterations", "")
    assert (run / "report.html").exists()


def test_verify_json_of_a_finished_run(finished):
    run, _, _ = finished
    rc, stdout, stderr = main_inprocess("verify", run, "--json")
    assert rc == 0, stderr
    v = json.loads(stdout)
    s = read_summary(run)
    assert v["theorem1_holds"] is True and v["route"] == s["path"]
    assert v["guaranteed_success"] == pytest.approx(s["guaranteed_success"], abs=1e-12)
    assert v["exact_success"] == pytest.approx(s["exact_success"], abs=1e-12)
    for n, sub in v["subsystems"].items():
        assert sub["trained"] == (s["subsystems"][n]["steps"] > 0)
        if sub["trained"]:
            assert sub["exact"] == pytest.approx(sub["recorded_exact"], abs=1e-12)
    rc, stdout, stderr = main_inprocess("verify", run)
    assert rc == 0 and "Theorem 1 holds" in stdout


def test_tight_layout_file_is_valid():
    from vcrl.envs.layout import load_layout

    lay = load_layout(DATA / "two-rooms-tight.yaml")
    assert [c.horizon for c in lay.subsystems] == [6, 6, 13, 10]


# ---------------------------------------------------------------- the error contract, numbers and start-up


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["verify", "DIR", "--rollouts", "0"], "--rollouts: must be at least 1, got 0"),
        (["verify", "DIR", "--rollouts", "-5"], "--rollouts: must be at least 1, got -5"),
        (["verify", "DIR", "--seed", "-1"], "--seed: must be at least 0"),
        (["run", "labyrinth", "--seed", "1.5"], "--seed: expected an integer, got '1.5'"),
        (["run", "labyrinth", "--delta", "1.5"], "--delta: must lie in [0, 1], got 1.5"),
        (["run", "labyrinth", "--tile-size", "0"], "--tile-size: must be at least 1"),
        (["plan", "labyrinth", "--delta", "nan"], "--delta: must lie in [0, 1], got nan"),
        (["baseline", "monolithic", "labyrinth", "--max-steps", "0"], "--max-steps: must be at least 1"),
        (["plan", "labyrinth", "--parametric"], "--parametric needs --prism FILE"),
    ],
)
def test_numeric_flags_are_validated(tmp_path, args, needle):
    args = [str(tmp_path) if a == "DIR" else a for a in args]
    before = snapshot(tmp_path)
    rc, out, err = main_inprocess(*args)
    assert_one_line_error(rc, out, err, needle)
    assert snapshot(tmp_path) == before


def test_yaml_errors_name_their_line(tmp_path):
    cfg = tmp_path / "c.yaml"
    cfg.write_text("loop:\n\tn_train: 5\n")  # a tab: not valid YAML
    rc, out, err = main_inprocess("run", TWO_ROOMS, "--config", cfg, "--out", tmp_path / "r")
    assert_one_line_error(rc, out, err, str(cfg), "line 2, column 1", "'\\t'")
    assert not (tmp_path / "r").exists()


def test_unknown_ppo_key_suggests_the_nearest(tmp_path):
    cfg = write_yaml(tmp_path / "c.yaml", {"ppo": {"n_envz": 3}})
    rc, out, err = main_inprocess("run", TWO_ROOMS, "--config", cfg, "--out", tmp_path / "r")
    assert_one_line_error(rc, out, err, "unknown ppo parameters: n_envz (did you mean n_envs?)")


def test_an_impossible_out_directory_gives_exactly_one_line(tmp_path):
    rc, out, err = main_inprocess("run", TWO_ROOMS, "--trainer", "optimal", "--out", "/proc/vcrl-cannot-be-here")
    assert_one_line_error(rc, out, err, "cannot create the run directory /proc/vcrl-cannot-be-here")


def test_records_are_written_readable_by_others(tmp_path):
    cfg = write_yaml(
        tmp_path / "c.yaml", {"loop": {"n_train": 1000, "n_max": 2000, "rollouts": 10, "estimate_rollouts": 10}}
    )
    out = tmp_path / "r"
    rc, _, err = main_inprocess("run", TWO_ROOMS, "--trainer", "optimal", "--config", cfg, "--out", out, "--no-report")
    assert rc == 0, err
    files = [p for p in out.rglob("*") if p.is_file()]
    assert files and {oct(p.stat().st_mode & 0o777) for p in files} == {"0o644"}


def test_python_dash_m_vcrl_and_a_light_start(tmp_path):
    """`python -m vcrl` works, and --version / --help import none of the library's heavy parts."""
    r = subprocess.run(
        [sys.executable, "-m", "vcrl", "--version"], capture_output=True, text=True, env=cli_env(), cwd=REPO
    )
    assert r.returncode == 0 and r.stdout.strip().startswith("vcrl ")
    probe = (
        "import sys\nfrom vcrl.cli import main\n"
        "try:\n    main(['--help'])\nexcept SystemExit:\n    pass\n"
        "print(sorted(m for m in ('numpy', 'scipy', 'yaml', 'jax', 'rich', 'vcrl.spec') if m in sys.modules))"
    )
    r = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, env=cli_env(), cwd=REPO)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip().splitlines()[-1] == "[]"


def test_progress_lines_announce_caps_and_replans_and_never_wrap(tmp_path):
    cfg = write_yaml(
        tmp_path / "c.yaml",
        {
            "loop": {
                "n_train": 10_000,
                "n_max": 20_000,
                "capability_bounds": False,
                "rollouts": 20,
                "estimate_rollouts": 20,
            }
        },
    )
    rc, _, err = main_inprocess(
        "run",
        TWO_ROOMS,
        "--trainer",
        "optimal",
        "--delta",
        "1e-6",
        "--config",
        cfg,
        "--out",
        tmp_path / "r",
        "--no-report",
    )
    assert rc == 0, err
    lines = err.splitlines()
    # off a terminal every line is one whole event: nothing wrapped at 80 columns
    kinds = ("vcrl run: ", "iteration ", "capped: ", "replanned: ", "certification attempt ", "ended ")
    assert all(line.startswith(kinds) for line in lines), [x for x in lines if not x.startswith(kinds)]
    assert lines[-1].startswith("ended infeasible after ")  # the end reason is announced
    assert any(len(line) > 80 for line in lines)
    assert "capped: c after 20,000 steps at " in err and "it is not trained again" in err
    assert "replanned: route c-d -> a-b" in err
    first = next(x for x in lines if x.startswith("iteration   1"))
    assert "route -  " in first  # nothing is certified yet: no route is shown as if it were
