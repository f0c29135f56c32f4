"""PPO in JAX: rollout and update jitted end to end, many environments in `vmap`.

One algorithm in one place, in the manner of CleanRL and PureJaxRL, with the
defaults of the paper's appendix (gamma 0.99, GAE lambda 0.95, clip 0.2,
entropy 0, value coefficient 0.5, learning rate 2.5e-4, minibatch 64, 10
epochs) and Stable-Baselines3's conventions where the paper is silent
(orthogonal initialisation, Adam eps 1e-5, gradient norm 0.5, advantages
normalised per minibatch, value loss = MSE, time-outs bootstrapped with the
value of the final observation).  Two defaults differ from SB3, each with a
switch back (PPOConfig): a zero-initialised value head (`value_head_gain`),
and lazy Adam on one-hot lookup layers (`sparse_updates`).

The environment is a `FunctionalEnv` handed in by the caller, so this module
imports no environment code; its parameters (layout, entry and exit sets,
horizon) are array data, so one compiled update serves every subsystem.
"""

from __future__ import annotations

import dataclasses
import math
import os

from vcrl.jaxsetup import jax_defaults

os.environ.update(jax_defaults())  # before JAX is imported: the CPU, and the compilation cache

from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cache
from typing import Any, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax


class FunctionalEnv(NamedTuple):
    """A pure environment: `reset(key, params) -> (state, obs)`, `step(key, state, action, params) -> out`
    with out.state, out.reward, out.terminated, out.truncated; `features(state, params)` is the
    network input (or an integer index when `n_categories` > 0); `start(row, params)` builds the state that starts at a given start-state row
    (used to estimate success state by state).  `n_actions` > 0 for a discrete action space,
    else `action_dim` for a continuous one."""

    reset: Callable
    step: Callable
    features: Callable
    start: Callable | None = None
    n_actions: int = 0
    action_dim: int = 0
    action_low: float = -1.0
    action_high: float = 1.0
    n_categories: int = 0  # > 0: features are integer indices in [0, n_categories) (one-hot inputs)


@dataclass(frozen=True)
class PPOConfig:
    """PPO hyperparameters (defaults: the paper's appendix; 8 x 64 = 512 steps per rollout, as the authors' code)."""

    n_envs: int = 8
    n_steps: int = 64  # per environment per rollout
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip: float = 0.2
    ent_coef: float = 0.0
    vf_coef: float = 0.5
    learning_rate: float = 2.5e-4
    minibatch_size: int = 64
    n_epochs: int = 10
    max_grad_norm: float = 0.5
    adam_eps: float = 1e-5
    hidden: tuple[int, ...] = (64, 64)
    normalize_advantage: bool = True
    network: str = "mlp"  # "mlp" or "cnn" (Nature-DQN torso for image features)
    # Orthogonal gain of the value head's initial weights.  SB3 uses 1.0; vcrl's default 0.0 starts
    # with V = 0, so that under a sparse reward every advantage is 0 until the first success.  With
    # 1.0 the random initial V acts as a random shaping potential: PPO (entropy 0) follows it, turns
    # deterministic before it ever reaches the exit, and never recovers.  Measured on the labyrinth
    # (T_c = 100, c3 and c4, seeds 0-4, 200k steps): with 1.0 c4 seed 0 never succeeded (and in ICRL
    # seed 0 c3 stayed at 0 for its whole 500k steps); with 0.0 all ten learned within 50k steps.
    value_head_gain: float = 0.0
    # One-hot (`n_categories`) inputs only: Adam on the lookup layer updates just the rows of the
    # states in the minibatch (lazy Adam, as TF Addons' LazyAdam and torch's SparseAdam), so a
    # minibatch step costs O(minibatch) rather than O(states).  False: dense Adam on every row (SB3).
    # The first step from a fresh state is identical either way; later steps differ only in that
    # rows absent from a minibatch keep still instead of coasting on their momentum.
    sparse_updates: bool = True

    def __post_init__(self):
        for name in ("n_envs", "n_steps", "minibatch_size", "n_epochs"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v <= 0:
                raise ValueError(f"{name} must be positive (an integer), got {v!r}")
        for name in (
            "gamma",
            "gae_lambda",
            "clip",
            "ent_coef",
            "vf_coef",
            "learning_rate",
            "max_grad_norm",
            "adam_eps",
            "value_head_gain",
        ):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | float) or v < 0:
                raise ValueError(f"{name} must be a non-negative number, got {v!r}")
        if isinstance(self.hidden, str) or not all(
            isinstance(h, int) and not isinstance(h, bool) and h > 0 for h in self.hidden
        ):
            raise ValueError(f"hidden must be a list of positive integers, got {self.hidden!r}")
        if self.rollout_size % self.minibatch_size:
            raise ValueError(
                f"n_envs * n_steps = {self.rollout_size} must be a multiple of minibatch_size = {self.minibatch_size}"
            )
        for name in ("gamma", "gae_lambda"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} must lie in [0, 1], got {getattr(self, name)!r}")
        for name in ("clip", "learning_rate", "max_grad_norm", "adam_eps"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)!r}")
        if not self.vf_coef >= 0:
            raise ValueError(f"vf_coef must be non-negative, got {self.vf_coef!r}")
        if not isinstance(self.sparse_updates, bool):
            raise ValueError(f"sparse_updates must be true or false, got {self.sparse_updates!r}")
        if self.network not in ("mlp", "cnn"):
            raise ValueError(f"unknown network {self.network!r}; use 'mlp' or 'cnn'")
        object.__setattr__(self, "hidden", tuple(self.hidden))

    @property
    def rollout_size(self) -> int:
        return self.n_envs * self.n_steps


