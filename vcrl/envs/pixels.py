"""Egocentric image observations (the paper's Section 6.2): MiniGrid's own renderer, tabulated per state.

The agent sees its `view_size` x `view_size` egocentric view (7 x 7 by default,
MiniGrid's `agent_view_size`), rendered by MiniGrid at `tile_size` pixels per
cell: an RGB image of (view_size * tile_size)^2 pixels, uint8, channel last.

The image is a deterministic function of the tabular state (x, y, d), so it is
rendered once per state into a table `images[i]` of shape (N_states, H, W, 3),
in the order of `tabular_model(layout).states`.  The JAX environment returns
images by lookup (`images[state_index(state)]`), and a vision policy induces a
policy over tabular states by applying the network to `images`: exact
verification (sigma_c, sigma*, composite success, Theorem 1) is unchanged.

The picture is MiniGrid's `get_frame(agent_pov=True)` (`get_pov_render`, what
`minigrid.wrappers.RGBImgPartialObsWrapper` returns): the cells of MiniGrid's
partial observation `gen_obs_grid()`, the agent at the bottom centre facing
up, visible cells highlighted.  With `see_through_walls=False` (MiniGrid's
default and the authors' setting) walls occlude: MiniGrid empties the cells
the agent cannot see, so they are drawn black.  This is the same picture as
the authors' `PixelMaze` (the encoded `gen_obs()['image']`, decoded and
rendered at the tile size); a test checks both, for every state.
The agent's own cell is drawn empty under the agent (MiniGrid removes it from
the view), so a lava state and the floor state beside it may look alike; lava
is absorbing, so what a policy does there never matters.

Resolutions: the Nature CNN (8x8/4, 4x4/2, 3x3/1, valid padding) needs inputs
of at least 36 x 36, so with a 7 x 7 view the smallest tile is 6 (42 x 42),
the default here (measured to keep a whole `vcrl run labyrinth-pixels` on a
2-core CPU within the time goal, see benchmarks/bench_pixels.py).  The paper's
exact configuration is `PAPER_PIXELS`: tile 20, 140 x 140.
"""

from __future__ import annotations

import os

from vcrl.jaxsetup import jax_defaults

os.environ.update(jax_defaults())  # before JAX is imported: the CPU, and the compilation cache

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from gymnasium import spaces
from minigrid.minigrid_env import MiniGridEnv

from vcrl.envs import jax_env as je
from vcrl.envs.layout import Layout, load_layout
from vcrl.envs.minigrid_env import LabyrinthEnv
from vcrl.fields import from_mapping

DEFAULT_TILE_SIZE = 6
NATURE_CNN_MIN_SIDE = 36  # 8x8/4 -> 4x4/2 -> 3x3/1 with valid padding leaves >= 1 x 1 only from 36 pixels on


