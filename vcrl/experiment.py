"""Wiring an ICRL run: configuration files, backend, run directory, resume, summary.

A thin shell between the CLI and the core: it reads and validates the user's
configuration, records the fully resolved configuration (seed, versions, the
layout itself) in the run directory, and rebuilds the same run from it.
"""

from __future__ import annotations

import json
import platform
import time
from dataclasses import asdict
from importlib import metadata
from pathlib import Path
from typing import Any

import yaml

from vcrl import __version__, yamlio
from vcrl.fields import check_keys, from_mapping
from vcrl.icrl import ICRL, Capability, ICRLConfig, LoopState, summary
from vcrl.icrl.executor import Executor
from vcrl.rundir import RunDir, RunDirError, dependency_record, stamp
from vcrl.trainer_names import BUILTIN_TRAINERS


class ConfigError(ValueError):
    """A configuration file or value is invalid."""


CONFIG_SECTIONS = {"trainer", "env", "ppo", "loop", "sb3", "model_based"}
ENV_KEYS = {"observation", "pixels"}
#: Built-in run names that stand for a layout plus settings (`vcrl run labyrinth-pixels`): the paper's
#: Section 6.2, the labyrinth seen through egocentric images (vcrl.envs.pixels) with the Nature CNN.
PRESETS = {"labyrinth-pixels": ("labyrinth", {"env": {"observation": "pixels"}})}


def with_env(user: dict, observation: str | None = None, tile_size: int | None = None) -> dict:
    """`user` with the command line's env settings on top (`--tile-size` implies image observations)."""
    env = dict(user.get("env") or {})
    if tile_size is not None:
        env.setdefault("observation", "pixels")
        env["pixels"] = {**(env.get("pixels") or {}), "tile_size": tile_size}
    if observation is not None:
        env["observation"] = observation
    return {**user, "env": env} if env else user


def load_config(path: str | Path | None) -> dict:
    """A user configuration: {trainer: ppo|optimal|model-based|sb3:ALGORITHM, env: {observation}, ppo: {PPOConfig
    fields}, sb3: {RL Zoo-style hyperparameters of the SB3 algorithm}, model_based: {ModelBasedConfig fields},
    loop: {ICRLConfig fields}}."""
    if path is None:
        return {}
    try:
        data = yamlio.load(Path(path).read_text())
    except FileNotFoundError:
        raise ConfigError(f"config file not found: {path}") from None
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML at {yamlio.describe(exc)}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"cannot read config file {path}: {type(exc).__name__}") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: the config must be a mapping with sections {', '.join(sorted(CONFIG_SECTIONS))}")
    if "schema_version" in data and "layout" in data:  # a run's own config.yaml: reuse its settings
        data = {k: v for k, v in data.items() if k in CONFIG_SECTIONS}
        data["env"] = {k: v for k, v in (data.get("env") or {}).items() if v is not None}
    try:
        check_keys(data, CONFIG_SECTIONS, "config sections")
    except ValueError as exc:
        raise ConfigError(f"{path}: {exc}") from None
    for sec in ("env", "ppo", "loop", "sb3", "model_based"):
        if sec in data and data[sec] is not None and not isinstance(data[sec], dict):
            raise ConfigError(f"{path}: '{sec}' must be a mapping")
    return data


def resolve(layout: str, user: dict, seed: int | None, delta: float | None, trainer: str | None = None) -> dict:
    """The fully resolved configuration, validated by building every part once, with what the run depends on
    (`dependencies`: the sha256 of the layout text, and the file and sha256 of every module a system file imports;
    `vcrl verify` and `--resume` refuse a run whose dependencies have changed)."""
    from vcrl.envs.system import recording_imports

    with recording_imports() as modules:
        config = _resolve(layout, user, seed, delta, trainer)
    return {**config, "dependencies": dependency_record(config["layout"]["text"], modules)}


