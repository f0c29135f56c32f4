"""Environments built from layout files: tabular model, MiniGrid env, JAX env, exports.

The tabular side (layout, tabular, export) needs only numpy and PyYAML.  The
MiniGrid environment (`vcrl.envs.minigrid_env`) and the JAX environment
(`vcrl.envs.jax_env`) need the `envs` extra and are imported on first use.
"""

from vcrl.envs.layout import Layout, LayoutError, layout_from_dict, load_layout
from vcrl.envs.tabular import ACTIONS, move, slip_matrix, tabular_model

__all__ = [
    "ACTIONS",
    "Layout",
    "LayoutError",
    "layout_from_dict",
    "load_layout",
    "move",
    "slip_matrix",
    "tabular_model",
]
