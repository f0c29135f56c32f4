"""Shared fixtures and independent oracles for the tests.

Nothing here calls the planner or the solvers under test: the oracles below
work from the HLM's raw structure (classes, available subsystems, succ) and
from first principles (Markov-chain reach probabilities by a linear solve,
enumeration of all deterministic memoryless policies, enumeration of simple
paths by depth-first search, and a generic NLP solver per path), or from a
tabular MDP's raw (S, A, K) arrays (finite-horizon reach probabilities by a
sparse matrix recursion written here, and Storm on the PRISM export).
"""

from __future__ import annotations

import itertools
import json
import math
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest
import scipy.sparse as sp
import yaml
from scipy.optimize import minimize

REPO = Path(__file__).resolve().parent.parent
LABYRINTH_YAML = REPO / "vcrl" / "data" / "labyrinth-hlm.yaml"

LEFT = ("c0", "c4", "c5", "c9")
RIGHT = ("c1", "c3", "c8", "c10", "c11")


# ---------------------------------------------------------------- specs


def labyrinth_dict() -> dict:
    """The bundled labyrinth spec as plain data, read with PyYAML directly."""
    return yaml.safe_load(LABYRINTH_YAML.read_text())


def sub(name, entry, exit, horizon=10, **kw) -> dict:
    return {"name": name, "entry": list(entry), "exit": list(exit), "horizon": horizon, **kw}


def spec_dict(subsystems, initial="s0", target=("g",), delta=0.05) -> dict:
    return {"initial_state": initial, "target": list(target), "delta": delta, "subsystems": list(subsystems)}


def write(tmp_path: Path, data, name="spec.yaml", fmt="yaml") -> Path:
    p = tmp_path / name
    if fmt == "json":
        p.write_text(json.dumps(data, indent=2))
    elif fmt == "raw":
        p.write_text(data)
    else:
        p.write_text(yaml.safe_dump(data))
    return p


# ---------------------------------------------------------------- oracles: reach probabilities


def transition_matrix(hlm, p, rows) -> np.ndarray:
    """The Markov chain induced by a stationary meta-policy, built from the HLM's raw structure.

    rows[s] maps subsystem index -> probability; subsystem k moves to succ[k]
    w.p. p_k, else to the failure class.  Unused probability mass (a row that
    sums to less than one) also goes to the failure class.  Goal and fail are absorbing.
    """
    n = hlm.n_states
    P = np.zeros((n, n))
    for s in range(n):
        if s in (hlm.goal, hlm.fail):
            P[s, s] = 1.0
            continue
        mass = 0.0
        for k, w in rows[s].items():
            assert k in hlm.actions[s]
            P[s, int(hlm.succ[k])] += w * p[k]
            P[s, hlm.fail] += w * (1.0 - p[k])
            mass += w
        P[s, hlm.fail] += 1.0 - mass
    return P


def reach_probabilities(P: np.ndarray, goal: int) -> np.ndarray:
    """P(eventually reach `goal`) in a finite Markov chain: graph precomputation plus a dense solve."""
    n = len(P)
    can = np.zeros(n, bool)
    can[goal] = True
    changed = True
    while changed:
        changed = False
        for s in range(n):
            if not can[s] and np.any((P[s] > 0) & can):
                can[s] = changed = True
    x = np.zeros(n)
    x[goal] = 1.0
    rest = [s for s in range(n) if can[s] and s != goal]
    if rest:
        A = np.eye(len(rest)) - P[np.ix_(rest, rest)]
        b = P[rest, goal]
        x[rest] = np.linalg.solve(A, b)
    return x


def policy_values(hlm, p, rows) -> np.ndarray:
    return reach_probabilities(transition_matrix(hlm, np.asarray(p, float), rows), hlm.goal)


def deterministic_policies(hlm):
    """Every deterministic memoryless meta-policy, as per-state rows."""
    choosers = [s for s in range(hlm.n_states) if hlm.actions[s]]
    for combo in itertools.product(*(hlm.actions[s] for s in choosers)):
        rows = [{} for _ in range(hlm.n_states)]
        for s, k in zip(choosers, combo):
            rows[s] = {k: 1.0}
        yield rows


def n_deterministic_policies(hlm) -> int:
    return math.prod(len(a) for a in hlm.actions if a)