def _resolve(layout: str, user: dict, seed: int | None, delta: float | None, trainer: str | None = None) -> dict:
    from vcrl.envs.layout import load_layout, resolve_layout_path
    from vcrl.envs.system import is_system_text, load_system
    from vcrl.learn.ppo import PPOConfig

    preset = None
    if str(layout) in PRESETS and not Path(layout).exists():
        preset, (layout, defaults) = str(layout), PRESETS[str(layout)]
        user = {**defaults, **user, **{k: {**v, **user.get(k, {})} for k, v in defaults.items()}}
    try:  # unreadable or binary files are load_layout's to report
        text = resolve_layout_path(layout).read_text() if resolve_layout_path(layout).is_file() else None
    except (OSError, UnicodeDecodeError):
        text = None
    from vcrl.envs.ball import is_ball_text

    if text is not None and is_ball_text(text):  # the continuous labyrinth: a ball file
        return _resolve_ball(layout, user, seed, delta, trainer, preset)
    system = None
    if text is not None and is_system_text(text):  # a third-party environment described by a system file
        system = load_system(layout)
        description = {"name": system.name, "source": system.source, "text": text, "kind": "system"}
        default_delta = system.spec.task.delta
        if not system.exact:  # no model: SB3 in the real environment, certified from rollouts
            user = {**user, "loop": {"estimator": "rollouts", **(user.get("loop") or {})}}
            trainer = trainer or user.get("trainer") or "sb3:PPO"
    else:
        lay = load_layout(layout)
        text = text if text is not None else resolve_layout_path(layout).read_text()
        if lay.rooms and "place" in (yamlio.load(text) or {}):  # a rooms labyrinth: record the layout it builds
            from vcrl.envs.layout import layout_text

            text = layout_text(lay, f"built by vcrl {__version__} from the rooms labyrinth {lay.source}")
        description = {"name": lay.name, "source": lay.source, "text": text}
        default_delta = lay.delta
    icrl = _loop_config(dict(user.get("loop", {})), seed, delta)
    image_obs = (user.get("env") or {}).get("observation") == "pixels"
    try:
        ppo = from_mapping(
            PPOConfig, {**({"network": "cnn"} if image_obs else {}), **user.get("ppo", {})}, "ppo parameters"
        )
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"invalid ppo parameter: {exc}") from None
    trainer = trainer or user.get("trainer", "ppo")
    from vcrl.backends.trainers import resolve_sb3, sb3_algorithm

    statistical = system is not None and not system.exact
    if system is not None and not system.exact:
        if sb3_algorithm(trainer) is None:
            raise ConfigError(
                f"{system.source} has no model: its subsystems train in the real environment with sb3:ALGORITHM "
                f"(e.g. sb3:PPO), not {trainer}"
            )
        if icrl.estimator != "rollouts":
            raise ConfigError(f"{system.source} has no model: estimator must be rollouts (exact needs a model)")

    if trainer not in BUILTIN_TRAINERS and sb3_algorithm(trainer) is None:
        raise ConfigError(
            f"unknown trainer '{trainer}': choose {', '.join(BUILTIN_TRAINERS)} or sb3:ALGORITHM (e.g. sb3:PPO)"
        )
    from vcrl.backends import OBSERVATIONS

    env = {"observation": "index", **user.get("env", {})}
    try:
        check_keys(env, ENV_KEYS, "env parameters")
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    if description.get("kind") == "system" and env["observation"] != "index":
        raise ConfigError(
            "a system's policies observe the model's state index, or (without a model) the system file's "
            "observation: env observation must be index"
        )
    if env["observation"] not in OBSERVATIONS:
        raise ConfigError(f"unknown observation {env['observation']!r}: choose one of {', '.join(OBSERVATIONS)}")
    if env["observation"] == "local":
        if system is not None or not lay.rooms:
            raise ConfigError(
                f"observation local needs a rooms labyrinth (a file with place: rooms on a grid); "
                f"{description['source'] or description['name']} is not one"
            )
        if trainer not in ("ppo", "optimal"):
            raise ConfigError(f"observation local trains with ppo or optimal in each room's local model, not {trainer}")
    if env["observation"] == "pixels":
        from vcrl.envs.pixels import PixelConfig

        try:
            pixels = PixelConfig.from_dict(env.get("pixels"))
            pixels.check_cnn()
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"invalid pixels setting: {exc}") from None
        if ppo.network != "cnn":
            raise ConfigError("image observations (env observation: pixels) need ppo network: cnn")
        env["pixels"] = pixels.to_dict()
    elif env.get("pixels") is not None:
        raise ConfigError("env 'pixels' settings need env observation: pixels")
    elif ppo.network == "cnn":
        raise ConfigError("ppo network 'cnn' needs image observations (env observation: pixels)")
    sb3 = None  # an sb3:ALGORITHM trainer's hyperparameters, every one written out
    if sb3_algorithm(trainer) is not None:
        if description.get("kind") == "system" and not statistical:
            raise ConfigError(
                f"trainer {trainer} runs on layouts and on systems without a model; a system with a model "
                "trains with ppo, optimal or model-based"
            )
        try:
            if statistical:
                from vcrl.backends.gymenv import GymBackend

                backend = GymBackend(system, str(sb3_algorithm(trainer)), user.get("sb3"))
                backend.check()
                sb3 = backend.config()["sb3"]
            else:
                sb3 = resolve_sb3(lay, trainer, user.get("sb3"), env["observation"])
        except (ImportError, TypeError, ValueError) as exc:
            raise ConfigError(" ".join(str(exc).split())) from None
    elif user.get("sb3") is not None:
        raise ConfigError(
            f"the sb3 section sets Stable-Baselines3 hyperparameters: it needs trainer sb3:ALGORITHM, not {trainer}"
        )
    model_based = None  # the model-based trainer's settings, every one written out
    if trainer == "model-based":
        if env["observation"] != "index":
            raise ConfigError(
                f"trainer model-based learns a table over the model's states: env observation must be index, "
                f"not {env['observation']}"
            )
        from vcrl.backends.model_based import ModelBasedConfig

        try:
            model_based = asdict(ModelBasedConfig.from_dict(user.get("model_based")))
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"invalid model_based setting: {exc}") from None
    elif user.get("model_based") is not None:
        raise ConfigError(
            f"the model_based section sets the model-based trainer: it needs trainer model-based, not {trainer}"
        )
    extra_pkgs = ("stable-baselines3", "torch") if sb3 is not None else ()
    versions = _versions(
        ("numpy", "scipy", "jax", "jaxlib", "flax", "optax", "minigrid", "gymnasium", "pyscipopt", *extra_pkgs)
    )
    return {
        "vcrl_version": __version__,
        "python": platform.python_version(),
        "versions": versions,
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "preset": preset,
        "layout": description,
        "trainer": trainer,
        "env": env,
        "ppo": {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(ppo).items()},
        **({"sb3": sb3} if sb3 is not None else {}),
        **({"model_based": model_based} if model_based is not None else {}),
        # a model system: how its model was checked against the environment (vcrl.envs.fidelity)
        **({"fidelity": system.fidelity_settings.to_dict()} if system is not None and system.fidelity_settings else {}),
        # every resolved value: the task's delta and the default budget are written out, not left null
        "loop": asdict(icrl)
        | {"delta": icrl.delta if icrl.delta is not None else default_delta, "budget": icrl.total_budget},
    }


def _loop_config(loop: dict, seed: int | None, delta: float | None) -> ICRLConfig:
    """The loop parameters with the command line's seed and delta on top (one line if any is invalid)."""
    loop = {**loop, **({"seed": seed} if seed is not None else {}), **({"delta": delta} if delta is not None else {})}
    try:
        return ICRLConfig.from_dict(loop)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"invalid loop parameter: {exc}") from None


def _check_margin(spec, icrl: ICRLConfig) -> None:
    """In rollouts mode a working value is at most 1 - certify_margin, so a route of n subsystems can be planned
    only if (1 - margin)^n >= 1 - delta: a margin that leaves no route plannable would train until the budget
    is spent.  (Not for runs that inherit library bounds, whose planning values are those bounds.)"""
    import numpy as np

    from vcrl.hlm import build_hlm
    from vcrl.hlm.planning import ShortestPathGraph

    hlm = build_hlm(spec)
    found = ShortestPathGraph(hlm).path_from_initial(np.ones(hlm.n_subsystems))
    if found is None:  # no route at all: the planner says so
        return
    n, m, need = len(found[1]), icrl.certify_margin, 1.0 - spec.task.delta
    if (1.0 - m) ** n < need:
        raise ConfigError(
            f"certify_margin {m:g} leaves no route plannable: working values are at most 1 - {m:g}, and the shortest "
            f"route has {n} subsystems ({(1.0 - m) ** n:.4f} < {need:g}); use a margin below "
            f"{1.0 - need ** (1.0 / n):.4g}"
        )


def _versions(packages) -> dict[str, str | None]:
    out: dict[str, str | None] = {}
    for pkg in packages:
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            out[pkg] = None
    return out


