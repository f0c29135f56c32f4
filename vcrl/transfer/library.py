"""A library of trained room subsystems on disk: what task transfer reuses (Section 6.4).

    LIBRARY/library.json          the index: schema version, vcrl version, one entry per subsystem key
    LIBRARY/policies/KEY-<sha>.npz the policy files (vcrl's policy format, `vcrl.learn.io`)

An entry is keyed by the subsystem's identity `room/entry-exit` and holds:
the policy file and its sha256; the certified `bound` on the room's local
success, with its `basis` and `alpha`; the rollout `estimate`; the training
`steps`; the `capability` bound (inf sigma* on the local model, or null in
the continuous labyrinth, which has no tabular model); where it
was trained; the trainer settings; and the room's local `fingerprint` with
the `local_model` description it hashes (so that a mismatch can be
explained).  Basis "exact": the bound is exact on the local model for the
policy's float64 table, and `alpha` is 0.  Basis "rollouts": the bound is
the Clopper-Pearson bound of its run's *final* certification of that policy
(per-entry-state counts in `certificate`), never a working estimate, and
`alpha` is the sum of the shares of every attempt of that run that
certified the subsystem (only the passing one is kept: a selection, which
the union over attempts covers).  Every write is atomic: the policy file
first, then the index, which is the commit point; a killed writer leaves
the old index, and at worst an unreferenced policy file.

A library written by another vcrl version, or of another schema, is
refused (`LibraryError`, one line): its bounds were made by other code.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from vcrl import __version__, jsonio
from vcrl.atomic import write_atomic

LIBRARY_SCHEMA_VERSION = 1
INDEX = "library.json"
BASES = ("exact", "rollouts")


class LibraryError(ValueError):
    """A library cannot be read, is of another version, or an entry does not fit; the message is one line."""


@dataclass(frozen=True)
class LibraryEntry:
    """One trained subsystem of the library (see the module docstring)."""

    key: str
    room: str
    entry: str
    exit: str
    policy_file: str
    policy_sha256: str
    bound: float
    basis: str
    alpha: float
    estimate: float
    steps: int
    capability: float | None  # inf sigma* on the local model; None without a tabular model (continuous)
    trained_in: str
    trained_order: int  # the labyrinth's place in its sequence (1 = first)
    trainer: Mapping[str, Any]  # trainer name, observation and its settings: a policy loads only into the same
    fingerprint: str
    local_model: Mapping[str, Any]
    certificate: Mapping[str, Any] | None = None  # basis rollouts: the final certification's per-state counts
    vcrl_version: str = __version__

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: Any, where: str) -> LibraryEntry:
        if not isinstance(data, Mapping):
            raise LibraryError(f"{where} is not a library entry")
        try:
            entry = cls(**dict(data))
        except TypeError as exc:
            raise LibraryError(f"{where} is not a library entry of this vcrl ({exc})") from None
        _check_types(entry, where)
        if entry.vcrl_version != __version__:
            raise LibraryError(
                f"{where} was written by vcrl {entry.vcrl_version}; this is vcrl {__version__}: "
                "its bound was made by other code, so retrain it in a new library"
            )
        if entry.basis not in BASES or not 0.0 <= float(entry.bound) <= 1.0 or not 0.0 <= float(entry.alpha) < 1.0:
            raise LibraryError(f"{where} has a bound this vcrl cannot use ({entry.basis}, {entry.bound!r})")
        if (entry.basis == "rollouts") != (entry.certificate is not None):
            raise LibraryError(f"{where}: a rollouts bound needs its certificate, an exact one has none")
        if entry.certificate is not None:
            from vcrl.verify.certify import SubsystemCertificate

            try:
                cert = SubsystemCertificate.from_dict(dict(entry.certificate))
                recomputed = cert.bound
            except (KeyError, TypeError, ValueError) as exc:
                raise LibraryError(f"{where}: its certificate is not one ({type(exc).__name__})") from None
            if abs(recomputed - float(entry.bound)) > 1e-12 or float(entry.alpha) < 1.0 - cert.confidence - 1e-12:
                raise LibraryError(
                    f"{where}: its bound {entry.bound!r} and alpha {entry.alpha!r} are not those of its certificate "
                    f"({recomputed!r} at confidence {cert.confidence!r}, so at least alpha {1 - cert.confidence!r})"
                )
        return entry


_TYPES: dict[str, tuple[type, ...]] = {
    "key": (str,),
    "room": (str,),
    "entry": (str,),
    "exit": (str,),
    "policy_file": (str,),
    "policy_sha256": (str,),
    "bound": (int, float),
    "basis": (str,),
    "alpha": (int, float),
    "estimate": (int, float),
    "steps": (int,),
    "capability": (int, float, type(None)),
    "trained_in": (str,),
    "trained_order": (int,),
    "trainer": (Mapping,),
    "fingerprint": (str,),
    "local_model": (Mapping,),
    "vcrl_version": (str,),
}


def _check_types(entry: LibraryEntry, where: str) -> None:
    """Every field of its documented type (booleans are not numbers), or one LibraryError line naming it."""
    for name, kinds in _TYPES.items():
        v = getattr(entry, name)
        if isinstance(v, bool) or not isinstance(v, kinds):
            raise LibraryError(f"{where}: {name} must be {' or '.join(k.__name__ for k in kinds)}, got {v!r}")
    if entry.certificate is not None and not isinstance(entry.certificate, Mapping):
        raise LibraryError(f"{where}: certificate must be a mapping or null, got {entry.certificate!r}")


def policy_name(key: str, digest: str, suffix: str) -> str:
    """A plain file name for a key's policy ('hall/w-s' -> 'hall.w-s-<sha8>.npz')."""
    return f"{key.replace('/', '.')}-{digest[:8]}{suffix}"


