"""``ncpdoom explain``: the NCP's neuron potentials when the monster is left, in front, right (Table 4).

Writes into ``--out``: ``table4.md`` and ``table4.json`` (the potential of every inter, command and
motor neuron per case, the most active marked), ``wiring.png`` (the NCP wiring, neurons coloured by
their potential in each case), ``traces.png`` (the 23 neurons over one played episode, with the
monster's bearing and the actions) and ``frames.png`` (the representative frame of each case).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from common.agent.explain import CASES, LAYERS, Explanation, explain
from common.agent.models import ACTION_NAMES, CNN_FEATURES, make_wiring
from common.config import Config, ConfigError
from common.learning.checkpoint import CheckpointError
from services.experiments import sources
from services.experiments.plots import plt, save
from services.flags import scenario_overrides

ACTION_COLORS = ("tab:blue", "tab:orange", "tab:red")
EDGE_STYLE = {"alpha": 0.5, "arrows": True, "arrowsize": 7, "connectionstyle": "arc3,rad=0.08"}  # every edge


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoint", metavar="PATH", required=True, help="an ncp (or cfc) checkpoint")
    parser.add_argument("--out", metavar="DIR", required=True, help="where the table and figures go")
    parser.add_argument("--episodes", type=int, default=20, help="greedy episodes played")
    parser.add_argument("--seed", type=int, default=2024, help="environment seed")
    parser.add_argument("--front-deg", type=float, default=2.5, help="|bearing| <= this: in front")
    parser.add_argument("--side-deg", type=float, default=8.0, help="|bearing| >= this: left or right")
    parser.add_argument("--min-frames", type=int, default=3, help="frames wanted per case")


def layered_positions(types: list[str]) -> dict[Any, tuple[float, float]]:
    """Columns: sensory inputs, inter, command, motor; each column centred vertically."""
    pos: dict[Any, tuple[float, float]] = {"sensory": (0.0, 0.0)}
    for col, layer in enumerate(LAYERS, start=1):
        ids = [i for i, t in enumerate(types) if t == layer]
        for k, i in enumerate(ids):
            pos[i] = (float(col), (len(ids) - 1) / 2 - k)
    return pos


def wiring_figure(ex: Explanation, cfg: Config, path: Path) -> Path:
    import networkx as nx

    wiring = make_wiring(cfg.model)
    wiring.build(CNN_FEATURES)
    graph = nx.DiGraph()
    graph.add_nodes_from(range(wiring.units))
    graph.add_node("sensory")
    for src, dst in zip(*np.nonzero(wiring.adjacency_matrix)):
        graph.add_edge(int(src), int(dst), polarity=int(wiring.adjacency_matrix[src, dst]))
    fanin = np.abs(wiring.sensory_adjacency_matrix).sum(axis=0)
    for dst in np.nonzero(fanin)[0]:
        graph.add_edge("sensory", int(dst), polarity=0, weight=int(fanin[dst]))
    pos = layered_positions(ex.types)
    values = np.array([ex.cases[c].mean for c in CASES])
    lim = float(np.abs(values).max()) or 1.0
    cmap = plt.get_cmap("coolwarm")
    fig, axes = plt.subplots(1, len(CASES), figsize=(6 * len(CASES), 6.5))
    for ax, case in zip(axes, CASES):
        stats = ex.cases[case]
        for polarity, color in ((1, "tab:green"), (-1, "tab:red"), (0, "0.6")):
            edges = [(u, v) for u, v, d in graph.edges(data=True) if d["polarity"] == polarity]
            widths = [0.25 * graph.edges[e].get("weight", 1) if polarity == 0 else 0.8 for e in edges]
            arrow = "-|>" if polarity else "-"  # a synapse has a direction; the sensory fan-in is a bundle
            nx.draw_networkx_edges(
                graph,
                pos,
                edgelist=edges,
                ax=ax,
                edge_color=color,
                width=widths,
                arrowstyle=arrow,
                **EDGE_STYLE,
            )
        neurons = list(range(wiring.units))
        nx.draw_networkx_nodes(
            graph,
            pos,
            nodelist=neurons,
            ax=ax,
            node_size=420,
            cmap=cmap,
            vmin=-lim,
            vmax=lim,
            node_color=[stats.mean[i] for i in neurons],
            edgecolors=["black" if i in stats.most_selective else "0.5" for i in neurons],
            linewidths=[2.8 if i in stats.most_selective else 0.6 for i in neurons],
        )
        nx.draw_networkx_nodes(
            graph,
            pos,
            nodelist=["sensory"],
            ax=ax,
            node_shape="s",
            node_size=900,
            node_color="0.85",
            edgecolors="0.4",
        )
        labels: dict[Any, str] = {i: str(i) for i in neurons}
        labels["sensory"] = f"CNN\n{CNN_FEATURES}"
        nx.draw_networkx_labels(graph, pos, labels=labels, ax=ax, font_size=7)
        for i in [i for i, t in enumerate(ex.types) if t == "motor"]:
            x, y = pos[i]
            ax.text(x + 0.12, y, ACTION_NAMES[i], fontsize=8, va="center")
        ax.set_title(
            f"monster {case}: mean bearing {stats.mean_bearing:+.1f}°, {stats.frames} frames", fontsize=10
        )
        ax.axis("off")
    sm = plt.cm.ScalarMappable(cmap=cmap, norm=plt.Normalize(-lim, lim))
    fig.colorbar(sm, ax=axes, shrink=0.6, label="mean potential")
    fig.suptitle(
        f"{ex.model}: NCP wiring coloured by neuron potential (green: excitatory, red: inhibitory synapse, "
        "black ring: most active)",
        fontsize=11,
    )
    return save(fig, path)


def trace_figure(ex: Explanation, path: Path) -> Path:
    frames = ex.trace
    steps = np.arange(len(frames))
    pots = np.stack([f.potentials for f in frames])
    fig, axes = plt.subplots(len(LAYERS) + 1, 1, figsize=(11, 10), sharex=True)
    for ax, layer in zip(axes, LAYERS):
        ids = ex.neurons_of(layer)
        colors = ACTION_COLORS if layer == "motor" else plt.get_cmap("tab20")(np.linspace(0, 1, len(ids)))
        for c, i in zip(colors, ids):
            name = f"{i} {ACTION_NAMES[i]}" if layer == "motor" else str(i)
            ax.plot(steps, pots[:, i], color=c, lw=1.2, label=name)
        ax.set_ylabel(f"{layer}\npotential")
        ax.legend(fontsize=6, ncol=min(len(ids), 6), loc="upper right")
    bearing = [np.nan if f.bearing is None else f.bearing for f in frames]
    ax = axes[-1]
    ax.plot(steps, bearing, color="k", lw=1.2, label="monster bearing (°, + left)")
    ax.axhline(0, color="0.6", lw=0.8)
    for a, (name, color) in enumerate(zip(ACTION_NAMES, ACTION_COLORS)):
        at = [s for s, f in zip(steps, frames) if f.action == a]
        ax.scatter(at, [0.0] * len(at), marker="|", s=120, color=color, label=name)
    ax.set(xlabel="step of the episode", ylabel="bearing (°)")
    ax.legend(fontsize=7, loc="upper right")
    fig.suptitle(f"{ex.model}: the {len(frames)} steps of one greedy episode, every neuron", fontsize=11)
    fig.tight_layout()
    return save(fig, path)


def frames_figure(ex: Explanation, path: Path) -> Path:
    fig, axes = plt.subplots(1, len(CASES), figsize=(10, 3.6))
    for ax, case in zip(axes, CASES):
        f = ex.representatives[case]
        if f.obs is not None:
            ax.imshow(f.obs, cmap="gray", vmin=0, vmax=255)
        ax.set_title(f"{case}: bearing {f.bearing:+.1f}°, greedy {ACTION_NAMES[f.action]}", fontsize=9)
        ax.axis("off")
    fig.tight_layout()
    return save(fig, path)


def write_outputs(ex: Explanation, cfg: Config, out: Path) -> list[Path]:
    out.mkdir(parents=True, exist_ok=True)
    (out / "table4.json").write_text(json.dumps(ex.to_json(), indent=2) + "\n")
    (out / "table4.md").write_text(ex.to_markdown())
    return [
        out / "table4.md",
        out / "table4.json",
        wiring_figure(ex, cfg, out / "wiring.png"),
        trace_figure(ex, out / "traces.png"),
        frames_figure(ex, out / "frames.png"),
    ]


def run(args: argparse.Namespace, cfg: Config) -> int:
    try:
        overrides = ["env.noise_sigma_max=0", *args.overrides, *scenario_overrides(args)]
        loaded = sources.from_checkpoint(args.checkpoint, overrides)
        if loaded.cfg.env.scenario != "basic":
            raise ValueError(
                f"{args.checkpoint} plays {loaded.cfg.env.scenario}: the paper's Table 4 needs basic's one "
                "monster (left, in front or right of the player); explain runs on basic only"
            )
        ex = explain(
            loaded.cfg,
            loaded.model,
            source=loaded.source,
            seed=args.seed,
            episodes=args.episodes,
            min_frames=args.min_frames,
            front_deg=args.front_deg,
            side_deg=args.side_deg,
        )
    except (CheckpointError, ConfigError, ValueError, RuntimeError) as exc:
        print(f"explain: {exc}", file=sys.stderr)
        return 2
    paths = write_outputs(ex, loaded.cfg, Path(args.out))
    print(ex.to_markdown())
    print("explain: wrote " + ", ".join(str(p) for p in paths))
    return 0