@dataclass(frozen=True)
class PixelConfig:
    """How the egocentric view is rendered: tile size (pixels per cell), view size (cells, odd), occlusion."""

    tile_size: int = DEFAULT_TILE_SIZE
    view_size: int = 7
    see_through_walls: bool = False

    def __post_init__(self):
        for name, low in (("tile_size", 1), ("view_size", 3)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < low:
                raise ValueError(f"{name} must be an integer >= {low}, got {v!r}")
        if self.view_size % 2 == 0:
            raise ValueError(f"view_size must be odd (MiniGrid's agent_view_size), got {self.view_size}")
        if not isinstance(self.see_through_walls, bool):
            raise ValueError(f"see_through_walls must be true or false, got {self.see_through_walls!r}")

    @property
    def side(self) -> int:
        return self.view_size * self.tile_size

    @property
    def image_shape(self) -> tuple[int, int, int]:
        """(H, W, 3): channel last, as MiniGrid renders and SB3's CnnPolicy expects."""
        return self.side, self.side, 3

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict | PixelConfig | None) -> PixelConfig:
        if data is None:
            return cls()
        if isinstance(data, PixelConfig):
            return data
        return from_mapping(cls, data, "pixels settings")

    def check_cnn(self) -> None:
        """The Nature CNN's valid convolutions need >= 36 pixels per side."""
        if self.side < NATURE_CNN_MIN_SIDE:
            smallest = -(-NATURE_CNN_MIN_SIDE // self.view_size)
            raise ValueError(
                f"a {self.side} x {self.side} image (view {self.view_size} x tile {self.tile_size}) is too small for the "
                f"Nature CNN, which needs at least {NATURE_CNN_MIN_SIDE} x {NATURE_CNN_MIN_SIDE}: use tile_size >= {smallest}"
            )


#: The paper's Section 6.2 setting: 7 x 7 view, MiniGrid tile size 20, 140 x 140 RGB; walls occlude.
PAPER_PIXELS = PixelConfig(tile_size=20, view_size=7, see_through_walls=False)


# -- the MiniGrid environment with image observations ----------------------------------------


class PixelLabyrinthEnv(LabyrinthEnv):
    """`LabyrinthEnv` whose observation is the agent's egocentric RGB view, (H, W, 3) uint8.

    Dynamics, slip, reward and termination are LabyrinthEnv's.  With `images`
    (the table of `pixel_table`) observations are looked up by state (fast);
    without, MiniGrid renders them live at every reset and step.

        env = PixelLabyrinthEnv("labyrinth", "c4", pixels={"tile_size": 20})
        obs, info = env.reset(seed=0)      # obs: (140, 140, 3) uint8
    """

    def __init__(self, layout="labyrinth", subsystem=None, *, pixels=None, images=None, **kwargs):
        cfg = PixelConfig.from_dict(pixels)
        if "observation" in kwargs:
            raise TypeError("PixelLabyrinthEnv's observation is always the egocentric image")
        super().__init__(layout, subsystem, observation="state", **kwargs)
        self.pixels = cfg
        self.observation = "pixels"
        self.agent_view_size = cfg.view_size
        self.see_through_walls = cfg.see_through_walls
        self.observation_space = spaces.Box(0, 255, cfg.image_shape, np.uint8)
        if images is not None:
            images = np.asarray(images)
            want = (len(self.layout.states), *cfg.image_shape)
            if images.shape != want or images.dtype != np.uint8:
                raise ValueError(f"images must be uint8 of shape {want}, got {images.dtype} {images.shape}")
        self.images = images

    def egocentric_view(self) -> np.ndarray:
        """MiniGrid's live rendering of the current egocentric view: `get_frame(agent_pov=True)`."""
        return MiniGridEnv.get_frame(self, tile_size=self.pixels.tile_size, agent_pov=True)

    def gen_obs(self) -> Any:
        if self.images is not None:
            return self.images[self._index[self.state]].copy()
        return self.egocentric_view()


# -- the table of images, one per tabular state --------------------------------------------------


def render_table(layout: Layout | str | Path, pixels: PixelConfig | dict | None = None) -> np.ndarray:
    """MiniGrid's rendering of every state's egocentric view: (N_states, H, W, 3) uint8, in `layout.states` order."""
    lay = load_layout(layout)
    cfg = PixelConfig.from_dict(pixels)
    env = PixelLabyrinthEnv(lay, None, pixels=cfg)
    env.reset(seed=0)
    out = np.empty((len(lay.states), *cfg.image_shape), dtype=np.uint8)
    for i, s in enumerate(lay.states):
        env.set_state(s)
        out[i] = env.egocentric_view()
    env.close()
    out.setflags(write=False)
    return out


_TABLES: dict[tuple, np.ndarray] = {}


def pixel_table(layout: Layout | str | Path, pixels: PixelConfig | dict | None = None) -> np.ndarray:
    """`render_table`, cached per (map, pixel settings): read-only, shared by every subsystem.

    The view depends only on the map (walls, doors, lava, goal cells), not on
    slip or subsystems.  The cache keeps the last few tables.
    """
    lay = load_layout(layout)
    cfg = PixelConfig.from_dict(pixels)
    key = (lay.rows, cfg)
    if key not in _TABLES:
        while len(_TABLES) >= 4:
            _TABLES.pop(next(iter(_TABLES)))
        _TABLES[key] = render_table(lay, cfg)
    return _TABLES[key]


# -- the functional JAX environment with image features -----------------------------------------


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class PixelParams:
    """`EnvParams` of one subsystem plus the image table (N_states, H, W, 3) uint8, shared by all subsystems."""

    env: je.EnvParams
    images: jax.Array


def make_pixel_params(
    layout: Layout | str | Path,
    subsystem: str | None = None,
    images: np.ndarray | None = None,
    pixels: PixelConfig | dict | None = None,
    **kwargs,
) -> PixelParams:
    """The JAX environment's arrays of one subsystem, with the image table (`pixel_table` unless given)."""
    lay = load_layout(layout)
    if images is None:
        images = pixel_table(lay, pixels)
    return PixelParams(je.make_params(lay, subsystem, **kwargs), jnp.asarray(images))


def observe_pixels(state, params: PixelParams):
    """The egocentric image of a state (or a batch of states), by lookup: uint8 (..., H, W, 3)."""
    return params.images[params.env.state_index[state.x, state.y, state.d]]


def pixel_reset(key, params: PixelParams):
    state, _ = je.reset(key, params.env)
    return state, observe_pixels(state, params)


def pixel_step(key, state, action, params: PixelParams):
    out = je.step(key, state, action, params.env)
    return out._replace(obs=observe_pixels(out.state, params))


def pixel_start(row, params: PixelParams):
    return je.EnvState(row[0], row[1], row[2], jnp.zeros((), jnp.int32))
