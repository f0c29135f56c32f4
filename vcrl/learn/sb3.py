"""A Stable-Baselines3 adapter: any SB3 algorithm trains a subsystem of any Gymnasium environment.

Optional extra `vcrl[sb3]` (stable-baselines3 and the CPU build torch==2.13.0);
torch and SB3 are imported only when a trainer is made, so this module imports
without them.  torch runs on one thread by default (`torch_threads`): with
small MLPs on few cores more threads were measured to be slower.

    trainer = SB3Trainer(lambda c: LabyrinthEnv("labyrinth", c, observation="onehot"))
    state = trainer.train("c5", None, 50_000, seed=0)      # a fresh policy
    state = trainer.train("c5", state, 50_000, seed=0)     # continues (reset_num_timesteps=False)
    trainer.steps(state)                                   # 100352: whole rollouts of 8 x 64
    probs = trainer.action_probs(state, observations)      # (N, A) float64, for exact verification
    trainer.save("c5.zip", state); state = trainer.load("c5.zip")

Semantics, in the terms of `vcrl.learn.Trainer`:
- `train(subsystem, None, n, seed)` builds `n_envs` copies of `make_env(subsystem)`
  (each in a `Monitor`, in a `DummyVecEnv` unless `vec_env_cls` says otherwise)
  and the algorithm with `seed`; SB3 seeds environment i with seed + i.
- `train(subsystem, state, n, seed)` continues the state's model, its
  optimiser and the episodes in progress; `seed` is then unused (the state
  carries its random streams, as vcrl's PPO state carries its key).  The
  model is trained in place: the returned state is a new `SB3State` around
  the same model (so a cache keyed by the state object sees the change).
- `on_update` is called once per SB3 `train()` call (a PPO update of
  n_epochs, a DQN round of gradient steps) with that call's `train/*`
  diagnostics, prefix dropped (approx_kl, value_loss, loss, ...).  SB3 logs to
  an in-memory logger: nothing is printed and no SB3-... log folder is made.
- SB3 draws from the process-global python, numpy and torch generators.  The
  adapter gives every policy state its own copy of them, installs it around
  each SB3 call and restores the caller's afterwards; so training in two calls
  equals training in one, whatever else the process draws in between.
- For PPO the defaults are the paper's appendix: 8 environments x 64 steps
  (512 per rollout), minibatch 64, 10 epochs, learning rate 2.5e-4, gamma
  0.99, GAE lambda 0.95, clip 0.2, entropy 0, value coefficient 0.5
  (gradient norm 0.5, SB3's default).  Keyword arguments override them; for
  other algorithms they go to the algorithm unchanged.
- `policy` is passed through ("MlpPolicy", "CnnPolicy" for image
  observations, "MultiInputPolicy", or a policy class).
- Which policy a state stands for (`policy_kind`): "sampling", the categorical
  distribution, for actor-critic policies (PPO, A2C); "greedy", the argmax of
  the Q-values, for value methods (DQN; QR-DQN alike).  DQN's
  `predict(deterministic=False)` is epsilon-greedy with the training
  exploration rate; that is not the policy `action_probs` gives (the greedy
  one, `predict(deterministic=True)`).

Hyperparameters in RL Zoo's YAML style (`resolve_settings`, `SB3Trainer.from_settings`):
a mapping with `policy`, `n_envs`, `policy_kwargs` (RL Zoo's string
"dict(net_arch=[64, 64], activation_fn=nn.ReLU)", parsed as data and never
evaluated: `parse_policy_kwargs`) and any argument of the algorithm's
__init__ (`hyperparameters`); an unknown key is named with the nearest known one.

File format (`save` / `load`): the model in SB3's own documented zip format
(`BaseAlgorithm.save`: JSON data, policy and optimiser state dicts; see
https://stable-baselines3.readthedocs.io/en/master/guide/save_format.html),
`NAME.zip`, plus a JSON sidecar `NAME.json` with vcrl's metadata:

    format          "vcrl-sb3-policy"
    schema_version  SCHEMA_VERSION (bumped on any incompatible change; version 1 called it format_version)
    vcrl_version, sb3_version, torch_version
    algorithm       the SB3 class name, e.g. "PPO"
    policy          the policy name or class name
    subsystem       the subsystem it was trained for
    steps           environment steps trained (model.num_timesteps)
    seed, n_envs, config (the algorithm keyword arguments), policy_kwargs
    zip, sha256     the model file's name and checksum
    extra           anything the caller records

So the sidecar's checksum covers both files: a run directory records that of
NAME.json (vcrl.backends.trainers.SB3LabyrinthTrainer).

The zip is written reproducibly, so that the same policy gives the same file
and checksum: its members are stamped 1980-01-01, the wall-clock fields
(start_time, the episode-info buffers) are left out, and the memory
addresses in the human-readable part of SB3's `data` (which SB3 never reads
back) are blanked.  Loading checks the sidecar's format and version, the
checksum, the algorithm,
policy and policy_kwargs against this trainer, and the spaces against the
environment (SB3's check); every problem raises `PolicyFileError` with one
line.  SB3's zip holds cloudpickled objects: load only files you trust (the
checksum guards against accidents, not against an attacker).  After loading,
training continues the parameters, the optimiser and the step count, but not
the episodes in progress nor the random streams (SB3 resets the environments
and reseeds from the model's seed), so it is not bit-identical to never
having saved.
"""

