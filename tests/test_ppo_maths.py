"""PPO's maths (`vcrl.learn.ppo`: gae, bootstrap_timeouts, ppo_loss, explained_variance) against references.

The references are written here from the definitions, in float64 with plain
Python loops, and do not share the code's formulation:

- GAE as the truncated sum of eq. (11) of Schulman et al. (2017), A_t =
  sum_l (gamma lambda)^l delta_{t+l} stopped at the end of t's episode (the code
  runs the backward recursion), and SB3's own RolloutBuffer as a second oracle;
- the clipped surrogate as eq. (7), L = mean(min(r A, clip(r) A)) (the code
  takes max of the negatives), and its gradient's zeros (the pessimistic bound);
- SB3's approx_kl and clip fraction, and SB3's explained_variance itself.

Each has a small hand-computed case and a negative control (a wrong lambda,
clip or convention must give a different number), so the tests can fail.
"""

from __future__ import annotations

import importlib.util
import math
import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from vcrl.learn.ppo import bootstrap_timeouts, explained_variance, gae, ppo_loss

SETTINGS = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
FLOATS = st.floats(-10.0, 10.0, allow_nan=False, width=32)
needs_sb3 = pytest.mark.skipif(importlib.util.find_spec("stable_baselines3") is None, reason="needs stable-baselines3")


# ---------------------------------------------------------------- references


def gae_reference(values, rewards, dones, last_value, gamma, lam):
    """Eq. (11): A_t = sum_{u >= t} (gamma lambda)^(u - t) delta_u, summed up to (and with) the step ending t's episode.

    delta_u = r_u + gamma V(s_{u+1}) - V(s_u), where V(s_{u+1}) counts 0 when step u ended its
    episode (s_{u+1} is then the next episode's start) and is `last_value` after the last row.
    """
    values, rewards, last_value = (np.asarray(x, np.float64) for x in (values, rewards, last_value))
    dones = np.asarray(dones, bool)
    n_steps, n_envs = values.shape
    adv = np.zeros((n_steps, n_envs))
    for e in range(n_envs):
        nxt = [values[u + 1, e] if u + 1 < n_steps else last_value[e] for u in range(n_steps)]
        delta = [rewards[u, e] + (0.0 if dones[u, e] else gamma * nxt[u]) - values[u, e] for u in range(n_steps)]
        for t in range(n_steps):
            total, weight = 0.0, 1.0
            for u in range(t, n_steps):
                total += weight * delta[u]
                if dones[u, e]:
                    break
                weight *= gamma * lam
            adv[t, e] = total
    return adv, adv + values


def surrogate_reference(logp, logp_old, adv, value, ret, ent, clip, vf_coef, ent_coef, normalize):
    """Eq. (7) sample by sample, SB3's value loss, approx_kl and clip fraction; float64."""
    logp, logp_old, adv, value, ret, ent = (np.asarray(x, np.float64) for x in (logp, logp_old, adv, value, ret, ent))
    n = len(adv)
    if normalize:  # SB3: (A - mean) / (std + 1e-8), population std
        mean = sum(adv) / n
        std = math.sqrt(sum((a - mean) ** 2 for a in adv) / n)
        adv = np.array([(a - mean) / (std + 1e-8) for a in adv])
    surr, kl, clipped = [], [], []
    for i in range(n):
        r = math.exp(logp[i] - logp_old[i])
        r_clip = min(max(r, 1 - clip), 1 + clip)
        surr.append(min(r * adv[i], r_clip * adv[i]))
        kl.append((r - 1) - math.log(r))
        clipped.append(abs(r - 1) > clip)
    policy_loss = -sum(surr) / n
    value_loss = sum((ret[i] - value[i]) ** 2 for i in range(n)) / n
    entropy = sum(ent) / n
    return {
        "loss": policy_loss + vf_coef * value_loss - ent_coef * entropy,
        "policy_loss": policy_loss,
        "value_loss": value_loss,
        "entropy": entropy,
        "approx_kl": sum(kl) / n,
        "clip_fraction": sum(clipped) / n,
    }


def ev_reference(values, returns):
    y, p = np.asarray(returns, np.float64), np.asarray(values, np.float64)
    var = np.var(y)
    return math.nan if var == 0 else 1 - np.var(y - p) / var


def f32(*xs):
    return [jnp.asarray(np.asarray(x, np.float32)) for x in xs]


# ---------------------------------------------------------------- GAE


