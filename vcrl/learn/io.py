"""The policy file format: versioned, documented, written atomically.

A policy file is a NumPy `.npz` archive (no pickles) holding
- `__meta__`: UTF-8 JSON with
    format          "vcrl-policy"
    schema_version  SCHEMA_VERSION (an integer; bumped on any incompatible change;
                    docs/schemas/policy.schema.json; version 1 files called it format_version)
    vcrl_version    the vcrl version that wrote it
    subsystem       {name, entry, exit, horizon} of the subsystem it was trained for
    steps           environment steps trained
    algorithm       e.g. "ppo"
    config          the trainer's hyperparameters
    paths           the pytree path of every leaf, in order
    extra           anything else the caller records (seed, layout, ...)
- `leaf_00000`, `leaf_00001`, ...: the leaves of the policy state (network
  parameters, optimiser state, environment state, RNG key, step count), in
  `jax.tree_util` order.

Loading checks the format and version, and that the leaves match the
structure, shapes and dtypes of a template state from the same trainer;
every mismatch raises `PolicyFileError` with one clear line.
"""

from __future__ import annotations

import io
import json
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from vcrl import __version__
from vcrl.atomic import write_atomic

FORMAT = "vcrl-policy"
SCHEMA_VERSION = 2


class PolicyFileError(ValueError):
    """A policy file is missing, corrupt, of another format version, or does not fit the trainer (`misfit`)."""

    def __init__(self, message: str, *, misfit: bool = False):
        super().__init__(message)
        self.misfit = misfit  # a readable policy file of this version whose structure is not the trainer's


def _flatten(state):
    import jax

    leaves, _ = jax.tree_util.tree_flatten_with_path(state)
    return [jax.tree_util.keystr(p) for p, _ in leaves], [np.asarray(x) for _, x in leaves]


def save_policy(
    path: str | Path,
    state: Any,
    *,
    subsystem: dict,
    steps: int,
    algorithm: str,
    config: dict,
    extra: dict | None = None,
) -> None:
    """Write a policy state and its metadata to `path` atomically (temporary file, then rename)."""
    path = Path(path)
    paths, leaves = _flatten(state)
    meta = {
        "format": FORMAT,
        "schema_version": SCHEMA_VERSION,
        "vcrl_version": __version__,
        "subsystem": subsystem,
        "steps": int(steps),
        "algorithm": algorithm,
        "config": config,
        "paths": paths,
        "extra": extra or {},
    }
    arrays = {f"leaf_{i:05d}": leaf for i, leaf in enumerate(leaves)}
    arrays["__meta__"] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
    write_atomic(path, _npz_bytes(arrays))


def _npz_bytes(arrays: dict[str, np.ndarray]) -> bytes:
    """What `np.savez` writes, but byte for byte reproducible: every member is stamped 1980-01-01 rather than
    the time of writing, so the same policy gives the same file and the same checksum (state.json)."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_STORED, allowZip64=True) as z:
        for key, arr in arrays.items():
            info = zipfile.ZipInfo(f"{key}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            with z.open(info, "w", force_zip64=True) as f:
                np.lib.format.write_array(f, np.asanyarray(arr), allow_pickle=False)
    return buf.getvalue()


def check_header(meta, where, fmt: str = FORMAT, version: int = SCHEMA_VERSION, what: str = "policy") -> dict:
    """Check a policy file's format name and schema version; raise PolicyFileError naming `where` otherwise."""
    if not isinstance(meta, dict) or meta.get("format") != fmt:
        raise PolicyFileError(f"{where} is not a vcrl {what} file")
    found = meta.get("schema_version", meta.get("format_version"))  # version 1 files: format_version
    if found != version:
        raise PolicyFileError(
            f"{where} has {what} schema version {found} (written by vcrl "
            f"{meta.get('vcrl_version')}); this vcrl {__version__} reads version {version}"
        )
    return meta


def read_metadata(path: str | Path) -> dict:
    """The metadata of a policy file, after checking its format and version."""
    meta, _ = _read(path)
    return meta


def _read(path: str | Path) -> tuple[dict, Any]:
    path = Path(path)
    try:
        data = np.load(path, allow_pickle=False)
        meta = json.loads(bytes(data["__meta__"]).decode())
    except FileNotFoundError:
        raise PolicyFileError(f"policy file not found: {path}") from None
    except (OSError, ValueError, KeyError, zipfile.BadZipFile, UnicodeDecodeError, EOFError) as exc:
        raise PolicyFileError(f"{path} is not a readable vcrl policy file ({type(exc).__name__})") from None
    return check_header(meta, path), data


def load_policy(path: str | Path, template: Any) -> tuple[Any, dict]:
    """Read a policy file into the structure of `template` (a fresh state of the same trainer)."""
    import jax
    import jax.numpy as jnp

    meta, data = _read(path)
    paths, leaves = _flatten(template)
    if meta.get("paths") != paths:
        raise PolicyFileError(f"{path} does not fit this trainer: its parameter structure differs", misfit=True)
    raw = jax.tree_util.tree_leaves(template)
    out = []
    try:
        for i, ref in enumerate(leaves):
            arr = data[f"leaf_{i:05d}"]
            if arr.shape != ref.shape or arr.dtype != ref.dtype:
                raise PolicyFileError(
                    f"{path} does not fit this trainer: {paths[i]} has shape {arr.shape} {arr.dtype}, "
                    f"expected {ref.shape} {ref.dtype}",
                    misfit=True,
                )
            # a NumPy leaf stays NumPy (JAX would make a float64 table float32); the rest become JAX arrays
            out.append(np.array(arr) if isinstance(raw[i], np.ndarray) else jnp.asarray(arr))
    except (KeyError, ValueError, zipfile.BadZipFile, OSError) as exc:
        if isinstance(exc, PolicyFileError):
            raise
        raise PolicyFileError(f"{path} is corrupt ({type(exc).__name__})") from None
    treedef = jax.tree_util.tree_structure(template)
    return jax.tree_util.tree_unflatten(treedef, out), meta
