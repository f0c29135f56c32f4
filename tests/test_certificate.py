"""The statistical certificate keeps its promise under adaptive stopping: coverage of the whole loop.

On a one-subsystem layout with a fixed policy (the `optimal` trainer returns
the same table at every training) the truth is known exactly: sigma, the
success of that table, computed on the tabular model.  With the requirement
set 1e-9 above sigma every `satisfied` is a false certificate, and at
confidence 0.95 the rate of false certificates must stay within 5% (with
the one-sided 99% binomial allowance 2.33 sqrt(0.05 * 0.95 / n) for n runs).
The same runs with the old rule -- stop the first time a re-estimated
Clopper-Pearson bound clears 1 - delta -- must fail that bound (a negative
control: the test can tell the difference); with the requirement well
below sigma, >= 90% of runs must end satisfied (a positive control).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.stats import beta, binom
from test_icrl_common import DATA

from vcrl.backends import LabyrinthBackend
from vcrl.icrl import ICRL, Capability, ICRLConfig, certificate_value
from vcrl.verify import subsystem_success
from vcrl.verify.certify import CERTIFY_POWER, attempt_alpha, rollouts_to_certify

ONE_ROOM = DATA / "one-room.yaml"
RUNS = 300
CONFIDENCE = 0.95


def allowed(n: int) -> float:
    """The false-certificate rate n runs may show at CONFIDENCE: 5% plus the one-sided 99% binomial allowance."""
    return (1 - CONFIDENCE) + 2.33 * math.sqrt(CONFIDENCE * (1 - CONFIDENCE) / n)


ALLOWED = allowed(RUNS)
# small budgets so that 300 whole runs take seconds; the margin only sizes the attempts (their power), the
# alpha accounting that makes `satisfied` sound does not depend on it
LOOP = {
    "n_train": 1000,
    "n_max": 10_000,
    "estimate_rollouts": 100,
    "rollouts": 10,
    "estimator": "rollouts",
    "capability_bounds": False,
    "certify_margin": 0.02,
    "confidence": CONFIDENCE,
}


@pytest.fixture(scope="module")
def one_room():
    """The backend, and sigma: the exact success of the oracle's (fixed) table on the tabular model."""
    be = LabyrinthBackend(ONE_ROOM, trainer="optimal")
    c = be.spec.subsystem("go")
    sigma = subsystem_success(be.mdp, c, be.train("go", None, 1, 0).table).infimum
    assert 0.5 < sigma < 0.95  # a coin the certificate can get wrong
    return be, sigma


def run(be, seed: int, threshold: float):
    return ICRL(be, ICRLConfig(**LOOP, seed=seed, delta=1 - threshold)).run()


@pytest.fixture(scope="module")
def tight_runs(one_room):
    be, sigma = one_room
    return [run(be, seed, sigma + 1e-9) for seed in range(RUNS)]


def test_false_certificates_stay_within_the_confidence(one_room, tight_runs):
    be, sigma = one_room
    satisfied = sum(s.status == "satisfied" for s in tight_runs)
    above_truth = sum(s.history[-1]["guaranteed_success"] > sigma for s in tight_runs)
    attempts = sum(s.attempts for s in tight_runs)
    assert attempts >= RUNS  # the loop did look, again and again: the test has power
    assert satisfied / RUNS <= ALLOWED, (satisfied, RUNS)
    assert above_truth / RUNS <= ALLOWED, (above_truth, RUNS)
    for s in tight_runs:
        assert s.alpha_spent <= 1 - CONFIDENCE + 1e-12  # the ledger never overspends


def test_every_recorded_attempt_recomputes_and_self_checks(one_room, tight_runs):
    """Each attempt's value follows from its own recorded counts; the self-check compares with the exact sigma."""
    be, sigma = one_room
    bounds = violations = 0
    for s in tight_runs[:60]:
        for r in s.history:
            for a in r["certifications"]:
                assert certificate_value(be.spec, a) == pytest.approx(a["value"], abs=1e-15)
                c = a["subsystems"]["go"]
                share = a["alpha"]  # one subsystem: the whole alpha_j
                k, n = c["successes"][0], c["trials"][0]
                assert c["bound"] == pytest.approx(beta.ppf(share, k, n - k + 1) if k else 0.0, abs=1e-12)
                assert c["exact"] == pytest.approx(sigma, abs=1e-12)
                bounds += 1
                violations += c["violated"]
        assert s.self_check["bounds"] == sum(len(r["certifications"]) for r in s.history)
    assert bounds > 0 and violations / bounds <= 1 - CONFIDENCE


