"""The Stable-Baselines3 adapter on the real MiniGrid labyrinth: trains, continues, saves, loads, verifies exactly.

SB3 runs at ~1.5k steps/s here, so the runs are a few thousand steps and
shared through a module fixture.
"""

from __future__ import annotations

import json
import random
import subprocess
import sys

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")
torch = pytest.importorskip("torch")

from reach_oracle import subsystem_infimum  # noqa: E402

from vcrl.envs.layout import load_layout  # noqa: E402
from vcrl.envs.minigrid_env import LabyrinthEnv  # noqa: E402
from vcrl.envs.tabular import tabular_model  # noqa: E402
from vcrl.learn import sb3 as sb3_adapter  # noqa: E402
from vcrl.learn.io import PolicyFileError  # noqa: E402
from vcrl.learn.sb3 import PAPER_PPO, SB3State, SB3Trainer  # noqa: E402
from vcrl.verify import subtask_success  # noqa: E402

LAYOUT = load_layout("labyrinth")
MDP = tabular_model(LAYOUT)


def onehot_env(subsystem: str):
    return LabyrinthEnv(LAYOUT, subsystem, observation="onehot")


def state_env(subsystem: str):
    return LabyrinthEnv(LAYOUT, subsystem, observation="state")


def onehot_observations() -> np.ndarray:
    """LabyrinthEnv's one-hot observation of every tabular state, in MDP order."""
    w, h = LAYOUT.shape
    st = np.array(MDP.states)
    obs = np.zeros((len(st), w + h + 4), np.float32)
    rows = np.arange(len(st))
    obs[rows, st[:, 0]] = obs[rows, w + st[:, 1]] = obs[rows, w + h + st[:, 2]] = 1.0
    return obs


def exact(table: np.ndarray, name: str) -> float:
    c = LAYOUT.subsystem(name)
    return subtask_success(MDP, table, c.entry, c.exit, c.horizon).infimum


def params_of(state: SB3State) -> dict:
    return {k: v.detach().clone() for k, v in state.model.policy.state_dict().items()}


