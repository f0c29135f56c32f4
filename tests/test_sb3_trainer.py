"""`vcrl run --trainer sb3:ALGO`: any Stable-Baselines3 algorithm in the ICRL loop, certified as it runs.

The runs are small (examples/two-rooms.yaml, N_train 4096: about 10 s of SB3
training each) and shared through module fixtures.  What the run certifies is
checked against SB3 itself, not against vcrl's adapter: the recorded exact
success of each subsystem against Monte Carlo of the saved model's own
`predict(obs, deterministic=False)` in the real MiniGrid environment, the
certified table against the model's `evaluate_actions` probabilities, and for
DQN the certified table against the argmax of its Q-network computed here.
"""

from __future__ import annotations

import csv
import hashlib
import json
import math
import shutil
import subprocess
import sys

import numpy as np
import pytest
import yaml

pytest.importorskip("stable_baselines3")
torch = pytest.importorskip("torch")

from reach_oracle import subsystem_infimum  # noqa: E402
from test_cli_run import assert_one_line_error, snapshot  # noqa: E402
from test_icrl_common import (  # noqa: E402
    REPO,
    cli_env,
    main_inprocess,
    read_iterations,
    read_state,
    read_summary,
    strip_times,
    validate,
    write_yaml,
)

import vcrl  # noqa: E402
from vcrl.envs.layout import load_layout  # noqa: E402
from vcrl.envs.minigrid_env import LabyrinthEnv  # noqa: E402

EXAMPLE = REPO / "examples" / "two-rooms.yaml"
LAYOUT = load_layout(EXAMPLE)
LOOP = {"n_train": 4096, "n_max": 16384, "rollouts": 200, "estimate_rollouts": 200}
#: the paper's PPO settings (appendix), in SB3's names: what sb3:PPO runs unless told otherwise
PAPER = {"n_envs": 8, "n_steps": 64, "batch_size": 64, "n_epochs": 10, "learning_rate": 2.5e-4, "gamma": 0.99}
PAPER |= {"gae_lambda": 0.95, "clip_range": 0.2, "ent_coef": 0.0, "vf_coef": 0.5, "max_grad_norm": 0.5}
DQN_SB3 = {"n_envs": 2, "learning_starts": 0, "buffer_size": 4000, "train_freq": 1, "target_update_interval": 200}


def sb3_run(tmp, name: str, config: dict, trainer: str) -> tuple:
    cfg = write_yaml(tmp / f"{name}.yaml", config)
    out = tmp / name
    rc, stdout, stderr = main_inprocess(
        "run", EXAMPLE, "--trainer", trainer, "--config", cfg, "--out", out, "--json", "--no-report"
    )
    assert rc == 0, stderr
    return out, json.loads(stdout)


@pytest.fixture(scope="module")
def ppo_run(tmp_path_factory):
    return sb3_run(tmp_path_factory.mktemp("sb3"), "ppo", {"loop": LOOP}, "sb3:PPO")


@pytest.fixture(scope="module")
def dqn_run(tmp_path_factory):
    loop = {**LOOP, "n_train": 1000, "n_max": 2000, "budget": 2000}
    return sb3_run(tmp_path_factory.mktemp("sb3"), "dqn", {"sb3": DQN_SB3, "loop": loop}, "sb3:DQN")


def policy_files(run) -> dict[str, str]:
    """subsystem -> the policy file state.json names for it."""
    return {n: r["policy_file"] for n, r in read_state(run)["subsystems"].items() if r["policy_file"]}


def observation(env: LabyrinthEnv, state) -> int:
    env.set_state(state)
    return env.gen_obs()