def test_gae_hand_computed_with_an_episode_end():
    """T = 3, gamma = lambda = 0.5, the episode ends at step 1, V(s_3) = 4.

    delta = [1 + 0.5*2 - 1, 0 - 2 (done: no bootstrap), 2 + 0.5*4 - 3] = [1, -2, 1];
    A_2 = 1, A_1 = -2 (cut), A_0 = 1 + 0.25 * (-2) = 0.5; returns = A + V = [1.5, 0, 4].
    """
    values, rewards, last = f32([[1.0], [2.0], [3.0]], [[1.0], [0.0], [2.0]], [4.0])
    dones = jnp.array([[False], [True], [False]])
    adv, ret = gae(values, rewards, dones, last, 0.5, 0.5)
    np.testing.assert_allclose(np.asarray(adv)[:, 0], [0.5, -2.0, 1.0], rtol=0, atol=1e-6)
    np.testing.assert_allclose(np.asarray(ret)[:, 0], [1.5, 0.0, 4.0], rtol=0, atol=1e-6)
    # negative controls: a wrong lambda, and no cut at the episode end, give other advantages
    wrong_lambda, _ = gae(values, rewards, dones, last, 0.5, 0.95)
    assert abs(float(wrong_lambda[0, 0]) - 0.5) > 0.4  # 1 + 0.475 * (-2) = 0.05
    no_cut, _ = gae(values, rewards, jnp.zeros_like(dones), last, 0.5, 0.5)
    assert abs(float(no_cut[1, 0]) - (-2.0)) > 1.0  # -0.5 + 0.25 * 1 = -0.25


def test_gae_special_lambdas():
    """lambda = 0: A = delta (one-step TD); lambda = 1: returns = discounted reward sums to the episode end,
    plus gamma^k V(last) for the episode still running at the end of the rollout (Monte Carlo)."""
    g = 0.9
    values, rewards, last = f32([[0.5], [-1.0], [2.0], [0.25]], [[1.0], [2.0], [3.0], [4.0]], [10.0])
    dones = jnp.array([[False], [True], [False], [False]])
    adv, _ = gae(values, rewards, dones, last, g, 0.0)
    delta = [1 + g * -1.0 - 0.5, 2 - (-1.0), 3 + g * 0.25 - 2.0, 4 + g * 10.0 - 0.25]
    np.testing.assert_allclose(np.asarray(adv)[:, 0], delta, atol=1e-5)
    _, ret = gae(values, rewards, dones, last, g, 1.0)
    mc = [1 + g * 2, 2, 3 + g * 4 + g**2 * 10, 4 + g * 10]
    np.testing.assert_allclose(np.asarray(ret)[:, 0], mc, atol=1e-5)


def test_timeouts_are_bootstrapped_terminations_are_not():
    """A time-out at step 1 keeps gamma V(final observation) in the target; a termination there does not.

    Rewards 0, V = 0 on the rollout, V(final observation) = 3, gamma = 0.9, lambda = 1:
    truncated: r_1 = 0.9 * 3 = 2.7 and returns [0.9 * 2.7, 2.7]; terminated: returns [0, 0].
    """
    g = 0.9
    raw, values, final_v, last = f32([[0.0], [0.0]], [[0.0], [0.0]], [[7.0], [3.0]], [5.0])
    dones = jnp.array([[False], [True]])
    truncated = jnp.array([[False], [True]])
    r = bootstrap_timeouts(raw, truncated, final_v, g)
    np.testing.assert_allclose(np.asarray(r)[:, 0], [0.0, 2.7], atol=1e-6)  # V(final) only where truncated
    _, ret = gae(values, r, dones, last, g, 1.0)
    np.testing.assert_allclose(np.asarray(ret)[:, 0], [0.9 * 2.7, 2.7], atol=1e-6)
    terminated = bootstrap_timeouts(raw, jnp.zeros_like(truncated), final_v, g)
    _, ret_term = gae(values, terminated, dones, last, g, 1.0)
    np.testing.assert_allclose(np.asarray(ret_term)[:, 0], [0.0, 0.0], atol=1e-6)
    # last_value 5 is never used: the episode of step 0 ends at step 1, inside the rollout
    _, ret_other_last = gae(values, r, dones, last + 100.0, g, 1.0)
    assert np.array_equal(np.asarray(ret_other_last), np.asarray(ret))