def _resolve_ball(layout: str, user: dict, seed: int | None, delta: float | None, trainer, preset) -> dict:
    """The resolved configuration of a continuous-labyrinth run: JAX PPO on MuJoCo, certified by rollouts."""
    from vcrl.envs.ball import ball_text, load_ball
    from vcrl.learn.ppo import PPOConfig

    lab = load_ball(layout)
    from vcrl.backends.ball import ball_defaults

    defaults = ball_defaults()
    trainer = trainer or user.get("trainer", "ppo")
    if trainer != "ppo":
        raise ConfigError(
            f"the continuous labyrinth trains with vcrl's JAX PPO on MuJoCo (trainer ppo), not {trainer}; "
            "benchmarks/bench_ball_paths.py measures the other training paths"
        )
    if user.get("sb3") is not None or user.get("model_based") is not None:
        section = "sb3" if user.get("sb3") is not None else "model_based"
        raise ConfigError(f"the {section} section sets another trainer; the continuous labyrinth trains with ppo")
    env = {k: v for k, v in (user.get("env") or {}).items() if v is not None}
    observation = env.get("observation", "state")
    if observation not in ("state", "local") or set(env) - {"observation"}:
        raise ConfigError(
            "the continuous labyrinth's policies observe the ball's state (position, target, velocity): "
            "env observation must be state, or local (room-relative, for task transfer)"
        )
    if observation == "local":
        from vcrl.envs.ball_local import ball_local_models

        if not lab.layout.rooms:
            raise ConfigError(
                f"observation local needs a ball file whose layout is a rooms labyrinth (place: rooms on a grid); "
                f"{lab.source}'s layout {lab.layout.name} is not one"
            )
        ball_local_models(lab)  # walls: cells, and every local model valid (BallError, one line)
    icrl = _loop_config({**defaults["loop"], **dict(user.get("loop") or {})}, seed, delta)
    if icrl.estimator != "rollouts":
        raise ConfigError("the continuous labyrinth has no tabular model: estimator must be rollouts")
    _check_margin(lab.spec(icrl.delta), icrl)
    try:
        ppo = from_mapping(PPOConfig, {**defaults["ppo"], **dict(user.get("ppo") or {})}, "ppo parameters")
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"invalid ppo parameter: {exc}") from None
    if ppo.network != "mlp":
        raise ConfigError("the continuous labyrinth's policies are MLPs: ppo network must be mlp")
    pkgs = ("numpy", "scipy", "jax", "jaxlib", "flax", "optax", "mujoco", "mujoco-core", "gymnasium", "pyscipopt")
    return {
        "vcrl_version": __version__,
        "python": platform.python_version(),
        "versions": _versions(pkgs),
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "preset": preset,
        "layout": {"name": lab.name, "source": lab.source, "text": ball_text(lab), "kind": "ball"},
        "trainer": trainer,
        "env": {"observation": observation},
        "ppo": {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(ppo).items()},
        "loop": asdict(icrl)
        | {"delta": icrl.delta if icrl.delta is not None else lab.layout.delta, "budget": icrl.total_budget},
    }


def build(config: dict):
    """Backend and loop configuration from a resolved configuration."""
    from vcrl.backends import LabyrinthBackend
    from vcrl.envs.layout import layout_from_dict

    ppo = dict(config["ppo"])
    ppo["hidden"] = tuple(ppo["hidden"])
    if config["layout"].get("kind") == "ball":
        from vcrl.backends.ball import BallBackend
        from vcrl.envs.ball import ball_from_text

        lab = ball_from_text(config["layout"]["text"], config["layout"]["source"])
        observation = (config.get("env") or {}).get("observation", "state")
        return BallBackend(lab, ppo, observation=observation), ICRLConfig(**config["loop"])
    if config["layout"].get("kind") == "system":
        from vcrl.backends.tabular import tabular_backend
        from vcrl.envs.system import system_from_text

        system = system_from_text(config["layout"]["text"], config["layout"]["source"], fidelity=config.get("fidelity"))
        if (config.get("env") or {}).get("observation", "index") != "index":
            raise ConfigError("a system's policies observe the model's state index: env observation must be index")
        if not system.exact:
            from vcrl.backends.gymenv import GymBackend
            from vcrl.backends.trainers import sb3_algorithm

            algorithm = sb3_algorithm(config["trainer"])
            if algorithm is None:
                raise ConfigError(f"{system.source} has no model: it trains with sb3:ALGORITHM")
            return GymBackend(system, algorithm, config.get("sb3")), ICRLConfig(**config["loop"])
        assert system.mdp is not None
        from vcrl.backends.system import SystemBackend  # rollouts in the real environment, not the model

        trainer = tabular_backend(system.mdp, system.spec, config["trainer"], ppo, config.get("model_based")).trainer
        return SystemBackend(system, trainer), ICRLConfig(**config["loop"])
    lay = layout_from_dict(yamlio.load(config["layout"]["text"]), source=config["layout"]["source"])
    backend = LabyrinthBackend(
        lay,
        trainer=config["trainer"],
        ppo=ppo,
        sb3=config.get("sb3"),
        model_based=config.get("model_based"),
        **config.get("env", {}),
    )
    return backend, ICRLConfig(**config["loop"])


def build_backend(config: dict):
    """The backend alone, from a resolved configuration: the recipe process and Ray workers build theirs with."""
    return build(config)[0]


def executor_for(
    backend, config: dict, executor: str | Executor = "local", workers: int | None = None, address: str | None = None
) -> Executor:
    """The executor that runs a run's trainings and estimates: `executor` itself when it is one, else the one it
    names (`vcrl.executors`), whose workers build the backend from `config` with `build_backend`.  Raises
    ExecutorError (one line) before any training when it cannot run."""
    if not isinstance(executor, str):
        return executor
    from vcrl.executors import make_executor

    return make_executor(executor, backend, build_backend, config, workers=workers, address=address)


def rebuild(rundir: RunDir):
    """`build` for a recorded run: a config.yaml that no longer builds (a layout, PPO or loop setting that
    vcrl refuses) gives one line naming it."""
    config = rundir.config()  # its own checks first (RunDirError)
    rundir.check_dependencies(config)  # before any of the system file's modules runs
    try:
        return build(config)
    except (KeyError, TypeError, ValueError, IndexError, yaml.YAMLError) as exc:  # LayoutError is a ValueError
        raise RunDirError(
            f"{rundir.path / 'config.yaml'} does not describe a run this vcrl can rebuild: {' '.join(str(exc).split())}"
        ) from None


def described_spec(config: dict):
    """The task specification of a resolved configuration's layout or system file (no backend is built)."""
    from vcrl.envs.layout import layout_from_dict

    text, source = config["layout"]["text"], config["layout"]["source"]
    if config["layout"].get("kind") == "ball":
        from vcrl.envs.ball import ball_from_text

        return ball_from_text(text, source).spec()
    if config["layout"].get("kind") == "system":
        from vcrl.envs.system import system_from_text

        return system_from_text(text, source, check=False).spec  # the spec alone: no fidelity check
    return layout_from_dict(yamlio.load(text), source=source).spec()


def default_out(config: dict) -> Path:
    stamp = time.strftime("%Y%m%d-%H%M%S")
    return Path("runs") / f"{config.get('preset') or config['layout']['name']}-seed{config['loop']['seed']}-{stamp}"


