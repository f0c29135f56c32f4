"""Egocentric image observations (vcrl.envs.pixels): the image table against MiniGrid's live rendering,
the JAX lookup against MiniGrid's dynamics, the fast convolution against flax's, settings.

The oracles are MiniGrid itself: its live `get_frame(agent_pov=True)` after
`reset` / `step` in a real MiniGrid environment, and the authors' path (the
encoded partial observation `gen_obs()['image']`, decoded by `Grid.decode`
and rendered with `Grid.render`), for every state of the labyrinth.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

pytest.importorskip("minigrid")
pytest.importorskip("jax")

import jax
import jax.numpy as jnp
from minigrid.core.grid import Grid
from minigrid.minigrid_env import MiniGridEnv

from vcrl.envs import jax_env as je
from vcrl.envs.layout import LAVA, load_layout
from vcrl.envs.pixels import (
    PAPER_PIXELS,
    PixelConfig,
    PixelLabyrinthEnv,
    make_pixel_params,
    observe_pixels,
    pixel_table,
    render_table,
)
from vcrl.learn.ppo import valid_conv

TWO_ROOMS = "tests/data/two-rooms.yaml"


def _authors_render(env, cfg: PixelConfig) -> np.ndarray:
    """The authors' PixelMaze observation: MiniGrid's encoded partial view, decoded and rendered at the tile size."""
    grid, vis = Grid.decode(MiniGridEnv.gen_obs(env)["image"])
    v = cfg.view_size
    return grid.render(cfg.tile_size, agent_pos=(v // 2, v - 1), agent_dir=3, highlight_mask=vis)


@pytest.mark.parametrize(
    "layout, cfg",
    [
        ("labyrinth", PixelConfig()),  # the default: tile 6, 42 x 42
        (TWO_ROOMS, PAPER_PIXELS),  # the paper's resolution: tile 20, 140 x 140
        (TWO_ROOMS, PixelConfig(tile_size=4, view_size=5, see_through_walls=True)),
    ],
    ids=["default", "paper", "see-through"],
)
def test_table_equals_minigrid_live_rendering_for_every_state(layout, cfg):
    lay = load_layout(layout)
    table = pixel_table(lay, cfg)
    assert table.shape == (len(lay.states), cfg.side, cfg.side, 3) and table.dtype == np.uint8
    assert not table.flags.writeable
    env = PixelLabyrinthEnv(lay, None, pixels=cfg)  # no table: every observation is rendered live
    assert env.observation_space.shape == cfg.image_shape
    cross_check = cfg.tile_size <= 6  # the other two render paths too (rendering 140 x 140 three times is slow)
    for i, s in enumerate(lay.states):
        obs, info = env.reset(seed=i, options={"state": s})
        assert info["state"] == s
        np.testing.assert_array_equal(obs, table[i], err_msg=f"state {s}")
        if cross_check:
            np.testing.assert_array_equal(env.get_frame(tile_size=cfg.tile_size, agent_pov=True), table[i])
            np.testing.assert_array_equal(_authors_render(env, cfg), table[i], err_msg=f"state {s}")
    # the view is egocentric and local: states differ, and the agent is drawn at the bottom centre
    assert len(np.unique(table.reshape(len(table), -1), axis=0)) > len(table) // 3
    t, v = cfg.tile_size, cfg.view_size
    agent_tile = table[:, (v - 1) * t :, (v // 2) * t : (v // 2 + 1) * t]
    assert (agent_tile[..., 0] > 200).any(axis=(1, 2)).all()  # MiniGrid's red agent triangle


def test_walls_occlude_by_default():
    """MiniGrid's default (and the authors'): cells behind walls are unseen, drawn black, unlike see-through views."""
    lay = load_layout("labyrinth")
    occluded = pixel_table(lay, PixelConfig(tile_size=6))
    seen = render_table(lay, PixelConfig(tile_size=6, see_through_walls=True))
    i = lay.states.index((1, 1, 0))  # the start room's corner: the wall to the north hides what lies beyond
    assert not np.array_equal(occluded[i], seen[i])

    def black_tiles(img):  # unseen tiles are near-black (max 55); seen floor is 114, walls 146
        return int((img.reshape(7, 6, 7, 6, 3).max(axis=(1, 3, 4)) < 110).sum())

    # by hand: facing east from (1, 1), the 7 x 7 view spans y = -2..4; the wall row y = 0 hides the two
    # rows behind it, 2 x 7 = 14 tiles.  MiniGrid's own visibility mask (gen_obs) says the same.
    env = PixelLabyrinthEnv(lay, None, pixels=PixelConfig(tile_size=6))
    env.reset(seed=0, options={"state": (1, 1, 0)})
    _, vis = Grid.decode(MiniGridEnv.gen_obs(env)["image"])
    assert black_tiles(occluded[i]) == 2 * 7 == int((~vis).sum())
    assert black_tiles(seen[i]) == 0  # control: seeing through walls leaves nothing unseen


def test_table_lookup_follows_minigrid_dynamics_lava_included():
    """Random executed actions from random states: JAX lookup of the image == MiniGrid's live view after its step."""
    lay = load_layout("labyrinth")
    cfg = PixelConfig()
    params = make_pixel_params(lay, None, pixels=cfg)
    env = PixelLabyrinthEnv(lay, None, pixels=cfg, horizon=10_000)
    rng = np.random.default_rng(0)
    step = jax.jit(je.step_executed)
    look = jax.jit(observe_pixels)
    lava_seen = 0
    lava_room = [s for s in lay.states if lay.cells[s[0], s[1]] != LAVA and 1 <= s[0] <= 7 and 6 <= s[1] <= 14]
    for ep in range(8):
        pool = lava_room if ep % 2 else lay.states  # half the episodes start among the lava rooms
        s = pool[rng.integers(len(pool))]
        obs, _ = env.reset(seed=ep, options={"state": s})
        js = je.EnvState(*(jnp.int32(v) for v in s), jnp.int32(0))
        np.testing.assert_array_equal(np.asarray(look(js, params)), obs)
        for _ in range(60):
            a = int(rng.integers(3))
            obs, _, _, _, info = env.step_executed(a)
            out = step(js, jnp.int32(a), params.env)
            js = out.state
            s = (int(js.x), int(js.y), int(js.d))
            assert info["state"] == s
            np.testing.assert_array_equal(np.asarray(look(js, params)), obs, err_msg=f"state {s}")
            lava_seen += int(lay.cells[s[0], s[1]] == LAVA)
    assert lava_seen > 0  # absorbing lava states were visited, and looked up like any other state


