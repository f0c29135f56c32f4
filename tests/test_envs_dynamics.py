"""One dynamics, three implementations: the tabular model, MiniGrid and JAX agree exactly.

The full transition function is extracted from MiniGrid (set each state, apply
each action under every slip outcome, i.e. every action that can actually
happen) and from JAX (the same, vmapped), weighted by the slip matrix, and
compared with the layout's tabular model to 1e-12, for both slip conventions,
on the built-in labyrinth, a user layout file and random layouts.
"""

from __future__ import annotations

from dataclasses import replace

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from vcrl.envs.jax_env import EnvState, make_params, step_executed
from vcrl.envs.layout import Layout, layout_from_dict, load_layout
from vcrl.envs.minigrid_env import LabyrinthEnv
from vcrl.envs.tabular import slip_matrix, tabular_model

USER_LAYOUT = """\
name: two-floors
map: |
  #########
  #S..#...#
  #.L.D.L.#
  #...#...#
  ##D###D##
  #..L...G#
  #########
slip: {probability: 0.2, convention: paper}
horizon: 30
subsystems:
  - {name: left,   entry: start,    exit: [[4, 2, 0]]}
  - {name: right,  entry: [[4, 2]], exit: [[6, 4, 1]]}
  - {name: down,   entry: start,    exit: [[2, 4, 1]]}
  - {name: bottom, entry: [[2, 4, 1]], exit: target, horizon: 12}
  - {name: last,   entry: [[6, 4, 1]], exit: target}
"""


@pytest.fixture(scope="module")
def user_layout(tmp_path_factory) -> Layout:
    path = tmp_path_factory.mktemp("layouts") / "two-floors.yaml"
    path.write_text(USER_LAYOUT)
    return load_layout(path)


def layouts(user: Layout) -> list[Layout]:
    lab = load_layout("labyrinth")
    return [
        lab,
        replace(lab, convention="uniform"),
        user,
        replace(user, convention="uniform", slip=0.35),
    ]


def dense(mdp) -> np.ndarray:
    """P[s, a, s'] of a TabularMDP."""
    n, a, _ = mdp.next_states.shape
    p = np.zeros((n, a, n))
    for k in range(mdp.next_states.shape[2]):
        np.add.at(p, (np.arange(n)[:, None], np.arange(a)[None, :], mdp.next_states[:, :, k]), mdp.probs[:, :, k])
    return p


def minigrid_outcomes(layout: Layout, subsystem: str | None = None, t: int = 0) -> dict:
    """(state, executed action) -> (next state, reward, terminated, truncated), from MiniGrid."""
    env = LabyrinthEnv(layout, subsystem=subsystem)
    env.reset(seed=0)
    out = {}
    for s in layout.states:
        for b in range(3):
            env.set_state(s)
            env.step_count = t
            _, r, term, trunc, info = env.step_executed(b)
            out[s, b] = (info["state"], r, term, trunc)
    return out


@jax.jit
def _jax_all(params, t):
    """step_executed on every (x, y, d) of the grid (walls included) and every executed action."""
    w, h = params.shape
    x, y, d = jnp.meshgrid(jnp.arange(w), jnp.arange(h), jnp.arange(4), indexing="ij")
    s = EnvState(x.ravel(), y.ravel(), d.ravel(), jnp.full(x.size, t, jnp.int32))
    per_state = jax.vmap(step_executed, in_axes=(None, 0, None))
    return jax.vmap(per_state, in_axes=(0, None, None))(s, jnp.arange(3), params)


def jax_outcomes(layout: Layout, subsystem: str | None = None, t: int = 0) -> dict:
    out = _jax_all(make_params(layout, subsystem), jnp.int32(t))
    ns = np.asarray(jnp.stack([out.state.x, out.state.y, out.state.d], axis=-1))
    r, term, trunc = (np.asarray(v) for v in (out.reward, out.terminated, out.truncated))
    w, h = layout.shape
    res = {}
    for s in layout.states:
        i = (s[0] * h + s[1]) * 4 + s[2]
        for b in range(3):
            res[s, b] = (tuple(int(v) for v in ns[i, b]), float(r[i, b]), bool(term[i, b]), bool(trunc[i, b]))
    return res


def table_from(layout: Layout, outcomes: dict) -> np.ndarray:
    """P[s, a, s'] = sum over happening actions b of slip[a, b] * [outcome of (s, b) is s']."""
    idx = {s: i for i, s in enumerate(layout.states)}
    slip = slip_matrix(layout.slip, layout.convention)
    p = np.zeros((len(idx), 3, len(idx)))
    for (s, b), (nxt, *_) in outcomes.items():
        p[idx[s], :, idx[nxt]] += slip[:, b]
    return p


