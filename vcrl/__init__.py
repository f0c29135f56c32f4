"""vcrl: verifiable compositional reinforcement learning (Neary et al.)."""

__version__ = "0.2.0"
