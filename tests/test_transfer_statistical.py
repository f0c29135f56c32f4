"""Statistical task transfer: library bounds that are final certifications, their alpha charged to every run that
may use them, and the coverage of the whole procedure where the truth is known.

The sequences run with the `optimal` trainer and observation local (the greedy policy of each room's local
model, the same at every training), so the truth each certificate bounds, the policy's exact local success, is
computed independently here (tests/test_rooms.py's hand-built local layout and tests/reach_oracle.py's brute
force), and Clopper-Pearson bounds are recomputed with scipy.
"""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import pytest
from reach_oracle import subsystem_infimum
from scipy.stats import beta
from test_icrl_common import main_inprocess
from test_rooms import oracle_local_layout

from vcrl.envs.layout import load_layout
from vcrl.envs.rooms import local_model
from vcrl.spec import Subsystem
from vcrl.transfer import Library, LibraryError, load_sequence, run_transfer
from vcrl.verify import greedy_optimal_table

REPO = Path(__file__).resolve().parent.parent
EXAMPLE = REPO / "examples" / "transfer"
LOOP = {"estimator": "rollouts", "n_train": 1000, "n_max": 10_000, "confidence": 0.95}
ROUTE_4 = ["start.start-e", "pillars.w-e", "lava.w-s", "goal.n-goal"]


def sequence_in(
    tmp: Path,
    loop: dict,
    labyrinths=("labyrinth-1.yaml", "labyrinth-2.yaml", "labyrinth-3.yaml", "labyrinth-4.yaml"),
    horizon: int | None = None,
) -> Path:
    """A copy of examples/transfer with an `optimal` + local config (rooms' T_c set to `horizon` if given)."""
    d = tmp / "transfer"
    shutil.copytree(EXAMPLE, d)
    if horizon is not None:
        for f in (d / "rooms").glob("*.yaml"):
            f.write_text(re.sub(r"^horizon: \d+", f"horizon: {horizon}", f.read_text(), flags=re.M))
    (d / "cfg.yaml").write_text(json.dumps({"trainer": "optimal", "env": {"observation": "local"}, "loop": loop}))
    seq = d / "seq.yaml"
    seq.write_text(json.dumps({"name": "stat", "labyrinths": list(labyrinths), "config": "cfg.yaml"}))
    return seq


def cp_lower(k: int, n: int, confidence: float) -> float:
    return float(beta.ppf(1 - confidence, k, n - k + 1)) if k > 0 else 0.0


def greedy_truth(lab: Path, name: str) -> float:
    """The exact local success of the greedy local policy, on the local model rebuilt from the room file."""
    lay = load_layout(lab)
    m = local_model(lay, name)
    table = greedy_optimal_table(m.mdp, m.exit, m.horizon)
    oracle, to_local = oracle_local_layout(lab, name)
    return subsystem_infimum(oracle, table[[m.mdp.index[to_local(s)] for s in oracle.states]], name)