def run(
    config: dict, out: Path, on_event=None, executor: str | Executor = "local", **executor_options
) -> tuple[dict, RunDir]:
    """Start a new run in `out`, its trainings and estimates on `executor` (`executor_for`; the workers are checked
    before the run directory is made)."""
    backend, icrl_cfg = build(config)
    runner = executor_for(backend, config, executor, **executor_options)
    rundir = None
    try:
        rundir = RunDir.create(out, config, hold=True)  # locked until the run ends: one process writes it
        if on_event is not None:
            on_event({"event": "start", "out": str(out), "config": config})
        loop = ICRL(backend, icrl_cfg, rundir, on_event, runner)
        state = loop.run()
        return finish(loop, state, rundir), rundir
    finally:
        try:
            runner.close()
        finally:
            if rundir is not None:
                rundir.release()


def resume(out: Path, on_event=None, executor: str | Executor = "local", **executor_options) -> tuple[dict, RunDir]:
    """Continue the run in `out` from its last complete iteration (on any executor: the result is the same), holding
    the directory's lock: a second process on it is refused before anything is read or written."""
    with RunDir.open(out).lock():
        loop, state, rundir = resumed(out, on_event, executor, **executor_options)
        try:
            state = loop.run(state)
            return finish(loop, state, rundir), rundir
        finally:
            loop.executor.close()


def resumed(
    out: Path, on_event=None, executor: str | Executor = "local", **executor_options
) -> tuple[ICRL, LoopState | None, RunDir]:
    """The loop of the run in `out`, its checkpoint and its policies loaded, ready to `run` on."""
    rundir = RunDir.open(out)
    backend, icrl_cfg = rebuild(rundir)
    loop = ICRL(backend, icrl_cfg, rundir, on_event)
    state = loop_state(rundir)
    if state is not None:
        loop.policies = load_policies(rundir, state, backend)
        caps = sigma_caps_differ(state, loop)
        if caps:
            raise RunDirError(
                f"{rundir.path / 'state.json'}: {caps}: the run was recorded with other entry sets or another model "
                "(an earlier vcrl); rerun it, or use the vcrl that wrote it"
            )
    rundir.trim_train_log(state.iteration if state is not None else 0, backend.spec.names)
    # last, once every check of the directory has passed: nothing after it can fail and leave workers running
    loop.executor = executor_for(backend, rundir.config(), executor, **executor_options)
    return loop, state, rundir


def sigma_caps_differ(state: LoopState, loop: ICRL) -> str | None:
    """Where the checkpoint's sigma* caps (`optimal`) are not what this vcrl computes for the run (None if they
    agree): caps over other entry sets would plan, cap and judge the resumed run on the wrong bounds."""
    fresh = loop.initial_state()
    for name, rec in state.subsystems.items():
        want, have = fresh.subsystems[name].optimal, rec.optimal
        if (have is None) != (want is None) or (have is not None and want is not None and abs(have - want) > 1e-9):
            return f"subsystem {name}'s sigma* cap is {rec.optimal}, this vcrl computes {want}"
    return None


def load_policies(rundir: RunDir, state: LoopState, backend) -> dict:
    """The run's policies (`RunDir.load_policies`: each against its checksum and its steps), each also against the
    entry states it was trained for (its file's header): a run recorded by a vcrl that read the layout's entry sets
    otherwise (before entry sets were cut to where subsystems are entered, docs/theorem1.md) certified other p_c,
    and is refused with one line rather than verified or resumed on other entry sets."""
    policies = rundir.load_policies(state, backend)
    for name in policies:
        path = rundir.policy_dir / str(state.subsystems[name].policy_file)
        trained = _trained_entry(path)
        now = sorted(json.dumps(_plain(s)) for s in backend.spec.subsystem(name).entry)
        if trained is not None and trained != now:
            raise RunDirError(
                f"{path} was trained for entry states {', '.join(trained)} of subsystem {name}, but this vcrl enters "
                f"it at {', '.join(now)}: the run was recorded with other entry sets (an earlier vcrl, which did not "
                "cut them to where subsystems are entered); rerun it, or use the vcrl that wrote it"
            )
    return policies


def _plain(state: Any) -> Any:
    return [_plain(v) for v in state] if isinstance(state, tuple | list) else state


def _trained_entry(path: Path) -> list[str] | None:
    """The entry states a policy file records (its header's subsystem), as sorted JSON; None where it keeps no list
    (a point of the continuous labyrinth)."""
    if path.suffix == ".npz":
        from vcrl.learn.io import read_metadata

        header = read_metadata(path).get("subsystem") or {}
    else:  # an SB3 sidecar
        try:
            header = (json.loads(path.read_text()).get("extra") or {}).get("spec") or {}
        except (OSError, ValueError, AttributeError):
            return None
    entry = header.get("entry") if isinstance(header, dict) else None
    if not isinstance(entry, list):
        return None
    return sorted(json.dumps(_plain(s)) for s in entry)


def loop_state(rundir: RunDir) -> LoopState | None:
    """The checkpoint as a LoopState (None before the first iteration); one line if its fields do not fit."""
    saved = rundir.state()
    if saved is None:
        return None
    try:
        return LoopState.from_dict(saved)
    except (TypeError, KeyError, ValueError, AttributeError) as exc:
        raise RunDirError(f"{rundir.path / 'state.json'} is not a valid checkpoint ({type(exc).__name__})") from None


#: Composite episodes of a continuous-labyrinth run recorded for its report (trajectories.json)
TRAJECTORIES = 24


def summarise(loop: ICRL, state: LoopState) -> dict:
    """summary.json's record of a finished loop (what `finish` writes, and what `vcrl verify` recomputes)."""
    exact = Capability.EXACT in loop.backend.capabilities
    policy = loop.backend.policy  # the certified policy: its trainer and kind
    out = stamp(summary(state, loop.config, loop.spec, loop.delta, exact, policy=policy))
    fidelity = getattr(loop.backend, "fidelity", None)
    if fidelity is not None:  # a model system: what its model was checked against the environment with
        from vcrl.envs.fidelity import describe

        out["fidelity"] = dict(fidelity)
        if exact:
            out["guarantee"] += "; the model was " + describe(fidelity)
    return out


def finish(loop: ICRL, state: LoopState, rundir: RunDir) -> dict:
    out = summarise(loop, state)
    from vcrl.backends.ball import BallBackend

    if isinstance(loop.backend, BallBackend):  # the report draws the final composite's trajectories on the map
        from vcrl.icrl.loop import derive_seed, planned

        hlm, plan = planned(loop.spec, state)
        episodes = loop.backend.trajectories(
            hlm, plan.policy, loop.policies, TRAJECTORIES, derive_seed(loop.config.seed, 0, 3)
        )
        rundir.write_json("trajectories.json", {"route": list(plan.path), "episodes": episodes})
    rundir.write_json("summary.json", out)
    return out