from __future__ import annotations

import ast
import difflib
import functools
import hashlib
import inspect
import io
import json
import random
import re
import zipfile
from collections.abc import Callable, Mapping
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from vcrl import __version__
from vcrl.atomic import write_atomic
from vcrl.fields import check_keys
from vcrl.learn import OnUpdate
from vcrl.learn.io import PolicyFileError, check_header

FORMAT = "vcrl-sb3-policy"
SCHEMA_VERSION = 2

#: The paper's PPO settings (appendix), in SB3's argument names; n_steps is per environment.
PAPER_PPO = {
    "n_steps": 64,
    "batch_size": 64,
    "n_epochs": 10,
    "learning_rate": 2.5e-4,
    "gamma": 0.99,
    "gae_lambda": 0.95,
    "clip_range": 0.2,
    "ent_coef": 0.0,
    "vf_coef": 0.5,
    "max_grad_norm": 0.5,
}

_INSTALL = "pip install 'vcrl[sb3]' (stable-baselines3 and torch==2.13.0, the CPU build)"


def _import_sb3():
    try:
        import stable_baselines3
        import torch
    except ImportError as exc:
        raise ImportError(f"the Stable-Baselines3 adapter needs the optional extra: {_INSTALL} ({exc})") from exc
    return torch, stable_baselines3


# -- algorithms and their hyperparameters (RL Zoo's YAML style) ---------------------------------

#: __init__ arguments that are not hyperparameters: the adapter or the caller sets them.
NOT_HYPERPARAMETERS = frozenset({"self", "env", "seed", "device", "verbose", "tensorboard_log", "_init_setup_model"})
#: RL Zoo keys that mean nothing here, and why.
ZOO_ONLY = {
    "n_timesteps": "the caller decides how long to train (vcrl run: loop n_train, n_max, budget)",
    "normalize": "observations and rewards are used as the environment gives them",
    "frame_stack": "the policy sees the current observation only",
    "env_wrapper": "the environment is the caller's",
    "callback": "callbacks are passed to train()",
}
#: The torch classes policy_kwargs may name (as RL Zoo writes them: nn.ReLU, th.optim.Adam, ...).
TORCH_NAMES = {
    "nn": ("ReLU", "Tanh", "ELU", "LeakyReLU", "SiLU", "GELU", "Sigmoid", "Softplus", "SELU", "CELU", "Mish"),
    "optim": ("Adam", "AdamW", "RMSprop", "SGD"),
}


def algorithm_class(algorithm: str | type) -> Any:
    """The SB3 algorithm class named `algorithm` (stable_baselines3, then sb3_contrib when installed), or the class."""
    _, sb3 = _import_sb3()
    from stable_baselines3.common.base_class import BaseAlgorithm

    def algorithms(module) -> dict[str, type]:
        return {n: c for n in dir(module) if isinstance(c := getattr(module, n), type) and issubclass(c, BaseAlgorithm)}

    if isinstance(algorithm, type):
        if issubclass(algorithm, BaseAlgorithm):
            return algorithm
        raise TypeError(f"algorithm must be an SB3 algorithm name or class, got {algorithm!r}")
    if not isinstance(algorithm, str):
        raise TypeError(f"algorithm must be an SB3 algorithm name or class, got {algorithm!r}")
    known = algorithms(sb3)
    try:
        import sb3_contrib

        known = {**algorithms(sb3_contrib), **known}
    except ImportError:
        pass
    if algorithm in known:
        return known[algorithm]
    near = [n for n in known if n.lower() == algorithm.lower()] or difflib.get_close_matches(algorithm, list(known), 1)
    hint = f" (did you mean {near[0]}?)" if near else ""
    raise ValueError(f"unknown Stable-Baselines3 algorithm {algorithm!r}{hint}; use one of {', '.join(sorted(known))}")