@st.composite
def rollouts(draw):
    n_steps, n_envs = draw(st.integers(1, 9)), draw(st.integers(1, 3))
    shape = (n_steps, n_envs)
    values = draw(hnp.arrays(np.float32, shape, elements=FLOATS))
    rewards = draw(hnp.arrays(np.float32, shape, elements=FLOATS))
    dones = draw(hnp.arrays(np.bool_, shape))
    last = draw(hnp.arrays(np.float32, (n_envs,), elements=FLOATS))
    gamma = draw(st.sampled_from([0.0, 0.5, 0.9, 0.99, 1.0]))
    lam = draw(st.sampled_from([0.0, 0.3, 0.95, 1.0]))
    return values, rewards, dones, last, gamma, lam


@SETTINGS
@given(rollouts())
def test_gae_equals_the_truncated_sum_of_eq11(rollout):
    values, rewards, dones, last, gamma, lam = rollout
    adv, ret = gae(*f32(values, rewards), jnp.asarray(dones), *f32(last), gamma, lam)
    ref_adv, ref_ret = gae_reference(values, rewards, dones, last, gamma, lam)
    np.testing.assert_allclose(np.asarray(adv), ref_adv, rtol=1e-5, atol=2e-4)
    np.testing.assert_allclose(np.asarray(ret), ref_ret, rtol=1e-5, atol=2e-4)


def test_gae_reference_is_sensitive_to_lambda():
    """The randomised comparison above is not vacuous: on a fixed rollout a wrong lambda is far off."""
    rng = np.random.default_rng(0)
    values, rewards = rng.normal(size=(8, 2)), rng.normal(size=(8, 2))
    dones, last = rng.random((8, 2)) < 0.2, rng.normal(size=2)
    adv, _ = gae(*f32(values, rewards), jnp.asarray(dones), *f32(last), 0.99, 0.95)
    np.testing.assert_allclose(np.asarray(adv), gae_reference(values, rewards, dones, last, 0.99, 0.95)[0], atol=1e-5)
    assert np.abs(np.asarray(adv) - gae_reference(values, rewards, dones, last, 0.99, 0.9)[0]).max() > 1e-2


@needs_sb3
@SETTINGS
@given(rollouts())
def test_gae_equals_sb3_rollout_buffer(rollout):
    """SB3's RolloutBuffer.compute_returns_and_advantage on the same rollout (episode_starts[t] = done[t-1])."""
    import torch
    from gymnasium import spaces
    from stable_baselines3.common.buffers import RolloutBuffer

    values, rewards, dones, last, gamma, lam = rollout
    n_steps, n_envs = values.shape
    buf = RolloutBuffer(
        n_steps, spaces.Box(-1, 1, (1,)), spaces.Discrete(2), device="cpu", gamma=gamma, gae_lambda=lam, n_envs=n_envs
    )
    starts = np.ones(n_envs, np.float32)
    for t in range(n_steps):
        buf.add(
            np.zeros((n_envs, 1), np.float32),
            np.zeros(n_envs),
            rewards[t],
            starts,
            torch.as_tensor(values[t]),
            torch.zeros(n_envs),
        )
        starts = dones[t].astype(np.float32)
    buf.compute_returns_and_advantage(torch.as_tensor(last), dones[-1])
    adv, ret = gae(*f32(values, rewards), jnp.asarray(dones), *f32(last), gamma, lam)
    np.testing.assert_allclose(np.asarray(adv), buf.advantages, rtol=1e-5, atol=2e-4)
    np.testing.assert_allclose(np.asarray(ret), buf.returns, rtol=1e-5, atol=2e-4)


# ---------------------------------------------------------------- the clipped surrogate and its statistics


def _loss(logr, adv, value, ret, ent, clip=0.2, vf_coef=0.5, ent_coef=0.0, normalize=False):
    logp_old = np.linspace(-2.0, -0.5, len(adv))
    loss, stats = ppo_loss(
        *f32(logp_old + np.asarray(logr), logp_old, adv, value, ret, ent), clip, vf_coef, ent_coef, normalize
    )
    return float(loss), {k: float(v) for k, v in stats.items()}