#: How closely `vcrl verify`'s recomputations must agree with the recorded values (absolute).
#: TABLE_TOLERANCE for values computed from policy tables (exact infima, the exact composite success, an exact-mode
#: guarantee): on the machine that wrote the run, verify repeats the same float64 computation on the same bytes
#: and agrees to about 1e-12 (in practice exactly).  A network's table (PPO, SB3) is its float32 forward pass, and
#: XLA or torch may round it differently on another CPU model (another vector instruction set), moving action
#: probabilities by a few float32 ulps (1e-7); 1e-6 leaves room for that and is far below any difference that
#: changes a verdict.  (Such rounding could in principle move a success by up to about T_c x 1e-7; a recomputation
#: off by more than 1e-6 is reported with both numbers, never passed over.)  COUNT_TOLERANCE for values recomputed
#: from recorded rollout counts alone (certificates, their alpha ledger): float64 arithmetic, 1e-9.
TABLE_TOLERANCE = 1e-6
COUNT_TOLERANCE = 1e-9


def _route_policy(hlm, route):
    """The deterministic meta-policy that runs `route` from the initial HLM class (MetaPolicy.deterministic), or
    None when `route` is not a chain of subsystems available one after the other from there."""
    from vcrl.hlm.planning import MetaPolicy

    choice, s = {}, hlm.initial
    for name in route:
        k = hlm.index.get(name)
        if k is None or k not in hlm.actions[s] or s in choice:
            return None
        choice[s] = k
        s = int(hlm.succ[k])
    return MetaPolicy.deterministic(hlm, choice)


def verify(out: Path, rollouts: int | None = None, seed: int | None = None) -> dict:
    """Check a run's records without training, holding the directory's lock (a run still writing it would be read
    half-way; a read-only directory is read unlocked).

    Every record is read through its validating reader (RunDirError, exit 2, for one that is unreadable, of
    another version, edited in config.yaml, inconsistent with the others, a policy file off its checksum, or a
    system file module changed since the run was built).  Then every recorded value that can be recomputed is
    recomputed and compared (`mismatches`, `verified`): exact infima and the exact composite success where the
    backend is exact, the guarantee (exact: the HLM value of the recorded route; rollouts: the passing attempt's
    certificate from its counts, with every attempt's value, verdict and alpha), and the route.  A separate check
    on fresh rollouts grants nothing: it is one more look at the composed system."""
    rundir = RunDir.open(out)
    with rundir.lock(required=False):
        return _verify(rundir, rollouts, seed)