def test_negative_control_the_old_rule_fails_coverage(one_room):
    """Re-estimate after every training and stop when the bound clears 1 - delta: most runs would lie."""
    be, sigma = one_room
    policy = be.train("go", None, 1, 0)
    lies = 0
    for seed in range(RUNS):
        for look in range(11):  # ceil(N_max / N_train) + 1 estimates, as the old loop could make
            est = be.estimate("go", policy, 300, CONFIDENCE, seed * 100 + look)
            if est.lower_bound >= sigma + 1e-9:
                lies += 1
                break
    assert lies / RUNS > ALLOWED, (lies, RUNS)


def test_positive_control_a_reachable_requirement_is_certified(one_room):
    be, sigma = one_room
    runs = [run(be, seed, sigma - 0.05) for seed in range(100)]
    assert sum(s.status == "satisfied" for s in runs) >= 90
    for s in runs:
        if s.status == "satisfied":
            assert sigma - 0.05 <= s.history[-1]["guaranteed_success"] <= 1.0


# ---------------------------------------------------------------- sampled entry sets: the end-to-end certificate


class SampledEntryBackend(LabyrinthBackend):
    """The same labyrinth, declaring its entry sets sampled (no FINITE_ENTRY): as a continuous region would."""

    capabilities = LabyrinthBackend.capabilities - {Capability.FINITE_ENTRY}


def test_sampled_entry_sets_rest_on_an_end_to_end_certificate(one_room):
    _, sigma = one_room
    be = SampledEntryBackend(ONE_ROOM, trainer="optimal")
    n = 150  # the HLM path's coverage runs 300; this variant costs twice as many rollouts per attempt
    tight = [ICRL(be, ICRLConfig(**LOOP, seed=s, delta=1 - (sigma + 1e-9))).run() for s in range(n)]
    assert sum(s.attempts for s in tight) >= n
    assert sum(s.status == "satisfied" for s in tight) / n <= allowed(n)
    for s in tight[:30]:
        for r in s.history:
            for a in r["certifications"]:
                e2e = a["end_to_end"]  # every attempt made one, on the composed system
                k, n = e2e["successes"], e2e["rollouts"]
                assert e2e["confidence"] == pytest.approx(1 - a["alpha"] / 2)
                expected = beta.ppf(a["alpha"] / 2, k, n - k + 1) if k else 0.0
                assert a["value"] == pytest.approx(expected, abs=1e-12) == certificate_value(be.spec, a)
                assert a["passed"] == (a["value"] >= sigma + 1e-9)
                assert a["subsystems"]["go"]["confidence"] == pytest.approx(1 - a["alpha"] / 2)  # the other half
    easy = [ICRL(be, ICRLConfig(**LOOP, seed=s, delta=1 - (sigma - 0.05))).run() for s in range(30)]
    assert sum(s.status == "satisfied" for s in easy) >= 27
    done = next(s for s in easy if s.status == "satisfied")
    from vcrl.icrl import summary

    text = summary(done, ICRLConfig(**LOOP), be.spec, 1 - (sigma - 0.05), True)["guarantee"]
    assert "end to end" in text and "holds only for the sampled entry distributions" in text


# ---------------------------------------------------------------- the rules themselves


def test_alpha_shares_sum_to_alpha():
    shares = [attempt_alpha(0.05, j) for j in range(1, 100_001)]
    assert sum(shares) < 0.05 and sum(shares) == pytest.approx(0.05, rel=1e-4)  # 6/pi^2 sum 1/j^2 -> 1
    assert shares[0] == pytest.approx(0.05 * 6 / math.pi**2)