def hyperparameters(algorithm: str | type) -> dict[str, Any]:
    """The algorithm's hyperparameters and their defaults: its __init__ arguments but env, seed, device, logging."""
    cls = algorithm_class(algorithm)
    params = inspect.signature(cls.__init__).parameters.values()
    return {
        p.name: None if p.default is inspect.Parameter.empty else p.default
        for p in params
        if p.name not in NOT_HYPERPARAMETERS and p.kind not in (p.VAR_POSITIONAL, p.VAR_KEYWORD)
    }


def policy_kind(algorithm: str | type, policy: str | type = "MlpPolicy") -> str:
    """ "sampling" for a policy with an action distribution (actor-critic: PPO, A2C), else "greedy" (DQN's argmax Q).

    The same test as `SB3Trainer.action_probs`, so the kind named is the table given."""
    cls = algorithm_class(algorithm)
    policy_cls = cls.policy_aliases.get(policy, policy) if isinstance(policy, str) else policy
    if not isinstance(policy_cls, type):
        raise ValueError(f"{cls.__name__} has no policy {policy!r}; use one of {', '.join(cls.policy_aliases)}")
    return "sampling" if hasattr(policy_cls, "get_distribution") else "greedy"


def _torch_name(node: ast.expr) -> Any:
    """nn.ReLU, th.nn.ReLU, torch.nn.ReLU, th.optim.Adam, ...: the whitelisted torch class, else None."""
    parts: list[str] = []
    while isinstance(node, ast.Attribute):
        parts.insert(0, node.attr)
        node = node.value
    if not isinstance(node, ast.Name):
        return None
    parts.insert(0, node.id)
    if parts[0] in ("th", "torch"):
        parts = parts[1:]
    if len(parts) != 2 or parts[1] not in TORCH_NAMES.get(parts[0], ()):
        return None
    torch, _ = _import_sb3()
    return getattr(getattr(torch, parts[0]), parts[1])


def _literal(node: ast.expr, text: str) -> Any:
    if isinstance(node, ast.Constant) and (node.value is None or isinstance(node.value, bool | int | float | str)):
        return node.value
    if isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.USub | ast.UAdd):
        value = _literal(node.operand, text)
        if isinstance(value, int | float) and not isinstance(value, bool):
            return -value if isinstance(node.op, ast.USub) else value
    if isinstance(node, ast.List | ast.Tuple):
        items = [_literal(x, text) for x in node.elts]
        return items if isinstance(node, ast.List) else tuple(items)
    if isinstance(node, ast.Dict) and all(isinstance(k, ast.Constant) and isinstance(k.value, str) for k in node.keys):
        return {k.value: _literal(v, text) for k, v in zip(node.keys, node.values)}  # type: ignore[union-attr]
    if (
        isinstance(node, ast.Call)
        and isinstance(node.func, ast.Name)
        and node.func.id == "dict"
        and not node.args
        and all(k.arg is not None for k in node.keywords)
    ):
        return {str(k.arg): _literal(k.value, text) for k in node.keywords}
    named = _torch_name(node)
    if named is not None:
        return named
    raise ValueError(
        f"policy_kwargs {text!r}: {ast.unparse(node)} is not allowed (only dict(...) of numbers, strings, booleans, "
        "lists and dicts, and torch classes such as nn.ReLU or th.optim.Adam)"
    )