def _verify(rundir: RunDir, rollouts: int | None, seed: int | None) -> dict:
    import copy

    from vcrl.hlm import build_hlm
    from vcrl.hlm.planning import MetaPolicy, evaluate
    from vcrl.icrl import certificate_value, certified_values, derive_seed, planned
    from vcrl.icrl.backend import exact_backend
    from vcrl.icrl.loop import CONTRADICTION_ALPHA, hlm_certificate_value
    from vcrl.properties import Reach
    from vcrl.verify import composite_success, subsystem_success
    from vcrl.verify.certify import SubsystemCertificate, attempt_alpha
    from vcrl.verify.estimate import clopper_pearson_upper, subsystem_confidence

    out = rundir.path
    config = rundir.config()
    backend, cfg = rebuild(rundir)  # config.yaml's seal and the system file's modules are checked first
    _, history, summary = rundir.records()  # each record checked, and all against each other
    state = loop_state(rundir)
    assert state is not None  # records() refuses a run without a checkpoint
    policies = load_policies(rundir, state, backend)  # each against its checksum in state.json
    spec, exact_be = backend.spec, exact_backend(backend)
    statistical = cfg.estimator == "rollouts"
    threshold = Reach.from_delta(cfg.delta if cfg.delta is not None else spec.task.delta).threshold
    last, last_line = state.history[-1], f"iterations.jsonl line {len(history)}"
    mismatches: list[dict] = []

    def check(record: str, field: str, recorded, recomputed, tol: float | None) -> None:
        if isinstance(recomputed, float | int) and isinstance(recorded, float | int) and not isinstance(recorded, bool):
            differs = abs(recorded - recomputed) > (tol or 0.0)
        else:
            differs = recorded != recomputed
        if differs:
            mismatches.append(
                {"record": record, "field": field, "recorded": recorded, "recomputed": recomputed, "tolerance": tol}
            )

    # per subsystem: the exact infimum (and mean) of the saved policy, against every record that holds it
    n = rollouts or cfg.estimate_rollouts
    base = derive_seed(cfg.seed if seed is None else seed, 10**6, 0, 3)
    conf = subsystem_confidence(cfg.confidence, len(spec.subsystems))
    subs, tables, infima = {}, {}, {}
    for k, c in enumerate(spec.subsystems):
        pol, rec = policies.get(c.name), state.subsystems[c.name]
        est = backend.estimate(c.name, pol, n, conf, base + k)
        exact = None
        if exact_be is not None:
            tables[c.name] = exact_be.table(c.name, pol)
            exact = subsystem_success(exact_be.mdp, c, tables[c.name])
            if rec.exact is not None or pol is not None:  # estimated by the run (untrained ones never are)
                infima[c.name] = exact.infimum
                for where, value in (
                    ("state.json", rec.exact),
                    (last_line, last["subsystems"][c.name]["exact"]),
                    *((("summary.json", summary["subsystems"][c.name]["exact"]),) if summary else ()),
                ):
                    check(where, f"subsystems.{c.name}.exact", value, exact.infimum, TABLE_TOLERANCE)
                check("state.json", f"subsystems.{c.name}.exact_mean", rec.exact_mean, exact.mean, TABLE_TOLERANCE)
        subs[c.name] = {
            "trained": pol is not None,
            "steps": rec.steps,
            "exact": None if exact is None else exact.infimum,
            "recorded_exact": rec.exact,
            "estimate": est.mean,
            "lower_bound": est.lower_bound,
            "rollouts": est.rollouts,
        }

    # the certification attempts (rollouts mode): each value from its counts, its verdict and its alpha
    attempts = [(line, a) for line, r in enumerate(state.history, 1) for a in r.get("certifications", [])]
    finite = Capability.FINITE_ENTRY in backend.capabilities
    alpha_left, spent = cfg.alpha - state.alpha_inherited, 0.0
    passing, recorded = None, None
    for line, a in attempts:
        where = f"iterations.jsonl line {line}, certification attempt {a['attempt']}"
        value = certificate_value(spec, a)
        check(where, "value", a["value"], value, COUNT_TOLERANCE)
        check(where, "passed", a["passed"], value >= threshold, None)
        fresh = [name for name, d in a["subsystems"].items() if "inherited" not in d]
        alpha_j = attempt_alpha(alpha_left, a["attempt"]) if fresh or not finite else 0.0
        spent += alpha_j
        check(where, "alpha", a["alpha"], alpha_j, COUNT_TOLERANCE)
        check(where, "alpha_spent", a["alpha_spent"], spent, COUNT_TOLERANCE)
        e2e_alpha = 0.0 if finite else alpha_j / 2
        share = (alpha_j - e2e_alpha) / max(1, len(fresh))
        for name, d in a["subsystems"].items():
            check(
                where, f"subsystems.{name}.bound", d["bound"], SubsystemCertificate.from_dict(d).bound, COUNT_TOLERANCE
            )
            lib = state.inherited.get(name)
            if "inherited" in d:  # the library's certificate, as the checkpoint holds it
                cert = (lib or {}).get("certificate") or {}
                for key in ("successes", "trials", "confidence"):
                    check(where, f"subsystems.{name}.{key}", d[key], cert.get(key), COUNT_TOLERANCE)
                check(where, f"subsystems.{name}.alpha", d.get("alpha"), (lib or {}).get("alpha"), COUNT_TOLERANCE)
            else:
                check(where, f"subsystems.{name}.confidence", d["confidence"], 1.0 - share, COUNT_TOLERANCE)
        if "end_to_end" in a:
            check(where, "end_to_end.confidence", a["end_to_end"]["confidence"], 1.0 - e2e_alpha, COUNT_TOLERANCE)
            check(
                where,
                "hlm_value_conditional",
                a["hlm_value_conditional"],
                hlm_certificate_value(spec, a),
                COUNT_TOLERANCE,
            )
        if a["passed"] and passing is None:
            passing = (line, a)
            recorded = {
                "attempt": a["attempt"],
                "value": value,
                "recorded_value": a["value"],
                "matches": abs(value - a["value"]) <= COUNT_TOLERANCE,
                "confidence": cfg.confidence,
                "attempts": len(attempts),
            }

    # the guarantee and its route
    hlm = build_hlm(spec)
    if not statistical:  # the HLM value of the recorded route with the recomputed infima (Theorem 1's bound)
        redone = copy.deepcopy(state)
        for name, v in infima.items():
            redone.subsystems[name].lower_bound = v
        planning_hlm, plan = planned(spec, redone)
        route = list(last["route"])
        meta = _route_policy(planning_hlm, route)
        if meta is None:  # not a route of the HLM: the recomputed plan's stands in (and the route differs below)
            route, meta = list(plan.path), plan.policy
        guaranteed = float(evaluate(planning_hlm, planning_hlm.lower, meta)[planning_hlm.initial])
        if plan.value > guaranteed + TABLE_TOLERANCE:  # the recorded route is not the best, nor tied with it
            mismatches.append(
                {
                    "record": last_line,
                    "field": "route",
                    "recorded": route,
                    "recomputed": f"{'-'.join(plan.path)} (HLM value {plan.value:.6g} > {guaranteed:.6g})",
                    "tolerance": TABLE_TOLERANCE,
                }
            )
        tolerance = TABLE_TOLERANCE
    elif passing is not None:  # the passing attempt's certificate, on its own route
        line, a = passing
        guaranteed = certificate_value(spec, a)
        route = list(a["end_to_end"]["route"] if "end_to_end" in a else a["route"])
        check("state.json", "certified", state.certified, guaranteed, COUNT_TOLERANCE)
        for name, d in a["subsystems"].items():
            if "exact" in d and name in infima:
                check(
                    f"iterations.jsonl line {line}, certification attempt {a['attempt']}",
                    f"subsystems.{name}.exact",
                    d["exact"],
                    infima[name],
                    TABLE_TOLERANCE,
                )
        redone = state
        tolerance = COUNT_TOLERANCE
    else:  # no attempt passed: no guarantee (but an initial target state's 1); the route is the last one planned
        guaranteed = 1.0 if hlm.initial == hlm.goal else 0.0
        route, redone, tolerance = list(last["route"]), state, COUNT_TOLERANCE
    recorded_route = list(last.get("guaranteed_route") or last["route"])
    check(last_line, "guaranteed_success", last["guaranteed_success"], guaranteed, tolerance)
    check(last_line, "guaranteed_route" if statistical else "route", recorded_route, route, None)
    if summary is not None:
        check("summary.json", "guaranteed_success", summary["guaranteed_success"], guaranteed, tolerance)
        check("summary.json", "path", summary["path"], route, None)
        if summary["status"] == "satisfied" and guaranteed < threshold - tolerance:
            mismatches.append(
                {
                    "record": "summary.json",
                    "field": "status",
                    "recorded": "satisfied",
                    "recomputed": f"not satisfied: the guaranteed success {guaranteed:.6g} is below 1 - delta",
                    "tolerance": tolerance,
                }
            )

    # the exact composite success: of the guaranteed route's meta-policy (Theorem 1's left side), and of the last
    # record's route, against the exact success recorded for it
    meta = _route_policy(hlm, route)
    exact_value = None
    if exact_be is not None:
        exact_value = float(composite_success(exact_be.mdp, hlm, meta, tables)) if meta is not None else 0.0
        planned_route = list(last["route"])
        planned_meta = _route_policy(hlm, planned_route)
        at_last = (
            exact_value
            if planned_route == route
            else (float(composite_success(exact_be.mdp, hlm, planned_meta, tables)) if planned_meta else 0.0)
        )
        check(last_line, "exact_success", last["exact_success"], at_last, TABLE_TOLERANCE)
        if summary is not None:
            check("summary.json", "exact_success", summary["exact_success"], at_last, TABLE_TOLERANCE)
    theorem1 = exact_value is None or exact_value >= guaranteed - TABLE_TOLERANCE
    # the run's own contradiction check (ICRL._satisfied), recomputed from its counts, and the status it decided
    check_rec = last.get("contradiction_check")
    if check_rec is not None:
        upper = float(clopper_pearson_upper(check_rec["successes"], check_rec["rollouts"], check_rec["confidence"]))
        check(last_line, "contradiction_check.upper", check_rec["upper"], upper, COUNT_TOLERANCE)
        check(last_line, "contradiction_check.contradicted", check_rec["contradicted"], upper < guaranteed, None)
        if summary is not None and summary["status"] in ("satisfied", "contradicted"):
            status = "contradicted" if upper < guaranteed else "satisfied"
            check("summary.json", "status", summary["status"], status, None)
    comp = backend.composite_rollouts(
        hlm, meta if meta is not None else MetaPolicy.deterministic(hlm, {}), policies, max(n, 300), base + 99
    )
    # the fresh check is one more look: where it contradicts a `satisfied` run's guarantee at the loop's stringent
    # level (in the real environment, for a system with a model), the run does not verify
    fresh_upper = float(clopper_pearson_upper(comp.successes, comp.rollouts, 1.0 - CONTRADICTION_ALPHA))
    if summary is not None and summary["status"] == "satisfied" and fresh_upper < guaranteed:
        mismatches.append(
            {
                "record": "summary.json",
                "field": "guaranteed_success",
                "recorded": guaranteed,
                "recomputed": f"contradicted by vcrl verify's fresh check: {comp.successes} of {comp.rollouts} "
                f"composite rollouts, at most {fresh_upper:.6g} with confidence 1 - {CONTRADICTION_ALPHA:g}",
                "tolerance": None,
            }
        )
    mismatches += _recomputed_records(backend, cfg, state, summary, policies, infima, last_line, statistical)
    deps = config.get("dependencies")
    return {
        "run": str(out),
        "status": summary["status"] if summary is not None else None,
        "verified": not mismatches and theorem1,
        "mismatches": mismatches,
        "tolerance": {"tables": TABLE_TOLERANCE, "counts": COUNT_TOLERANCE},
        "records": {
            "sealed": "seal" in config,  # false: config.yaml written before vcrl sealed it (not checked by key)
            "modules": [m["module"] for m in deps["modules"]] if deps else None,  # null: not recorded (older run)
        },
        "route": route,
        "guaranteed_success": guaranteed,
        "recorded_guaranteed_success": last["guaranteed_success"],
        "guarantee": "exact for the tabular model"
        if not statistical
        else f"with confidence {cfg.confidence:g} (recomputed from the recorded certification rollouts)",
        "recorded_certificate": recorded,
        # the p_c behind guaranteed_success (recomputed exact infima, or the passing attempt's bounds)
        "certified_values": certified_values(spec, redone, statistical),
        "exact_success": exact_value,
        "fresh_check": {
            "what": "fresh rollouts drawn by vcrl verify: a separate check, not part of the run's certificate",
            "empirical_success": comp.successes / comp.rollouts,
            "rollouts": comp.rollouts,
        },
        "empirical_success": comp.successes / comp.rollouts,
        "rollouts": comp.rollouts,
        "theorem1_holds": theorem1,
        "subsystems": subs,
    }