def _dense(n: int, gain: float) -> nn.Dense:
    return nn.Dense(n, kernel_init=nn.initializers.orthogonal(gain), bias_init=nn.initializers.zeros)


def valid_conv(x: jax.Array, kernel: jax.Array, stride: int) -> jax.Array:
    """A VALID strided convolution (NHWC, HWIO kernel) as unit-stride patches and one matmul.

    The same function as `nn.Conv(padding="VALID")`, about 6x faster on CPU for
    the Nature CNN (XLA's CPU convolution and its gradient are slow for these
    shapes).  When the kernel is a multiple of the stride the input is first
    rearranged space-to-depth, so few patches are sliced.
    """
    k, s = kernel.shape[0], stride
    *lead, h, w, c = x.shape
    oh, ow = (h - k) // s + 1, (w - k) // s + 1
    if s > 1 and k % s == 0:
        q = k // s
        x = x[..., : s * (oh - 1) + k, : s * (ow - 1) + k, :]
        x = x.reshape(*lead, oh - 1 + q, s, ow - 1 + q, s, c)
        x = jnp.swapaxes(x, -4, -3).reshape(*lead, oh - 1 + q, ow - 1 + q, s * s * c)
        kernel = kernel.reshape(q, s, q, s, c, -1).transpose(0, 2, 1, 3, 4, 5).reshape(q, q, s * s * c, -1)
        k, s, c = q, 1, s * s * c
    cols = [x[..., i : i + s * (oh - 1) + 1 : s, j : j + s * (ow - 1) + 1 : s, :] for i in range(k) for j in range(k)]
    patches = jnp.concatenate(cols, axis=-1) if len(cols) > 1 else cols[0]
    return patches @ kernel.reshape(k * k * c, -1)


class _Conv(nn.Module):
    """`nn.Conv(features, (k, k), (s, s), padding="VALID")` with the same parameters, computed by `valid_conv`."""

    features: int
    kernel_size: int
    stride: int

    @nn.compact
    def __call__(self, x):
        k = self.kernel_size
        kernel = self.param("kernel", nn.initializers.orthogonal(math.sqrt(2)), (k, k, x.shape[-1], self.features))
        bias = self.param("bias", nn.initializers.zeros, (self.features,))
        return valid_conv(x, kernel, self.stride) + bias