def parse_policy_kwargs(value: str | Mapping | None) -> dict | None:
    """RL Zoo's policy_kwargs, "dict(net_arch=[64, 64], activation_fn=nn.ReLU)" (or a mapping), as data.

    The text is parsed (`ast`), never evaluated: only dict(...) calls and
    literals of numbers, strings, booleans, lists and dicts pass, plus the
    torch activation and optimiser classes of TORCH_NAMES; anything else (a
    call, a name, an attribute) raises ValueError naming it.  In a mapping,
    strings such as "nn.ReLU" name those classes too.
    """
    if value is None:
        return None
    if isinstance(value, Mapping):
        if not _plain(dict(value)):
            raise ValueError(f"policy_kwargs {dict(value)!r} must hold numbers, strings, booleans, lists and dicts")
        return {k: _resolve_names(v) for k, v in value.items()}
    if not isinstance(value, str):
        raise ValueError(
            f"policy_kwargs must be a string such as 'dict(net_arch=[64, 64])' or a mapping, got {value!r}"
        )
    try:
        node = ast.parse(value.strip(), mode="eval").body
    except SyntaxError:
        raise ValueError(
            f"policy_kwargs {value!r} is not a Python expression such as dict(net_arch=[64, 64])"
        ) from None
    out = _literal(node, value)
    if not isinstance(out, dict):
        raise ValueError(f"policy_kwargs {value!r} must be a dict(...), got {type(out).__name__}")
    return out