def test_env_with_table_returns_the_same_observations_as_live_rendering():
    lay = load_layout(TWO_ROOMS)
    cfg = PixelConfig()
    table = pixel_table(lay, cfg)
    fast = PixelLabyrinthEnv(lay, "a", pixels=cfg, images=table)
    live = PixelLabyrinthEnv(lay, "a", pixels=cfg)
    o1, _ = fast.reset(seed=3)
    o2, _ = live.reset(seed=3)
    np.testing.assert_array_equal(o1, o2)
    for a in [2, 2, 1, 2, 0, 2, 2, 2, 1, 2]:
        r1, r2 = fast.step(a), live.step(a)
        np.testing.assert_array_equal(r1[0], r2[0])
        assert r1[1:4] == r2[1:4]
    assert o1.flags.writeable and not np.shares_memory(o1, table)  # a copy, not a view of the read-only table
    with pytest.raises(ValueError, match="images must be uint8"):
        PixelLabyrinthEnv(lay, "a", pixels=cfg, images=table[:-1])


def test_pixel_settings_are_validated():
    assert PixelConfig().image_shape == (42, 42, 3)
    assert PAPER_PIXELS.image_shape == (140, 140, 3) and not PAPER_PIXELS.see_through_walls
    assert PixelConfig.from_dict({"tile_size": 8}).to_dict() == {
        "tile_size": 8,
        "view_size": 7,
        "see_through_walls": False,
    }
    for bad, msg in [
        ({"tile_size": 0}, "tile_size"),
        ({"tile_size": 2.5}, "tile_size"),
        ({"view_size": 6}, "odd"),
        ({"view_size": 1}, "view_size"),
        ({"see_through_walls": "yes"}, "see_through_walls"),
        ({"tile": 6}, "unknown pixels settings"),
    ]:
        with pytest.raises(ValueError, match=msg):
            PixelConfig.from_dict(bad)
    with pytest.raises(ValueError, match="too small for the Nature CNN.*tile_size >= 6"):
        PixelConfig(tile_size=5).check_cnn()
    PixelConfig(tile_size=6).check_cnn()


def test_valid_conv_equals_xla_convolution():
    """ppo.valid_conv (patches + matmul, space-to-depth) is the VALID convolution, values and gradients."""
    for side, c, f, k, s in [(37, 3, 32, 8, 4), (9, 32, 64, 4, 2), (11, 4, 6, 3, 2)]:
        rng = np.random.default_rng(side)
        x = jnp.asarray(rng.normal(size=(2, side, side, c)), jnp.float32)
        w = jnp.asarray(rng.normal(size=(k, k, c, f)) / math.sqrt(k * k * c), jnp.float32)

        def ref(x, w, s=s):
            return jax.lax.conv_general_dilated(
                x, w, (s, s), "VALID", dimension_numbers=("NHWC", "HWIO", "NHWC"), precision=jax.lax.Precision.HIGHEST
            )

        def mine(x, w, s=s):
            return valid_conv(x, w, s)

        y1, y2 = jax.jit(mine)(x, w), jax.jit(ref)(x, w)
        g1 = jax.jit(jax.grad(lambda x, w: (mine(x, w) ** 2).sum(), (0, 1)))(x, w)
        g2 = jax.jit(jax.grad(lambda x, w: (ref(x, w) ** 2).sum(), (0, 1)))(x, w)
        np.testing.assert_allclose(y1, y2, rtol=1e-4, atol=1e-4)
        for a, b in zip(g1, g2):
            np.testing.assert_allclose(a, b, rtol=1e-3, atol=1e-3)