class NatureCNN(nn.Module):
    """The Nature-DQN torso (32x8x8/4, 64x4x4/2, 64x3x3/1, dense 512), as in the paper's Section 6.2."""

    @nn.compact
    def __call__(self, x):
        x = x.astype(jnp.float32) / 255.0
        for i, (feat, k, s) in enumerate(((32, 8, 4), (64, 4, 2), (64, 3, 1))):
            x = nn.relu(_Conv(feat, k, s, name=f"Conv_{i}")(x))
        x = x.reshape(x.shape[:-3] + (-1,))
        return nn.relu(_dense(512, math.sqrt(2))(x))


class OneHotDense(nn.Module):
    """Dense layer on the one-hot encoding of an integer input, computed as a row lookup.

    The same function (and the same orthogonal initialisation) as nn.Dense on
    one_hot(x, n_categories), without the matrix product.
    """

    features: int
    n_categories: int

    @nn.compact
    def __call__(self, idx):
        kernel = self.param("kernel", nn.initializers.orthogonal(math.sqrt(2)), (self.n_categories, self.features))
        bias = self.param("bias", nn.initializers.zeros, (self.features,))
        return kernel[idx] + bias


class ActorCritic(nn.Module):
    """Separate tanh MLPs for policy and value (SB3's MlpPolicy), or a shared CNN torso with linear heads.

    Returns (logits or Gaussian mean, value); a continuous policy has a
    state-independent log standard deviation parameter.
    """

    n_out: int
    hidden: tuple[int, ...]
    continuous: bool = False
    network: str = "mlp"
    n_categories: int = 0  # > 0: x is an integer index, one-hot encoded by the first layer
    value_gain: float = 0.0  # orthogonal gain of the value head (0: zero-initialised)

    @nn.compact
    def __call__(self, x):
        if self.network == "cnn":
            pi = vf = NatureCNN()(x)
        else:
            pi = vf = x if self.n_categories else x.astype(jnp.float32)
            for i, h in enumerate(self.hidden):
                layer = OneHotDense(h, self.n_categories) if i == 0 and self.n_categories else _dense(h, math.sqrt(2))
                pi = nn.tanh(layer(pi))
            for i, h in enumerate(self.hidden):
                layer = OneHotDense(h, self.n_categories) if i == 0 and self.n_categories else _dense(h, math.sqrt(2))
                vf = nn.tanh(layer(vf))
        out = _dense(self.n_out, 0.01)(pi)
        value = _dense(1, self.value_gain)(vf)[..., 0]
        if self.continuous:
            log_std = self.param("log_std", nn.initializers.zeros, (self.n_out,))
            return (out, jnp.broadcast_to(log_std, out.shape)), value
        return out, value


def log_prob(dist, action, continuous: bool):
    if continuous:
        mean, log_std = dist
        z = (action - mean) / jnp.exp(log_std)
        return jnp.sum(-0.5 * z**2 - log_std - 0.5 * jnp.log(2 * jnp.pi), axis=-1)
    return jnp.take_along_axis(jax.nn.log_softmax(dist), action[..., None], axis=-1)[..., 0]


def entropy(dist, continuous: bool):
    if continuous:
        _, log_std = dist
        return jnp.sum(log_std + 0.5 * jnp.log(2 * jnp.pi * jnp.e), axis=-1)
    logp = jax.nn.log_softmax(dist)
    return -jnp.sum(jnp.exp(logp) * logp, axis=-1)


def sample(key, dist, continuous: bool):
    if continuous:
        mean, log_std = dist
        return mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape)
    return jax.random.categorical(key, dist)


def bootstrap_timeouts(reward, truncated, final_value, gamma: float):
    """The reward PPO trains on: `reward + gamma * V(final observation)` on a time-out, else `reward`.

    A time-out (`truncated`, the horizon reached) is not a failure of the value function, so
    the step's target keeps the value of the state it stopped in (SB3's convention); `gae`
    then cuts the recursion there as at any episode end.
    """
    return reward + gamma * final_value * truncated


