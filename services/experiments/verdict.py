"""The verdict rules of docs/results/paper-condition/PLAN.md, applied to one set of runs.

Input: for each head, one dict per training seed with that seed's figures (each the mean over its
150 test episodes): ``success σ0``, ``success σ50``, ``steps σ0``, ``steps σ50``, ``tics σ50``,
``score σ0``, ``score σ50``. Output: the tables and one verdict per claim, as markdown lines, and the
same as a JSON-ready dict. Where neither side's seeds spread at all, Welch's test is undefined and its
limit is used (p 1 for equal means, 0 otherwise). The families, their metrics and the rules are the
plan's; a change here is a change of the plan and goes under its "Changes".
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from services.experiments.stats import bootstrap_ci, fmt, format_p, holm, welch

Seeds = list[dict[str, float]]
PAPER_HEADS = ("gru", "lstm", "rnn")  # the paper's other heads: its claims are about these
EXPLORATORY = ("cfc", "rowwise")
ALPHA = 0.05
SUFFICIENT_SUCCESS = 0.90  # the paper's "an average of 90 % success rate"


@dataclass(frozen=True)
class Family:
    claim: str
    metric: str
    higher_is_better: bool
    digits: int


FAMILIES = (
    Family("C1, the most noise-resilient", "success σ50", True, 3),
    Family("C2, fewer steps", "steps σ50", False, 1),
    Family("C3, 20 control neurons are sufficient", "success σ0", True, 3),
)
COLUMNS = (  # the head table: metric, digits
    ("success σ0", 3),
    ("success σ50", 3),
    ("steps σ0", 1),
    ("steps σ50", 1),
    ("tics σ50", 0),
    ("score σ0", 1),
    ("score σ50", 1),
)


@dataclass(frozen=True)
class Comparison:
    other: str
    diff: float  # NCP minus the other head
    ci: tuple[float, float]
    p: float
    p_holm: float
    n: tuple[int, int]

    def better(self, higher_is_better: bool) -> bool:
        """The NCP significantly better, after Holm."""
        return self.p_holm < ALPHA and (self.diff > 0) == higher_is_better

    def worse(self, higher_is_better: bool) -> bool:
        return self.p_holm < ALPHA and (self.diff < 0) == higher_is_better


def values(runs: dict[str, Seeds], head: str, metric: str) -> list[float]:
    return [seed[metric] for seed in runs.get(head, [])]


def compare(runs: dict[str, Seeds], metric: str, others: tuple[str, ...]) -> list[Comparison]:
    """The NCP against each of ``others`` present: Welch, Holm over them, the bootstrap interval."""
    present = [o for o in others if o in runs]
    ncp = values(runs, "ncp", metric)
    tests = [welch(ncp, values(runs, o, metric)) for o in present]
    for i, t in enumerate(tests):
        if math.isnan(t.p) and min(t.n_a, t.n_b) >= 2:  # no spread on either side: the limit of the test
            tests[i] = replace(t, p=1.0 if t.diff == 0 else 0.0)
    adjusted = holm([t.p for t in tests])
    return [
        Comparison(o, t.diff, bootstrap_ci(ncp, values(runs, o, metric)), t.p, p_holm, (t.n_a, t.n_b))
        for o, t, p_holm in zip(present, tests, adjusted)
    ]


def interval(ci: tuple[float, float], digits: int) -> str:
    return "–" if math.isnan(ci[0]) else f"[{ci[0]:+.{digits}f}, {ci[1]:+.{digits}f}]"


def head_table(runs: dict[str, Seeds]) -> list[str]:
    lines = [
        "| head | seeds | " + " | ".join(m for m, _ in COLUMNS) + " |",
        "|---|---:|" + "---:|" * len(COLUMNS),
    ]
    for head, seeds in runs.items():
        cells = []
        for metric, digits in COLUMNS:
            vs = values(runs, head, metric)
            low, high = bootstrap_ci(vs)
            ci = "" if math.isnan(low) else f" [{low:.{digits}f}, {high:.{digits}f}]"
            cells.append(fmt(vs, digits) + ci)
        lines.append(f"| {head} | {len(seeds)} | " + " | ".join(cells) + " |")
    return lines


def family_table(family: Family, comparisons: list[Comparison], label: str) -> list[str]:
    d = family.digits
    lines = [
        f"| {label}: NCP minus | n | difference of means | 95 % bootstrap interval | Welch p | Holm p |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for c in comparisons:
        lines.append(
            f"| {c.other} | {c.n[0]} and {c.n[1]} | {c.diff:+.{d}f} | {interval(c.ci, d)} | "
            f"{format_p(c.p)} | {format_p(c.p_holm)} |"
        )
    return lines


def _names(cs: list[Comparison]) -> str:
    return ", ".join(f"{c.other} (Holm p {format_p(c.p_holm)})" for c in cs)


def rule(family: Family, comparisons: list[Comparison], runs: dict[str, Seeds]) -> tuple[str, str]:
    """(verdict, sentence) by the plan's rule for ``family``: supported, refuted or not shown."""
    up = family.higher_is_better
    better = [c for c in comparisons if c.better(up)]
    worse = [c for c in comparisons if c.worse(up)]
    missing = [h for h in PAPER_HEADS if h not in runs]
    if "ncp" not in runs or missing or any(math.isnan(c.p) for c in comparisons):
        if "ncp" not in runs or missing:
            return (
                "not tested",
                f"not tested: {'the NCP' if 'ncp' not in runs else ', '.join(missing)} missing.",
            )
        return "not tested", "not tested: too few seeds for Welch's test (2 a side at least)."
    ncp_mean = float(np.mean(values(runs, "ncp", family.metric)))
    if family.metric == "success σ0":
        if ncp_mean < SUFFICIENT_SUCCESS or worse:
            why = [f"the NCP's clean success {ncp_mean:.3f} is below {SUFFICIENT_SUCCESS}"] * (
                ncp_mean < SUFFICIENT_SUCCESS
            )
            why += [f"{_names(worse)} above it"] * bool(worse)
            return "refuted", "refuted: " + "; ".join(why) + "."
        if len(better) == len(comparisons):
            return "supported (outperforms)", (
                f"supported, and the NCP outperforms: clean success {ncp_mean:.3f}, above {_names(better)}."
            )
        return "supported (matches)", (
            f"supported (matches): clean success {ncp_mean:.3f} ≥ {SUFFICIENT_SUCCESS}, and no paper head is "
            "significantly above it after Holm."
        )
    word = "above" if up else "below"
    if worse:
        return "refuted", f"refuted: {_names(worse)} significantly better than the NCP on {family.metric}."
    if len(better) == len(comparisons):
        return "supported", f"supported: the NCP significantly {word} {_names(better)} on {family.metric}."
    rest = [c for c in comparisons if c not in better]
    return "not shown", (
        f"not shown at these seeds: the NCP is not significantly {word} "
        + ", ".join(
            f"{c.other} (difference {c.diff:+.{family.digits}f}, {interval(c.ci, family.digits)})"
            for c in rest
        )
        + (f"; it is {word} {_names(better)}" if better else "")
        + "."
    )


