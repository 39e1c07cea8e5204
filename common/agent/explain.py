"""The paper's Table 4: which NCP neurons are active when the monster is left of, in front of, or
right of the player.

Frames are labelled from the game's own object positions (``DoomEnv(track_objects=True)``: the
monster's bearing from the player's view axis, + = left), never picked by hand. The network plays
greedily, its recurrent state carried as in any evaluation; every frame's neuron potentials (the LTC
state after the frame, one value per neuron in ncps id order: motor, command, inter) are recorded
with the frame's bearing. A case's potential of a neuron is its mean over all frames of that case.
If the agent's own play leaves a case unseen (an agent that never lets the monster drift to one side),
further episodes are driven by a scripted sweep (left, then right) while the model still reads every
frame; the JSON says how many frames of each case came from which behaviour.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from common.agent.evaluation import ModelPolicy, play_episodes
from common.agent.models import ACTION_NAMES, RecurrentQNet, make_wiring
from common.config import Config

CASES = ("left", "front", "right")
LAYERS = ("inter", "command", "motor")


def classify(bearing: float | None, front_deg: float = 2.5, side_deg: float = 8.0) -> str | None:
    """``left`` (bearing >= side_deg), ``front`` (|bearing| <= front_deg), ``right``, or None between."""
    if bearing is None:
        return None
    if abs(bearing) <= front_deg:
        return "front"
    if bearing >= side_deg:
        return "left"
    if bearing <= -side_deg:
        return "right"
    return None


def neuron_types(cfg: Config) -> list[str]:
    """``inter``/``command``/``motor`` per neuron id, from ncps's ``get_type_of_neuron``."""
    wiring = make_wiring(cfg.model)
    return [wiring.get_type_of_neuron(i) for i in range(wiring.units)]


def wired_state_check(cfg: Config, model: RecurrentQNet) -> None:
    if cfg.model.name not in ("ncp", "cfc"):
        raise ValueError(
            f"explain needs a wired recurrent head (ncp or cfc) whose state is the neurons' potentials; "
            f"this checkpoint is {cfg.model.name!r}"
        )
    units = make_wiring(cfg.model).units
    if model.state_size != units:
        raise ValueError(f"model state has {model.state_size} values, the wiring has {units} neurons")


@dataclass
class Frame:
    episode: int
    step: int
    bearing: float | None
    offset: float | None
    potentials: np.ndarray  # [units], after the model read this frame
    q: np.ndarray  # [actions]
    action: int  # the model's greedy choice
    behaviour: str  # "model" (it acted) or "sweep" (a script acted, the model only read)
    obs: np.ndarray | None = None  # kept only for the representative frames


def _bearing(frame: Frame) -> float:
    """The bearing of a frame that has a case (:func:`classify` gives none to a frame without one)."""
    assert frame.bearing is not None
    return frame.bearing


class RecordingPolicy:
    """Runs the model on every frame and records its neuron potentials; acts greedily, or ``sweep``."""

    needs_objects = True

    def __init__(self, model: RecurrentQNet, name: str, front_deg: float, side_deg: float) -> None:
        self.inner = ModelPolicy(model, name)
        self.name = name
        self.front_deg, self.side_deg = front_deg, side_deg
        self.frames: list[list[Frame]] = []
        self.sweep = False

    def reset(self) -> None:
        self.inner.reset()
        self.frames.append([])

    def act(self, obs: np.ndarray, info: dict[str, Any]) -> int:
        action = self.inner.act(obs, info)
        episode = self.frames[-1]
        step = len(episode)
        bearing = info.get("monster_bearing")
        frame = Frame(
            episode=len(self.frames) - 1,
            step=step,
            bearing=bearing,
            offset=info.get("monster_offset"),
            potentials=self.inner.state[0].numpy().copy(),
            q=self.inner.last_q.copy(),
            action=action,
            behaviour="sweep" if self.sweep else "model",
        )
        if classify(bearing, self.front_deg, self.side_deg) is not None:
            frame.obs = obs.copy()
        episode.append(frame)
        if self.sweep:  # strafe left for 6 steps, then right: the monster crosses the view
            return 0 if step % 18 < 6 else 1
        return action


@dataclass
class CaseStats:
    frames: int
    by_behaviour: dict[str, int]
    mean: list[float]
    std: list[float]
    mean_q: list[float]
    actions: dict[str, float]  # share of the model's greedy choices
    mean_bearing: float
    most_active: list[int]  # the k highest mean potentials per layer (raw level)
    representative: dict[str, Any] = field(default_factory=dict)
    deviation: list[float] = field(default_factory=list)  # mean here minus the mean over the cases
    most_selective: list[int] = field(default_factory=list)  # the k largest |deviation| per layer: marked