def brute_max_reach(hlm, p) -> np.ndarray:
    """Optimal reach probability of every HLM state: the best deterministic memoryless policy, per state."""
    best = np.zeros(hlm.n_states)
    for rows in deterministic_policies(hlm):
        best = np.maximum(best, policy_values(hlm, p, rows))
    return best


def bellman_max_reach(hlm, p) -> np.ndarray:
    """Optimal reach probabilities by Bellman iteration on the full MDP (succ w.p. p, fail w.p. 1 - p).

    From V = [goal] the k-th iterate is the best reach within k steps; every
    HLM action has one non-failure successor, so an optimal route is simple
    and n_states iterations are exact.
    """
    p = np.asarray(p, float)
    v = np.zeros(hlm.n_states)
    v[hlm.goal] = 1.0
    for _ in range(hlm.n_states + 1):
        new = v.copy()
        for s, acts in enumerate(hlm.actions):
            if s in (hlm.goal, hlm.fail) or not acts:
                continue
            new[s] = max(p[k] * v[int(hlm.succ[k])] + (1 - p[k]) * v[hlm.fail] for k in acts)
        if np.array_equal(new, v):
            break
        v = new
    return v


# ---------------------------------------------------------------- oracles: decomposition


def simple_routes(hlm) -> list[tuple[int, ...]]:
    """Every route from the initial class to the goal that visits no class twice (own DFS)."""
    out = []

    def dfs(s, visited, path):
        for k in hlm.actions[s]:
            t = int(hlm.succ[k])
            if t == hlm.goal:
                out.append(tuple(path + [k]))
            elif t != hlm.fail and t not in visited:
                dfs(t, visited | {t}, path + [k])

    if hlm.initial == hlm.goal:
        return [()]
    dfs(hlm.initial, {hlm.initial}, [])
    return out


def route_optimum(lower, upper, required) -> float | None:
    """min sum(p - l) s.t. prod p >= required, l <= p <= u, by SLSQP in log space; None if infeasible."""
    lower, upper = np.asarray(lower, float), np.asarray(upper, float)
    if len(lower) == 0:
        return 0.0 if required <= 1.0 else None
    if np.prod(upper) < required * (1 - 1e-12):
        return None
    if np.prod(lower) >= required:
        return 0.0
    L = math.log(required)
    lo = np.log(np.maximum(lower, 1e-12))
    hi = np.log(upper)
    res = minimize(
        lambda y: float(np.exp(y).sum()),
        x0=hi.copy(),
        jac=lambda y: np.exp(y),
        bounds=list(zip(lo, hi)),
        constraints=[{"type": "ineq", "fun": lambda y: y.sum() - L, "jac": lambda y: np.ones_like(y)}],
        method="SLSQP",
        options={"ftol": 1e-15, "maxiter": 1000},
    )
    y = np.clip(res.x, lo, hi)
    if y.sum() < L - 1e-9:  # SLSQP came back slightly infeasible: the start point is a safe answer
        y = hi
    return float(np.exp(y).sum() - lower.sum())


def brute_decomposition(hlm) -> tuple[str, float | None]:
    """Status and optimal objective of the decomposition, by enumerating simple routes."""
    lower, upper = hlm.lower, hlm.upper
    required = 1.0 - hlm.spec.task.delta
    if required <= 0:
        return "optimal", 0.0  # nothing is required: p = estimates will do
    costs = []
    for ks in simple_routes(hlm):
        ks = list(ks)
        c = route_optimum(lower[ks], upper[ks], required)
        if c is not None:
            costs.append(c)
    if not costs:
        return "infeasible", None
    return "optimal", min(costs)


# ---------------------------------------------------------------- Storm


def storm_pmax(prism_text: str) -> float:
    """Pmax=? [F "goal"] by Storm, with an exact-enough solver (policy iteration, precision 1e-12)."""
    import stormpy
    import stormpy.environments as E

    with tempfile.NamedTemporaryFile("w", suffix=".prism", delete=False) as f:
        f.write(prism_text)
        path = f.name
    try:
        prog = stormpy.parse_prism_program(path)
        props = stormpy.parse_properties('Pmax=? [F "goal"]', prog)
        model = stormpy.build_model(prog, props)
        env = E.Environment()
        mm = env.solver().min_max()
        mm.method = E.MinMaxMethod.POLICY_ITERATION
        mm.precision = E.Rational(1e-12)
        res = stormpy.model_checking(model, props[0], environment=env)
        return float(res.get_value(model.initial_states[0]))
    finally:
        Path(path).unlink(missing_ok=True)


