"""Vision policies on egocentric images, verified exactly: the CNN induces a policy over tabular states.

- vcrl's PPO with the Nature CNN, trained briefly on the two-rooms layout: its
  policy table is the network applied to every state's rendered image (and to
  MiniGrid's live rendering), and Theorem 1 holds on the composition: the
  exact composite success >= the HLM value with p_c = inf_s sigma_c(s).
- SB3's CnnPolicy through the SB3 adapter on the same images.
- `vcrl run` with image observations: configuration, a tiny real run, verify.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import yaml

pytest.importorskip("minigrid")
pytest.importorskip("jax")

from reach_oracle import subsystem_infimum
from test_icrl_common import ROUTES, check_run, jax_cache, read_summary, run_vcrl  # noqa: F401

from vcrl.envs.layout import load_layout
from vcrl.envs.pixels import PixelConfig, PixelLabyrinthEnv, pixel_table
from vcrl.envs.tabular import tabular_model

TWO_ROOMS = "tests/data/two-rooms.yaml"
SMALL_PPO = {"n_envs": 8, "n_steps": 32, "n_epochs": 2, "minibatch_size": 128}  # 2 minibatches: a short compile


def test_cnn_policy_table_is_the_network_on_the_images_and_theorem1_holds():
    from vcrl.backends import LabyrinthBackend
    from vcrl.hlm import build_hlm, max_reach

    be = LabyrinthBackend(TWO_ROOMS, observation="pixels", ppo=SMALL_PPO)
    assert be.trainer.algo.config.network == "cnn" and be.pixels == PixelConfig().to_dict()
    images = np.asarray(be.trainer.features)
    np.testing.assert_array_equal(images, pixel_table(be.layout, PixelConfig()))
    policies = {}
    for k, name in enumerate(("a", "b")):
        policies[name] = be.train(name, None, 4096, seed=k)
        assert be.steps(policies[name]) >= 4096

    # the table is the CNN on each state's image: in any batch, and on MiniGrid's live rendering
    table = be.table("a", policies["a"])
    assert table.shape == (be.mdp.n_states, 3)
    np.testing.assert_allclose(table.sum(axis=1), 1.0, atol=1e-12)
    direct = be.trainer.algo.action_probs(policies["a"].params, images)
    np.testing.assert_allclose(table, direct, atol=1e-5)
    env = PixelLabyrinthEnv(be.layout, "a")  # MiniGrid renders every view live
    live = np.stack([env.reset(seed=0, options={"state": s})[0] for s in be.mdp.states])
    np.testing.assert_allclose(table, be.trainer.algo.action_probs(policies["a"].params, live), atol=1e-5)
    assert len(images) > 128  # table() ran the CNN in two batches of 128, the second one padded
    # a vision policy cannot tell states apart that look alike: equal images, equal rows
    flat = images.reshape(len(images), -1)
    _, first, inverse = np.unique(flat, axis=0, return_index=True, return_inverse=True)
    assert len(first) < len(images)
    np.testing.assert_allclose(table, table[first[inverse.ravel()]], atol=1e-6)
    assert not np.allclose(table, 1 / 3, atol=1e-3)  # it learned something

    # Theorem 1 on the composition of the two vision policies, route a -> b
    from vcrl.verify import composite_success, subsystem_success

    sigma = {
        n: subsystem_success(be.mdp, be.spec.subsystem(n), be.table(n, policies.get(n))).infimum for n in be.spec.names
    }
    assert sigma["a"] > 0.2 and sigma["b"] > 0.2
    hlm = build_hlm(be.spec.with_estimates(sigma))
    plan = max_reach(hlm, hlm.lower)
    assert plan.value > 0 and tuple(plan.path) == ("a", "b")  # the layout's only route
    exact = composite_success(be.mdp, hlm, plan.policy, {n: be.table(n, policies.get(n)) for n in hlm.names})
    assert exact >= plan.value - 1e-9
    assert exact == pytest.approx(sigma["a"] * sigma["b"], abs=1e-9)  # one entry state each: a product

    # saving and loading a CNN policy gives the same table
    import tempfile
    from pathlib import Path

    with tempfile.TemporaryDirectory() as d:
        be.save("a", policies["a"], Path(d) / "a.npz", {})
        again = be.load("a", Path(d) / "a.npz")
    np.testing.assert_allclose(be.table("a", again), table, atol=1e-12)


def test_sb3_cnn_policy_on_the_same_images():
    pytest.importorskip("stable_baselines3")
    from stable_baselines3.common.vec_env import VecTransposeImage

    from vcrl.learn.sb3 import SB3Trainer
    from vcrl.verify import subsystem_success

    lay = load_layout(TWO_ROOMS)
    images = pixel_table(lay, PixelConfig())
    trainer = SB3Trainer(
        lambda c: PixelLabyrinthEnv(lay, c, images=images),
        policy="CnnPolicy",
        n_envs=2,
        n_steps=64,
        batch_size=64,
        n_epochs=1,
    )
    state = trainer.train("a", None, 256, seed=0)
    assert trainer.steps(state) >= 256
    assert isinstance(state.model.get_env(), VecTransposeImage)  # HxWxC uint8 -> CxHxW for torch
    assert state.model.observation_space.shape == (3, 42, 42)
    extractor = state.model.policy.features_extractor
    assert type(extractor).__name__ == "NatureCNN" and extractor.features_dim == 512
    table = trainer.action_probs(state, np.array(images))  # channel-last images, as the environment returns them
    assert table.shape == (len(lay.states), 3)
    np.testing.assert_allclose(table.sum(axis=1), 1.0, atol=1e-12)
    result = subsystem_success(tabular_model(lay), lay.subsystem("a"), table)
    # the exact success of the CNN's table against dynamic programming written in the tests
    assert result.infimum == pytest.approx(subsystem_infimum(lay, table, "a"), rel=1e-9, abs=1e-12)


def test_run_configuration_with_pixels():
    from vcrl import experiment
    from vcrl.experiment import ConfigError

    cfg = experiment.resolve("labyrinth-pixels", {}, 0, None)
    assert cfg["preset"] == "labyrinth-pixels" and cfg["layout"]["name"] == "labyrinth"
    assert cfg["env"] == {
        "observation": "pixels",
        "pixels": {"tile_size": 6, "view_size": 7, "see_through_walls": False},
    }
    assert cfg["ppo"]["network"] == "cnn"
    assert experiment.default_out(cfg).name.startswith("labyrinth-pixels-seed0-")
    backend, _ = experiment.build(yaml.safe_load(yaml.safe_dump(cfg)))  # as read back from config.yaml
    assert backend.observation == "pixels" and backend.trainer.pixel_config == PixelConfig()

    paper = experiment.resolve("labyrinth-pixels", {"env": {"pixels": {"tile_size": 20}}}, 0, None)
    assert paper["env"]["pixels"]["tile_size"] == 20
    user = experiment.with_env({}, None, 8)
    assert experiment.resolve(TWO_ROOMS, user, 0, None)["env"]["pixels"]["tile_size"] == 8
    assert experiment.resolve("labyrinth", {}, 0, None)["ppo"]["network"] == "mlp"
    for bad, msg in [
        ({"env": {"observation": "pixels", "pixels": {"tile_size": 5}}}, "too small for the Nature CNN"),
        ({"env": {"observation": "pixels", "pixels": {"zoom": 2}}}, "unknown pixels settings"),
        ({"env": {"observation": "pixels"}, "ppo": {"network": "mlp"}}, "need ppo network: cnn"),
        ({"env": {"pixels": {"tile_size": 6}}}, "need env observation: pixels"),
        ({"ppo": {"network": "cnn"}}, "needs image observations"),
    ]:
        with pytest.raises(ConfigError, match=msg):
            experiment.resolve(TWO_ROOMS, bad, 0, None)


def expected_status(s: dict, routes, budget: int) -> str:
    """The loop's stopping rule, recomputed from the summary's numbers (not the loop's decision).

    satisfied: the guarantee reaches 1 - delta; else infeasible: on every route the product of the
    upper bounds stays below 1 - delta (a capped subsystem's bound is its certified value, an uncapped
    one's its capability bound sigma*); else the budget is spent, to the last step.
    """
    target = 1 - s["delta"]
    if s["guaranteed_success"] >= target:
        return "satisfied"
    subs = s["subsystems"]
    upper = {n: min(v["lower_bound"], v["optimal"]) if v["capped"] else v["optimal"] for n, v in subs.items()}
    if all(math.prod(upper[n] for n in route) < target for route in routes):
        return "infeasible"
    assert s["total_steps"] == budget, "neither satisfied nor infeasible, yet stopped before the budget"
    return "budget_exhausted"


def test_cli_run_with_image_observations(tmp_path, jax_cache):  # noqa: F811
    config = tmp_path / "small.yaml"
    config.write_text(
        yaml.safe_dump(
            {"ppo": SMALL_PPO, "loop": {"n_train": 2048, "n_max": 2048, "rollouts": 100, "estimate_rollouts": 100}}
        )
    )
    out = tmp_path / "run"
    r = run_vcrl("run", TWO_ROOMS, "--tile-size", "6", "--config", config, "--out", out, "--json", env=jax_cache)
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout)
    assert summary == read_summary(out)
    check_run(out, routes=ROUTES["two-rooms"], rollouts=100, n_train=2048, n_max=2048)  # the loop's invariants
    assert summary["status"] == expected_status(summary, ROUTES["two-rooms"], budget=12 * 2048)
    assert summary["exact_success"] >= summary["guaranteed_success"] - 1e-9  # Theorem 1
    saved = yaml.safe_load((out / "config.yaml").read_text())
    assert saved["env"]["observation"] == "pixels" and saved["ppo"]["network"] == "cnn"
    assert (out / "plots" / "views.png").is_file()
    assert "Egocentric image observations" in (out / "report.html").read_text()
    v = run_vcrl("verify", out, "--json", env=jax_cache)  # rebuilt from config.yaml: the same vision policies
    assert v.returncode == 0, v.stderr
    ver = json.loads(v.stdout)
    assert ver["theorem1_holds"]
    for s in ver["subsystems"].values():
        assert s["trained"] == (s["steps"] > 0)
        if s["trained"]:  # the saved vision policy is the one the loop verified
            assert s["exact"] == pytest.approx(s["recorded_exact"], abs=1e-6)
        else:  # never trained, never estimated
            assert s["recorded_exact"] is None


def test_monolithic_baseline_with_image_observations():
    from vcrl import experiment

    user = {"env": {"observation": "pixels"}, "ppo": SMALL_PPO, "loop": {"n_train": 1024}}
    out = experiment.monolithic(TWO_ROOMS, user, 0, 2048, None)
    steps = [n for n, _ in out["curve"]]
    assert steps == sorted(steps) and steps[-1] == out["total_steps"] and all(n % 1024 == 0 for n in steps)
    assert out["exact_success"] == out["curve"][-1][1]  # the last check is the reported success
    satisfied = out["exact_success"] >= 1 - out["delta"]
    assert out["status"] == ("satisfied" if satisfied else "budget_exhausted")
    assert satisfied or out["total_steps"] == 2048  # it stops only when satisfied or at the bound
    assert all(s < 1 - out["delta"] for _, s in out["curve"][:-1])  # never ran past a satisfied check