def sb3_monte_carlo(model, name: str, n_envs: int = 500, per_env: int = 6, seed: int = 0) -> tuple[int, int]:
    """Episodes of SB3's own `predict(deterministic=False)` in the MiniGrid env of subsystem `name`.

    Each of `n_envs` environments runs exactly `per_env` episodes (stopping at
    a total would favour the short, successful ones): (successes, episodes).
    """
    torch.manual_seed(seed)
    envs = [LabyrinthEnv(LAYOUT, name, observation="index") for _ in range(n_envs)]
    obs = np.array([e.reset(seed=seed + i)[0] for i, e in enumerate(envs)])
    left = np.full(n_envs, per_env)
    successes = 0
    while left.any():
        active = np.flatnonzero(left)
        actions, _ = model.predict(obs[active], deterministic=False)
        for i, a in zip(active, np.asarray(actions).reshape(-1)):
            o, reward, terminated, truncated, _ = envs[i].step(int(a))
            if terminated or truncated:
                successes += int(reward > 0)
                left[i] -= 1
                if left[i]:
                    o, _ = envs[i].reset()
            obs[i] = o
    return successes, n_envs * per_env


def binomial_tolerance(p: float, n: int) -> float:
    return 4.5 * math.sqrt(max(p * (1 - p), 1e-4) / n) + 1.0 / n


# ---------------------------------------------------------------- sb3:PPO end to end


def test_sb3_ppo_run_is_satisfied_and_recorded(ppo_run):
    out, printed = ppo_run
    s = read_summary(out)
    assert s == printed
    validate(s, "summary")
    assert s["status"] == "satisfied", s["reason"]
    assert {k: s["policy"][k] for k in ("trainer", "kind")} == {"trainer": "sb3:PPO", "kind": "sampling"}
    assert "sampled in float64" in s["policy"]["executed"]  # the table, as every certificate runs it
    assert tuple(s["path"]) == ("door", "goal")  # the example's only route
    # single-state entry and exit sets: the route's exact success is the product of its subsystems'
    assert s["exact_success"] == pytest.approx(s["subsystems"]["door"]["exact"] * s["subsystems"]["goal"]["exact"])
    assert s["exact_success"] >= s["guaranteed_success"] - 1e-9 >= 1 - s["delta"] - 1e-9
    config = yaml.safe_load((out / "config.yaml").read_text())
    validate(config, "config")
    assert config["trainer"] == "sb3:PPO" and config["versions"]["stable-baselines3"] and config["versions"]["torch"]
    assert config["sb3"]["policy"] == "MlpPolicy" and config["sb3"]["policy_kwargs"] is None
    assert {k: config["sb3"][k] for k in PAPER} == PAPER
    lines = read_iterations(out)
    assert all(r["steps_trained"] % (8 * 64) == 0 for r in lines)  # whole rollouts of 8 envs x 64 steps
    for r in lines:  # the estimation rollouts execute the certified table: their mean agrees with its exact value
        sub = r["subsystems"][r["trained"]]
        assert abs(sub["estimate"] - sub["exact"]) <= binomial_tolerance(sub["exact"], LOOP["estimate_rollouts"])
    with open(out / "train.csv") as f:  # one row per PPO update, with SB3's train/ diagnostics
        rows = list(csv.DictReader(f))
    assert len(rows) == s["total_steps"] // 512 and all(float(r["approx_kl"]) >= 0 for r in rows)


def test_policy_files_are_sb3_zips_with_sidecars_and_checksummed(ppo_run):
    """state.json names each subsystem's sidecar and its checksum; the sidecar holds the zip's: both are covered."""
    out, _ = ppo_run
    state = read_state(out)
    files = sorted(p.name for p in (out / "policies").iterdir())
    expected = []
    for n, rec in state["subsystems"].items():
        stem = f"{n}-{rec['steps']:010d}"
        assert rec["policy_file"] == stem + ".json"
        sidecar = (out / "policies" / rec["policy_file"]).read_bytes()
        assert rec["policy_sha256"] == hashlib.sha256(sidecar).hexdigest()
        meta = json.loads(sidecar)
        model = (out / "policies" / f"{stem}.zip").read_bytes()
        assert meta["format"] == "vcrl-sb3-policy" and meta["sha256"] == hashlib.sha256(model).hexdigest()
        assert (meta["zip"], meta["algorithm"], meta["subsystem"], meta["steps"]) == (
            f"{stem}.zip",
            "PPO",
            n,
            rec["steps"],
        )
        expected += [stem + ".json", stem + ".zip"]
    assert files == sorted(expected)  # nothing else, and no .npz


