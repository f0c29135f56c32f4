"""Certified estimation: Clopper-Pearson bounds against an independent oracle, and their coverage.

The oracle is the binomial tail itself (scipy.stats.binom), not the beta
quantile the implementation uses.  Coverage is checked three ways: exactly
(summing the binomial pmf over the k whose bound lies below p), by Monte
Carlo with a one-sided binomial test, and with the rollouts that certify a
PPO policy (its table over the model's states, sampled on the model in
float64, as `PPOTrainer.rollouts` draws them) for a fixed network whose
success is known exactly from `subtask_success`.  A Wald bound
serves as a negative control: the same test must reject it.
"""

from __future__ import annotations

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.stats import binom, norm

from vcrl.envs import jax_env as je
from vcrl.envs.layout import load_layout
from vcrl.envs.tabular import tabular_model
from vcrl.learn.ppo import PPO, FunctionalEnv, PPOConfig
from vcrl.verify import simulate_subtask, subtask_success
from vcrl.verify.estimate import (
    Estimate,
    clopper_pearson_lower,
    clopper_pearson_upper,
    estimate_from_counts,
    split_rollouts,
    subsystem_confidence,
)

ALPHA_TEST = 1e-3  # significance of the one-sided coverage tests (a false alarm once in a thousand runs)


def coverage_not_rejected(covered: int, reps: int, confidence: float) -> bool:
    """H0: coverage >= confidence. Reject when P(Bin(reps, confidence) <= covered) < ALPHA_TEST."""
    return binom.cdf(covered, reps, confidence) >= ALPHA_TEST


# ---------------------------------------------------------------- the bound against the binomial tail


