"""Figures for the experiments (matplotlib, Agg backend: no display needed)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np


def save(fig: Any, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path


def eval_figure(report: dict[str, Any], path: str | Path) -> Path:
    """One eval JSON: success rate per test (bars), steps and score per episode (boxes) per test."""
    tests = report["tests"]
    n = len(tests)
    per_test: list[list[dict[str, Any]]] = [[] for _ in range(n)]
    for ep in report.get("episodes", []):
        per_test[ep["test"]].append(ep)
    labels = [str(i + 1) for i in range(n)]
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    axes[0].bar(np.arange(1, n + 1), [t["success_rate"] for t in tests], color="tab:green")
    axes[0].set_xticks(np.arange(1, n + 1), labels)
    axes[0].axhline(report["overall"]["success_rate"], color="k", ls="--", lw=1, label="overall")
    axes[0].set(ylim=(0, 1.05), title="success rate", xlabel="test")
    axes[0].legend(loc="lower right")
    for ax, key, title in ((axes[1], "steps", "steps per episode"), (axes[2], "score", "game score")):
        data = [[e[key] for e in eps] or [np.nan] for eps in per_test]
        ax.boxplot(data, tick_labels=labels)
        ax.axhline(report["overall"][f"mean_{key}"], color="k", ls="--", lw=1)
        ax.set(title=title, xlabel="test")
    o = report["overall"]
    fig.suptitle(
        f"{report['model']} · noise sigma {report['noise_sigma']:g} · {n} tests x "
        f"{tests[0]['episodes']} episodes: success {o['success_rate']:.3f}, steps {o['mean_steps']:.1f}, "
        f"score {o['mean_score']:.1f}",
        fontsize=10,
    )
    fig.tight_layout()
    return save(fig, path)


def band(ax: Any, x: np.ndarray, ys: Sequence[np.ndarray], label: str, color: Any) -> None:
    """The mean of several curves on a common x, with their min-max range shaded."""
    stack = np.vstack(ys)
    mean = np.nanmean(stack, axis=0)
    ax.plot(x, mean, label=label, color=color, lw=1.6)
    if len(ys) > 1:
        ax.fill_between(x, np.nanmin(stack, axis=0), np.nanmax(stack, axis=0), color=color, alpha=0.15)


def main(argv: list[str] | None = None) -> int:
    """``python -m services.experiments.plots EVAL.json OUT.png``: an eval JSON's figure, redrawn."""
    import argparse
    import json

    parser = argparse.ArgumentParser(description=main.__doc__)
    parser.add_argument("eval_json")
    parser.add_argument("out_png")
    args = parser.parse_args(argv)
    print(eval_figure(json.loads(Path(args.eval_json).read_text()), args.out_png))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