def gae(values, rewards, dones, last_value, gamma: float, gae_lambda: float):
    """Generalised advantage estimates and returns of a rollout (Schulman et al. 2017, eqs. (11)-(12)).

    `values`, `rewards`, `dones` have shape (T, ...) (time first; any batch shape after it),
    `last_value` the batch shape: V of the observation after the last step.  Row t holds
    V(s_t), the reward r_t of the step from s_t, and whether that step ended the episode; when
    it did, s_{t+1} is the next episode's first state, so `nonterminal_t = 1 - done_t` cuts
    the recursion there:

        delta_t = r_t + gamma * nonterminal_t * V(s_{t+1}) - V(s_t)
        A_t     = delta_t + gamma * lambda * nonterminal_t * A_{t+1},   A_T = 0, V(s_T) = last_value

    Returns (A, A + values): the advantages and the value targets (lambda-returns).  A time-out
    (truncation) is an episode end like any other here; PPO bootstraps it by folding
    gamma * V(final observation) into that step's reward before calling this (SB3's convention).
    `gamma` and `gae_lambda` are Python floats (constants of the compiled update).
    """

    def back(carry, x):
        adv_next, v_next = carry
        v, r, d = x
        nonterminal = 1.0 - d.astype(jnp.float32)
        delta = r + gamma * v_next * nonterminal - v
        adv = delta + gamma * gae_lambda * nonterminal * adv_next
        return (adv, v), adv

    _, adv = jax.lax.scan(back, (jnp.zeros_like(last_value), last_value), (values, rewards, dones), reverse=True)
    return adv, adv + values


def ppo_loss(
    logp, logp_old, adv, value, ret, ent, clip: float, vf_coef: float, ent_coef: float, normalize_advantage: bool
):
    """PPO's minibatch loss and its statistics, from the network's outputs on the minibatch.

    `logp`: log pi_theta(a | s) of the minibatch's actions under the current parameters,
    `logp_old`: the same under the rollout's parameters, `adv`: their advantages, `value`:
    V_theta(s), `ret`: the value targets, `ent`: the policy's entropy at each s (all of shape (B,)).
    With r = exp(logp - logp_old) and A the advantages (standardised over the minibatch,
    (A - mean) / (std + 1e-8) with the population std, when `normalize_advantage`, as SB3):

        policy_loss = mean(max(-A r, -A clip(r, 1 - clip, 1 + clip)))     (-L^CLIP, eq. (7))
        value_loss  = mean((ret - value)^2)
        entropy     = mean(ent)
        loss        = policy_loss + vf_coef * value_loss - ent_coef * entropy

    Returns (loss, stats): stats holds those four and SB3's diagnostics, which take no part in
    the gradient: approx_kl = mean((r - 1) - log r) (an unbiased, non-negative estimator of
    KL(pi_old || pi_theta)), clip_fraction = mean(|r - 1| > clip).
    """
    if normalize_advantage:
        adv = (adv - adv.mean()) / (adv.std() + 1e-8)
    log_ratio = logp - logp_old
    ratio = jnp.exp(log_ratio)
    pg = jnp.maximum(-adv * ratio, -adv * jnp.clip(ratio, 1 - clip, 1 + clip)).mean()
    v_loss = jnp.mean((ret - value) ** 2)
    ent = ent.mean()
    loss = pg + vf_coef * v_loss - ent_coef * ent
    stats = {
        "loss": loss,
        "policy_loss": pg,
        "value_loss": v_loss,
        "entropy": ent,
        "approx_kl": jnp.mean((ratio - 1) - log_ratio),
        "clip_fraction": jnp.mean((jnp.abs(ratio - 1) > clip).astype(jnp.float32)),
    }
    return loss, jax.lax.stop_gradient(stats)


def explained_variance(values, returns):
    """1 - Var[returns - values] / Var[returns] (SB3's), NaN when Var[returns] = 0.

    1: the values predict the returns exactly; 0: no better than a constant; negative: worse.
    With a constant target the ratio is undefined and, as SB3, this is NaN (for instance
    before the first reward under a sparse reward and a zero value head).  "Constant" is
    tested exactly (all returns equal), not on the float32 variance, which rounding can
    leave a little above 0 for equal returns (and SB3's test `var == 0` then misses).
    """
    constant = jnp.min(returns) == jnp.max(returns)
    var_ret = jnp.where(constant, 1.0, jnp.var(returns))
    return jnp.where(constant, jnp.nan, 1 - jnp.var(returns - values) / var_ret)


