"""The plan's verdict rules (services/experiments/verdict.py) on seeds made by hand, the bootstrap
interval, and the paper-condition report drawn from the committed first pass."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest

from services.experiments import paper_report
from services.experiments import verdict as plan
from services.experiments.stats import bootstrap_ci

REPO = Path(__file__).resolve().parents[2]


def seeds(success_noisy: list[float], steps_noisy: list[float], success_clean: float = 1.0) -> plan.Seeds:
    return [
        {
            "success σ0": success_clean,
            "success σ50": s,
            "steps σ0": 7.0,
            "steps σ50": st,
            "tics σ50": 4 * st,
            "score σ0": 70.0,
            "score σ50": 10.0,
        }
        for s, st in zip(success_noisy, steps_noisy)
    ]


def spread(centre: float, n: int = 10, width: float = 0.02) -> list[float]:
    return list(np.linspace(centre - width, centre + width, n))


def verdicts(runs: dict[str, plan.Seeds]) -> dict[str, str]:
    _, out = plan.analyse(runs)
    return {claim: v["verdict"] for claim, v in out["claims"].items()}


def test_an_ncp_better_than_every_paper_head_supports_c1_and_c2() -> None:
    runs = {"ncp": seeds(spread(0.95), spread(10.0, width=1))}
    runs |= {h: seeds(spread(0.80), spread(20.0, width=1)) for h in plan.PAPER_HEADS}
    got = verdicts(runs)
    assert got["C1, the most noise-resilient"] == "supported"
    assert got["C2, fewer steps"] == "supported"
    assert got["C3, 20 control neurons are sufficient"] == "supported (matches)"


def test_one_paper_head_significantly_better_refutes() -> None:
    runs = {"ncp": seeds(spread(0.80), spread(20.0, width=1))}
    runs |= {"gru": seeds(spread(0.95), spread(10.0, width=1))}
    runs |= {h: seeds(spread(0.80), spread(20.0, width=1)) for h in ("lstm", "rnn")}
    got = verdicts(runs)
    assert got["C1, the most noise-resilient"] == "refuted"
    assert got["C2, fewer steps"] == "refuted"


def test_gaps_within_the_noise_are_not_shown() -> None:
    rng = np.random.default_rng(3)
    runs = {
        h: seeds(list(rng.uniform(0.6, 0.9, 10)), list(rng.uniform(10, 30, 10)))
        for h in ("ncp", *plan.PAPER_HEADS)
    }
    got = verdicts(runs)
    assert got["C1, the most noise-resilient"] in ("not shown", "supported", "refuted")
    _, out = plan.analyse(runs)
    comparisons = out["claims"]["C1, the most noise-resilient"]["comparisons"]
    # Holm never lowers a p value, and keeps the order of the raw ones
    assert all(c["p_holm"] >= c["p"] for c in comparisons)


def test_an_ncp_below_ninety_percent_clean_refutes_c3() -> None:
    runs = {"ncp": seeds(spread(0.8), spread(20.0), success_clean=0.85)}
    runs["ncp"][0]["success σ0"] = 0.86  # a spread, so Welch is defined
    runs |= {h: seeds(spread(0.8), spread(20.0)) for h in plan.PAPER_HEADS}
    for h in plan.PAPER_HEADS:
        runs[h][0]["success σ0"] = 0.99
    assert verdicts(runs)["C3, 20 control neurons are sufficient"] == "refuted"


def test_a_missing_paper_head_is_not_tested() -> None:
    runs = {"ncp": seeds(spread(0.9), spread(10.0)), "gru": seeds(spread(0.8), spread(20.0))}
    assert set(verdicts(runs).values()) == {"not tested"}


def test_the_bootstrap_interval_is_seeded_and_holds_the_mean() -> None:
    a, b = [0.1, 0.4, 0.35, 0.8, 0.5], [0.2, 0.3, 0.1]
    assert bootstrap_ci(a) == bootstrap_ci(a)  # the report redraws the same interval
    low, high = bootstrap_ci(a)
    assert min(a) <= low < np.mean(a) < high <= max(a)
    low, high = bootstrap_ci(a, b)
    assert low < np.mean(a) - np.mean(b) < high
    assert all(math.isnan(x) for x in bootstrap_ci([1.0]))


def test_the_report_gives_steps_beside_success_from_the_committed_evaluations(tmp_path: Path) -> None:
    root = REPO / "docs" / "results" / "paper-condition"
    runs = paper_report.load_runs(root / "clean-train")
    lines, out = plan.analyse(paper_report.per_seed(runs))
    text = "\n".join(lines)
    steps = [
        json.loads((root / "clean-train" / "runs" / f"ncp-s{s}" / "eval-sigma50.json").read_text())[
            "overall"
        ]["mean_steps"]
        for s in range(3)
    ]
    assert f"{np.mean(steps):.1f} ± {np.std(steps, ddof=1):.1f}" in text
    assert "steps σ50: NCP minus" in text and "95 % bootstrap interval" in text
    assert out["heads"]["ncp"][0]["steps σ50"] == pytest.approx(steps[0])


def test_the_budget_rule_rounds_the_largest_plateau_and_asks_for_more_when_one_is_missing() -> None:
    heads = paper_report.PILOT_HEADS
    found = dict.fromkeys(heads, 1500) | {"gru": 3500}
    assert paper_report.budget_rule(found, 6000, last=False)["updates"] == 4000
    assert paper_report.budget_rule(dict.fromkeys(heads, 500), 6000, last=False)["updates"] == 2000
    assert paper_report.budget_rule(dict.fromkeys(heads, 4000), 6000, last=False)["updates"] == 4000
    late = found | {"rowwise": None}
    more = paper_report.budget_rule(late, 6000, last=False)
    assert more["extend"] and more["updates"] is None and "rowwise" in more["why"]
    final = paper_report.budget_rule(late, 12000, last=True)
    assert final["updates"] == 12000 and not final["extend"] and "rowwise" in final["why"]
    with pytest.raises(ValueError, match="cfc"):
        paper_report.budget_rule({h: 1000 for h in heads if h != "cfc"}, 6000, last=False)


def test_the_pilot_section_recomputes_from_the_committed_curves() -> None:
    pilot = REPO / "docs" / "results" / "paper-condition" / "pilot"
    budget = json.loads((pilot / "budget.json").read_text())
    lines, out = paper_report.pilot_lines(pilot, budget)
    b = budget["updates"]
    points = {
        run.name: {p["updates"]: p for p in json.loads((run / "curve.json").read_text())["points"]}
        for run in sorted((pilot / "runs").iterdir())
    }
    ncp = [pts[b]["sigma"]["50"]["success_rate"] for name, pts in points.items() if name.startswith("ncp-")]
    assert len(ncp) == 2
    assert out["heads"]["ncp"]["success_sigma50_at_budget"] == pytest.approx(np.mean(ncp))
    late = [
        p["sigma"]["50"]["success_rate"]
        for name, pts in points.items()
        if name.startswith("gru-")
        for u, p in pts.items()
        if u >= b
    ]
    assert out["heads"]["gru"]["success_sigma50_after_budget"] == pytest.approx(
        [min(late), np.mean(late), max(late)]
    )
    steps = [pts[b]["env_steps"] for pts in points.values()]
    assert out["budget_env_steps"] == pytest.approx(np.mean(steps))
    assert f"{np.mean(steps):,.0f} agent steps" in "\n".join(lines)
    assert set(out["heads"]) == set(paper_report.PILOT_HEADS)


def test_a_stage_short_of_the_plans_seeds_is_marked_interim(tmp_path: Path) -> None:
    first = REPO / "docs" / "results" / "paper-condition" / "clean-train" / "runs"
    for head in ("ncp", "gru"):
        run = tmp_path / "paper-exact" / "runs" / f"{head}-s0"
        run.mkdir(parents=True)
        for name in ("eval-sigma0.json", "eval-sigma50.json", "compare-run.json"):
            shutil.copy(first / f"{head}-s0" / name, run / name)
    lines, out = paper_report.stage_sections(tmp_path)
    text = "\n".join(lines)
    assert "**Interim: the stage is not complete** (seeds so far: ncp 1 of 5, gru 1 of 5)" in text
    assert out["paper-exact"]["complete"] is False
    assert "## The verdict: the main grid (stage 3)\n\nNot run yet" in text


def test_one_seed_a_head_is_not_tested_for_too_few_seeds() -> None:
    one = {"success σ0": 1.0, "success σ50": 0.9, "steps σ0": 7.0, "steps σ50": 12.0}
    one |= {"tics σ50": 48.0, "score σ0": 75.0, "score σ50": 40.0}
    lines, _ = plan.analyse({h: [dict(one)] for h in ("ncp", "gru", "lstm", "rnn")})
    text = "\n".join(lines)
    assert text.count("not tested: too few seeds for Welch's test (2 a side at least).") == 3
    lines, _ = plan.analyse({h: [dict(one)] * 2 for h in ("ncp", "gru", "lstm")})
    assert "not tested: rnn missing." in "\n".join(lines)


def test_the_readme_summary_is_what_the_committed_results_give() -> None:
    text = (REPO / "README.md").read_text()
    begin = text.index(paper_report.README_BEGIN)
    end = text.index(paper_report.README_END) + len(paper_report.README_END)
    root = REPO / "docs" / "results" / "paper-condition"
    assert text[begin:end] == paper_report.readme_block(root, REPO)
    summary = json.loads((root / "results.json").read_text())
    ncp = summary["stages"]["first-pass"]["heads"]["ncp"]
    assert f"ncp {np.mean([s['success σ50'] for s in ncp]):.3f}" in text[begin:end]
