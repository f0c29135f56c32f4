"""The public API for runs (`vcrl.load_run`) and Gymnasium registration on `import vcrl`.

`load_run`'s policies are checked against an independent executor: the real
MiniGrid environment (`vcrl/Labyrinth-v0`, stepped by MiniGrid), driven by
the returned callable, must succeed at the rate that exact verification
recorded for that policy.  The policies are trained briefly, so they are far
from deterministic and a greedy stand-in would succeed at a different rate.
"""

from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest
from test_icrl_common import REPO, cli_env, main_inprocess, write_yaml

EXAMPLE = REPO / "examples" / "two-rooms.yaml"


@pytest.fixture(scope="module")
def short_run(tmp_path_factory):
    """Two rooms with 2,048 PPO steps per subsystem: half-trained, stochastic policies."""
    tmp = tmp_path_factory.mktemp("runs")
    cfg = write_yaml(tmp / "cfg.yaml", {"loop": {"n_train": 2048, "n_max": 2048, "rollouts": 20}})
    out = tmp / "run"
    rc, _, err = main_inprocess("run", EXAMPLE, "--config", cfg, "--out", out, "--no-report", "--json")
    assert rc == 0, err
    return out


def test_load_run_policies_succeed_as_certified_in_minigrid(short_run):
    import gymnasium

    import vcrl

    run = vcrl.load_run(short_run)
    assert run.finished and run.summary is not None
    assert [r["iteration"] for r in run.iterations] == list(range(1, len(run.iterations) + 1))
    trained = [n for n, p in run.policies.items() if p.trained]
    assert trained, "the run trained nothing"
    last_exact = {}
    for record in run.iterations:  # the exact value recorded after each subsystem's last training
        name = record["trained"]
        last_exact[name] = record["subsystems"][name]["exact"]
    checked = 0
    for name in trained:
        policy = run.policies[name]
        assert policy.kind == "sampling"
        assert np.allclose(policy.table.sum(axis=1), 1.0)
        env = gymnasium.make("vcrl/Labyrinth-v0", layout=EXAMPLE, subsystem=name, observation="state")
        if len(env.unwrapped.start_states) != 1:  # the recorded value is an infimum; compare on one state
            continue
        rng = np.random.default_rng(7)
        n, wins = 1500, 0
        for episode in range(n):
            obs, _ = env.reset(seed=episode)
            done = False
            while not done:
                obs, reward, terminated, truncated, _ = env.step(policy(obs, rng))
                done = terminated or truncated
            wins += reward > 0
        p = last_exact[name]
        sd = math.sqrt(max(p * (1 - p), 1e-4) / n)
        assert abs(wins / n - p) <= 4.5 * sd + 1e-3, (name, wins / n, p)
        checked += 1
    assert checked >= 1


def test_load_run_greedy_for_the_oracle(tmp_path):
    import vcrl

    out = tmp_path / "oracle"
    rc, _, err = main_inprocess("run", EXAMPLE, "--trainer", "optimal", "--out", out, "--no-report", "--json")
    assert rc == 0, err
    run = vcrl.load_run(out)
    for policy in run.policies.values():
        assert policy.kind == "greedy"
        assert set(np.unique(policy.table)) <= {0.0, 1.0}  # one-hot rows: sampling is the greedy action
        row = int(np.argmax(policy.table.sum(axis=1) > 0))
        assert policy(policy.states[row]) == int(np.argmax(policy.table[row]))
        assert policy(row) == int(np.argmax(policy.table[row]))  # a state index works as well
    with pytest.raises(ValueError, match="neither a state of the model nor a state index"):
        run.policies["door"]((0, 0, 0))  # a wall cell


def test_load_run_refuses_a_non_run(tmp_path):
    import vcrl
    from vcrl.rundir import RunDirError

    with pytest.raises(RunDirError, match="not a vcrl run directory"):
        vcrl.load_run(tmp_path)


def _python(code: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, env=cli_env(), timeout=120
    )


@pytest.mark.parametrize(
    "code",
    [
        # vcrl first, Gymnasium later: registered once Gymnasium is imported, without importing MiniGrid
        "import sys, vcrl; assert 'gymnasium' not in sys.modules; import gymnasium; "
        "assert 'vcrl/Labyrinth-v0' in gymnasium.registry; assert 'minigrid' not in sys.modules",
        # Gymnasium first, then vcrl
        "import gymnasium, vcrl; assert 'vcrl/Labyrinth-v0' in gymnasium.registry",
        # without importing vcrl: the module:id form
        "import gymnasium; assert 'vcrl/Labyrinth-v0' not in gymnasium.registry; "
        "env = gymnasium.make('vcrl.envs:Labyrinth-v0', subsystem='c4'); obs, _ = env.reset(seed=0); "
        "assert env.unwrapped.subsystem == 'c4' and len(obs) == 3",
    ],
)
def test_gymnasium_registration(code):
    proc = _python(code)
    assert proc.returncode == 0, proc.stderr


def test_version_and_help_are_fast():
    code = (
        "import time, subprocess, sys; t = time.perf_counter(); "
        "subprocess.run([sys.executable, '-m', 'vcrl', '--help'], check=True, capture_output=True); "
        "print(time.perf_counter() - t)"
    )
    times = sorted(float(_python(code).stdout) for _ in range(3))
    assert times[1] < 0.5, times  # the median of three, in a fresh interpreter each time
