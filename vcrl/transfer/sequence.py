"""Task transfer: rooms labyrinths solved in order, each reusing what the earlier ones trained (Section 6.4).

A sequence file names the labyrinths (rooms labyrinth files, `vcrl.envs.rooms`) and one run configuration::

    name: paper-transfer
    labyrinths: [labyrinth-1.yaml, labyrinth-2.yaml]   # relative to this file
    config: config.yaml                                 # optional; env observation must be local

`run_transfer` solves them in order in OUT (one run directory per
labyrinth, `OUT/<k>-<name>/`, and the subsystem library `OUT/library/`).
Before labyrinth k takes a step, every subsystem whose key
(room/entry-exit) is in the library is checked (`adopt`): same trainer
settings, same local fingerprint (its room's local dynamics, what it can
reach within T_c; `vcrl.envs.rooms`).  A match loads the policy at no
environment step.  With estimator exact it is re-verified exactly on the
new labyrinth's model: that value, at least the library's local bound (the
coupling of `vcrl.envs.rooms`; checked, and a violation stops the run), is
the p_c the HLM plans with.  With estimator rollouts the library's final
certification (per-state counts of the local model) is the p_c, and the
entry's alpha is charged to the run (`LoopState.inherited`; the loop's
attempts share what is left).  A ball labyrinth built on rooms (the
continuous version, `vcrl.envs.ball_local`) has no tabular model: its
library bound is the local model's pooled certification under the entry
distribution, nothing is re-verified, and each labyrinth is certified by its
own fresh end-to-end rollouts.  A mismatch is printed with its reason and
the subsystem starts untrained.  The HLM with these values is planned
before any step (`planned_before_steps` in transfer.json); ICRL then trains
only what the decomposition still asks for, preferring routes through
reused subsystems since their gaps are small.  After the run, the
subsystems trained in it enter the library: with estimator exact each with
its exact local bound, with rollouts only those of the passing (final)
certification, with its bound and counts, charged the alpha shares of
every attempt of the run that certified it.

transfer.json (atomic, versioned) has one row per labyrinth; one process at
a time writes OUT (`vcrl.rundir.RunLock`); a killed `vcrl transfer` resumes: a finished labyrinth is skipped (its library
update redone, which is idempotent), an interrupted one resumes from its
run directory, whose state.json holds the reused policies from the start.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from vcrl import jsonio, yamlio
from vcrl.atomic import write_atomic
from vcrl.fields import check_keys
from vcrl.icrl.loop import STATUSES
from vcrl.rundir import RunDir, RunLock, check_version, stamp
from vcrl.transfer.library import Library, LibraryEntry, LibraryError

RECORD = "transfer.json"
_SEQ_FIELDS = {"name", "description", "labyrinths", "config"}


class TransferError(ValueError):
    """A sequence file, a transfer directory or a reuse check is wrong; the message is one line."""


@dataclass(frozen=True)
class TransferSequence:
    name: str
    labyrinths: tuple[Path, ...]
    config: Path | None
    source: str


def load_sequence(path: str | Path) -> TransferSequence:
    path = Path(path)
    try:
        data = yamlio.load(path.read_text())
    except (OSError, UnicodeDecodeError) as exc:
        raise TransferError(f"cannot read sequence file {path}: {type(exc).__name__}") from None
    except yaml.YAMLError as exc:
        raise TransferError(f"{path}: not valid YAML at {yamlio.describe(exc)}") from None
    if not isinstance(data, Mapping):
        raise TransferError(f"{path}: a sequence file is a mapping with labyrinths (and config)")
    try:
        check_keys(data, _SEQ_FIELDS, "sequence fields")
    except ValueError as exc:
        raise TransferError(f"{path}: {exc}") from None
    labs = data.get("labyrinths")
    if not isinstance(labs, list) or not labs or not all(isinstance(x, str) for x in labs):
        raise TransferError(f"{path}: labyrinths must be a non-empty list of labyrinth files")
    files = tuple(path.parent / x for x in labs)
    for f in files:
        if not f.is_file():
            raise TransferError(f"{path}: labyrinth file {f} does not exist")
    config = data.get("config")
    if config is not None and not isinstance(config, str):
        raise TransferError(f"{path}: config must be a file name")
    return TransferSequence(
        str(data.get("name") or path.stem), files, path.parent / config if config else None, str(path)
    )


# -- reuse --------------------------------------------------------------------------------------------


def trainer_settings(backend) -> dict:
    """What a policy file depends on beyond its room: the trainer, the observation and the PPO settings."""
    return {"trainer": backend.trainer.name, "observation": backend.observation, "ppo": backend.trainer.config()}


def local_bound(backend, name: str, policy) -> tuple[float | None, float | None]:
    """(inf_s sigma on the local model, inf_s sigma* on the local model) of subsystem `name`'s policy, exact;
    (None, None) where the backend has no tabular model (the continuous labyrinth)."""
    from vcrl.icrl import Capability
    from vcrl.spec import Subsystem
    from vcrl.verify import optimal_subsystem_success, subsystem_success

    if Capability.EXACT not in backend.capabilities:
        return None, None
    m = backend.local_model(name)
    sub = Subsystem(name, m.entry, m.exit, m.horizon)
    value = subsystem_success(m.mdp, sub, backend.trainer.local_table(name, policy)).infimum
    return float(value), float(optimal_subsystem_success(m.mdp, sub).infimum)


def rooms_of(world) -> tuple[Any, Callable[[str], Any]]:
    """(the rooms layout, subsystem name -> its room's local model) of a rooms `Layout`
    (`vcrl.envs.rooms.local_model`) or of a ball labyrinth built on one (`vcrl.envs.ball_local.ball_local_model`)."""
    from vcrl.envs.ball import BallLabyrinth

    if isinstance(world, BallLabyrinth):
        from vcrl.envs.ball_local import ball_local_model

        return world.layout, lambda name: ball_local_model(world, name)
    from vcrl.envs.rooms import local_model

    return world, lambda name: local_model(world, name)


def reusable(library: Library, world) -> dict[str, dict]:
    """Per subsystem of `world` (a rooms `Layout`, or a ball labyrinth on one), whether the library has it with
    the same local fingerprint (`vcrl library check`; `adopt` also requires the same trainer settings):
    {reusable, bound, basis, trained_in} or {reusable: False, reason}."""
    layout, local_of = rooms_of(world)
    rows: dict[str, dict] = {}
    for c in layout.subsystems:
        ref = layout.room(c.name)
        entry = library.get(ref.key) if ref is not None else None
        if ref is None or entry is None:
            absent = "names no room" if ref is None else f"{ref.key} is not in the library"
            rows[c.name] = {"reusable": False, "reason": absent}
            continue
        why = local_mismatch(entry, local_of(c.name))
        if why is None:
            rows[c.name] = {
                "reusable": True,
                "bound": entry.bound,
                "basis": entry.basis,
                "trained_in": entry.trained_in,
            }
        else:
            rows[c.name] = {"reusable": False, "reason": why}
    return rows


def local_mismatch(entry: LibraryEntry, local) -> str | None:
    """Why a library entry's room dynamics are not those of `local` (a `LocalModel` or `BallLocalModel`), or
    None when they are."""
    if entry.fingerprint == local.fingerprint:
        return None
    why = local.difference(entry.local_model)
    return (
        f"the room's local dynamics differ from {entry.trained_in}'s "
        f"(fingerprint {local.fingerprint[:12]} here, {entry.fingerprint[:12]} there: {why})"
    )


def adopt(library: Library, backend, loop, state) -> tuple[dict[str, dict], dict[str, str], dict[str, Any]]:
    """Load every library subsystem that transfers to this labyrinth into `loop` and `state`, at no step.

    Exact runs (estimator exact) plan with the policy's exact success re-verified on this labyrinth's model,
    whatever the entry's basis; it is at least the library's exact bound (checked: a violation is a bug).
    Rollouts runs take only final certifications (basis rollouts), plan with their bound, and charge their
    alpha to the run (`LoopState.inherited`); an entry whose alpha would leave the run none of its own is
    refused.  Without a tabular model (the continuous labyrinth) nothing is re-verified: the library bound is
    the planning value, and the run's guarantee comes from its own end-to-end rollouts.  Returns (reused:
    name -> what was checked, refused: name -> reason, policies: name -> policy)."""
    from vcrl.icrl import Capability
    from vcrl.verify import subsystem_success

    exact_model = Capability.EXACT in backend.capabilities
    settings = trainer_settings(backend)
    statistical = loop.statistical
    reused: dict[str, dict] = {}
    refused: dict[str, str] = {}
    policies: dict[str, Any] = {}
    for c in backend.spec.subsystems:
        ref = backend.layout.room(c.name)
        entry = library.get(ref.key) if ref is not None else None
        if entry is None:
            continue
        local = backend.local_model(c.name)
        if jsonio.dumps(entry.trainer) != jsonio.dumps(settings):
            refused[c.name] = f"{ref.key} was trained with other trainer settings ({entry.trained_in})"
            continue
        mismatch = local_mismatch(entry, local)
        if mismatch is not None:
            refused[c.name] = f"{ref.key}: {mismatch}"
            continue
        if statistical and entry.basis != "rollouts":
            refused[c.name] = f"{ref.key} has an exact library bound; a rollouts run certifies from rollouts only"
            continue
        if statistical and state.alpha_inherited + entry.alpha >= loop.config.alpha:
            refused[c.name] = (
                f"{ref.key}: its alpha {entry.alpha:.3g} and the library bounds already taken "
                f"({state.alpha_inherited:.3g}) would leave this run no alpha of its own ({loop.config.alpha:.3g})"
            )
            continue
        policy = backend.load(c.name, library.policy_path(entry))
        if backend.steps(policy) != entry.steps:
            raise LibraryError(
                f"library entry {ref.key}: its policy holds {backend.steps(policy)} steps, not {entry.steps}"
            )
        exact = subsystem_success(backend.mdp, c, backend.table(c.name, policy)) if exact_model else None
        if exact is not None and entry.basis == "exact":
            bound_here, _ = local_bound(backend, c.name, policy)
            assert bound_here is not None, "an exact model verifies the local model too"
            if abs(bound_here - entry.bound) > 1e-9 or exact.infimum < entry.bound - 1e-9:
                raise TransferError(
                    f"{ref.key}: re-verification contradicts the library (local {bound_here:.12g}, exact here "
                    f"{exact.infimum:.12g}, library bound {entry.bound:.12g}); this is a bug, please report it"
                )
        rec = state.subsystems[c.name]
        rec.steps, rec.estimate = entry.steps, entry.estimate
        if exact is not None:
            rec.exact, rec.exact_mean = exact.infimum, exact.mean
        rec.lower_bound = entry.bound if statistical or exact is None else exact.infimum
        rec.capped = entry.steps >= loop.config.n_max
        loop.policies[c.name] = policies[c.name] = policy
        state.inherited[c.name] = {
            "key": ref.key,
            "steps": entry.steps,
            "trained_in": entry.trained_in,
            "basis": entry.basis if statistical else "exact",
            "bound": entry.bound if statistical or exact is None else exact.infimum,
            "alpha": entry.alpha if statistical else 0.0,
            "certificate": dict(entry.certificate) if statistical and entry.certificate else None,
        }
        reused[c.name] = {
            "key": ref.key,
            "trained_in": entry.trained_in,
            "trained_order": entry.trained_order,
            "basis": entry.basis,
            "library_bound": entry.bound,
            "alpha": entry.alpha,
            "exact_here": None if exact is None else exact.infimum,
            "steps": entry.steps,
            "fingerprint": entry.fingerprint,
        }
    return reused, refused, policies


def update_library(
    library: Library, backend, loop, state, label: str, order: int, adopted: Mapping[str, int]
) -> list[str]:
    """Enter the subsystems this labyrinth trained: exact runs, every one with its exact local bound; rollouts
    runs, only those of the passing (final) certification attempt, with its bound and counts, charged the alpha
    shares of all the run's attempts that certified it (the stored bound is the one that passed)."""
    from vcrl.verify.certify import SubsystemCertificate

    added = []
    settings = trainer_settings(backend)
    final: dict[str, dict] = {}
    if loop.statistical:
        attempts = state.certifications()
        passing = [a for a in attempts if a["passed"]]
        final = {n: d for n, d in passing[-1]["subsystems"].items() if "inherited" not in d} if passing else {}
        # the alpha a stored bound carries: the shares of *every* attempt that certified the subsystem afresh in
        # this run, since only a passing attempt's bound is stored (a selection; the union over attempts covers it)
        charged = {
            n: sum(
                1.0 - d["confidence"]
                for a in attempts
                for m, d in a["subsystems"].items()
                if m == n and "inherited" not in d
            )
            for n in final
        }
    for c in backend.spec.subsystems:
        rec = state.subsystems[c.name]
        policy = loop.policies.get(c.name)
        if policy is None or rec.steps <= adopted.get(c.name, 0):
            continue
        if loop.statistical and c.name not in final:
            continue  # trained, but no final certification of it: a working estimate never enters the library
        ref = backend.layout.room(c.name)
        local_exact, capability = local_bound(backend, c.name, policy)
        local = backend.local_model(c.name)
        certificate = None
        bound, alpha, basis = local_exact or 0.0, 0.0, "exact"
        if not loop.statistical:
            assert local_exact is not None, "an exact run has a tabular model"
        else:
            cert = SubsystemCertificate.from_dict(final[c.name])
            certificate = cert.to_dict() | {k: final[c.name][k] for k in ("rollouts_per_state", "steps")}
            bound, alpha, basis = cert.bound, min(1.0, charged[c.name]), "rollouts"
        entry = LibraryEntry(
            key=ref.key,
            room=ref.room,
            entry=ref.entry,
            exit=ref.exit,
            policy_file="policy" + backend.policy_suffix,
            policy_sha256="",
            bound=bound,
            basis=basis,
            alpha=alpha,
            estimate=float(rec.estimate),
            steps=int(rec.steps),
            capability=capability,
            trained_in=label,
            trained_order=order,
            trainer=settings,
            fingerprint=local.fingerprint,
            local_model=local.describe(),
            certificate=certificate,
        )
        old = library.get(ref.key)
        if old is not None and old.steps == entry.steps and old.trained_in == label:
            continue  # already entered (a resumed transfer redoes this step)
        library.add(
            entry, lambda path, c=c, policy=policy, key=ref.key: backend.save(c.name, policy, path, {"library": key})
        )
        added.append(c.name)
    return added