class Library:
    """A subsystem library directory (`open` reads an existing one, `create` makes one, `at` does either)."""

    def __init__(self, path: Path, entries: dict[str, LibraryEntry]):
        self.path = Path(path)
        self.entries = entries

    @property
    def policy_dir(self) -> Path:
        return self.path / "policies"

    @classmethod
    def at(cls, path: str | Path) -> Library:
        """The library at `path`, made (empty) if there is none."""
        p = Path(path)
        if (p / INDEX).exists():
            return cls.open(p)
        return cls.create(p)

    @classmethod
    def create(cls, path: str | Path) -> Library:
        p = Path(path)
        if p.exists() and any(p.iterdir()):
            raise LibraryError(f"{p} exists and is not a subsystem library (it has no {INDEX})")
        (p / "policies").mkdir(parents=True, exist_ok=True)
        lib = cls(p, {})
        lib._write_index()
        return lib

    @classmethod
    def open(cls, path: str | Path) -> Library:
        p = Path(path)
        index = p / INDEX
        try:
            data = json.loads(index.read_text())
        except FileNotFoundError:
            raise LibraryError(f"{p} is not a subsystem library: it has no {INDEX}") from None
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise LibraryError(f"{index} cannot be read as a library index ({type(exc).__name__})") from None
        if not isinstance(data, dict) or data.get("schema_version") != LIBRARY_SCHEMA_VERSION:
            version = data.get("schema_version") if isinstance(data, dict) else None
            raise LibraryError(
                f"{index} has library schema version {version}; this vcrl {__version__} reads "
                f"version {LIBRARY_SCHEMA_VERSION}"
            )
        if data.get("vcrl_version") != __version__:
            raise LibraryError(
                f"{index} was written by vcrl {data.get('vcrl_version')}; this is vcrl {__version__}: "
                "its bounds were made by other code, so start a new library"
            )
        raw = data.get("entries")
        if not isinstance(raw, dict):
            raise LibraryError(f"{index} has no entries mapping")
        entries = {k: LibraryEntry.from_dict(v, f"{index} entry {k}") for k, v in raw.items()}
        for k, e in entries.items():
            if e.key != k:
                raise LibraryError(f"{index} entry {k} names itself {e.key}")
        (p / "policies").mkdir(exist_ok=True)
        return cls(p, entries)

    def get(self, key: str) -> LibraryEntry | None:
        return self.entries.get(key)

    def policy_path(self, entry: LibraryEntry) -> Path:
        """The entry's policy file, checked against its sha256 (LibraryError if it is missing or corrupt)."""
        path = self.policy_dir / entry.policy_file
        try:
            digest = hashlib.sha256(path.read_bytes()).hexdigest()
        except OSError as exc:
            raise LibraryError(f"cannot read {path}, the policy of library entry {entry.key}: {exc.strerror}") from None
        if digest != entry.policy_sha256:
            raise LibraryError(f"{path} does not match its checksum in {self.path / INDEX}: the file is corrupt")
        return path

    def add(self, entry: LibraryEntry, write_policy) -> LibraryEntry:
        """Store an entry: `write_policy(path)` writes its policy file (to a temporary name, made atomic here),
        then the index is replaced atomically.  Returns the entry with its file name and checksum."""
        tmp = self.policy_dir / f".incoming-{entry.key.replace('/', '.')}{Path(entry.policy_file).suffix}"
        write_policy(tmp)
        data = tmp.read_bytes()
        digest = hashlib.sha256(data).hexdigest()
        name = policy_name(entry.key, digest, tmp.suffix)
        write_atomic(self.policy_dir / name, data)
        tmp.unlink(missing_ok=True)
        stored = LibraryEntry(**{**entry.to_dict(), "policy_file": name, "policy_sha256": digest})
        self.entries[entry.key] = stored
        self._write_index()
        return stored

    def _write_index(self) -> None:
        body = {
            "schema_version": LIBRARY_SCHEMA_VERSION,
            "vcrl_version": __version__,
            "entries": {k: e.to_dict() for k, e in sorted(self.entries.items())},
        }
        write_atomic(self.path / INDEX, jsonio.dumps(body, indent=2) + "\n")
