"""Gymnasium registration of vcrl's environments, made when `vcrl` is imported.

Gymnasium 1.0 removed entry-point plugins, so a package registers its ids
itself.  Entry points are strings, so registering imports neither MiniGrid
nor the environment module.  Two ids name the same environment:
`vcrl/Labyrinth-v0`, and `Labyrinth-v0`, which
`gymnasium.make("vcrl.envs:Labyrinth-v0")` finds after importing `vcrl.envs`;
`vcrl/BallLabyrinth-v0` is the continuous labyrinth (`vcrl.envs.ball_gym`).

`import vcrl` must not import Gymnasium itself (0.2-0.4 s, with NumPy): the
CLI's `--help` answers in well under 0.5 s.  So if Gymnasium is already
imported the ids are registered at once, and otherwise the registration runs
right after Gymnasium is first imported, by a finder on `sys.meta_path` that
wraps Gymnasium's loader once and then removes itself.
"""

from __future__ import annotations

import importlib.abc
import importlib.util
import sys

ENV_IDS = ("vcrl/Labyrinth-v0", "Labyrinth-v0")
ENTRY_POINT = "vcrl.envs.minigrid_env:LabyrinthEnv"
ENTRY_POINTS = {"vcrl/BallLabyrinth-v0": "vcrl.envs.ball_gym:BallLabyrinthEnv"}  # ids with another entry point


def register_envs() -> None:
    """Register every id in `ENV_IDS` and `ENTRY_POINTS` with Gymnasium's registry (idempotent)."""
    import gymnasium

    for env_id in ENV_IDS + tuple(ENTRY_POINTS):
        if env_id not in gymnasium.registry:
            gymnasium.register(id=env_id, entry_point=ENTRY_POINTS.get(env_id, ENTRY_POINT))


class _RegisterAfterImport(importlib.abc.MetaPathFinder):
    """Finds `gymnasium` like the other finders, and registers vcrl's ids once its module has run."""

    def find_spec(self, fullname, path, target=None):
        if fullname != "gymnasium":
            return None
        sys.meta_path.remove(self)  # one use; also keeps the lookup below from finding this finder again
        spec = importlib.util.find_spec(fullname)
        if spec is None or spec.loader is None or not hasattr(spec.loader, "exec_module"):
            return spec  # not installed (the `envs` extra is missing), or a loader this cannot wrap
        run = spec.loader.exec_module

        def exec_module(module) -> None:
            run(module)
            register_envs()

        spec.loader.exec_module = exec_module
        return spec


def install() -> None:
    """Register now if Gymnasium is loaded, else as soon as it is."""
    if "gymnasium" in sys.modules:
        register_envs()
    elif not any(isinstance(f, _RegisterAfterImport) for f in sys.meta_path):
        sys.meta_path.insert(0, _RegisterAfterImport())
