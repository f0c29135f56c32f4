"""Theorem 1 as a property test on the discrete labyrinth, with exact values on both sides from separate code.

For random subsystem policies, p_c = inf_{s in I_c} sigma_c(s) computed exactly
by a DP written in the tests (`conftest.reach_within`, from the raw MDP
tables; vcrl's own infima must agree with it to 1e-12); the HLM value with
those parameters (Section 4.1) must lower-bound the exact composite success
computed by vcrl.verify (Theorem 1, Section 4.2; proof in the appendix) under
the HLM-optimal meta-policy and under random stationary meta-policies. Any
violation (beyond 1e-12 of rounding) fails.

Two specs:
- the built-in labyrinth: every entry set is a single state and every exit set a
  single state or F_targ, so the HLM with p_c = sigma_c is exact and the gap is
  0 up to rounding (asserted: this is the sharp form of the theorem here);
- a widened labyrinth: entry sets hold all four headings of the entry cell and
  non-target exit sets two headings, so inf over I_c is strictly conservative
  and the gap is positive.
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import reach_within

from vcrl.hlm import MetaPolicy, build_hlm, evaluate, max_reach
from vcrl.spec import Spec, Subsystem, validate
from vcrl.verify import compose
from vcrl.verify.policies import reach_q_values, softmax_policies

N_TRIALS = 1000  # labyrinth systems per meta-policy kind; each has 12 fresh subsystem policies
N_WIDE = 300  # widened-labyrinth systems (two exit groups per subsystem: the slower DP)
CHUNK = 250
TOL = 1e-12


@pytest.fixture(scope="module")
def labyrinth():
    from vcrl.envs.layout import load_layout
    from vcrl.envs.tabular import tabular_model

    layout = load_layout("labyrinth")
    return tabular_model(layout), layout.spec()


def widened(spec: Spec) -> Spec:
    """Entry sets: every heading at the entry cell; non-target exits: the exit heading and the next one."""
    target = spec.task.target
    subs = []
    for c in spec.subsystems:
        entry = frozenset((x, y, d) for x, y, _ in c.entry for d in range(4))
        exit_ = (
            c.exit if c.exit == target else frozenset(s for x, y, d in c.exit for s in ((x, y, d), (x, y, (d + 1) % 4)))
        )
        subs.append(Subsystem(c.name, entry, exit_, c.horizon))
    return validate(Spec(spec.task, tuple(subs)))


def goal_logits(mdp, spec):
    """log Q_c of discounted reachability over -log(discount): about minus the steps to F_c, per action."""
    discount = 0.9
    return {
        c.name: np.log(np.maximum(reach_q_values(mdp, c.exit, discount), 1e-300)) / -np.log(discount)
        for c in spec.subsystems
    }


def random_policies(rng, mdp, logits, n):
    """n draws of every subsystem's policy: softmax((beta * goal logits + N(0, 1) noise) / tau).

    A third of the draws have beta = 0 (pure random logits) and tau
    log-uniform in [0.1, 10], from near-deterministic to near-uniform; the
    others are goal directed, beta log-uniform in [0.3, 3] and tau in
    [0.3, 3], which spans hopeless through near-optimal subsystems.
    """
    random = rng.random(n) < 1 / 3
    beta = np.where(random, 0.0, np.exp(rng.uniform(np.log(0.3), np.log(3), n)))
    tau = np.where(
        random, np.exp(rng.uniform(np.log(0.1), np.log(10), n)), np.exp(rng.uniform(np.log(0.3), np.log(3), n))
    )
    out = {}
    for name, g in logits.items():
        z = rng.standard_normal((n, mdp.n_states, mdp.n_actions))
        z += beta[:, None, None] * np.maximum(g, -1e3)[None]
        out[name] = softmax_policies(z, tau)
    return out


def random_metas(rng, hlm, n):
    probs = np.zeros((n, hlm.n_states, hlm.n_subsystems))
    for s, acts in enumerate(hlm.actions):
        if acts:
            probs[:, s, list(acts)] = rng.dirichlet(np.ones(len(acts)), size=n)
    return probs


def dense(hlm, policy: MetaPolicy) -> np.ndarray:
    out = np.zeros((hlm.n_states, hlm.n_subsystems))
    for s, row in enumerate(policy.rows):
        for k, v in row.items():
            out[s, k] = v
    return out


def independent_infima(mdp, spec, policies) -> np.ndarray:
    """p_c = inf over I_c of sigma_c per system and subsystem, shape (B, m), by `conftest.reach_within`."""
    cols = []
    for c in spec.subsystems:
        values = reach_within(mdp, policies[c.name], c.exit, c.horizon)
        cols.append(values[:, [mdp.index[s] for s in c.entry]].min(axis=1))
    return np.clip(np.stack(cols, axis=1), 0.0, 1.0)  # rounding can leave 1 + 1e-16


def theorem1_gaps(mdp, spec, seed, trials):
    """Exact composite minus HLM value for `trials` random systems, per meta-policy kind."""
    hlm = build_hlm(spec)
    rng = np.random.default_rng(seed)
    logits = goal_logits(mdp, spec)
    gaps = {"optimal": [], "random": []}
    values = {"optimal": [], "random": []}
    for start in range(0, trials, CHUNK):
        n = min(CHUNK, trials - start)
        policies = random_policies(rng, mdp, logits, n)
        system = compose(mdp, spec, policies)
        p = independent_infima(mdp, spec, policies)
        np.testing.assert_allclose(system.infima(), p, rtol=0, atol=1e-12)
        plans = [max_reach(hlm, p[b]) for b in range(n)]
        optimal = np.stack([dense(hlm, plan.policy) for plan in plans])
        composite = system.success(optimal)
        bound = np.array([plan.value for plan in plans])
        gaps["optimal"].append(composite - bound)
        values["optimal"].append(composite)
        metas = random_metas(rng, hlm, n)
        composite = system.success(metas)
        bound = np.array([evaluate(hlm, p[b], MetaPolicy(metas[b]))[hlm.initial] for b in range(n)])
        gaps["random"].append(composite - bound)
        values["random"].append(composite)
    return ({k: np.concatenate(v) for k, v in gaps.items()}, {k: np.concatenate(v) for k, v in values.items()})


def report(capsys, name, gaps, values):
    with capsys.disabled():
        n = len(next(iter(gaps.values())))
        print(f"\nTheorem 1 gap (exact composite - HLM value), {name}, {n} systems per meta-policy kind:")
        for kind, g in gaps.items():
            v = values[kind]
            q = np.quantile(v, [0.1, 0.5, 0.9])
            print(
                f"  {kind:>7} meta-policy: gap min {g.min():.3e}  median {np.median(g):.3e}  max {g.max():.3e}"
                f"  | composite min {v.min():.3g}, deciles 10/50/90 {q[0]:.3g} {q[1]:.3g} {q[2]:.3g},"
                f" max {v.max():.6f}"
            )


def test_theorem1_labyrinth(labyrinth, capsys):
    mdp, spec = labyrinth
    gaps, values = theorem1_gaps(mdp, spec, seed=2024, trials=N_TRIALS)
    report(capsys, "built-in labyrinth", gaps, values)
    for kind, g in gaps.items():
        assert len(g) == N_TRIALS
        assert g.min() >= -TOL, f"Theorem 1 violated under the {kind} meta-policy by {-g.min():.3e}"
        # singleton entry sets: the HLM is exact, so the bound is attained
        assert np.abs(g).max() <= 1e-10
    # the draws cover the whole range, from hopeless to near-certain systems
    assert values["optimal"].min() < 0.01 and values["optimal"].max() > 0.99


def test_theorem1_widened_labyrinth(labyrinth, capsys):
    mdp, spec = labyrinth
    wide = widened(spec)
    assert build_hlm(wide).cycles()  # the c6/c7 cycle survives
    gaps, values = theorem1_gaps(mdp, wide, seed=7, trials=N_WIDE)
    report(capsys, "widened labyrinth (4-heading entries, 2-heading exits)", gaps, values)
    for kind, g in gaps.items():
        assert g.min() >= -TOL, f"Theorem 1 violated under the {kind} meta-policy by {-g.min():.3e}"
        assert np.median(g) > 0  # inf over I_c is strictly conservative here