def _resolve_names(value: Any) -> Any:
    """Strings in a policy_kwargs mapping that name a whitelisted torch class (nn.ReLU) become that class."""
    if isinstance(value, str):
        try:
            node = ast.parse(value, mode="eval").body
        except SyntaxError:
            return value
        named = _torch_name(node)
        return value if named is None else named
    if isinstance(value, dict):
        return {k: _resolve_names(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return type(value)(_resolve_names(v) for v in value)
    return value


def _plain(value: Any) -> bool:
    """Plain YAML data: what a recorded setting may be."""
    if value is None or isinstance(value, bool | int | float | str):
        return True
    if isinstance(value, list | tuple):
        return all(_plain(v) for v in value)
    if isinstance(value, dict):
        return all(isinstance(k, str) and _plain(v) for k, v in value.items())
    return False


def _check_type(key: str, value: Any, default: Any) -> None:
    """A setting whose default is a number, a boolean or a string must be one too (SB3 itself checks few types);
    train_freq may also be RL Zoo's [n, "step" | "episode"]."""
    number = isinstance(value, int | float) and not isinstance(value, bool)
    if isinstance(default, bool):
        ok, what = isinstance(value, bool), "true or false"
    elif isinstance(default, int | float):
        ok, what = number or (key == "train_freq" and isinstance(value, list | tuple)), "a number"
    elif isinstance(default, str):
        ok, what = isinstance(value, str) or number, "a string or a number"  # SAC's ent_coef: "auto" or a number
    else:
        return
    if not ok:
        raise ValueError(f"sb3 parameter {key} must be {what} (default {default!r}), got {value!r}")


def resolve_settings(algorithm: str | type, settings: Mapping | None = None) -> dict:
    """RL Zoo-style settings checked and completed with every default, as plain data (what vcrl records).

    Keys: policy ("MlpPolicy" unless given; one of the algorithm's policy
    aliases), n_envs (8), the algorithm's hyperparameters (for PPO over the
    paper's defaults; a default that is not plain data is left to SB3) and
    policy_kwargs (as given: RL Zoo's string, or a mapping).  An unknown key
    raises ValueError with the nearest known one.  `from_settings` builds a
    trainer from the result, and resolving it again changes nothing.
    """
    cls = algorithm_class(algorithm)
    if settings is not None and not isinstance(settings, Mapping):
        raise ValueError(f"the sb3 settings must be a mapping, got {settings!r}")
    data = dict(settings or {})
    for key, why in ZOO_ONLY.items():
        if key in data:
            raise ValueError(f"sb3 parameter {key} is not used by vcrl: {why}")
    known = hyperparameters(cls)
    check_keys(data, [*known, "n_envs"], f"sb3 parameters of {cls.__name__}")
    policy = data.get("policy", "MlpPolicy")
    if not isinstance(policy, str) or policy not in cls.policy_aliases:
        raise ValueError(f"sb3 policy {policy!r}: {cls.__name__} has {', '.join(cls.policy_aliases)}")
    parse_policy_kwargs(data.get("policy_kwargs"))  # checked here, recorded as written
    for key, value in data.items():
        _check_type(key, value, known.get(key, 8 if key == "n_envs" else None))
    from stable_baselines3 import PPO

    defaults = {k: v for k, v in known.items() if k not in ("policy", "policy_kwargs") and _plain(v)}
    if issubclass(cls, PPO):
        defaults.update(PAPER_PPO)
    out: dict[str, Any] = {"policy": policy, "n_envs": data.get("n_envs", 8)}
    out.update({k: data.get(k, v) for k, v in defaults.items()})
    out.update({k: v for k, v in data.items() if k not in out})  # a non-plain default the user did set
    out["policy_kwargs"] = data.get("policy_kwargs")
    return out


@dataclass
class SB3State:
    """A trained SB3 model (with its vectorised environments) and what vcrl tracks about it."""

    model: Any  # stable_baselines3 BaseAlgorithm
    subsystem: str
    seed: int
    rng: tuple | None = None  # (python, numpy, torch) generator states the next SB3 call starts from

    @property
    def steps(self) -> int:
        return int(self.model.num_timesteps)


def _monitored(make_env: Callable, subsystem: str):
    from stable_baselines3.common.monitor import Monitor

    return Monitor(make_env(subsystem))


def _jsonable(value: Any) -> Any:
    """Plain JSON data for the sidecar; anything else by its repr (it is recorded, not read back)."""
    if value is None or isinstance(value, bool | int | float | str):
        return value
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, type):
        return f"{value.__module__}.{value.__qualname__}"
    return repr(value)


def policy_paths(path: str | Path) -> tuple[Path, Path]:
    """(model zip, JSON sidecar) for `path`: NAME.zip and NAME.json (`.zip` is added when missing)."""
    path = Path(path)
    if path.suffix == ".json":
        path = path.with_suffix(".zip")
    zip_path = path if path.suffix == ".zip" else path.with_name(path.name + ".zip")
    return zip_path, zip_path.with_suffix(".json")


class SB3Trainer:
    """Trains subsystems with a Stable-Baselines3 algorithm (see the module docstring).

    make_env        subsystem name -> a fresh Gymnasium environment of that subsystem
    algorithm       an SB3 algorithm name ("PPO", "A2C", "DQN", ...) or class
    policy          passed through: "MlpPolicy", "CnnPolicy" (image observations), ...
    n_envs          environments per model (8, as vcrl's PPO)
    vec_env_cls     DummyVecEnv by default (SubprocVecEnv needs a picklable make_env)
    policy_kwargs   passed to the algorithm
    torch_threads   torch.set_num_threads, applied when the trainer is made (1)
    device          "cpu"
    **algo_kwargs   the algorithm's keyword arguments (for PPO over the paper's defaults)
    """

    def __init__(
        self,
        make_env: Callable[[str], Any],
        algorithm: str | type = "PPO",
        policy: str | type = "MlpPolicy",
        n_envs: int = 8,
        *,
        vec_env_cls: type | None = None,
        policy_kwargs: dict | None = None,
        torch_threads: int | None = 1,
        device: str = "cpu",
        **algo_kwargs,
    ):
        torch, _ = _import_sb3()
        cls = algorithm_class(algorithm)
        if isinstance(n_envs, bool) or not isinstance(n_envs, int) or n_envs <= 0:
            raise ValueError(f"n_envs must be a positive integer, got {n_envs!r}")
        if torch_threads is not None:
            torch.set_num_threads(int(torch_threads))
        self.make_env = make_env
        self.algorithm = cls
        self.policy = policy
        self.n_envs = n_envs
        self.vec_env_cls = vec_env_cls
        self.policy_kwargs = dict(policy_kwargs) if policy_kwargs else None
        self.device = device
        from stable_baselines3 import PPO

        self.algo_kwargs = {**PAPER_PPO, **algo_kwargs} if issubclass(cls, PPO) else dict(algo_kwargs)

    @classmethod
    def from_settings(cls, make_env: Callable[[str], Any], algorithm: str | type, settings: Mapping | None, **kw):
        """A trainer from RL Zoo-style settings (`resolve_settings`: policy, n_envs, policy_kwargs, hyperparameters)."""
        resolved = resolve_settings(algorithm, settings)
        policy, n_envs = resolved.pop("policy"), resolved.pop("n_envs")
        policy_kwargs = parse_policy_kwargs(resolved.pop("policy_kwargs"))
        if isinstance(resolved.get("train_freq"), list):  # YAML has no tuples: [4, "step"] as RL Zoo reads it
            resolved["train_freq"] = tuple(resolved["train_freq"])
        return cls(make_env, algorithm, policy, n_envs, policy_kwargs=policy_kwargs, **kw, **resolved)

    # -- names recorded in files ----------------------------------------------------

    @property
    def algorithm_name(self) -> str:
        return self.algorithm.__name__

    @property
    def policy_name(self) -> str:
        return self.policy if isinstance(self.policy, str) else self.policy.__name__

    @property
    def config(self) -> dict:
        """The algorithm's keyword arguments, as JSON data."""
        return _jsonable(self.algo_kwargs)

    @property
    def kind(self) -> str:
        """The policy `action_probs` gives: "sampling" (a distribution: PPO, A2C) or "greedy" (argmax Q: DQN)."""
        return policy_kind(self.algorithm, self.policy)

    # -- building -------------------------------------------------------------------

    def make_vec_env(self, subsystem: str):
        """`n_envs` monitored copies of `make_env(subsystem)` in one VecEnv."""
        from stable_baselines3.common.vec_env import DummyVecEnv

        cls = self.vec_env_cls or DummyVecEnv
        return cls([functools.partial(_monitored, self.make_env, subsystem) for _ in range(self.n_envs)])

    def _new_model(self, subsystem: str, seed: int):
        kwargs = dict(self.algo_kwargs)
        if self.policy_kwargs is not None:
            kwargs["policy_kwargs"] = self.policy_kwargs
        return self.algorithm(
            self.policy, self.make_vec_env(subsystem), seed=int(seed), device=self.device, verbose=0, **kwargs
        )

    def check(self, subsystem: str, observations: Any = None) -> None:
        """Build the algorithm on `subsystem`'s environments and drop it, training nothing: SB3's own checks of
        the spaces and the settings, and (given `observations`) that its policy gives `action_probs`; one
        ValueError line otherwise (the caller's random streams are kept)."""
        caller = _get_rng()
        try:
            model = self._new_model(subsystem, 0)
            if observations is not None:
                self.action_probs(model, observations)
            model.get_env().close()
        except (AssertionError, TypeError, ValueError, KeyError) as exc:  # SB3 asserts the spaces it supports
            msg = re.sub(r"<class '(?:[\w]+\.)*(\w+)'>", r"\1", " ".join(str(exc).split())) or type(exc).__name__
            raise ValueError(f"{self.algorithm_name} does not fit this environment or these settings: {msg}") from None
        finally:
            _set_rng(caller)

    # -- the Trainer interface ------------------------------------------------------

    def train(
        self,
        subsystem: str,
        state: SB3State | None,
        n_steps: int,
        seed: int = 0,
        callback: Any = None,
        on_update: OnUpdate | None = None,
    ) -> SB3State:
        """Train `subsystem` for at least `n_steps` environment steps (whole rollouts for on-policy algorithms)."""
        if isinstance(n_steps, bool) or int(n_steps) != n_steps or n_steps < 0:
            raise ValueError(f"n_steps must be a non-negative integer, got {n_steps!r}")
        if state is not None and state.subsystem != subsystem:
            raise ValueError(f"this policy state was trained for subsystem {state.subsystem!r}, not {subsystem!r}")
        caller = _get_rng()
        try:
            if state is None:
                model = self._new_model(subsystem, seed)  # seeds the global generators from `seed`
                state = SB3State(model, str(subsystem), int(seed))
            else:
                _set_rng(state.rng)
                state = replace(state)  # a new state object, the same (continued) model
            if n_steps > 0:
                logger = _update_logger(on_update)
                state.model.set_logger(logger)
                callbacks = [_update_callback(logger)] + ([] if callback is None else [callback])
                state.model.learn(int(n_steps), callback=callbacks, reset_num_timesteps=False, progress_bar=False)
                logger.flush()
            state.rng = _get_rng()
        finally:
            _set_rng(caller)
        return state

    def steps(self, state: SB3State) -> int:
        """Environment steps the policy has been trained for."""
        return int(state.model.num_timesteps)

    def action_probs(self, state: SB3State | Any, observations, batch_size: int = 1024) -> np.ndarray:
        """pi(a | o) for a batch of observations of a discrete policy: (N, A) float64 rows summing to 1.

        Stochastic policies (PPO, A2C, ...) give their categorical
        distribution; policies without one (DQN) give the greedy action, the
        one `predict(deterministic=True)` takes.  Image observations may be
        channel-last, as the environment returns them.

        What gets certified is this table: for PPO and A2C the *sampling*
        policy, not `predict(deterministic=True)` (a different, greedy policy
        that a certificate of the sampling policy does not cover); for DQN the
        greedy policy, which is what DQN runs.
        """
        torch, _ = _import_sb3()
        from gymnasium import spaces
        from stable_baselines3.common.distributions import CategoricalDistribution

        model = state.model if isinstance(state, SB3State) else state
        policy = model.policy
        if not isinstance(model.action_space, spaces.Discrete):
            raise ValueError(f"action_probs needs a Discrete action space, got {model.action_space}")
        n_actions = int(model.action_space.n)
        obs = np.asarray(observations)
        out = []
        was_training = policy.training
        policy.set_training_mode(False)
        try:
            with torch.no_grad():
                for i in range(0, len(obs), batch_size):
                    x, _ = policy.obs_to_tensor(obs[i : i + batch_size])
                    if hasattr(policy, "get_distribution"):
                        dist = policy.get_distribution(x)
                        if not isinstance(dist, CategoricalDistribution):
                            raise ValueError(f"action_probs needs a categorical policy, got {type(dist).__name__}")
                        p = dist.distribution.probs.double().cpu().numpy()
                    else:
                        a = policy._predict(x, deterministic=True).cpu().numpy().reshape(-1)
                        p = np.eye(n_actions)[a]
                    out.append(p)
        finally:
            policy.set_training_mode(was_training)
        p = np.concatenate(out) if out else np.zeros((0, n_actions))
        return p / p.sum(axis=1, keepdims=True)

    # -- persistence ------------------------------------------------------------------

    def save(self, path: str | Path, state: SB3State, extra: dict | None = None) -> tuple[Path, Path]:
        """Write NAME.zip (SB3's format) and NAME.json (vcrl's metadata), each atomically; returns both paths."""
        torch, sb3 = _import_sb3()
        zip_path, meta_path = policy_paths(path)
        buf = io.BytesIO()
        state.model.save(buf, exclude=list(UNSAVED))
        data = _reproducible(buf.getvalue())
        meta = {
            "format": FORMAT,
            "schema_version": SCHEMA_VERSION,
            "vcrl_version": __version__,
            "sb3_version": sb3.__version__,
            "torch_version": torch.__version__,
            "algorithm": self.algorithm_name,
            "policy": self.policy_name,
            "subsystem": state.subsystem,
            "steps": self.steps(state),
            "seed": state.seed,
            "n_envs": self.n_envs,
            "config": self.config,
            "policy_kwargs": _jsonable(self.policy_kwargs),
            "zip": zip_path.name,
            "sha256": hashlib.sha256(data).hexdigest(),
            "extra": _jsonable(extra or {}),
        }
        write_atomic(zip_path, data)
        write_atomic(meta_path, (json.dumps(meta, indent=2) + "\n").encode())
        return zip_path, meta_path

    def read_metadata(self, path: str | Path) -> dict:
        """The sidecar of a saved policy, after checking its format and version."""
        _, meta_path = policy_paths(path)
        try:
            meta = json.loads(meta_path.read_text())
        except FileNotFoundError:
            raise PolicyFileError(f"policy metadata not found: {meta_path}") from None
        except (OSError, ValueError, UnicodeDecodeError) as exc:
            raise PolicyFileError(f"{meta_path} is not a readable vcrl SB3 sidecar ({type(exc).__name__})") from None
        return check_header(meta, meta_path, FORMAT, SCHEMA_VERSION, what="SB3 policy sidecar")

    def load(self, path: str | Path, subsystem: str | None = None) -> SB3State:
        """Read a saved policy; its environments are fresh copies of make_env(subsystem)."""
        zip_path, meta_path = policy_paths(path)
        meta = self.read_metadata(path)
        if meta.get("algorithm") != self.algorithm_name:
            raise PolicyFileError(
                f"{zip_path} holds an SB3 {meta.get('algorithm')} policy; this trainer runs {self.algorithm_name}",
                misfit=True,
            )
        if meta.get("policy") != self.policy_name or meta.get("policy_kwargs") != _jsonable(self.policy_kwargs):
            raise PolicyFileError(
                f"{zip_path} does not fit this trainer: policy {meta.get('policy')} {meta.get('policy_kwargs')}, "
                f"expected {self.policy_name} {_jsonable(self.policy_kwargs)}",
                misfit=True,
            )
        name = meta.get("subsystem")
        if not isinstance(name, str):
            raise PolicyFileError(f"{meta_path} names no subsystem (got {name!r})")
        if subsystem is not None and name != subsystem:
            raise PolicyFileError(f"{zip_path} was trained for subsystem {name!r}, not {subsystem!r}", misfit=True)
        try:
            data = zip_path.read_bytes()
        except FileNotFoundError:
            raise PolicyFileError(f"policy model not found: {zip_path} (its sidecar {meta_path.name} exists)") from None
        if hashlib.sha256(data).hexdigest() != meta.get("sha256"):
            raise PolicyFileError(f"{zip_path} does not match its sidecar {meta_path.name} (corrupt or replaced)")
        caller = _get_rng()
        try:
            from stable_baselines3.common.save_util import load_from_zip_file

            try:  # first read it, so that a broken file is not mistaken for one that does not fit
                saved, _, _ = load_from_zip_file(io.BytesIO(data), device=self.device)
                if not isinstance(saved, dict) or "observation_space" not in saved:
                    raise ValueError("no data")
            except Exception as exc:
                raise PolicyFileError(f"{zip_path} is not a readable SB3 model ({type(exc).__name__})") from None
            venv = self.make_vec_env(name)
            try:
                model = self.algorithm.load(io.BytesIO(data), env=venv, device=self.device)
            except (ValueError, KeyError, RuntimeError) as exc:  # SB3's space check, or mismatching state dicts
                msg = " ".join(str(exc).split())
                raise PolicyFileError(f"{zip_path} does not fit this trainer: {msg}", misfit=True) from None
            if int(model.num_timesteps) != meta.get("steps"):
                raise PolicyFileError(
                    f"{zip_path} has {model.num_timesteps} steps, its sidecar says {meta.get('steps')}"
                )
            rng = _get_rng()  # SB3 reseeded the generators from the model's seed
        finally:
            _set_rng(caller)
        return SB3State(model, str(name), int(meta.get("seed", 0)), rng)


#: Model fields left out of the zip: wall-clock times and episode statistics (they would change every file).
UNSAVED = ("start_time", "ep_info_buffer", "ep_success_buffer")
_ADDRESS = re.compile(rb" at 0x[0-9a-f]+>")


def _reproducible(data: bytes) -> bytes:
    """SB3's zip with fixed member times and the (never read) memory addresses in `data` blanked."""
    out = io.BytesIO()
    with zipfile.ZipFile(io.BytesIO(data)) as src, zipfile.ZipFile(out, "w", zipfile.ZIP_STORED) as dst:
        for info in src.infolist():
            body = src.read(info.filename)
            if info.filename == "data":
                body = _ADDRESS.sub(b" at 0x0>", body)
            dst.writestr(zipfile.ZipInfo(info.filename, date_time=(1980, 1, 1, 0, 0, 0)), body)
    return out.getvalue()


def _update_logger(on_update: OnUpdate | None) -> Any:
    """An in-memory SB3 logger that hands each `train()` call's train/* values to `on_update` (at `flush`)."""
    from stable_baselines3.common.logger import Logger

    class UpdateLogger(Logger):
        def __init__(self) -> None:
            super().__init__(folder=None, output_formats=[])
            self.pending: dict[str, float] = {}

        def record(self, key: str, value: Any, exclude: Any = None) -> None:
            super().record(key, value, exclude)
            if key.startswith("train/") and isinstance(value, int | float | np.generic):
                self.pending[key[len("train/") :]] = float(value)

        def flush(self) -> None:
            """Hand over what the last train() call recorded (nothing when no update happened since)."""
            if self.pending and on_update is not None:
                on_update(dict(self.pending))
            self.pending = {}

    return UpdateLogger()


def _update_callback(logger: Any) -> Any:
    """Flushes `logger` at each rollout start: SB3 calls train() between two rollouts (and once before learn ends)."""
    from stable_baselines3.common.callbacks import BaseCallback

    class Flush(BaseCallback):
        def _on_rollout_start(self) -> None:
            logger.flush()

        def _on_step(self) -> bool:
            return True

    return Flush()


def _get_rng() -> tuple:
    import torch

    return random.getstate(), np.random.get_state(), torch.get_rng_state()


def _set_rng(rng: tuple | None) -> None:
    if rng is None:
        return
    import torch

    random.setstate(rng[0])
    np.random.set_state(rng[1])
    torch.set_rng_state(rng[2])