class PPOState(NamedTuple):
    """Everything needed to continue training exactly where it stopped."""

    params: Any
    opt_state: Any
    env_state: Any
    features: jax.Array
    key: jax.Array
    steps: jax.Array  # environment steps trained so far (int)


@dataclass(frozen=True)
class PPO:
    """The trainer for one environment family: `init` a policy, then `train` it for more steps."""

    env: FunctionalEnv
    config: PPOConfig = field(default_factory=PPOConfig)

    @property
    def continuous(self) -> bool:
        return self.env.n_actions == 0

    @property
    def network(self) -> ActorCritic:
        c = self.config
        n_out = self.env.action_dim if self.continuous else self.env.n_actions
        return ActorCritic(n_out, c.hidden, self.continuous, c.network, self.env.n_categories, c.value_head_gain)

    @property
    def sparse(self) -> bool:
        """Lazy Adam on the one-hot lookup layer (see PPOConfig.sparse_updates)."""
        return self.config.sparse_updates and self.env.n_categories > 0 and self.config.network == "mlp"

    def optimizer(self) -> optax.GradientTransformation:
        """Gradient clipping by global norm, then Adam (SB3's).  With `sparse`, the other parameters' Adam."""
        c = self.config
        # Adam is elementwise, so running it on all parameters as one flat vector is the same
        # update; one fused kernel instead of one per leaf (about 1.35x faster PPO here)
        adam = optax.flatten(optax.adam(c.learning_rate, eps=c.adam_eps))
        if self.sparse:
            return adam
        return optax.chain(optax.clip_by_global_norm(c.max_grad_norm), adam)

    def init_optimizer(self, params):
        if not self.sparse:
            return self.optimizer().init(params)
        dense, tables = _split_tables(params)
        return (self.optimizer().init(dense), {k: (jnp.zeros_like(t), jnp.zeros_like(t)) for k, t in tables.items()})

    def init(self, env_params, seed: int) -> PPOState:
        """A fresh policy and fresh environments, from `seed`."""
        return _init_fn(self)(env_params, jax.random.PRNGKey(seed))

    def train(self, state: PPOState, env_params, n_steps: int, callback: Callable | None = None) -> PPOState:
        """Continue training for at least `n_steps` environment steps (whole rollouts; 0 trains nothing).

        After each update `callback(i, n_updates, state, metrics)` (i from 1), where `metrics` holds
        scalar arrays with SB3's names and definitions (see `ppo_loss`, `explained_variance`):
        loss, policy_loss, value_loss, entropy, approx_kl, clip_fraction -- each averaged over all
        minibatches of all epochs (SB3 logs the same averages, except that its `train/loss` is the
        last minibatch's and its `train/entropy_loss` is -entropy); explained_variance of the
        rollout's values against its GAE returns (NaN when the returns are constant); episodes,
        the episodes that ended in the rollout (terminated or truncated); successes, the sum of
        the environment's rewards over the rollout (without the time-out bootstrap), which counts
        successes under a reward of 1 on success.
        """
        if n_steps <= 0:
            return state
        update = _update_fn(self)
        n_updates = max(1, math.ceil(n_steps / self.config.rollout_size))
        for i in range(n_updates):
            state, metrics = update(state, env_params)
            if callback is not None:
                callback(i + 1, n_updates, state, metrics)
        return state

    def action_probs(self, params, features: jax.Array) -> np.ndarray:
        """pi(a | x) for a batch of features (discrete actions), in float64 with rows summing to 1."""
        p = np.asarray(_probs_fn(self)(params, features), dtype=np.float64)
        return p / p.sum(axis=-1, keepdims=True)


@cache
def _init_fn(algo: PPO):
    env, c, net = algo.env, algo.config, algo.network

    @jax.jit
    def init(env_params, key):
        k_net, k_env, key = jax.random.split(key, 3)
        env_state, _ = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(k_env, c.n_envs), env_params)
        feats = jax.vmap(env.features, in_axes=(0, None))(env_state, env_params)
        params = net.init(k_net, feats[:1])
        opt_state = algo.init_optimizer(params)
        return PPOState(params, opt_state, env_state, feats, key, jnp.zeros((), jnp.int32))

    return init