def test_surrogate_hand_computed():
    """Three samples, clip 0.2: (r, A) = (1.5, 1), (0.5, -1), (1.1, 2).

    min(r A, clip(r) A) = min(1.5, 1.2) = 1.2, min(-0.5, -0.8) = -0.8, min(2.2, 2.2) = 2.2, so
    policy_loss = -(1.2 - 0.8 + 2.2) / 3; two of three ratios lie outside [0.8, 1.2].
    """
    logr = np.log([1.5, 0.5, 1.1])
    value, ret, ent = [0.0, 1.0, 2.0], [1.0, 1.0, 0.0], [1.0, 0.5, 0.0]
    loss, s = _loss(logr, [1.0, -1.0, 2.0], value, ret, ent, ent_coef=0.01)
    assert s["policy_loss"] == pytest.approx(-2.6 / 3, abs=1e-6)
    assert s["value_loss"] == pytest.approx(5 / 3, abs=1e-6)  # (1 + 0 + 4) / 3
    assert s["entropy"] == pytest.approx(0.5, abs=1e-6)
    assert s["clip_fraction"] == pytest.approx(2 / 3, abs=1e-6)
    kl = ((0.5 - math.log(1.5)) + (-0.5 - math.log(0.5)) + (0.1 - math.log(1.1))) / 3
    assert s["approx_kl"] == pytest.approx(kl, abs=1e-6)
    assert loss == s["loss"] == pytest.approx(-2.6 / 3 + 0.5 * 5 / 3 - 0.01 * 0.5, abs=1e-6)
    # negative control: clip 0.3 gives min(1.5, 1.3) + min(-0.5, -0.7) + 2.2 = 2.8
    _, wide = _loss(logr, [1.0, -1.0, 2.0], value, ret, ent, clip=0.3)
    assert wide["policy_loss"] == pytest.approx(-2.8 / 3, abs=1e-6)
    assert abs(wide["policy_loss"] - s["policy_loss"]) > 0.05
    # without clipping at all the objective would be mean(r A) = (1.5 - 0.5 + 2.2) / 3
    assert abs(s["policy_loss"] - (-3.2 / 3)) > 0.1


def test_clipping_removes_the_gradient_only_where_it_would_help():
    """d policy_loss / d logp_i = -A_i r_i / n where r A is the minimum, 0 where the clipped term is (eq. (7)).

    (r, A) = (1.5, +1): clipped, no gradient; (0.5, -1): clipped, none; (0.5, +1): unclipped side is
    smaller, gradient -0.5 / 4; (1.5, -1): likewise, +1.5 / 4.
    """
    r = np.array([1.5, 0.5, 0.5, 1.5])
    adv = np.array([1.0, -1.0, 1.0, -1.0])
    logp_old = jnp.asarray(np.full(4, -1.0, np.float32))
    zeros = jnp.zeros(4)

    def policy_loss(logp):
        return ppo_loss(logp, logp_old, jnp.asarray(adv, jnp.float32), zeros, zeros, zeros, 0.2, 0.0, 0.0, False)[0]

    grad = jax.grad(policy_loss)(logp_old + jnp.asarray(np.log(r), jnp.float32))
    np.testing.assert_allclose(np.asarray(grad), [0.0, 0.0, -0.5 / 4, 1.5 / 4], atol=1e-6)


@st.composite
def minibatches(draw):
    n = draw(st.integers(2, 16))
    arr = lambda lo, hi: draw(hnp.arrays(np.float64, n, elements=st.floats(lo, hi, allow_nan=False)))
    logp_old = arr(-5.0, 0.0)
    logr = arr(-0.7, 0.7)  # ratios in [0.5, 2]: both sides of the clip range
    adv, value, ret, ent = arr(-5.0, 5.0), arr(-3.0, 3.0), arr(-3.0, 3.0), arr(0.0, 2.0)
    clip = draw(st.sampled_from([0.1, 0.2, 0.3]))
    coefs = draw(st.sampled_from([(0.5, 0.0), (1.0, 0.01), (0.0, 0.1)]))
    normalize = draw(st.booleans())
    return logp_old, logr, adv, value, ret, ent, clip, coefs, normalize


@SETTINGS
@given(minibatches())
def test_ppo_loss_equals_the_reference(mb):
    logp_old, logr, adv, value, ret, ent, clip, (vf_coef, ent_coef), normalize = mb
    logp_old, logp = np.float32(logp_old), np.float32(logp_old + logr)
    ratio = np.exp(np.float64(logp) - np.float64(logp_old))
    # a ratio within float32 rounding of the clip boundary could be counted on either side, and
    # standardising nearly equal advantages is ill-conditioned in float32: such draws are not compared
    assume(not np.any(np.abs(np.abs(ratio - 1) - clip) < 1e-4))
    assume(not normalize or np.std(adv) > 1e-2)
    loss, stats = ppo_loss(*f32(logp, logp_old, adv, value, ret, ent), clip, vf_coef, ent_coef, normalize)
    ref = surrogate_reference(logp, logp_old, adv, value, ret, ent, clip, vf_coef, ent_coef, normalize)
    assert sorted(stats) == sorted(ref)
    for k, v in ref.items():
        assert float(stats[k]) == pytest.approx(v, rel=1e-4, abs=1e-4), k
    assert float(loss) == float(stats["loss"])
    assert float(stats["approx_kl"]) >= -1e-6  # (r - 1) - log r >= 0