@dataclass
class Explanation:
    model: str
    source: str
    types: list[str]
    cases: dict[str, CaseStats]
    trace: list[Frame]  # one episode played by the model, for the trace plot
    representatives: dict[str, Frame]
    thresholds: dict[str, float]
    episodes: dict[str, int]

    def neurons_of(self, layer: str) -> list[int]:
        return [i for i, t in enumerate(self.types) if t == layer]

    def to_json(self) -> dict[str, Any]:
        return {
            "model": self.model,
            "checkpoint": self.source,
            "neurons": [{"id": i, "type": t} for i, t in enumerate(self.types)],
            "thresholds_deg": self.thresholds,
            "episodes": self.episodes,
            "marking": "per case and layer, the k most selective neurons (largest |mean potential in the "
            "case - mean of the three case means|); most_active keeps the k highest raw means: "
            + ", ".join(f"{layer} {marked_count(self.types, layer)}" for layer in LAYERS),
            "cases": {
                name: {
                    "frames": c.frames,
                    "frames_by_behaviour": c.by_behaviour,
                    "mean_bearing_deg": c.mean_bearing,
                    "potential": {str(i): v for i, v in enumerate(c.mean)},
                    "potential_std": {str(i): v for i, v in enumerate(c.std)},
                    "most_active": c.most_active,
                    "deviation": {str(i): v for i, v in enumerate(c.deviation)},
                    "most_selective": c.most_selective,
                    "mean_q": dict(zip(ACTION_NAMES, c.mean_q)),
                    "greedy_actions": c.actions,
                    "representative": c.representative,
                }
                for name, c in self.cases.items()
            },
        }

    def to_markdown(self) -> str:
        k = ", ".join(f"{marked_count(self.types, la)} {la}" for la in LAYERS)
        lines = [
            f"# Neuron potentials by monster position ({self.model}, the paper's Table 4)",
            "",
            f"Checkpoint: `{self.source}`. Cases from the game's object positions: left = bearing >= "
            f"{self.thresholds['side']:g}°, front = |bearing| <= {self.thresholds['front']:g}°, right = "
            f"bearing <= -{self.thresholds['side']:g}°.",
            "",
            "## The decision per case",
            "",
            "| | " + " | ".join(CASES) + " |",
            "|---|" + "---:|" * len(CASES),
        ]
        for a, name in enumerate(ACTION_NAMES):
            lines.append(
                f"| mean Q {name} | " + " | ".join(f"{self.cases[c].mean_q[a]:+.3f}" for c in CASES) + " |"
            )
        for name in ACTION_NAMES:
            lines.append(
                f"| greedy {name} | " + " | ".join(f"{self.cases[c].actions[name]:.2f}" for c in CASES) + " |"
            )
        lines += [
            "| frames | " + " | ".join(str(self.cases[c].frames) for c in CASES) + " |",
            "| of which the script drove | "
            + " | ".join(str(self.cases[c].by_behaviour.get("sweep", 0)) for c in CASES)
            + " |",
            "| mean bearing (°) | " + " | ".join(f"{self.cases[c].mean_bearing:+.1f}" for c in CASES) + " |",
            "",
            "## Neurons",
            "",
            "Each cell: the neuron's mean potential (LTC state after reading the frame) over the frames of "
            "the case, then in brackets how far it lies from the neuron's mean over the three cases. "
            f"**Bold**: per case and layer the most selective neurons, those with the largest distance "
            f"({k}); a neuron high in every case is not marked. The raw level alone is in `table4.json` "
            "(`most_active`).",
            "",
            "| neuron | type | " + " | ".join(CASES) + " |",
            "|---|---|" + "---:|" * len(CASES),
        ]
        for layer in LAYERS:
            for i in self.neurons_of(layer):
                cells = []
                for case in CASES:
                    c = self.cases[case]
                    text = f"{c.mean[i]:+.3f} ({c.deviation[i]:+.3f})"
                    cells.append(f"**{text}**" if i in c.most_selective else text)
                label = f"{layer} ({ACTION_NAMES[i]})" if layer == "motor" else layer
                lines.append(f"| {i} | {label} | " + " | ".join(cells) + " |")
        return "\n".join(lines) + "\n"