@pytest.mark.parametrize("n", [1, 2, 10, 100, 300, 1000])
@pytest.mark.parametrize("confidence", [0.5, 0.9, 0.95, 0.999])
def test_lower_bound_solves_the_binomial_tail_equation(n, confidence):
    for k in sorted({1, 2, n // 3, n // 2, n - 1, n} & set(range(1, n + 1))):
        lo = clopper_pearson_lower(k, n, confidence)
        # L is the p at which seeing >= k successes has probability exactly 1 - confidence ...
        assert binom.sf(k - 1, n, lo) == pytest.approx(1 - confidence, rel=1e-7, abs=1e-12)
        # ... so any p a little below L would make the observation too unlikely (L is the largest valid bound).
        assert binom.sf(k - 1, n, lo * (1 - 1e-6)) < 1 - confidence


@pytest.mark.parametrize("n", [1, 10, 300])
@pytest.mark.parametrize("confidence", [0.9, 0.99])
def test_upper_bound_solves_the_binomial_tail_equation(n, confidence):
    for k in range(0, n):
        up = clopper_pearson_upper(k, n, confidence)
        assert binom.cdf(k, n, up) == pytest.approx(1 - confidence, rel=1e-7, abs=1e-12)


def test_edge_cases():
    for n in (1, 7, 300):
        assert clopper_pearson_lower(0, n, 0.95) == 0.0
        assert clopper_pearson_lower(n, n, 0.95) == pytest.approx(0.05 ** (1 / n), rel=1e-12)
        assert clopper_pearson_upper(n, n, 0.95) == pytest.approx(1.0)
        assert clopper_pearson_upper(0, n, 0.95) == pytest.approx(1 - 0.05 ** (1 / n), rel=1e-12)
    # 300 successes in 300 rollouts certify only ~0.990 at 95% (the paper's 300 rollouts can never certify 0.995)
    assert clopper_pearson_lower(300, 300, 0.95) == pytest.approx(0.99006, abs=1e-5)
    # monotone in k and in the confidence
    lows = clopper_pearson_lower(np.arange(101), np.full(101, 100), 0.95)
    assert lows.shape == (101,) and np.all(np.diff(lows) > 0)
    assert clopper_pearson_lower(50, 100, 0.99) < clopper_pearson_lower(50, 100, 0.9) < 0.5


def test_vectorised_equals_scalar():
    k, n = np.array([0, 3, 10, 99]), np.array([10, 10, 10, 100])
    vec = clopper_pearson_lower(k, n, 0.9)
    assert np.allclose(vec, [clopper_pearson_lower(int(a), int(b), 0.9) for a, b in zip(k, n)], rtol=0, atol=0)
    up = clopper_pearson_upper(k, n, 0.9)
    assert np.allclose(up, [clopper_pearson_upper(int(a), int(b), 0.9) for a, b in zip(k, n)])


@pytest.mark.parametrize(
    "k, n, conf", [(5, 4, 0.9), (-1, 4, 0.9), (0, 0, 0.9), (1, 4, 0.0), (1, 4, 1.0), (1, 4, 1.5), ([1, 5], [4, 4], 0.9)]
)
def test_invalid_arguments(k, n, conf):
    with pytest.raises(ValueError):
        clopper_pearson_lower(k, n, conf)


# ---------------------------------------------------------------- coverage


@pytest.mark.parametrize("p", [0.5, 0.9, 0.99])
@pytest.mark.parametrize("n, confidence", [(300, 0.95), (100, 0.9), (20, 0.99)])
def test_exact_coverage(p, n, confidence):
    """P(L(K) <= p) for K ~ Bin(n, p), summed exactly over k: never below the confidence."""
    lows = clopper_pearson_lower(np.arange(n + 1), np.full(n + 1, n), confidence)
    coverage = binom.pmf(np.arange(n + 1), n, p)[lows <= p].sum()
    assert coverage >= confidence - 1e-12


@pytest.mark.parametrize("p", [0.5, 0.9, 0.99])
def test_monte_carlo_coverage(p):
    """4000 repetitions of 300 Bernoulli(p) rollouts each: the bound lies below p often enough."""
    reps, n, confidence = 4000, 300, 0.95
    rng = np.random.default_rng(int(p * 1000))
    k = rng.binomial(n, p, size=reps)
    covered = int(np.sum(clopper_pearson_lower(k, np.full(reps, n), confidence) <= p))
    assert coverage_not_rejected(covered, reps, confidence), covered


def test_the_coverage_test_rejects_a_wald_bound():
    """Negative control: the normal-approximation bound undercovers at p = 0.99, n = 100, and the test sees it."""
    reps, n, p, confidence = 4000, 100, 0.99, 0.95
    k = np.random.default_rng(0).binomial(n, p, size=reps)
    phat = k / n
    wald = phat - norm.ppf(confidence) * np.sqrt(phat * (1 - phat) / n)
    assert not coverage_not_rejected(int(np.sum(wald <= p)), reps, confidence)


# ---------------------------------------------------------------- estimates and the confidence split


def test_estimate_from_counts_targets_the_worst_state():
    est = estimate_from_counts([290, 240, 299], [300, 300, 300], confidence=0.95, steps=1234)
    assert isinstance(est, Estimate)
    assert est.mean == pytest.approx(829 / 900) and est.worst_mean == pytest.approx(0.8)
    # the bound of the worst state alone covers the infimum, so no split across states is needed
    assert est.lower_bound == pytest.approx(clopper_pearson_lower(240, 300, 0.95))
    assert est.lower_bound < est.worst_mean < est.mean
    assert (est.rollouts, est.steps, est.successes, est.trials, est.confidence) == (
        900,
        1234,
        (290, 240, 299),
        (300,) * 3,
        0.95,
    )
    assert set(est.to_dict()) >= {"mean", "worst_mean", "lower_bound", "confidence", "rollouts", "steps"}
    one = estimate_from_counts([240], [300], 0.95)
    assert one.lower_bound == pytest.approx(clopper_pearson_lower(240, 300, 0.95))


def test_union_bound_split():
    assert subsystem_confidence(0.95, 5) == pytest.approx(0.99)
    assert subsystem_confidence(0.95, 1) == pytest.approx(0.95)
    assert subsystem_confidence(0.95, 0) == pytest.approx(0.95)
    assert split_rollouts(300, 1) == 300 and split_rollouts(300, 7) == 43 and split_rollouts(2, 5) == 1


# ---------------------------------------------------------------- real rollouts of a policy with known success

LAYOUT = load_layout("labyrinth")
MDP = tabular_model(LAYOUT)
UNIFORM = np.full((MDP.n_states, 3), 1 / 3)


def _start(row, params):
    return je.EnvState(row[0], row[1], row[2], jnp.zeros((), jnp.int32))


ALGO = PPO(FunctionalEnv(je.reset, je.step, je.onehot, _start, n_actions=3), PPOConfig())


def rollout_counts(params, starts, n_per_start: int, horizon: int, seed: int, exit_states):
    """Certificate rollouts of the network `params` (PPOTrainer.rollouts' path): its table over every state's
    one-hot input, sampled on the model."""
    st = np.asarray(MDP.states, dtype=np.int32)
    feats = je.onehot(
        je.EnvState(*(jnp.asarray(st[:, i]) for i in range(3)), jnp.zeros(len(st), jnp.int32)),
        je.make_params(LAYOUT, "c0"),
    )
    table = ALGO.action_probs(params, feats)
    return simulate_subtask(MDP, table, starts, exit_states, horizon, n_per_start, np.random.default_rng(seed))


@pytest.fixture(scope="module")
def uniform_params():
    """PPO network parameters whose policy is exactly uniform: the output layer's weights and bias set to 0."""
    params = ALGO.init(je.make_params(LAYOUT, "c0"), seed=0).params

    def zero_head(path, leaf):
        return jnp.zeros_like(leaf) if leaf.shape in ((64, 3), (3,)) else leaf

    params = jax.tree_util.tree_map_with_path(zero_head, params)
    z = jnp.zeros(4, jnp.int32)
    probs = ALGO.action_probs(
        params,
        je.onehot(
            je.EnvState(jnp.arange(1, 5), jnp.ones(4, jnp.int32), jnp.arange(4), z), je.make_params(LAYOUT, "c0")
        ),
    )
    assert np.array_equal(probs, np.full((4, 3), 1 / 3))
    return params


def test_coverage_with_real_rollouts(uniform_params):
    """The uniform policy on c0 (exact success 0.114): 200 estimates of 100 rollouts each, bound at 90%."""
    c = LAYOUT.subsystem("c0")
    truth = subtask_success(MDP, UNIFORM, c.entry, c.exit, c.horizon).infimum
    assert 0.1 < truth < 0.13
    reps, n, confidence = 200, 100, 0.9
    entry = np.array(sorted(c.entry), dtype=np.int32)
    succ, steps = rollout_counts(uniform_params, np.repeat(entry, reps, axis=0), n, c.horizon, 11, c.exit)
    assert succ.shape == (reps,) and steps <= reps * n * c.horizon
    # the rollouts are Binomial(n, truth): their total agrees with the exact value
    total, trials = succ.sum(), reps * n
    assert abs(total / trials - truth) < 4 * np.sqrt(truth * (1 - truth) / trials)
    lows = clopper_pearson_lower(succ, np.full(reps, n), confidence)
    covered = int(np.sum(lows <= truth))
    assert coverage_not_rejected(covered, reps, confidence), covered
    # per-estimate, the Estimate API gives the same bound
    assert estimate_from_counts(succ[:1], [n], confidence).lower_bound == pytest.approx(lows[0])


def test_multi_state_entry_set_targets_the_infimum(uniform_params):
    """Two entry states with exact success 0.114 and 0.348: the per-state bound covers the infimum, the paper's does not.

    c0's exit and horizon, with the entry set {(1,1,0), (3,4,1)}.  The paper's
    estimate pools uniform-entry rollouts, so it estimates the mean (0.231),
    and its Clopper-Pearson bound lies above the worst state's success almost
    always: Theorem 1's hypothesis p_c <= inf_s sigma_c(s) would fail.
    """
    c = LAYOUT.subsystem("c0")
    entry = [(1, 1, 0), (3, 4, 1)]
    exact = subtask_success(MDP, UNIFORM, entry, c.exit, c.horizon)
    values = exact.as_dict()
    worst, mean = exact.infimum, exact.mean
    assert values[(1, 1, 0)] == pytest.approx(worst) and 0.3 < values[(3, 4, 1)] < 0.4 and worst < 0.13

    reps, n, confidence = 200, 100, 0.9
    starts = np.tile(np.array(entry, dtype=np.int32), (reps, 1))  # rep r: rows 2r (worst state), 2r + 1
    succ, _ = rollout_counts(uniform_params, starts, n, c.horizon, 12, c.exit)
    succ = succ.reshape(reps, 2)
    ours = np.array([estimate_from_counts(s, [n, n], confidence).lower_bound for s in succ])
    pooled = clopper_pearson_lower(succ.sum(axis=1), np.full(reps, 2 * n), confidence)  # the paper's estimate, bounded
    paper_mean = succ.sum(axis=1) / (2 * n)

    assert coverage_not_rejected(int(np.sum(ours <= worst)), reps, confidence)
    assert np.mean(pooled > worst) > 0.95  # the pooled bound misses the infimum nearly always
    assert np.mean(paper_mean > worst) > 0.99
    assert abs(paper_mean.mean() - mean) < 0.01  # because it estimates the mean over entry states