# -- the sequence -------------------------------------------------------------------------------------


def _read_record(out: Path) -> dict | None:
    p = out / RECORD
    if not p.exists():
        return None
    try:
        data = check_version(json.loads(p.read_text()), p)
    except (OSError, ValueError, RecursionError) as exc:
        raise TransferError(f"{p} cannot be read: {' '.join(str(exc).split())}") from None
    problem = _record_problem(data)
    if problem:
        raise TransferError(f"{p} is not a transfer record this vcrl wrote: {problem}")
    return data


_ROW_TYPES: dict[str, tuple[type, ...]] = {
    "labyrinth": (str,),
    "file": (str,),
    "run": (str,),
    "reused_available": (dict,),
    "refused": (dict,),
    "planned_before_steps": (dict,),
}
_DONE_TYPES: dict[str, tuple[type, ...]] = {
    "route": (list,),
    "trained": (list,),
    "reused": (list,),
    "training_steps": (int,),
    "estimation_steps": (int,),
    "guaranteed_success": (int, float),
    "trained_in": (dict,),
    "library_added": (list,),
}


def _record_problem(data: dict) -> str | None:
    """What is wrong with the shape of a transfer.json (the fields this module reads), or None."""
    if (
        not isinstance(data.get("sequence"), str)
        or isinstance(data.get("seed"), bool)
        or not isinstance(data.get("seed"), int)
    ):
        return "it needs a sequence name and an integer seed"
    rows = data.get("labyrinths")
    if not isinstance(rows, list) or not all(isinstance(r, dict) for r in rows):
        return "labyrinths must be a list of rows"
    for k, row in enumerate(rows, 1):
        status = row.get("status")
        if status is not None and status not in STATUSES:
            return f"row {k}: unknown status {status!r}"
        if status is not None and any(r.get("status") is None for r in rows[: k - 1]):
            return f"row {k} is finished after an unfinished one"
        wanted = {**_ROW_TYPES, **(_DONE_TYPES if status is not None else {})}
        for name, kinds in wanted.items():
            v = row.get(name)
            if isinstance(v, bool) or not isinstance(v, kinds):
                return f"row {k}: {name} must be {' or '.join(t.__name__ for t in kinds)}, got {v!r}"
        if "/" in row["run"] or row["run"].startswith("."):
            return f"row {k}: run must be a directory name, got {row['run']!r}"
        if not all(isinstance(v, dict) and isinstance(v.get("steps"), int) for v in row["reused_available"].values()):
            return f"row {k}: reused_available must map subsystems to what was checked"
    return None