def mark_selective(stats: dict[str, CaseStats], types: list[str]) -> None:
    """Fill each case's ``deviation`` (mean there minus the mean of the case means, so that a case with
    more frames weighs no more) and ``most_selective`` (the largest |deviation| per layer)."""
    overall = np.mean([c.mean for c in stats.values()], axis=0)
    for c in stats.values():
        c.deviation = [float(v) for v in np.asarray(c.mean) - overall]
        c.most_selective = []
        for layer in LAYERS:
            ids = [i for i, t in enumerate(types) if t == layer]
            top = sorted(ids, key=lambda i: -abs(c.deviation[i]))[: marked_count(types, layer)]
            c.most_selective += sorted(top)


def marked_count(types: list[str], layer: str) -> int:
    """How many neurons of a layer are marked per case: a quarter of it, at least one."""
    return max(1, math.ceil(sum(t == layer for t in types) / 4))


def summarise(frames: list[Frame], types: list[str]) -> CaseStats:
    pots = np.stack([f.potentials for f in frames])
    mean = pots.mean(axis=0)
    marked: list[int] = []
    for layer in LAYERS:
        ids = [i for i, t in enumerate(types) if t == layer]
        top = sorted(ids, key=lambda i: -mean[i])[: marked_count(types, layer)]
        marked += sorted(top)
    actions = np.bincount([f.action for f in frames], minlength=len(ACTION_NAMES)) / len(frames)
    behaviours: dict[str, int] = {}
    for f in frames:
        behaviours[f.behaviour] = behaviours.get(f.behaviour, 0) + 1
    return CaseStats(
        frames=len(frames),
        by_behaviour=behaviours,
        mean=[float(v) for v in mean],
        std=[float(v) for v in pots.std(axis=0)],
        mean_q=[float(v) for v in np.stack([f.q for f in frames]).mean(axis=0)],
        actions={name: float(actions[a]) for a, name in enumerate(ACTION_NAMES)},
        mean_bearing=float(np.mean([f.bearing for f in frames])),
        most_active=marked,
    )


def explain(
    cfg: Config,
    model: RecurrentQNet,
    *,
    source: str = "",
    seed: int = 2024,
    episodes: int = 20,
    max_sweep_episodes: int = 10,
    min_frames: int = 3,
    front_deg: float = 2.5,
    side_deg: float = 8.0,
) -> Explanation:
    """Play ``episodes`` greedy episodes (then scripted sweeps while a case has < ``min_frames``
    frames) and summarise the neuron potentials per case."""
    wired_state_check(cfg, model)
    types = neuron_types(cfg)
    env_cfg = cfg.env
    recorder = RecordingPolicy(model, cfg.model.name, front_deg, side_deg)

    def by_case() -> dict[str, list[Frame]]:
        out: dict[str, list[Frame]] = {c: [] for c in CASES}
        for ep in recorder.frames:
            for f in ep:
                case = classify(f.bearing, front_deg, side_deg)
                if case is not None:
                    out[case].append(f)
        return out

    play_episodes(env_cfg, recorder, episodes, seed)
    model_episodes = len(recorder.frames)
    trace = max(recorder.frames[:model_episodes], key=len)  # the longest: the most to look at
    recorder.sweep = True
    sweeps = 0
    while sweeps < max_sweep_episodes and min(len(v) for v in by_case().values()) < min_frames:
        batch = min(3, max_sweep_episodes - sweeps)
        play_episodes(env_cfg, recorder, batch, seed + 1 + sweeps)
        sweeps += batch
    cases = by_case()
    missing = [c for c, v in cases.items() if not v]
    if missing:
        raise RuntimeError(f"explain: no frame with the monster {', '.join(missing)} after {sweeps} sweeps")
    stats, reps = {}, {}
    for case, frames in cases.items():
        stats[case] = summarise(frames, types)
        # the representative frame: the model's own play if possible, the bearing most typical of the case
        pool = [f for f in frames if f.behaviour == "model"] or frames
        target = 0.0 if case == "front" else stats[case].mean_bearing
        rep = min(pool, key=lambda f: abs(_bearing(f) - target))
        reps[case] = rep
        stats[case].representative = {
            "episode": rep.episode,
            "step": rep.step,
            "bearing_deg": rep.bearing,
            "behaviour": rep.behaviour,
            "potential": {str(i): float(v) for i, v in enumerate(rep.potentials)},
            "greedy_action": ACTION_NAMES[rep.action],
        }
    mark_selective(stats, types)
    for ep in recorder.frames:  # drop the frames we do not need to keep
        for f in ep:
            if all(f is not r for r in reps.values()):
                f.obs = None
    return Explanation(
        model=cfg.model.name,
        source=source,
        types=types,
        cases=stats,
        trace=trace,
        representatives=reps,
        thresholds={"front": front_deg, "side": side_deg},
        episodes={"model": model_episodes, "sweep": sweeps},
    )