def test_exact_success_is_that_of_the_sb3_model_run_in_minigrid(ppo_run):
    """Monte Carlo of the saved model, loaded by SB3 itself, against the recorded exact success."""
    from stable_baselines3 import PPO

    out, _ = ppo_run
    s = read_summary(out)
    run = vcrl.load_run(out)
    env = LabyrinthEnv(LAYOUT, "door", observation="index")
    states = list(LAYOUT.states)
    for name, file in policy_files(out).items():
        model = PPO.load(out / "policies" / file.replace(".json", ".zip"), device="cpu")
        recorded = s["subsystems"][name]["exact"]
        k, n = sb3_monte_carlo(model, name)
        assert abs(k / n - recorded) <= binomial_tolerance(recorded, n), (name, k / n, recorded)
        # the certified table is SB3's sampling distribution at every state ...
        obs = torch.as_tensor([observation(env, st) for st in states])
        with torch.no_grad():
            probs = np.stack(
                [model.policy.evaluate_actions(obs, torch.full((len(states),), a))[1].exp() for a in (0, 1, 2)], 1
            )
        table = run.policies[name].table
        assert run.policies[name].kind == "sampling" and run.policies[name].states == tuple(states)
        np.testing.assert_allclose(table, probs, atol=1e-6)
        # ... whose exact success, by dynamic programming written in the tests, is the recorded one
        assert subsystem_infimum(LAYOUT, table, name) == pytest.approx(recorded, abs=1e-9)
        # negative control: SB3's greedy policy (deterministic=True) is another policy, with another success,
        # which the Monte Carlo check above would tell apart (door: 0.976 sampling, 0.884 greedy; on goal the
        # two differ by 0.002, less than the test's tolerance)
        if name == "door":
            greedy = np.eye(3)[probs.argmax(axis=1)]
            assert abs(subsystem_infimum(LAYOUT, greedy, name) - recorded) > 3 * binomial_tolerance(recorded, n)


def test_verify_recomputes_the_run(ppo_run):
    out, _ = ppo_run
    s = read_summary(out)
    rc, stdout, stderr = main_inprocess("verify", out, "--json")
    assert rc == 0, stderr
    v = json.loads(stdout)
    assert v["theorem1_holds"] is True and v["exact_success"] == pytest.approx(s["exact_success"], abs=1e-12)
    for n, sub in v["subsystems"].items():
        assert sub["trained"] and sub["exact"] == pytest.approx(sub["recorded_exact"], abs=1e-12)


def test_the_same_seed_gives_the_same_run(ppo_run, tmp_path):
    a, _ = ppo_run
    b, _ = sb3_run(tmp_path, "again", {"loop": LOOP}, "sb3:PPO")
    assert strip_times(read_summary(a)) == strip_times(read_summary(b))
    assert strip_times(read_iterations(a)) == strip_times(read_iterations(b))
    assert strip_times(read_state(a)) == strip_times(read_state(b))  # the policy checksums included
    for f in ["train.csv", *sorted(p.relative_to(a).as_posix() for p in (a / "policies").iterdir())]:
        assert (a / f).read_bytes() == (b / f).read_bytes(), f