@pytest.mark.parametrize(
    ("requirement", "margin", "alpha"), [(0.9, 0.02, 0.01), (0.5, 0.05, 0.001), (0.98, 0.01, 0.006)]
)
def test_rollout_rule_gives_the_stated_power(requirement, margin, alpha):
    """Independently: with n from the rule and true success requirement + margin, the bound at 1 - alpha
    reaches the requirement with probability >= 0.9 (exact binomial sum over successes, SciPy's beta), and
    with n // 2 rollouts it would not always."""
    n = rollouts_to_certify(requirement, margin, alpha, CERTIFY_POWER)
    q = requirement + margin

    def power(m: int) -> float:
        k = np.arange(m + 1)
        lower = np.where(k > 0, beta.ppf(alpha, np.maximum(k, 1), m - k + 1), 0.0)
        return float(binom.pmf(k[lower >= requirement], m, q).sum())

    assert power(n) >= CERTIFY_POWER
    assert power(n // 2) < CERTIFY_POWER


def test_a_requirement_of_one_cannot_be_certified_statistically():
    from vcrl.verify.certify import MAX_ROLLOUTS

    assert rollouts_to_certify(1.0, 0.01, 0.01, CERTIFY_POWER) == MAX_ROLLOUTS


# ---------------------------------------------------------------- the alpha ledger survives --resume


def test_alpha_ledger_survives_an_interrupted_run(one_room, tmp_path):
    """Interrupted after its second certification attempt was committed, the resumed run ends as the
    uninterrupted one: same attempts, same alpha spent, same certificate (so no attempt is forgotten
    or repeated with fresh luck)."""
    from test_icrl_common import assert_same_run

    from vcrl import experiment

    _, sigma = one_room
    loop = {**LOOP, "seed": 9, "delta": 1 - (sigma - 0.01)}  # seed 9: five attempts, the last one passes
    config = experiment.resolve(str(ONE_ROOM), {"trainer": "optimal", "loop": loop}, None, None)
    whole, _ = experiment.run(config, tmp_path / "whole")
    assert whole["status"] == "satisfied" and whole["certification"]["attempts"] >= 3

    seen = []

    def interrupt(ev: dict) -> None:
        seen.append(ev["event"])
        if ev["event"] == "train" and seen.count("certification") == 2:
            raise KeyboardInterrupt  # after the second attempt's checkpoint, before the next training

    with pytest.raises(KeyboardInterrupt):
        experiment.run(config, tmp_path / "cut", interrupt)
    state = experiment.RunDir.open(tmp_path / "cut").state()
    assert state is not None and state["attempts"] == 2
    assert state["alpha_spent"] == pytest.approx(attempt_alpha(0.05, 1) + attempt_alpha(0.05, 2))
    resumed, _ = experiment.resume(tmp_path / "cut")
    assert resumed["certification"] == whole["certification"]
    assert_same_run(tmp_path / "whole", tmp_path / "cut")


# ---------------------------------------------------------------- what the tools say


def test_verify_recomputes_the_certificate_and_the_report_states_the_confidence(tmp_path):
    import json

    from test_icrl_common import TWO_ROOMS, main_inprocess, write_yaml

    cfg = write_yaml(tmp_path / "c.yaml", {"loop": {"estimator": "rollouts", "n_train": 10_000}})
    out = tmp_path / "run"
    rc, stdout, err = main_inprocess("run", TWO_ROOMS, "--trainer", "optimal", "--out", out, "--config", cfg, "--json")
    assert rc == 0, err
    s = json.loads(stdout)
    assert s["status"] == "satisfied" and s["confidence"] == 0.95
    assert s["guarantee"].startswith(
        f"the composed system succeeds with probability at least {s['guaranteed_success']:.6g}"
    )
    assert "with confidence 0.95" in s["guarantee"]
    assert s["self_check"]["bounds"] > 0 and s["self_check"]["violations"] == 0
    assert s["exact_success"] >= s["guaranteed_success"]
    rc, stdout, err = main_inprocess("verify", out, "--json")
    assert rc == 0, err
    v = json.loads(stdout)
    assert v["recorded_certificate"]["matches"] and v["recorded_certificate"]["value"] == s["guaranteed_success"]
    assert (
        v["guaranteed_success"] == s["guaranteed_success"]
        and "fresh rollouts drawn by vcrl verify" in v["fresh_check"]["what"]
    )
    html = (out / "report.html").read_text()
    assert "with confidence 0.95" in html and "exact infimum" not in html