def _write_record(out: Path, record: dict) -> None:
    write_atomic(out / RECORD, jsonio.dumps(stamp(record), indent=2) + "\n")


def run_transfer(
    sequence: TransferSequence, out: Path, seed: int = 0, on_event: Callable[[dict], None] | None = None
) -> dict:
    """Solve the sequence's labyrinths in order in `out` (resuming whatever is there); returns transfer.json."""
    from vcrl import experiment
    from vcrl.icrl import ICRL, Capability, planned

    emit = on_event or (lambda event: None)
    record = _read_record(out)
    if record is None:
        record = {"sequence": sequence.name, "source": sequence.source, "seed": seed, "labyrinths": []}
    elif record.get("sequence") != sequence.name or record.get("seed") != seed:
        raise TransferError(
            f"{out} holds transfer {record.get('sequence')!r} with seed {record.get('seed')}, "
            f"not {sequence.name!r} with seed {seed}: choose another --out"
        )
    user = experiment.load_config(sequence.config) if sequence.config else {}
    if ((user.get("env") or {}).get("observation")) != "local":
        raise TransferError(f"{sequence.source}: the sequence's config must set env observation: local")
    out.mkdir(parents=True, exist_ok=True)
    with RunLock(out):  # one transfer at a time writes `out` (a second one is refused naming the pid)
        library = Library.at(out / "library")
        rows: list[dict] = record["labyrinths"]
        for k, path in enumerate(sequence.labyrinths, 1):
            config = experiment.resolve(str(path), user, seed, None)
            label = config["layout"]["name"]
            run_path = out / f"{k}-{label}"
            row = rows[k - 1] if len(rows) >= k else None
            if row is not None and row["labyrinth"] != label:
                raise TransferError(
                    f"{out / RECORD} has {row['labyrinth']} as labyrinth {k}; the sequence now has {label} there: "
                    "choose another --out"
                )
            if row is not None and row.get("status") is not None:
                emit({"event": "transfer_skip", "labyrinth": label, "row": row})
                continue
            if row is None or not (run_path / "state.json").exists():
                if run_path.exists():  # created, but nothing committed (killed before the first checkpoint)
                    if {p.name for p in run_path.iterdir()} - {"config.yaml", "policies", "plots", "run.lock"}:
                        raise TransferError(f"{run_path} holds a run that {out / RECORD} does not record")
                    shutil.rmtree(run_path)
                backend, icrl_cfg = experiment.build(config)
                rundir = RunDir.create(run_path, config)
                loop = ICRL(backend, icrl_cfg, rundir, on_event)
                state = loop.initial_state()
                reused, refused, policies = adopt(library, backend, loop, state)
                for name, reason in refused.items():
                    emit({"event": "transfer_refused", "labyrinth": label, "subsystem": name, "reason": reason})
                _, plan = planned(backend.spec, state)
                finite = Capability.FINITE_ENTRY in backend.capabilities
                row = {
                    "labyrinth": label,
                    "file": str(path),
                    "run": run_path.name,
                    "status": None,
                    "reused_available": reused,
                    "refused": refused,
                    "planned_before_steps": {
                        "value": plan.value,
                        "route": list(plan.path),
                        "environment_steps": 0,
                        # the paper's prediction: the library's point estimates along the planned route
                        "predicted": float(np.prod([state.subsystems[n].estimate for n in plan.path])),
                        # sampled entry regions (the ball): library bounds of the local models under the sampled entry
                        # distributions, so this HLM value holds for those distributions only, not Theorem 1's infimum
                        "holds_for": "every entry state" if finite else "the sampled entry distributions only",
                    },
                }
                rows[k - 1 : k] = [row]
                _write_record(out, record)  # first: a run directory without a row is never left behind
                rundir.checkpoint(state, policies, backend)  # the reused policies, committed before any step
                emit({"event": "transfer_start", "labyrinth": label, "row": row})
                emit({"event": "start", "out": str(run_path), "config": config})
            else:
                emit({"event": "transfer_resume", "labyrinth": label})
                emit({"event": "start", "out": str(run_path), "config": config})
                loop, resumed_state, rundir = experiment.resumed(run_path, on_event)
                assert resumed_state is not None
                state, backend = resumed_state, loop.backend
            state = loop.run(state)
            summary = experiment.finish(loop, state, rundir)
            adopted = {n: v["steps"] for n, v in state.inherited.items()}  # the checkpoint's record of what was reused
            added = update_library(library, backend, loop, state, label, k, adopted)
            last = state.history[-1]
            route = list(summary["path"])
            trained = sorted(n for n, r in state.subsystems.items() if r.steps > adopted.get(n, 0))
            row.update(
                {
                    "status": summary["status"],
                    "route": route,
                    "trained": trained,
                    "reused": [n for n in route if n in adopted and n not in trained],
                    "training_steps": state.total_steps,
                    "estimation_steps": state.estimation_steps,
                    "guaranteed_success": summary["guaranteed_success"],
                    "exact_success": last.get("exact_success"),
                    "empirical_success": last.get("empirical_success"),
                    "wall_time_s": state.elapsed_s,
                    # sampled entry sets (the continuous labyrinth): the fresh composite rollouts that granted it
                    "end_to_end": next(
                        (a["end_to_end"] for a in state.certifications() if a["passed"] and "end_to_end" in a), None
                    ),
                    "library_added": added,
                    "trained_in": {
                        n: (state.inherited[n]["trained_in"] if n in adopted and n not in trained else label)
                        for n in route
                    },
                }
            )
            _write_record(out, record)
            emit({"event": "transfer_done", "labyrinth": label, "row": row})
        return record


def open_record(out: str | Path) -> dict:
    """A finished or partial transfer directory's transfer.json (TransferError if there is none)."""
    rec = _read_record(Path(out))
    if rec is None:
        raise TransferError(f"{out} is not a transfer directory: it has no {RECORD}")
    return rec


__all__ = ["TransferError", "TransferSequence", "adopt", "load_sequence", "open_record", "run_transfer"]
