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
  model is trained in place: the returned state wraps the same model.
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

Loading checks the sidecar's format and version, the checksum, the algorithm,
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

import functools
import hashlib
import io
import json
import random
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from vcrl import __version__
from vcrl.atomic import write_atomic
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
        torch, sb3 = _import_sb3()
        from stable_baselines3.common.base_class import BaseAlgorithm

        if isinstance(algorithm, str):
            cls = getattr(sb3, algorithm, None)
            if not (isinstance(cls, type) and issubclass(cls, BaseAlgorithm)):
                known = ", ".join(
                    sorted(
                        n
                        for n in dir(sb3)
                        if isinstance(getattr(sb3, n), type) and issubclass(getattr(sb3, n), BaseAlgorithm)
                    )
                )
                raise ValueError(f"unknown Stable-Baselines3 algorithm {algorithm!r}; use one of {known} or a class")
        elif isinstance(algorithm, type) and issubclass(algorithm, BaseAlgorithm):
            cls = algorithm
        else:
            raise TypeError(f"algorithm must be an SB3 algorithm name or class, got {algorithm!r}")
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

    # -- the Trainer interface ------------------------------------------------------

    def train(
        self, subsystem: str, state: SB3State | None, n_steps: int, seed: int = 0, callback: Any = None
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
            if n_steps > 0:
                state.model.learn(int(n_steps), callback=callback, reset_num_timesteps=False, progress_bar=False)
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
        state.model.save(buf)
        data = buf.getvalue()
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
                f"{zip_path} holds an SB3 {meta.get('algorithm')} policy; this trainer runs {self.algorithm_name}"
            )
        if meta.get("policy") != self.policy_name or meta.get("policy_kwargs") != _jsonable(self.policy_kwargs):
            raise PolicyFileError(
                f"{zip_path} does not fit this trainer: policy {meta.get('policy')} {meta.get('policy_kwargs')}, "
                f"expected {self.policy_name} {_jsonable(self.policy_kwargs)}"
            )
        name = meta.get("subsystem")
        if not isinstance(name, str):
            raise PolicyFileError(f"{meta_path} names no subsystem (got {name!r})")
        if subsystem is not None and name != subsystem:
            raise PolicyFileError(f"{zip_path} was trained for subsystem {name!r}, not {subsystem!r}")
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
                raise PolicyFileError(f"{zip_path} does not fit this trainer: {msg}") from None
            if int(model.num_timesteps) != meta.get("steps"):
                raise PolicyFileError(
                    f"{zip_path} has {model.num_timesteps} steps, its sidecar says {meta.get('steps')}"
                )
            rng = _get_rng()  # SB3 reseeded the generators from the model's seed
        finally:
            _set_rng(caller)
        return SB3State(model, str(name), int(meta.get("seed", 0)), rng)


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