# ---------------------------------------------------------------- oracles: tabular subtasks


def _exit_mask(mdp, exit_states) -> np.ndarray:
    """The exit set as a mask over MDP states, lava removed (lava fails even inside an exit set)."""
    mask = np.zeros(mdp.n_states, bool)
    mask[[mdp.index[s] for s in exit_states]] = True
    return mask & ~mdp.absorbing


def reach_within(mdp, policies, exit_states, horizon: int) -> np.ndarray:
    """P^s(reach the exit set within `horizon` steps | pi) for a (B, S, A) batch of policies: shape (B, S).

    From the raw (S, A, K) tables, not vcrl.verify: one block-diagonal CSR
    matrix P_pi over B x S states with one entry per (s, a, k) (repeated
    successors stay separate entries, which a matrix-vector product sums),
    and the backward recursion V_0 = 1_F, V_k = P_pi V_{k-1} + 1_F, with the
    rows of exit and lava states zeroed so that they keep 1 and 0.
    """
    pi = np.asarray(policies, dtype=float)
    if pi.ndim == 2:
        pi = pi[None]
    b_n, (n, a, k) = len(pi), mdp.next_states.shape
    exit_mask = _exit_mask(mdp, exit_states)
    transient = ~exit_mask & ~mdp.absorbing
    data = pi[:, :, :, None] * mdp.probs[None] * transient[None, :, None, None]
    cols = mdp.next_states[None].astype(np.int64) + (np.arange(b_n, dtype=np.int64) * n)[:, None, None, None]
    width = a * k
    matrix = sp.csr_matrix(
        (
            data.ravel(),
            np.ascontiguousarray(np.broadcast_to(cols, data.shape)).ravel(),
            np.arange(0, b_n * n * width + 1, width),
        ),
        shape=(b_n * n, b_n * n),
    )
    start = np.tile(exit_mask.astype(float), b_n)
    value = start
    for _ in range(int(horizon)):
        value = matrix @ value + start
    return value.reshape(b_n, n)


def storm_bounded_pmax(mdp, subtasks) -> dict:
    """sigma*(s) = Pmax=? [F<=T "exit"] by Storm on the PRISM export, for every MDP state.

    `subtasks` maps a name to (exit states, horizon) or (exit states, horizon,
    avoid states); with avoid states the property is Pmax=? [!"avoid" U<=T
    "exit"].  Lava states are left out of the exit label (lava wins) and are
    absorbing in the export. The model is built once, with the labels of
    every subtask. Returns name -> (S,) array.
    """
    import stormpy

    from vcrl.envs.export import mdp_to_prism

    lava = {mdp.states[i] for i in np.flatnonzero(mdp.absorbing)}
    labels, props = {}, {}
    for i, (name, (exit_, horizon, *rest)) in enumerate(subtasks.items()):
        avoid = set(rest[0]) if rest else set()
        labels[f"exit{i}"] = [s for s in exit_ if s not in lava and s not in avoid]
        props[name] = f'F<={int(horizon)} "exit{i}"'
        if avoid:
            labels[f"avoid{i}"] = sorted(avoid)
            props[name] = f'!"avoid{i}" U<={int(horizon)} "exit{i}"'
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "mdp.prism"
        path.write_text(mdp_to_prism(mdp, labels=labels))
        program = stormpy.parse_prism_program(str(path))
    opts = stormpy.BuilderOptions()
    opts.set_build_state_valuations(True)
    opts.set_build_all_labels()
    model = stormpy.build_model(program, options=opts)
    var = program.get_module("env").get_integer_variable("s").expression_variable
    index = np.array([model.state_valuations.get_value(sid, var) for sid in range(model.nr_states)])
    assert sorted(index) == list(range(mdp.n_states))
    out = {}
    for name, formula in props.items():
        prop = stormpy.parse_properties(f"Pmax=? [{formula}]", program)[0]
        result = stormpy.model_checking(model, prop)
        values = np.empty(mdp.n_states)
        values[index] = [result.get_value(sid) for sid in range(model.nr_states)]
        out[name] = values
    return out


