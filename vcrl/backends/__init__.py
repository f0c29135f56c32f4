"""Backends: environments wired to learners for the ICRL loop (`vcrl.icrl.backend.Backend`).

`LabyrinthBackend` serves every layout file: the JAX PPO (or the value
iteration oracle) trains on the layout's JAX environment, and verification is
exact on its tabular model.
"""

from vcrl.backends.labyrinth import OBSERVATIONS, TRAINERS, LabyrinthBackend

__all__ = ["OBSERVATIONS", "TRAINERS", "LabyrinthBackend"]
