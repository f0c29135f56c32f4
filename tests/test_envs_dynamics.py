"""One dynamics, three implementations: the tabular model, MiniGrid and JAX agree exactly.

The full transition function is extracted from MiniGrid (set each state, apply
each action under every slip outcome, i.e. every action that can actually
happen) and from JAX (the same, vmapped), weighted by the slip matrix (written
here from the conventions' definitions), and compared with the layout's tabular
model to 1e-12, for both slip conventions, on the built-in labyrinth, a user
layout file and random layouts; a few rows are also written out by hand.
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
from vcrl.envs.layout import LAVA, WALL, Layout, layout_from_dict, load_layout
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


def hand_slip(p: float, convention: str) -> np.ndarray:
    """slip[a, b] from the conventions' definitions, element by element (not vcrl's slip_matrix).

    paper: the chosen action happens w.p. 1 - p, each of the other two w.p. p / 2.
    uniform: w.p. p the action is redrawn uniformly from all three, so the chosen one happens
    w.p. 1 - p + p / 3 and each other one w.p. p / 3.
    """
    stay, other = {"paper": (1 - p, p / 2), "uniform": (1 - p + p / 3, p / 3)}[convention]
    return np.array([[stay if a == b else other for b in range(3)] for a in range(3)])


def table_from(layout: Layout, outcomes: dict, convention: str | None = None) -> np.ndarray:
    """P[s, a, s'] = sum over happening actions b of slip[a, b] * [outcome of (s, b) is s']."""
    idx = {s: i for i, s in enumerate(layout.states)}
    slip = hand_slip(layout.slip, convention or layout.convention)
    p = np.zeros((len(idx), 3, len(idx)))
    for (s, b), (nxt, *_) in outcomes.items():
        p[idx[s], :, idx[nxt]] += slip[:, b]
    return p


def test_slip_matrix_values():
    assert np.array_equal(slip_matrix(0.1, "paper"), [[0.9, 0.05, 0.05], [0.05, 0.9, 0.05], [0.05, 0.05, 0.9]])
    u = slip_matrix(0.1, "uniform")
    assert np.allclose(np.diag(u), 0.9 + 0.1 / 3, atol=1e-15) and np.allclose(u[0, 1:], 0.1 / 3, atol=1e-15)
    # by hand at p = 0.3: paper 0.7 stays, 0.15 to each other; uniform 0.7 + 0.1 = 0.8 stays, 0.1 each other
    np.testing.assert_allclose(
        slip_matrix(0.3, "paper"), [[0.7, 0.15, 0.15], [0.15, 0.7, 0.15], [0.15, 0.15, 0.7]], rtol=0, atol=1e-15
    )
    np.testing.assert_allclose(
        slip_matrix(0.3, "uniform"), [[0.8, 0.1, 0.1], [0.1, 0.8, 0.1], [0.1, 0.1, 0.8]], rtol=0, atol=1e-15
    )
    for p in (0.0, 0.2, 0.35, 1.0):  # every slip the layouts below use, against the definitions
        for conv in ("paper", "uniform"):
            np.testing.assert_allclose(slip_matrix(p, conv), hand_slip(p, conv), rtol=0, atol=1e-15)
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
        # negative control: the same outcomes weighted by the other convention's slip are far from the model
        other = {"paper": "uniform", "uniform": "paper"}[lay.convention]
        assert np.abs(table_from(lay, minigrid_outcomes(lay), other) - ref).max() > 0.01


def test_hand_computed_transitions(user_layout):
    """A few rows of P written out by hand (slip 0.2, paper: 0.8 for the chosen action, 0.1 for each other).

    Actions 0 left (d - 1), 1 right (d + 1), 2 forward; directions 0 E, 1 S, 2 W, 3 N.  In the map
    (3, 1) has a wall to the east, (2, 2) is lava, (4, 2) is a door.
    """
    lay = user_layout
    assert lay.cells[4, 1] == WALL and lay.cells[2, 2] == LAVA and lay.rows[2][4] == "D"
    hand = {
        # forward into the wall: nothing moves (0.8); slips turn north (left) or south (right)
        ((3, 1, 0), 2): {(3, 1, 0): 0.8, (3, 1, 3): 0.1, (3, 1, 1): 0.1},
        # forward into lava
        ((1, 2, 0), 2): {(2, 2, 0): 0.8, (1, 2, 3): 0.1, (1, 2, 1): 0.1},
        # turn left in front of the door; a forward slip goes through it
        ((3, 2, 0), 0): {(3, 2, 3): 0.8, (3, 2, 1): 0.1, (4, 2, 0): 0.1},
        # lava absorbs whatever is chosen
        ((2, 2, 1), 0): {(2, 2, 1): 1.0},
        ((2, 2, 1), 2): {(2, 2, 1): 1.0},
    }
    idx = {s: i for i, s in enumerate(lay.states)}
    tables = {
        "tabular": dense(tabular_model(lay)),
        "minigrid": table_from(lay, minigrid_outcomes(lay)),
        "jax": table_from(lay, jax_outcomes(lay)),
    }
    for name, P in tables.items():
        for (s, a), row in hand.items():
            want = np.zeros(len(idx))
            for t, q in row.items():
                want[idx[t]] += q
            np.testing.assert_allclose(P[idx[s], a], want, rtol=0, atol=1e-12, err_msg=f"{name} {s} {a}")


def test_env_slip_tables_are_the_layouts(user_layout):
    for lay in layouts(user_layout):
        exact = hand_slip(lay.slip, lay.convention)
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
    outcomes = minigrid_outcomes(user_layout, "left")
    from_lava = [(s, o) for (s, _), o in outcomes.items() if s in lava]
    into_lava = [(s, o) for (s, _), o in outcomes.items() if s not in lava and o[0] in lava]
    assert len(from_lava) == 3 * len(lava) and into_lava  # both kinds of step are really checked
    for s, (nxt, r, term, _) in from_lava:
        assert nxt == s and term and r == 0.0
    for _, (_, r, term, _) in into_lava:
        assert term and r == 0.0
    # and only lava ends an episode without reward here (the exit set is rewarded)
    assert all(o[0] in lava or o[1] == 1.0 for o in outcomes.values() if o[2])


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
