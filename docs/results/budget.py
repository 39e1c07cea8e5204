"""Draw the NCP's evaluation scores against its training budget, from the committed compare reports.

Run from the repository root: ``python docs/results/budget.py`` writes ``docs/results/ncp-budget.png``.
Each folder's ``results.json`` is what ``ncpdoom compare`` wrote there; a folder not yet made is skipped.
"""

from __future__ import annotations

import json
from pathlib import Path
from statistics import fmean

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

HERE = Path(__file__).resolve().parent
NCP_FOLDERS = {3: "compare-3min", 6: "compare", 12: "ncp-12min", 18: "ncp-18min", 24: "ncp-24min"}
FINETUNED = (24, "ncp-finetune")  # 18 minutes as above, then 6 at learn.lr 3e-4, temperature from 0.3
OTHER_FOLDERS = {3: "compare-3min", 6: "compare"}  # where the other heads were measured
OTHER_COLOURS = {"cfc": "tab:red", "lstm": "tab:purple", "gru": "tab:brown", "rnn": "tab:pink"}
GOAL = {"clean": 70.0, "noisy": 60.0}


def scores(folder: str, model: str, condition: str) -> list[float]:
    path = HERE / folder / "results.json"
    if not path.is_file():
        return []
    runs = json.loads(path.read_text()).get(model, {}).get(condition, [])
    return [r["mean_score"] for r in runs]


def main() -> None:
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.4))
    for ax, (condition, title) in zip(
        axes, (("clean", "clean"), ("noisy", "Gaussian noise, sigma 50")), strict=True
    ):
        points = {m: scores(f, "ncp", condition) for m, f in NCP_FOLDERS.items()}
        points = {m: s for m, s in points.items() if s}
        for seed in range(3):
            xs = [m for m, s in points.items() if len(s) > seed]
            ax.plot(xs, [points[m][seed] for m in xs], "o-", alpha=0.5, label=f"ncp seed {seed}")
        means = {m: fmean(s) for m, s in points.items()}
        ax.plot(list(means), list(means.values()), "k-", lw=2.5, label="ncp mean of seeds")
        tuned = scores(FINETUNED[1], "ncp", condition)
        if tuned:
            ax.plot(
                [FINETUNED[0] + 0.6] * len(tuned),
                tuned,
                "*",
                color="k",
                ms=11,
                alpha=0.6,
                label="ncp 18 min + 6 fine-tuned (seeds)",
            )
            ax.plot([18, FINETUNED[0] + 0.6], [means[18], fmean(tuned)], "k:", lw=2)
        for i, (model, colour) in enumerate(OTHER_COLOURS.items()):
            for minutes, folder in OTHER_FOLDERS.items():
                runs = scores(folder, model, condition)
                label = f"{model} (mean of seeds)" if minutes == 6 else None
                x = minutes + 0.35 * (i - 1.5)
                ax.plot(x, fmean(runs), "s", color=colour, ms=6, label=label)
        ax.axhline(GOAL[condition], color="grey", ls="--", lw=1, label="issue 4's goal")
        ax.set_title(title)
        ax.set_xlabel("wall minutes of `ncpdoom up` per run")
        ax.set_xticks(list(NCP_FOLDERS))
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("mean game score (5 x 30 greedy episodes)")
    axes[0].set_ylim(25, 85)
    axes[1].set_ylim(-100, 85)
    axes[1].legend(fontsize=8, loc="lower right")
    fig.suptitle("The NCP trained longer (noisy training, 3 seeds); the other heads at 3 and 6 minutes")
    fig.tight_layout()
    out = HERE / "ncp-budget.png"
    fig.savefig(out, dpi=110)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
