"""vcrl: verifiable compositional reinforcement learning (Neary et al.)."""

__version__ = "0.2.0"

from vcrl import registration as _registration

_registration.install()  # Gymnasium ids, registered once Gymnasium is imported (vcrl/registration.py)


def __getattr__(name: str):
    """`vcrl.load_run` (and `vcrl.Run`), imported on first use: `import vcrl` stays light."""
    if name in ("load_run", "Run", "Policy"):
        from vcrl import runs

        return getattr(runs, name)
    raise AttributeError(f"module 'vcrl' has no attribute {name!r}")


__all__ = ["Policy", "Run", "__version__", "load_run"]