def _leaves(record: Any, key: str = "") -> dict[str, Any]:
    if isinstance(record, dict) and record:
        return {
            k: v for name, value in record.items() for k, v in _leaves(value, f"{key}.{name}" if key else name).items()
        }
    return {key: record}


def _recomputed_records(backend, cfg, state, summary, policies, infima, last_line: str, statistical: bool) -> list:
    """What `vcrl verify` recomputes beyond the guarantee, as mismatches: the sigma* caps on this model and these
    entry sets; in exact mode every planning value (the exact infimum), point estimate (`rollout_checks: changes`:
    the exact mean), the planned and predicted success and, by the run's own seed, the last composite check; the
    verdict (status and reason) from the final checkpoint; and summary.json as a whole, from state.json (the
    summary `finish` would write now)."""
    from vcrl.hlm import max_reach
    from vcrl.icrl import derive_seed, planned, planning_spec
    from vcrl.icrl.loop import certified_reason
    from vcrl.verify.estimate import clopper_pearson_lower, clopper_pearson_upper

    out: list[dict] = []
    last = state.history[-1]

    def check(record: str, field: str, recorded, recomputed, tol: float | None) -> None:
        number = isinstance(recomputed, float | int) and isinstance(recorded, float | int)
        differs = (
            abs(recorded - recomputed) > (tol or 0.0)
            if number and not isinstance(recorded, bool)
            else recorded != recomputed
        )
        if differs:
            out.append(
                {"record": record, "field": field, "recorded": recorded, "recomputed": recomputed, "tolerance": tol}
            )

    loop = ICRL(backend, cfg)  # no recorder: nothing is written
    loop.policies = dict(policies)
    fresh = loop.initial_state()
    for name, rec in state.subsystems.items():
        check("state.json", f"subsystems.{name}.optimal", rec.optimal, fresh.subsystems[name].optimal, 1e-9)
    emp = last["empirical_success"]
    if emp is not None and "successes" in emp:  # the interval the record gives is the one its counts give
        k, n = emp["successes"], emp["rollouts"]
        check(last_line, "empirical_success.mean", emp["mean"], k / n, COUNT_TOLERANCE)
        check(last_line, "empirical_success.lower", emp["lower"], float(clopper_pearson_lower(k, n, 0.975)), 1e-9)
        check(last_line, "empirical_success.upper", emp["upper"], float(clopper_pearson_upper(k, n, 0.975)), 1e-9)
    if not statistical:  # the planning values are exact, so everything planned from them can be recomputed
        for name, rec in state.subsystems.items():
            if name in infima:
                check("state.json", f"subsystems.{name}.lower_bound", rec.lower_bound, infima[name], TABLE_TOLERANCE)
                if cfg.rollout_checks == "changes" and rec.exact_mean is not None:
                    check("state.json", f"subsystems.{name}.estimate", rec.estimate, rec.exact_mean, TABLE_TOLERANCE)
        hlm, plan = planned(backend.spec, state)
        check(last_line, "planned_success", last["planned_success"], plan.value, TABLE_TOLERANCE)
        point = hlm.params({n: state.subsystems[n].estimate for n in hlm.names})
        check(last_line, "predicted_success", last["predicted_success"], max_reach(hlm, point).value, TABLE_TOLERANCE)
        check_rec = last.get("contradiction_check") or {}
        if emp is not None and "successes" in emp and not check_rec.get("fresh"):  # drawn by _evaluate, this seed
            comp = backend.composite_rollouts(
                hlm, plan.policy, loop.policies, emp["rollouts"], derive_seed(cfg.seed, max(1, last["iteration"]), 0, 2)
            )
            # the same draws; a network's table rounded otherwise on another CPU model may move a rare draw
            check(last_line, "empirical_success.successes", emp["successes"], comp.successes, 2)
    # the verdict
    status, reason = state.status, state.reason
    if status == "infeasible":
        dec, _ = loop._decompose(planning_spec(backend.spec, state), state)
        if dec.feasible:
            check("state.json", "status", status, "not infeasible: the decomposition has a solution", None)
        else:
            check("state.json", "reason", reason, loop._infeasible_reason(dec, state), None)
    elif status == "budget_exhausted":
        reasons = {
            f"the global budget of {cfg.total_budget} training steps is spent": state.total_steps >= cfg.total_budget,
            f"{cfg.max_certifications} certification attempts made, none passed": state.attempts
            >= cfg.max_certifications,
        }
        check("state.json", "reason", reason, reason if reasons.get(reason) else "a spent budget", None)
    elif status == "satisfied":
        passed = any(a["passed"] for a in last.get("certifications", []))
        allowed = (
            {certified_reason(state, cfg.confidence)}
            if statistical and passed
            else {"every requirement is met", "the guaranteed success reaches 1 - delta"}
        )
        check("state.json", "reason", reason, reason if reason in allowed else " or ".join(sorted(allowed)), None)
    elif status == "contradicted":
        lead = "the empirical check contradicts the guarantee"
        check("state.json", "reason", reason, reason if reason.startswith(lead) else f"{lead}: ...", None)
    if summary is not None:  # the summary finish() would write from this checkpoint, leaf by leaf
        want, have = _leaves(summarise(loop, state)), _leaves(summary)
        for key in sorted(want.keys() | have.keys()):
            if key == "schema_version":
                continue
            check("summary.json", key, have.get(key), want.get(key), TABLE_TOLERANCE)
    return out