def analyse(runs: dict[str, Seeds]) -> tuple[list[str], dict[str, Any]]:
    """The head table, each family's table and verdict, and the exploratory comparisons."""
    lines = [*head_table(runs), ""]
    lines += [
        "Each cell: mean ± sample std (ddof 1) over the seeds, then the 95 % bootstrap interval of the mean "
        "(10,000 resamples of the seeds). Steps: agent steps per test episode, all episodes (a failed one "
        "counts its steps to the limit); tics: steps x frame skip.",
        "",
    ]
    out: dict[str, Any] = {"heads": runs, "claims": {}}
    for family in FAMILIES:
        comparisons = compare(runs, family.metric, PAPER_HEADS)
        verdict, sentence = rule(family, comparisons, runs)
        lines += [f"**{family.claim}** ({family.metric}): {sentence}", ""]
        lines += [*family_table(family, comparisons, family.metric), ""]
        exploratory = compare(runs, family.metric, EXPLORATORY)
        if exploratory and "ncp" in runs:
            lines += [*family_table(family, exploratory, f"exploratory, {family.metric}"), ""]
        out["claims"][family.claim] = {
            "metric": family.metric,
            "verdict": verdict,
            "sentence": sentence,
            "comparisons": [c.__dict__ for c in comparisons],
            "exploratory": [c.__dict__ for c in exploratory],
        }
    return lines, out