def same_params(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


@pytest.fixture(scope="module")
def trainer():
    return SB3Trainer(onehot_env)


@pytest.fixture(scope="module")
def run(trainer):
    """c0: 4096 steps, the global generators disturbed, 4096 more."""
    s = trainer.train("c0", None, 4096, seed=0)
    first = params_of(s), trainer.steps(s), trainer.action_probs(s, onehot_observations())
    random.random(), np.random.rand(3), torch.rand(2)  # the caller draws from the global generators in between
    s = trainer.train("c0", s, 4096, seed=123)  # seed is unused when continuing
    return s, first


def test_paper_defaults_and_threads(trainer):
    m = trainer.train("c0", None, 0, seed=0).model
    assert torch.get_num_threads() == 1
    assert (m.n_steps, m.n_envs, m.batch_size, m.n_epochs, m.gamma, m.gae_lambda) == (64, 8, 64, 10, 0.99, 0.95)
    assert (m.clip_range(1.0), m.ent_coef, m.vf_coef, m.learning_rate, m.max_grad_norm) == (0.2, 0.0, 0.5, 2.5e-4, 0.5)
    assert trainer.algo_kwargs == PAPER_PPO and m.num_timesteps == 0
    assert SB3Trainer(onehot_env, n_steps=128).algo_kwargs["n_steps"] == 128


def test_sb3_ppo_learns_and_continues(trainer, run):
    s, (p1, steps1, table1) = run
    assert steps1 == 4096 and trainer.steps(s) == s.steps == 8192
    assert not same_params(p1, params_of(s))
    table2 = trainer.action_probs(s, onehot_observations())
    assert table2.shape == (MDP.n_states, 3) and table2.dtype == np.float64
    assert np.allclose(table2.sum(axis=1), 1.0, atol=1e-12)
    baseline = exact(np.full((MDP.n_states, 3), 1 / 3), "c0")
    assert exact(table2, "c0") > 2 * baseline  # 0.11 -> 0.53 with seed 0 (0.83 with seed 1)
    assert exact(table1, "c0") != exact(table2, "c0")


def test_two_calls_equal_one_call_and_the_callers_rng_is_kept(trainer, run):
    s, _ = run
    before = np.random.get_state()[1].copy(), torch.get_rng_state().clone(), random.getstate()
    one_go = trainer.train("c0", None, 8192, seed=0)
    after = np.random.get_state()[1], torch.get_rng_state(), random.getstate()
    assert np.array_equal(before[0], after[0]) and torch.equal(before[1], after[1]) and before[2] == after[2]
    assert same_params(params_of(one_go), params_of(s))


def test_wrong_subsystem_and_bad_steps(trainer, run):
    s, _ = run
    with pytest.raises(ValueError, match="trained for subsystem 'c0', not 'c1'"):
        trainer.train("c1", s, 512)
    with pytest.raises(ValueError, match="n_steps"):
        trainer.train("c0", s, -1)


def test_save_load_round_trip_and_continue(tmp_path, trainer, run):
    s, _ = run
    zip_path, meta_path = trainer.save(tmp_path / "c0", s, extra={"note": "x", "array": np.int64(3)})
    assert zip_path.name == "c0.zip" and meta_path.name == "c0.json"
    meta = json.loads(meta_path.read_text())
    assert meta["format"] == "vcrl-sb3-policy" and meta["schema_version"] == sb3_adapter.SCHEMA_VERSION
    assert (meta["algorithm"], meta["policy"], meta["subsystem"], meta["steps"], meta["seed"]) == (
        "PPO",
        "MlpPolicy",
        "c0",
        8192,
        0,
    )
    assert meta["config"]["n_steps"] == 64 and meta["extra"] == {"note": "x", "array": 3}
    loaded = trainer.load(zip_path, subsystem="c0")
    assert trainer.load(meta_path).steps == 8192  # either file names the pair
    assert loaded.subsystem == "c0" and trainer.steps(loaded) == 8192
    assert same_params(params_of(loaded), params_of(s))
    obs = onehot_observations()
    assert np.array_equal(trainer.action_probs(loaded, obs), trainer.action_probs(s, obs))
    # the optimiser state came back too
    opt_a, opt_b = s.model.policy.optimizer.state_dict(), loaded.model.policy.optimizer.state_dict()
    assert all(torch.equal(opt_a["state"][k]["exp_avg"], opt_b["state"][k]["exp_avg"]) for k in opt_a["state"])
    loaded = trainer.train("c0", loaded, 512)
    assert trainer.steps(loaded) == 8192 + 512


def _error(fn, *args, **kw) -> str:
    with pytest.raises(PolicyFileError) as info:
        fn(*args, **kw)
    msg = str(info.value)
    assert msg and "\n" not in msg
    return msg


def test_load_errors(tmp_path, trainer, run):
    s, _ = run
    zip_path, meta_path = trainer.save(tmp_path / "p.zip", s)
    good_zip, good_meta = zip_path.read_bytes(), meta_path.read_text()

    assert "trained for subsystem 'c0', not 'c5'" in _error(trainer.load, zip_path, subsystem="c5")
    assert "holds an SB3 PPO policy" in _error(SB3Trainer(onehot_env, algorithm="A2C").load, zip_path)
    assert "does not fit" in _error(SB3Trainer(onehot_env, policy_kwargs={"net_arch": [32]}).load, zip_path)
    assert "does not fit" in _error(SB3Trainer(state_env).load, zip_path)  # other observation space: SB3's check

    meta = json.loads(good_meta)
    meta_path.write_text(json.dumps({**meta, "schema_version": 99, "vcrl_version": "9.9"}))
    assert "version 99" in _error(trainer.load, zip_path)
    meta_path.write_text(json.dumps({**meta, "format": "other"}))
    assert "not a vcrl SB3 policy sidecar" in _error(trainer.load, zip_path)
    meta_path.write_text(good_meta[: len(good_meta) // 2])
    assert "not a readable" in _error(trainer.load, zip_path)
    meta_path.write_text(good_meta)

    zip_path.write_bytes(good_zip[: len(good_zip) // 2])  # truncated
    assert "does not match its sidecar" in _error(trainer.load, zip_path)
    corrupt = bytearray(good_zip)
    corrupt[len(corrupt) // 2] ^= 0xFF
    zip_path.write_bytes(bytes(corrupt))
    assert "corrupt" in _error(trainer.load, zip_path)
    # a broken zip whose checksum was updated too: SB3 itself cannot read it
    for data in (good_zip[: len(good_zip) // 2], b"not a zip at all"):
        zip_path.write_bytes(data)
        meta_path.write_text(json.dumps({**meta, "sha256": sb3_adapter.hashlib.sha256(data).hexdigest()}))
        assert "not a readable SB3 model" in _error(trainer.load, zip_path)

    zip_path.unlink()
    assert "model not found" in _error(trainer.load, zip_path)
    meta_path.unlink()
    assert "not found" in _error(trainer.load, zip_path)


def test_other_algorithms_and_greedy_policies():
    a2c = SB3Trainer(onehot_env, algorithm="A2C", n_envs=2)
    s = a2c.train("c1", None, 200, seed=0)
    assert a2c.steps(s) >= 200 and a2c.action_probs(s, onehot_observations()[:5]).shape == (5, 3)
    from stable_baselines3 import DQN

    dqn = SB3Trainer(onehot_env, algorithm=DQN, n_envs=2, buffer_size=1000, learning_starts=50)
    s = dqn.train("c1", None, 200, seed=0)
    table = dqn.action_probs(s, onehot_observations())
    assert set(np.unique(table)) <= {0.0, 1.0} and np.all(table.sum(axis=1) == 1.0)  # the greedy action
    greedy, _ = s.model.predict(onehot_observations(), deterministic=True)  # SB3's own choice, state by state
    assert np.array_equal(table.argmax(axis=1), greedy)
    # the exact success of the greedy table (0.0015 here) against dynamic programming written in the tests
    assert exact(table, "c1") == pytest.approx(subsystem_infimum(LAYOUT, table, "c1"), rel=1e-9, abs=1e-12)
    with pytest.raises(ValueError, match="unknown Stable-Baselines3 algorithm"):
        SB3Trainer(onehot_env, algorithm="NotAnAlgorithm")
    with pytest.raises(ValueError, match="n_envs"):
        SB3Trainer(onehot_env, n_envs=0)


def test_cnn_policy_on_image_observations():
    """CnnPolicy passes through: MiniGrid's rgb render (40 x 40 x 3 at tile size 2), channel-last observations."""

    def rgb_env(subsystem):
        return LabyrinthEnv(LAYOUT, subsystem, observation="rgb", tile_size=2)

    t = SB3Trainer(rgb_env, policy="CnnPolicy", n_envs=2, n_steps=32, batch_size=32, n_epochs=1)
    s = t.train("c0", None, 64, seed=0)
    assert t.steps(s) == 64
    env = rgb_env("c0")
    obs = np.stack([env.reset(options={"state": st})[0] for st in [(1, 1, 0), (2, 3, 1), (4, 4, 3)]])
    assert obs.shape == (3, 40, 40, 3) and obs.dtype == np.uint8
    p = t.action_probs(s, obs)
    assert p.shape == (3, 3) and np.allclose(p.sum(axis=1), 1.0)

    # the same probabilities from SB3's evaluate_actions on the images transposed as VecTransposeImage does
    def sb3_probs(images_chw):
        x = torch.as_tensor(images_chw)
        with torch.no_grad():
            return np.stack(
                [s.model.policy.evaluate_actions(x, torch.full((3,), a))[1].exp().numpy() for a in range(3)], 1
            )

    np.testing.assert_allclose(p, sb3_probs(obs.transpose(0, 3, 1, 2)), rtol=1e-5, atol=1e-7)
    # negative control: the images transposed the wrong way (x and y swapped) give other probabilities
    assert np.abs(p - sb3_probs(obs.transpose(0, 3, 2, 1))).max() > 1e-4  # 9e-4 here


def test_module_imports_without_torch_and_errors_clearly(monkeypatch):
    code = "import sys, vcrl.learn.sb3; assert 'torch' not in sys.modules and 'stable_baselines3' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)
    monkeypatch.setitem(sys.modules, "stable_baselines3", None)  # as if the extra were not installed
    with pytest.raises(ImportError, match=r"vcrl\[sb3\]"):
        SB3Trainer(onehot_env)
