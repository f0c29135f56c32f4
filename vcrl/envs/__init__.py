"""Environments built from layout files: tabular model, MiniGrid env, JAX env, exports.

The tabular side (layout, tabular, export) needs only numpy and PyYAML.  The
MiniGrid environment (`vcrl.envs.minigrid_env.LabyrinthEnv`) and the JAX
environment (`vcrl.envs.jax_env`) need the `envs` extra; import them from
their modules.
"""

from vcrl.envs.export import export_mdp, export_prism, mdp_to_json, mdp_to_prism
from vcrl.envs.layout import Layout, LayoutError, layout_from_dict, load_layout, start_distribution
from vcrl.envs.tabular import ACTIONS, move, slip_matrix, tabular_model

__all__ = [
    "ACTIONS",
    "Layout",
    "LayoutError",
    "export_mdp",
    "export_prism",
    "layout_from_dict",
    "load_layout",
    "mdp_to_json",
    "mdp_to_prism",
    "move",
    "slip_matrix",
    "start_distribution",
    "tabular_model",
]