@cache
def _probs_fn(algo: PPO):
    net = algo.network
    return jax.jit(lambda params, x: jax.nn.softmax(net.apply(params, x)[0]))


def _split_tables(params) -> tuple[dict, dict]:
    """(the other parameters, the lookup layers' kernels), as flat dicts keyed by parameter path."""
    from flax.traverse_util import flatten_dict

    flat = flatten_dict(params)
    is_table = lambda path: path[-1] == "kernel" and path[-2].startswith("OneHotDense")
    return {k: v for k, v in flat.items() if not is_table(k)}, {k: v for k, v in flat.items() if is_table(k)}


def _merge_tables(dense: dict, tables: dict):
    from flax.traverse_util import unflatten_dict

    return unflatten_dict({**dense, **tables})


def _sparse_step(c: PPOConfig, tx, grad_fn, params, opt_state, mb):
    """One minibatch step with lazy Adam on the lookup tables (PPOConfig.sparse_updates).

    The loss is differentiated with respect to the minibatch's gathered table
    rows (the tables replaced by those rows, the indices by 0..B-1), so no
    dense table gradient is formed; rows of repeated states are summed.  The
    gradient is clipped by its global norm exactly as optax.clip_by_global_norm
    would clip the dense gradient (the norms are equal), the other parameters
    take optax's Adam, and the touched rows take the same Adam update with the
    shared step count.
    """
    idx, *rest = mb
    b = idx.shape[0]
    dense, tables = _split_tables(params)
    rows = {k: t[idx] for k, t in tables.items()}
    (_, stats), (g_dense, g_rows) = grad_fn(dense, rows, (jnp.arange(b, dtype=idx.dtype), *rest))
    u, inv = jnp.unique(idx, size=b, fill_value=next(iter(tables.values())).shape[0], return_inverse=True)
    g_u = {k: jax.ops.segment_sum(g, inv.reshape(-1), num_segments=b) for k, g in g_rows.items()}
    norm = optax.tree.norm((g_dense, g_u))
    scale = jnp.where(norm < c.max_grad_norm, 1.0, c.max_grad_norm / norm)
    g_dense, g_u = jax.tree.map(lambda g: g * scale, (g_dense, g_u))
    dense_state, moments = opt_state
    updates, dense_state = tx.update(g_dense, dense_state, dense)
    dense = optax.apply_updates(dense, updates)
    t = dense_state[0].count  # optax.adam's step count, already incremented for this step
    b1, b2 = 0.9, 0.999  # optax.adam's defaults, as used for the other parameters
    new_tables, new_moments = {}, {}
    for k, table in tables.items():
        m, v = moments[k]
        m_u = b1 * m.at[u].get(mode="fill", fill_value=0.0) + (1 - b1) * g_u[k]
        v_u = b2 * v.at[u].get(mode="fill", fill_value=0.0) + (1 - b2) * g_u[k] ** 2
        m_hat = m_u / (1 - b1 ** t.astype(jnp.float32))
        v_hat = v_u / (1 - b2 ** t.astype(jnp.float32))
        step = -c.learning_rate * m_hat / (jnp.sqrt(v_hat) + c.adam_eps)
        new_tables[k] = table.at[u].add(step, mode="drop")
        new_moments[k] = (m.at[u].set(m_u, mode="drop"), v.at[u].set(v_u, mode="drop"))
    return _merge_tables(dense, new_tables), (dense_state, new_moments), stats