@pytest.fixture(scope="module")
def stat(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("stat")
    seq = sequence_in(tmp, LOOP)
    out = tmp / "out"
    return seq, out, run_transfer(load_sequence(seq), out, seed=0)


def test_each_labyrinth_is_certified_and_the_last_one_from_library_certificates_alone(stat):
    seq, out, record = stat
    rows = record["labyrinths"]
    assert [r["status"] for r in rows] == ["satisfied"] * 4
    four = rows[3]
    assert four["training_steps"] == 0 and four["route"] == ROUTE_4 and four["reused"] == ROUTE_4
    state = json.loads((out / four["run"] / "state.json").read_text())
    (attempt,) = [a for r in state["history"] for a in r["certifications"]]
    assert attempt["passed"] and attempt["alpha"] == 0.0 and attempt["steps"] == 0 and state["alpha_spent"] == 0.0
    assert all(d["inherited"] == n.replace(".", "/", 1) and d["steps"] == 0 for n, d in attempt["subsystems"].items())
    # the certified value is the product of the library's bounds, each recomputed from its counts with scipy
    lib = Library.open(out / "library")
    product = 1.0
    for n in ROUTE_4:
        cert = lib.get(n.replace(".", "/", 1)).certificate
        product *= min(
            cp_lower(k, t, cert["confidence"]) for k, t in zip(cert["successes"], cert["trials"], strict=True)
        )
    assert attempt["value"] == pytest.approx(product, abs=1e-12) and product >= 0.95
    summary = json.loads((out / four["run"] / "summary.json").read_text())
    assert summary["guaranteed_success"] == pytest.approx(product, abs=1e-12)
    assert "library" in summary["guarantee"] and "confidence 0.95" in summary["guarantee"]


def charged_alpha(out: Path, record: dict) -> dict[str, float]:
    """Per library key, recomputed from the runs' own attempt records: the shares (1 - confidence) of every
    attempt of the run that certified the subsystem afresh and then passed with it."""
    charged: dict[str, float] = {}
    for row in record["labyrinths"]:
        state = json.loads((out / row["run"] / "state.json").read_text())
        attempts = [a for r in state["history"] for a in r["certifications"]]
        for a in attempts:
            if not a["passed"]:
                continue
            for n, d in a["subsystems"].items():
                if "inherited" not in d:
                    charged[n.replace(".", "/", 1)] = sum(
                        1.0 - b["subsystems"][n]["confidence"]
                        for b in attempts
                        if n in b["subsystems"] and "inherited" not in b["subsystems"][n]
                    )
    return charged


def test_the_alpha_ledger_of_every_run_stays_within_its_confidence(stat):
    """1 - confidence covers the library bounds a run may use and its own attempts."""
    seq, out, record = stat
    charged = charged_alpha(out, record)
    for row in record["labyrinths"]:
        state = json.loads((out / row["run"] / "state.json").read_text())
        inherited = state["inherited"]
        assert set(inherited) == set(row["reused_available"])
        for v in inherited.values():  # what the run is charged is what the earlier runs spent on that bound
            assert v["alpha"] == pytest.approx(charged[v["key"]], abs=1e-15)
        spent = sum(charged[v["key"]] for v in inherited.values()) + state["alpha_spent"]
        assert 0.0 < spent <= 0.05 + 1e-12, (row["labyrinth"], spent)
        cert = json.loads((out / row["run"] / "summary.json").read_text())["certification"]
        assert cert.get("alpha_inherited", 0.0) + cert["alpha_spent"] == pytest.approx(spent, abs=1e-12)
    # labyrinth 4 may use four library bounds: their alpha is charged although it spends none of its own
    four = json.loads((out / record["labyrinths"][3]["run"] / "state.json").read_text())
    assert len(four["inherited"]) == 4 and four["alpha_spent"] == 0.0
    assert sum(charged[v["key"]] for v in four["inherited"].values()) > 0.0


def test_only_final_certifications_enter_the_library_each_with_its_counts_and_alpha(stat):
    """A library entry is its run's passing attempt's certificate of the subsystem, charged the alpha shares of
    every attempt of that run that certified the subsystem afresh (the passing one is a selection among them)."""
    seq, out, record = stat
    lib = Library.open(out / "library")
    assert {e.basis for e in lib.entries.values()} == {"rollouts"}
    passing = {}
    for row in record["labyrinths"]:
        state = json.loads((out / row["run"] / "state.json").read_text())
        for r in state["history"]:
            for a in r["certifications"]:
                if a["passed"]:
                    passing |= {n: d for n, d in a["subsystems"].items() if "inherited" not in d}
    charged = charged_alpha(out, record)
    assert {n.replace(".", "/", 1) for n in passing} == set(lib.entries)
    for key, e in lib.entries.items():
        d = passing[key.replace("/", ".", 1)]
        assert e.certificate["successes"] == d["successes"] and e.certificate["trials"] == d["trials"]
        assert e.alpha == pytest.approx(charged[key], abs=1e-15)
        assert e.alpha >= 1.0 - d["confidence"] - 1e-15
        recomputed = min(cp_lower(k, t, d["confidence"]) for k, t in zip(d["successes"], d["trials"], strict=True))
        assert e.bound == pytest.approx(recomputed, abs=1e-12)
        # a bound of the room's local model: below the greedy policy's exact local success (seed 0)
        lab = EXAMPLE / f"labyrinth-{e.trained_order}.yaml"
        assert e.bound <= greedy_truth(lab, key.replace("/", ".", 1)) + 1e-12


def test_the_runs_verify_from_their_records(stat):
    seq, out, record = stat
    for row in record["labyrinths"]:
        rc, text, err = main_inprocess("verify", out / row["run"], "--json")
        assert rc == 0, err
        rec = json.loads(text)["recorded_certificate"]
        assert rec["matches"] and rec["value"] == pytest.approx(row["guaranteed_success"], abs=1e-12)


def test_a_rollouts_run_refuses_exact_library_bounds(tmp_path):
    exact_seq = sequence_in(tmp_path / "a", {"n_train": 1000}, ("labyrinth-1.yaml",))
    out = tmp_path / "out"
    run_transfer(load_sequence(exact_seq), out, seed=0)
    assert {e.basis for e in Library.open(out / "library").entries.values()} == {"exact"}
    # the same directory, a rollouts run of labyrinth 2: the sequence name and seed match, the mode does not
    stat_seq = sequence_in(tmp_path / "b", LOOP, ("labyrinth-1.yaml", "labyrinth-2.yaml"))
    stat_seq.write_text(json.dumps({"name": "stat", "labyrinths": ["labyrinth-2.yaml"], "config": "cfg.yaml"}))
    shutil.copytree(out / "library", tmp_path / "out2" / "library")
    record = run_transfer(load_sequence(stat_seq), tmp_path / "out2", seed=0)
    row = record["labyrinths"][0]
    assert row["reused_available"] == {}
    assert set(row["refused"]) == {"start.start-e", "goal.n-goal"}
    assert all("exact library bound" in why for why in row["refused"].values())


def test_library_bounds_whose_alpha_would_exhaust_the_run_are_refused(stat, tmp_path):
    seq, out, record = stat
    lib_dir = tmp_path / "out" / "library"
    shutil.copytree(out / "library", lib_dir)
    index = json.loads((lib_dir / "library.json").read_text())
    for e in index["entries"].values():  # each at confidence 0.97: alpha 0.03, consistent with its counts
        e["certificate"]["confidence"] = 0.97
        k, t = e["certificate"]["successes"], e["certificate"]["trials"]
        e["bound"] = e["certificate"]["bound"] = min(cp_lower(a, b, 0.97) for a, b in zip(k, t, strict=True))
        e["alpha"] = 1.0 - 0.97
    (lib_dir / "library.json").write_text(json.dumps(index))
    seq2 = sequence_in(tmp_path / "b", LOOP, ("labyrinth-4.yaml",))
    row = run_transfer(load_sequence(seq2), tmp_path / "out", seed=0)["labyrinths"][0]
    assert len(row["reused_available"]) == 1  # 0.03, then 0.06 would pass 0.05
    assert sum(v["alpha"] for v in row["reused_available"].values()) == pytest.approx(0.03)
    assert len(row["refused"]) == 3 and all("no alpha of its own" in why for why in row["refused"].values())


def test_an_entry_whose_bound_is_not_its_certificate_s_is_refused(stat, tmp_path):
    seq, out, record = stat
    lib_dir = tmp_path / "library"
    shutil.copytree(out / "library", lib_dir)
    index = json.loads((lib_dir / "library.json").read_text())
    index["entries"]["lava/w-s"]["bound"] += 0.001  # a raised bound the counts do not give
    (lib_dir / "library.json").write_text(json.dumps(index))
    with pytest.raises(LibraryError, match="not those of its certificate"):
        Library.open(lib_dir)


# ---------------------------------------------------------------- coverage


def coverage(tmp: Path, runs: int, weaken: bool) -> int:
    """Satisfied runs of labyrinth 1 -> labyrinth 1 again (all three reused) where 1 - delta exceeds the route's
    exact local success: each one a false certificate.  `weaken` is the negative control (see the benchmark)."""
    import sys

    sys.path.insert(0, str(REPO / "benchmarks"))
    import bench_transfer_coverage as b

    d, best = b.prepare(tmp)
    seq = b.write_sequence(d, "labyrinth-1b.yaml", 1.0 - (best["labyrinth-1b.yaml"] + 1e-9))
    return sum(b.one(seq, tmp / f"run{s}", s, weaken)["status"] == "satisfied" for s in range(runs))


def test_coverage_of_the_whole_transfer_procedure(tmp_path):
    """False certificates within alpha = 0.05 (binomial: at most 5 of 40 has probability 0.86 even at rate 0.05;
    the benchmark measures 0 of 200), and the negative control (library alpha not charged) above it."""
    runs = 40
    false = coverage(tmp_path / "tight", runs, weaken=False)
    assert false <= 5, f"{false} false certificates in {runs} runs"
    control = coverage(tmp_path / "control", 20, weaken=True)
    assert control >= 3, f"the negative control made only {control} false certificates in 20 runs"


def test_subsystem_truths_match_vcrl_verify():
    """The oracle behind the coverage's truth agrees with vcrl.verify on the local model."""
    from vcrl.verify import subsystem_success

    lab = EXAMPLE / "labyrinth-1.yaml"
    lay = load_layout(lab)
    for name in ("start.start-e", "hall.w-s", "goal.n-goal"):
        m = local_model(lay, name)
        table = greedy_optimal_table(m.mdp, m.exit, m.horizon)
        ours = subsystem_success(m.mdp, Subsystem(name, m.entry, m.exit, m.horizon), table).infimum
        assert greedy_truth(lab, name) == pytest.approx(ours, abs=1e-12)


def test_the_report_says_what_inherited_certificates_rest_on(stat):
    seq, out, record = stat
    first, four = (out / record["labyrinths"][k]["run"] for k in (0, 3))
    for run, expected in ((first, False), (four, True)):  # labyrinth 1 inherits nothing
        rc, _, err = main_inprocess("report", run)
        assert rc == 0, err
        html = (run / "report.html").read_text()
        assert ("marks inherited stand on their final certification in an earlier run" in html) is expected, run