def test_a_corrupt_model_or_sidecar_is_refused(ppo_run, tmp_path):
    out, _ = ppo_run
    for target in ("zip", "json"):
        copy = tmp_path / target
        shutil.copytree(out, copy)
        file = copy / "policies" / policy_files(copy)["door"].replace(".json", f".{target}")
        data = bytearray(file.read_bytes())
        data[len(data) // 2] ^= 0x20  # one bit, anywhere: in the model, or in its metadata
        file.write_bytes(bytes(data))
        before = snapshot(copy)
        rc, stdout, stderr = main_inprocess("verify", copy, "--json")
        needle = "does not match its sidecar" if target == "zip" else "does not match its checksum in state.json"
        assert_one_line_error(rc, stdout, stderr, file.name, needle)
        assert snapshot(copy) == before


def test_resume_continues_an_sb3_run(tmp_path, monkeypatch):
    """Interrupted after iteration 1 (Ctrl-C), resumed: the saved policy is the certified one, and it trains on."""
    from vcrl.rundir import RunDir

    loop = {**LOOP, "n_train": 2048}
    cfg = write_yaml(tmp_path / "c.yaml", {"loop": loop})
    out = tmp_path / "run"
    checkpoint = RunDir.checkpoint

    def interrupted(self, state, *args, **kwargs):
        checkpoint(self, state, *args, **kwargs)
        if state.iteration == 1:
            raise KeyboardInterrupt

    monkeypatch.setattr(RunDir, "checkpoint", interrupted)
    rc, _, stderr = main_inprocess("run", EXAMPLE, "--trainer", "sb3:PPO", "--config", cfg, "--out", out, "--no-report")
    assert rc == 130 and "interrupted" in stderr
    monkeypatch.setattr(RunDir, "checkpoint", checkpoint)
    first = read_iterations(out)
    assert [r["iteration"] for r in first] == [1] and not (out / "summary.json").exists()
    trained = first[0]["trained"]
    saved = vcrl.load_run(out).policies[trained]  # the policy file, loaded as --resume loads it
    assert saved.steps == 2048
    assert subsystem_infimum(LAYOUT, saved.table, trained) == pytest.approx(first[0]["subsystems"][trained]["exact"])

    rc, stdout, stderr = main_inprocess("run", "--resume", out, "--json", "--no-report")
    assert rc == 0, stderr
    s = json.loads(stdout)
    lines = read_iterations(out)
    assert s["status"] == "satisfied" and s["iterations"] == len(lines) >= 2 and lines[0] == first[0]
    again = [r for r in lines[1:] if r["trained"] == trained]
    assert again, "the resumed run never trained the loaded policy again"
    assert s["subsystems"][trained]["steps"] == 2048 * (1 + len(again))  # it continued from 2048 steps
    files = sorted(p.name for p in (out / "policies").iterdir())
    assert files == sorted(f"{n}-{v['steps']:010d}{x}" for n, v in s["subsystems"].items() for x in (".json", ".zip"))
    rc, stdout, stderr = main_inprocess("verify", out, "--json")
    assert rc == 0, stderr
    v = json.loads(stdout)
    assert v["theorem1_holds"] and all(
        x["exact"] == pytest.approx(x["recorded_exact"]) for x in v["subsystems"].values()
    )


# ---------------------------------------------------------------- sb3:DQN: the greedy policy


def test_dqn_certifies_its_greedy_policy(dqn_run):
    from stable_baselines3 import DQN

    from vcrl.trainer_names import POLICY_KINDS

    out, s = dqn_run
    assert s["status"] == "budget_exhausted" and s["total_steps"] == 2000
    assert {k: s["policy"][k] for k in ("trainer", "kind")} == {"trainer": "sb3:DQN", "kind": "greedy"}
    assert POLICY_KINDS["sb3:DQN"] == "greedy"
    run = vcrl.load_run(out)
    env = LabyrinthEnv(LAYOUT, "door", observation="index")
    n = len(LAYOUT.states)
    assert [observation(env, st) for st in run.policies["door"].states] == list(range(n))
    for name, file in policy_files(out).items():
        model = DQN.load(out / "policies" / file.replace(".json", ".zip"), device="cpu")
        assert model.exploration_rate > 0  # DQN's predict while training explores; the certified policy does not
        with torch.no_grad():  # the Q-network on the one-hot of every state index, without SB3's preprocessing
            q = model.q_net.q_net(torch.eye(n)).numpy()
        policy = run.policies[name]
        assert policy.kind == "greedy"
        np.testing.assert_array_equal(policy.table, np.eye(3)[q.argmax(axis=1)])
        assert s["subsystems"][name]["exact"] == pytest.approx(subsystem_infimum(LAYOUT, policy.table, name))


def test_policy_kinds_agree_with_the_trainers():
    from vcrl.backends.trainers import SB3LabyrinthTrainer
    from vcrl.envs.tabular import tabular_model
    from vcrl.trainer_names import POLICY_KINDS

    mdp = tabular_model(LAYOUT)
    for algorithm, kind in {"PPO": "sampling", "A2C": "sampling", "DQN": "greedy"}.items():
        t = SB3LabyrinthTrainer(LAYOUT, mdp, LAYOUT.spec(), algorithm)
        assert t.kind == POLICY_KINDS[f"sb3:{algorithm}"] == kind and t.name == f"sb3:{algorithm}"


# ---------------------------------------------------------------- settings in RL Zoo's style


def test_rl_zoo_settings_are_resolved_recorded_and_applied(tmp_path):
    from vcrl import experiment
    from vcrl.backends import LabyrinthBackend

    zoo = {
        "policy": "MlpPolicy",
        "n_steps": 32,
        "learning_rate": 1e-3,
        "policy_kwargs": "dict(net_arch=[16, 16], activation_fn=nn.ReLU)",
    }
    cfg = write_yaml(tmp_path / "c.yaml", {"trainer": "sb3:A2C", "sb3": zoo})
    config = experiment.resolve(str(EXAMPLE), experiment.load_config(cfg), None, None)
    validate({"schema_version": 2, **config}, "config")
    assert config["trainer"] == "sb3:A2C"
    assert {k: config["sb3"][k] for k in zoo} == zoo  # as written, policy_kwargs string included
    assert config["sb3"]["gamma"] == 0.99 and config["sb3"]["n_envs"] == 8  # every other value written out
    backend, _ = experiment.build(config)
    assert isinstance(backend, LabyrinthBackend)
    state = backend.train("door", None, 0, seed=0)  # builds the model, trains nothing
    net = state.model.policy.mlp_extractor.policy_net
    assert [m.out_features for m in net if isinstance(m, torch.nn.Linear)] == [16, 16]
    assert all(isinstance(m, torch.nn.ReLU) for m in net if not isinstance(m, torch.nn.Linear))
    assert state.model.n_steps == 32 and state.model.learning_rate == 1e-3
    # a run's own config.yaml, given back to --config, resolves to the same settings
    out = write_yaml(tmp_path / "config.yaml", {"schema_version": 2, **config})
    assert experiment.resolve(str(EXAMPLE), experiment.load_config(out), None, None)["sb3"] == config["sb3"]


@pytest.mark.parametrize(
    "text",
    [
        "__import__('os').system('touch PWNED')",
        "dict(net_arch=[64], activation_fn=open('x'))",
        "dict(**globals())",
        "dict(activation_fn=nn.Module)",
        "dict(net_arch=[64]) if True else 1",
        "lambda: dict()",
        "[64, 64]",
        "dict(net_arch=[64",
    ],
)
def test_policy_kwargs_are_parsed_never_evaluated(text, tmp_path, monkeypatch):
    from vcrl.learn.sb3 import parse_policy_kwargs

    monkeypatch.chdir(tmp_path)
    with pytest.raises(ValueError, match="policy_kwargs") as info:
        parse_policy_kwargs(text)
    assert "\n" not in str(info.value) and not (tmp_path / "PWNED").exists()


def test_policy_kwargs_rl_zoo_examples():
    from vcrl.learn.sb3 import parse_policy_kwargs

    assert parse_policy_kwargs("dict(net_arch=[64, 64])") == {"net_arch": [64, 64]}
    got = parse_policy_kwargs(
        "dict(log_std_init=-2, ortho_init=False, activation_fn=nn.ReLU, net_arch=dict(pi=[64], vf=[64]))"
    )
    assert got == {
        "log_std_init": -2,
        "ortho_init": False,
        "activation_fn": torch.nn.ReLU,
        "net_arch": {"pi": [64], "vf": [64]},
    }
    assert parse_policy_kwargs("dict(optimizer_class=th.optim.RMSprop, optimizer_kwargs=dict(eps=1e-5))") == {
        "optimizer_class": torch.optim.RMSprop,
        "optimizer_kwargs": {"eps": 1e-5},
    }
    assert parse_policy_kwargs({"net_arch": [8], "activation_fn": "nn.Tanh"}) == {
        "net_arch": [8],
        "activation_fn": torch.nn.Tanh,
    }
    assert parse_policy_kwargs(None) is None


# ---------------------------------------------------------------- bad input: one line, exit 2

BAD = [
    (["--trainer", "sb3:Nope"], None, "unknown Stable-Baselines3 algorithm 'Nope'"),
    (["--trainer", "sb3:ppo"], None, "did you mean PPO?"),
    (["--trainer", "sb3:SAC"], None, "Discrete(3)"),
    (["--trainer", "sb3:"], None, "invalid choice"),
    (["--trainer", "sb3:PPO"], {"sb3": {"n_step": 32}}, "n_step (did you mean n_steps?)"),
    (
        ["--trainer", "sb3:DQN"],
        {"sb3": {"n_steps": 64, "exploration_fractoin": 0.2}},
        "did you mean exploration_fraction?",
    ),
    (["--trainer", "sb3:PPO"], {"sb3": {"n_timesteps": 1e6}}, "n_timesteps"),
    (["--trainer", "sb3:PPO"], {"sb3": {"gamma": "high"}}, "gamma must be a number"),
    (["--trainer", "sb3:PPO"], {"sb3": {"policy": "CnnPolicy"}}, "Box"),
    (["--trainer", "sb3:PPO"], {"sb3": {"policy_kwargs": "__import__('os')"}}, "not allowed"),
    (["--trainer", "sb3:PPO"], {"sb3": {"policy_kwargs": "dict(net_arch=[8], bogus=1)"}}, "bogus"),
    (["--trainer", "sb3:PPO"], {"sb3": [1, 2]}, "'sb3' must be a mapping"),
    (["--trainer", "sb3:PPO"], {"env": {"observation": "pixels"}}, "index or xyd"),
    ([], {"trainer": "sb3:Nope"}, "Nope"),
    ([], {"sb3": {"n_steps": 32}}, "needs trainer sb3:ALGORITHM"),
]


@pytest.mark.parametrize(("args", "config", "needle"), BAD, ids=[b[2][:30] for b in BAD])
def test_bad_sb3_input(tmp_path, args, config, needle):
    extra = [] if config is None else ["--config", write_yaml(tmp_path / "c.yaml", config)]
    out = tmp_path / "run"
    rc, stdout, stderr = main_inprocess("run", EXAMPLE, *args, *extra, "--out", out, "--json", "--no-report")
    assert_one_line_error(rc, stdout, stderr, needle)
    assert not out.exists()


def test_without_sb3_installed_one_line_and_exit_2(ppo_run, tmp_path):
    """A real process in which stable_baselines3 cannot be imported (as without the vcrl[sb3] extra): a new run,
    and verify and resume of an existing SB3 run, each give one line and exit 2."""
    out, _ = ppo_run
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    (copy / "summary.json").unlink()  # so that --resume has something to do
    before = snapshot(copy)
    calls = [
        ["run", str(EXAMPLE), "--trainer", "sb3:PPO", "--out", str(tmp_path / "run")],
        ["verify", str(copy)],
        ["run", "--resume", str(copy)],
    ]
    code = (
        "import contextlib, io, json, sys\n"
        "sys.modules['stable_baselines3'] = None\n"
        "from vcrl.cli import main\n"
        "results = []\n"
        f"for args in {calls!r}:\n"
        "    out, err = io.StringIO(), io.StringIO()\n"
        "    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):\n"
        "        rc = main(args)\n"
        "    results.append((rc, out.getvalue(), err.getvalue()))\n"
        "print(json.dumps(results))\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=cli_env(), timeout=120)
    assert r.returncode == 0, r.stderr
    for rc, stdout, stderr in json.loads(r.stdout):
        assert_one_line_error(rc, stdout, stderr, "vcrl[sb3]")
    assert not (tmp_path / "run").exists() and snapshot(copy) == before