@cache
def _update_fn(algo: PPO):
    """One PPO iteration (rollout of n_envs x n_steps, GAE, n_epochs of minibatch updates), jitted."""
    env, c, net, cont = algo.env, algo.config, algo.network, algo.continuous
    tx = algo.optimizer()
    v_step = jax.vmap(env.step, in_axes=(0, 0, 0, None))
    v_reset = jax.vmap(env.reset, in_axes=(0, None))
    v_feat = jax.vmap(env.features, in_axes=(0, None))

    def rollout_step(carry, _):
        params, env_state, feats, key, env_params = carry
        key, k_act, k_step, k_reset = jax.random.split(key, 4)
        dist, value = net.apply(params, feats)
        action = sample(k_act, dist, cont)
        logp = log_prob(dist, action, cont)
        env_action = jnp.clip(action, env.action_low, env.action_high) if cont else action
        out = v_step(jax.random.split(k_step, c.n_envs), env_state, env_action, env_params)
        done = out.terminated | out.truncated
        _, final_value = net.apply(params, v_feat(out.state, env_params))
        reward = bootstrap_timeouts(out.reward, out.truncated, final_value, c.gamma)
        fresh, _ = v_reset(jax.random.split(k_reset, c.n_envs), env_params)
        nxt = jax.tree.map(
            lambda a, b: jnp.where(done.reshape(done.shape + (1,) * (a.ndim - 1)), a, b), fresh, out.state
        )
        transition = (feats, action, logp, value, reward, done, out.reward)
        return (params, nxt, v_feat(nxt, env_params), key, env_params), transition

    def loss_fn(params, batch, net=net):
        feats, action, logp_old, adv, ret = batch
        dist, value = net.apply(params, feats)
        logp = log_prob(dist, action, cont)
        ent = entropy(dist, cont)
        return ppo_loss(logp, logp_old, adv, value, ret, ent, c.clip, c.vf_coef, c.ent_coef, c.normalize_advantage)

    # lazy Adam: the loss as a function of the other parameters and the minibatch's table rows,
    # through the same network with a B-row lookup table (row i is the minibatch's i-th state)
    rows_net = dataclasses.replace(net, n_categories=c.minibatch_size)
    sparse_grad = jax.value_and_grad(
        lambda dense, rows, mb: loss_fn(_merge_tables(dense, rows), mb, rows_net), argnums=(0, 1), has_aux=True
    )

    @jax.jit
    def update(state: PPOState, env_params):
        carry = (state.params, state.env_state, state.features, state.key, env_params)
        (params, env_state, feats, key, _), traj = jax.lax.scan(rollout_step, carry, None, c.n_steps)
        t_feats, t_action, t_logp, t_value, t_reward, t_done, t_raw = traj
        _, last_value = net.apply(params, feats)
        adv, ret = gae(t_value, t_reward, t_done, last_value, c.gamma, c.gae_lambda)
        flat = jax.tree.map(lambda x: x.reshape((c.rollout_size,) + x.shape[2:]), (t_feats, t_action, t_logp, adv, ret))
        n_mb = c.rollout_size // c.minibatch_size

        def epoch(carry, _):
            params, opt_state, key = carry
            key, k_perm = jax.random.split(key)
            perm = jax.random.permutation(k_perm, c.rollout_size)
            mbs = jax.tree.map(lambda x: x[perm].reshape((n_mb, c.minibatch_size) + x.shape[1:]), flat)

            def minibatch(carry, mb):
                params, opt_state = carry
                if algo.sparse:
                    params, opt_state, stats = _sparse_step(c, tx, sparse_grad, params, opt_state, mb)
                    return (params, opt_state), stats
                (_, stats), grads = jax.value_and_grad(loss_fn, has_aux=True)(params, mb)
                updates, opt_state = tx.update(grads, opt_state, params)
                return (optax.apply_updates(params, updates), opt_state), stats

            (params, opt_state), stats = jax.lax.scan(minibatch, (params, opt_state), mbs, unroll=min(n_mb, 8))
            return (params, opt_state, key), stats

        (params, opt_state, key), stats = jax.lax.scan(epoch, (params, state.opt_state, key), None, c.n_epochs)
        # the minibatch statistics averaged over all minibatches of all epochs (see ppo_loss), and the rollout's
        metrics = {k: v.mean() for k, v in stats.items()}
        metrics["explained_variance"] = explained_variance(t_value.reshape(-1), ret.reshape(-1))
        metrics["episodes"] = t_done.sum()
        metrics["successes"] = t_raw.sum()
        new = PPOState(params, opt_state, env_state, feats, key, state.steps + c.rollout_size)
        return new, metrics

    return update