def certified_model(out: Path) -> tuple[Any, dict[str, float], str]:
    """A run's certified HLM from its records alone (no policy is loaded): the HLM, the p_c behind its
    guaranteed success, and a sentence saying what they rest on."""
    from vcrl.hlm import build_hlm
    from vcrl.icrl import certified_values

    rundir = RunDir.open(out)
    config = rundir.config()
    rundir.check_dependencies(config)  # the spec below runs the system file's modules
    state = loop_state(rundir)
    if state is None:
        raise RunDirError(f"{out} has no completed iteration: nothing is certified yet")
    try:
        spec = described_spec(config)
        statistical = config["loop"]["estimator"] == "rollouts"
        confidence = float(config["loop"]["confidence"])
    except (KeyError, TypeError, ValueError) as exc:
        raise RunDirError(f"{out}/config.yaml is incomplete ({exc})") from None
    values = certified_values(spec, state, statistical)
    basis = (
        f"p_c: Clopper-Pearson bounds of the passing certification attempt, confidence {confidence:g} for the run"
        if statistical
        else "p_c: exact infima over entry states of each policy's success (tabular model)"
    )
    passing = [a for a in state.certifications() if a["passed"]]
    if passing and "end_to_end" in passing[0]:  # sampled entry sets: the run's guarantee is the end-to-end bound
        basis += "; they hold for the sampled entry distributions only, not the infimum Theorem 1 needs"
    return build_hlm(spec), values, basis


def monolithic(layout: str, user: dict, seed: int, max_steps: int, delta: float | None, on_event=None) -> dict:
    """The monolithic PPO baseline: one policy from the initial state to the target, same PPO settings.

    Trains in chunks of the loop's N_train steps until the exact success of
    the task policy (tabular) reaches 1 - delta or `max_steps` is spent.
    """
    from vcrl.backends import LabyrinthBackend
    from vcrl.backends.trainers import PPOTrainer
    from vcrl.envs import jax_env as je
    from vcrl.envs.layout import load_layout
    from vcrl.verify import subtask_success

    t0 = time.perf_counter()
    config = resolve(layout, user, seed, delta)
    if config["layout"].get("kind") == "ball":
        return _monolithic_ball(config, seed, max_steps, on_event, t0)
    lay = load_layout(PRESETS[layout][0] if config.get("preset") else layout)
    ppo = dict(config["ppo"])
    ppo["hidden"] = tuple(ppo["hidden"])
    backend = LabyrinthBackend(lay, ppo=ppo, **config["env"])
    params: Any = je.make_params(lay, None)
    trainer = backend.trainer
    assert isinstance(trainer, PPOTrainer)
    if backend.observation == "pixels":  # egocentric images by lookup, as in the ICRL backend
        from vcrl.envs.pixels import PixelParams

        params = PixelParams(params, trainer.features)
    d = config["loop"]["delta"] if config["loop"]["delta"] is not None else lay.delta
    chunk = config["loop"]["n_train"]
    horizon = lay.task_horizon
    assert horizon is not None  # set in Layout.__post_init__
    state = trainer.algo.init(params, seed)
    success, curve = 0.0, []
    while int(state.steps) < max_steps:
        state = trainer.algo.train(state, params, min(chunk, max_steps - int(state.steps)))
        table = trainer.table("task", state)  # the task policy over every tabular state
        success = subtask_success(backend.mdp, table, {lay.initial_state}, lay.target, horizon).infimum
        curve.append((int(state.steps), success))
        if on_event:
            on_event({"event": "monolithic", "steps": int(state.steps), "success": success})
        if success >= 1 - d:
            break
    return {
        "status": "satisfied" if success >= 1 - d else "budget_exhausted",
        "seed": seed,
        "total_steps": int(state.steps),
        "wall_time_s": time.perf_counter() - t0,
        "delta": d,
        "exact_success": success,
        "guaranteed_success": success,
        "confidence": None,
        "task_horizon": lay.task_horizon,
        "curve": curve,
    }


#: The monolithic ball policy is looked at every MONOLITHIC_EVERY training steps (an untrained policy's episodes
#: last all 2000 decisions, so looks are costly)
MONOLITHIC_EVERY = 500_000


def _monolithic_ball(config: dict, seed: int, max_steps: int, on_event, t0: float) -> dict:
    """The monolithic baseline on the continuous labyrinth: one JAX PPO policy from the start disc to the goal
    (T = task_horizon decisions), the same PPO settings and reward as the subsystems.

    Every MONOLITHIC_EVERY steps, `loop.rollouts` MuJoCo rollouts decide whether to stop (a point estimate);
    the reported bound comes from `loop.estimate_rollouts` fresh rollouts of the final policy, so the stopping
    looks do not touch it."""
    from dataclasses import replace

    from vcrl.backends.ball import BallBackend
    from vcrl.envs.ball import BallSubsystem, ball_from_text

    lab = ball_from_text(config["layout"]["text"], config["layout"]["source"])
    task = replace(lab, subsystems=(BallSubsystem("task", lab.start, lab.goal, lab.task_horizon),))
    ppo = dict(config["ppo"])
    ppo["hidden"] = tuple(ppo["hidden"])
    backend = BallBackend(task, ppo)
    d = config["loop"]["delta"]
    conf = config["loop"]["confidence"]
    chunk = max(config["loop"]["n_train"], MONOLITHIC_EVERY)
    state: Any = None
    mean, curve = 0.0, list[tuple[int, float]]()
    while backend.steps(state) < max_steps:
        state = backend.train("task", state, min(chunk, max_steps - backend.steps(state)), seed)
        mean = backend.estimate("task", state, config["loop"]["rollouts"], conf, seed + len(curve) + 1).mean
        curve.append((backend.steps(state), mean))
        if on_event:
            on_event({"event": "monolithic", "steps": backend.steps(state), "success": mean, "exact": False})
        if mean >= 1 - d:
            break
    final = backend.estimate("task", state, config["loop"]["estimate_rollouts"], conf, seed + 10**6)
    return {
        "status": "satisfied" if final.lower_bound >= 1 - d else "budget_exhausted",
        "seed": seed,
        "total_steps": backend.steps(state),
        "wall_time_s": time.perf_counter() - t0,
        "delta": d,
        "exact_success": None,
        "guaranteed_success": final.lower_bound,
        "confidence": conf,
        "estimate": final.mean,
        "rollouts": final.rollouts,
        "task_horizon": lab.task_horizon,
        "curve": curve,
    }