def test_slip_matrix_values():
    assert np.array_equal(slip_matrix(0.1, "paper"), [[0.9, 0.05, 0.05], [0.05, 0.9, 0.05], [0.05, 0.05, 0.9]])
    u = slip_matrix(0.1, "uniform")
    assert np.allclose(np.diag(u), 0.9 + 0.1 / 3, atol=1e-15) and np.allclose(u[0, 1:], 0.1 / 3, atol=1e-15)
    for conv in ("paper", "uniform"):
        assert np.allclose(slip_matrix(0.3, conv).sum(axis=1), 1.0, atol=1e-15)
    assert np.array_equal(slip_matrix(0.0, "paper"), np.eye(3))
    with pytest.raises(ValueError, match="unknown slip convention"):
        slip_matrix(0.1, "gauss")


def test_three_implementations_agree(user_layout):
    for lay in layouts(user_layout):
        ref = dense(tabular_model(lay))
        mg = table_from(lay, minigrid_outcomes(lay))
        jx = table_from(lay, jax_outcomes(lay))
        assert np.abs(mg - ref).max() <= 1e-12, (lay.name, lay.convention)
        assert np.abs(jx - ref).max() <= 1e-12, (lay.name, lay.convention)
        assert np.array_equal(mg, jx)


def test_env_slip_tables_are_the_layouts(user_layout):
    for lay in layouts(user_layout):
        exact = slip_matrix(lay.slip, lay.convention)
        assert np.abs(LabyrinthEnv(lay).slip - exact).max() <= 1e-15
        assert np.abs(make_params(lay).slip - exact).max() <= 1e-7  # the JAX sampler is float32


def test_reward_and_termination_agree(user_layout):
    """Reward, lava, exit and horizon semantics: MiniGrid and JAX, every state and happening action."""
    cases = [(user_layout, c.name) for c in user_layout.subsystems] + [(user_layout, None)]
    lab = load_layout("labyrinth")
    cases += [(lab, name) for name in ("c4", "c9", "c7")] + [(lab, None)]
    for lay, name in cases:
        horizon = lay.subsystem(name).horizon if name else lay.task_horizon
        for t in (0, horizon - 1):
            mg, jx = minigrid_outcomes(lay, name, t), jax_outcomes(lay, name, t)
            assert mg == jx, (lay.name, name, t)
        exit_set = lay.subsystem(name).exit if name else lay.target
        rewarded = {nxt for nxt, r, *_ in mg.values() if r == 1.0}
        assert rewarded and rewarded <= exit_set
        assert all(term for nxt, r, term, _ in mg.values() if r == 1.0)
        assert all(trunc == (not term) for _, _, term, trunc in mg.values())  # t = horizon - 1


def test_lava_is_absorbing_and_terminal(user_layout):
    mdp = tabular_model(user_layout)
    lava = {s for s, a in zip(mdp.states, mdp.absorbing, strict=True) if a}
    assert lava == {(x, y, d) for x, y in user_layout.lava for d in range(4)}
    for (s, _), (nxt, r, term, _) in minigrid_outcomes(user_layout, "left").items():
        if s in lava:
            assert nxt == s and term and r == 0.0
        if nxt in lava:
            assert term and r == 0.0


# -- random layouts ----------------------------------------------------------------

W, H = 6, 5


@st.composite
def random_layouts(draw) -> Layout:
    cells = [(x, y) for y in range(1, H - 1) for x in range(1, W - 1)]
    chars = draw(st.lists(st.sampled_from(".#LD.."), min_size=len(cells), max_size=len(cells)))
    i, j = draw(st.lists(st.integers(0, len(cells) - 1), min_size=2, max_size=2, unique=True))
    chars[i], chars[j] = "S", "G"
    grid = [["#"] * W for _ in range(H)]
    for (x, y), c in zip(cells, chars, strict=True):
        grid[y][x] = c
    return layout_from_dict(
        {
            "map": ["".join(r) for r in grid],
            "slip": {
                "probability": draw(st.sampled_from([0.0, 0.1, 0.25, 1.0])),
                "convention": draw(st.sampled_from(["paper", "uniform"])),
            },
            "start_direction": draw(st.integers(0, 3)),
            "horizon": draw(st.integers(1, 5)),
            "subsystems": [{"name": "go", "entry": "start", "exit": "target"}],
        }
    )


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(random_layouts())
def test_random_layouts_agree(lay):
    ref = dense(tabular_model(lay))
    mg_out, jx_out = minigrid_outcomes(lay, "go"), jax_outcomes(lay, "go")
    assert mg_out == jx_out
    assert np.abs(table_from(lay, mg_out) - ref).max() <= 1e-12