def storm_caps(layout) -> dict:
    """inf over I_c of sigma*_c per subsystem of a layout (name or path), by `storm_bounded_pmax`."""
    from vcrl.envs.layout import load_layout
    from vcrl.envs.tabular import tabular_model

    lay = load_layout(layout)
    mdp, spec = tabular_model(lay), lay.spec()
    values = storm_bounded_pmax(mdp, {c.name: (c.exit, c.horizon) for c in spec.subsystems})
    return {c.name: float(min(values[c.name][mdp.index[s]] for s in c.entry)) for c in spec.subsystems}


# ---------------------------------------------------------------- CLI


def run_cli(*args, cwd=None, env=None):
    """Run `python -m vcrl.cli ARGS` as a subprocess; returns the CompletedProcess."""
    import os

    e = dict(os.environ)
    e["COLUMNS"] = "200"
    e.update(env or {})
    return subprocess.run(
        [sys.executable, "-m", "vcrl.cli", *map(str, args)],
        capture_output=True,
        text=True,
        cwd=cwd or REPO,
        env=e,
        timeout=120,
    )


@pytest.fixture
def labyrinth():
    from vcrl.spec import load_spec

    return load_spec(LABYRINTH_YAML)


# ---------------------------------------------------------------- hypothesis: small random specs

from hypothesis import strategies as st  # noqa: E402

PROB = st.one_of(st.just(0.0), st.just(1.0), st.floats(0.0, 1.0, allow_nan=False))


@st.composite
def small_spec_dicts(draw, max_locations=4, max_subsystems=6, estimates=True):
    """Composable specs built from whole 'locations' (1-2 states each): cycles, dead ends, shared entries.

    An independent generator (not vcrl.hlm.generate): subsystem 0 starts at
    location 0, which holds the initial state (0, 0), and the last one exits
    into the target, so every draw is a valid spec.
    """
    m = draw(st.integers(1, max_locations))
    sizes = [draw(st.integers(1, 2)) for _ in range(m)]
    locs = [[[i, j] for j in range(sizes[i])] for i in range(m)]
    n = draw(st.integers(1, max_subsystems))
    subs = []
    for k in range(n):
        a = 0 if k == 0 else draw(st.integers(0, m - 1))
        entry = list(locs[a])
        if draw(st.booleans()) and draw(st.booleans()):
            b = draw(st.integers(0, m - 1))
            if b != a:
                entry += locs[b]
        kind = "target" if k == n - 1 else draw(st.sampled_from(["loc", "loc", "target", "dead"]))
        if kind == "target":
            exit_ = [["goal", 0], ["goal", 1]]
        elif kind == "dead":
            exit_ = [["dead", k]]
        else:
            exit_ = list(locs[draw(st.integers(0, m - 1))])
        est = draw(st.one_of(st.just(0.0), st.floats(0.0, 1.0, allow_nan=False))) if estimates else 0.0
        conv = draw(st.booleans()) if estimates else False
        subs.append({"name": f"k{k}", "entry": entry, "exit": exit_, "horizon": 5, "estimate": est, "converged": conv})
    delta = draw(st.floats(0.0, 1.0, allow_nan=False))
    return {"initial_state": [0, 0], "target": [["goal", 0], ["goal", 1]], "delta": delta, "subsystems": subs}


# ---------------------------------------------------------------- Ray


@pytest.fixture(scope="session")
def ray_cluster(tmp_path_factory):
    """One real Ray instance for the whole test run (Ray has no local mode): 2 CPUs, started from a directory
    without vcrl's sources, so that its workers import vcrl as installed (a test can then shadow it).  Yields the
    address (GCS host:port) that `vcrl run --executor ray --address` connects to.  Ray is a test dependency:
    without it this fails, it does not skip."""
    import os

    import ray

    here = os.getcwd()
    os.chdir(tmp_path_factory.mktemp("ray-driver"))
    try:
        ray.init(
            num_cpus=2,
            include_dashboard=False,
            log_to_driver=False,
            configure_logging=False,
            object_store_memory=200 * 1024**2,
        )
    finally:
        os.chdir(here)
    yield ray.get_runtime_context().gcs_address
    ray.shutdown()