def test_normalisation_matters():
    """With normalize_advantage the surrogate is on standardised advantages: scaling A changes nothing."""
    logr = np.log([1.3, 0.9, 1.05, 0.7])
    adv, z = np.array([2.0, -1.0, 0.5, 3.0]), np.zeros(4)
    _, a = _loss(logr, adv, z, z, z, normalize=True)
    _, b = _loss(logr, 10 * adv + 4, z, z, z, normalize=True)
    assert a["policy_loss"] == pytest.approx(b["policy_loss"], abs=1e-5)
    _, raw = _loss(logr, adv, z, z, z, normalize=False)
    assert abs(raw["policy_loss"] - a["policy_loss"]) > 0.05
    ref = surrogate_reference(np.log([1.3, 0.9, 1.05, 0.7]), z, adv, z, z, z, 0.2, 0.5, 0.0, True)
    assert a["policy_loss"] == pytest.approx(ref["policy_loss"], abs=1e-5)


def test_no_policy_change_no_kl_no_clipping():
    """At the rollout's parameters (r = 1): approx_kl = 0, clip_fraction = 0, policy_loss = -mean(A)."""
    adv = [1.0, 2.0, -0.5]
    _, s = _loss(np.zeros(3), adv, np.zeros(3), np.zeros(3), np.zeros(3))
    assert s["approx_kl"] == 0.0 and s["clip_fraction"] == 0.0
    assert s["policy_loss"] == pytest.approx(-2.5 / 3, abs=1e-6)


# ---------------------------------------------------------------- explained variance


def test_explained_variance_hand_computed_and_nan():
    ret = np.array([1.0, 2.0, 3.0, 4.0])  # Var = 1.25
    assert float(explained_variance(*f32(ret, ret))) == 1.0
    assert float(explained_variance(*f32(np.full(4, 2.5), ret))) == pytest.approx(0.0, abs=1e-6)  # the mean
    # values off by [1, -1, 1, -1]: Var[ret - values] = 1, so 1 - 1 / 1.25 = 0.2
    assert float(explained_variance(*f32(ret - [1, -1, 1, -1], ret))) == pytest.approx(0.2, abs=1e-6)
    assert float(explained_variance(*f32(-ret, ret))) == pytest.approx(1 - 4.0, abs=1e-5)  # Var[2 ret] / Var[ret] = 4
    assert math.isnan(float(explained_variance(*f32([0.0, 1.0, 2.0], [3.0, 3.0, 3.0]))))  # constant returns: NaN


PAIRS = st.integers(2, 20).flatmap(
    lambda n: st.tuples(hnp.arrays(np.float32, n, elements=FLOATS), hnp.arrays(np.float32, n, elements=FLOATS))
)


@SETTINGS
@given(PAIRS)
def test_explained_variance_equals_the_reference(pair):
    values, returns = pair
    assume(np.var(np.float64(returns)) > 1e-3)  # float32 variance of nearly constant returns is only roughly right
    got = float(explained_variance(*f32(values, returns)))
    assert got == pytest.approx(ev_reference(values, returns), rel=1e-3, abs=1e-3)


@SETTINGS
@given(PAIRS, FLOATS)
def test_explained_variance_of_constant_returns_is_nan(pair, c):
    values, _ = pair
    assert math.isnan(ev_reference(values, np.full_like(values, c)))
    assert math.isnan(float(explained_variance(*f32(values, np.full_like(values, c)))))


@needs_sb3
@SETTINGS
@given(PAIRS)
def test_explained_variance_equals_sb3s(pair):
    from stable_baselines3.common.utils import explained_variance as sb3_explained_variance

    values, returns = pair
    assume(np.var(np.float64(returns)) > 1e-3)
    got = float(explained_variance(*f32(values, returns)))
    assert got == pytest.approx(sb3_explained_variance(values, returns), rel=1e-3, abs=1e-3)
    assert math.isnan(sb3_explained_variance(values, np.full_like(values, 2.0)))  # SB3's convention, which we follow
