"""Measuring code of ``ncpdoom bench`` that needs no Zenoh: timing, the LTC benchmark, raw ViZDoom.

Shared machines are noisy, so every benchmark measures its two sides *side by side in one run*: the
sides take turns in short rounds (A B B A A B ...) and each side's figure is the median over its
rounds; the ratio of the medians is what a benchmark reports. Absolute times are given too, but only
the ratios are comparable from run to run. Wall time is the measure; the CPU time of this process is
recorded beside it (on a loaded machine a single-threaded side's CPU time is the steadier figure).
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from common.config import Config, EnvConfig, ModelConfig

if TYPE_CHECKING:
    from common.env.doom import DoomEnv


@dataclass(frozen=True)
class Timing:
    """Per-call medians over the rounds of one side."""

    wall_s: float  # median wall seconds per call
    cpu_s: float  # median CPU seconds (this process) per call
    calls: int  # calls measured in all
    rounds: int

    def to_dict(self) -> dict[str, float | int]:
        return {"wall_s": self.wall_s, "cpu_s": self.cpu_s, "calls": self.calls, "rounds": self.rounds}


def interleave(
    sides: dict[str, Callable[[], Any]], rounds: int = 5, round_s: float = 0.3, warmup: int = 2
) -> dict[str, Timing]:
    """Time each side's zero-argument call in alternating rounds of about ``round_s`` seconds.

    Each side is warmed up, calibrated to a call count that fills a round, then run for ``rounds``
    rounds, the order of the sides flipping every round so neither always runs first.
    """
    names = list(sides)
    counts: dict[str, int] = {}
    for name in names:
        fn = sides[name]
        for _ in range(warmup):
            fn()
        t0, n = time.perf_counter(), 0
        while True:
            fn()
            n += 1
            if time.perf_counter() - t0 >= round_s / 4 or n >= 10_000:
                break
        per_call = (time.perf_counter() - t0) / n
        counts[name] = max(1, int(round_s / max(per_call, 1e-9)))
    walls: dict[str, list[float]] = {n: [] for n in names}
    cpus: dict[str, list[float]] = {n: [] for n in names}
    for r in range(rounds):
        for name in names if r % 2 == 0 else reversed(names):
            fn, k = sides[name], counts[name]
            w0, c0 = time.perf_counter(), time.process_time()
            for _ in range(k):
                fn()
            walls[name].append((time.perf_counter() - w0) / k)
            cpus[name].append((time.process_time() - c0) / k)
    return {
        n: Timing(statistics.median(walls[n]), statistics.median(cpus[n]), counts[n] * rounds, rounds)
        for n in names
    }


def format_table(header: Sequence[str], rows: Iterable[Sequence[Any]]) -> str:
    """A plain aligned text table (numbers right-aligned)."""
    cells = [[_cell(v) for v in row] for row in [header, *rows]]
    widths = [max(len(r[i]) for r in cells) for i in range(len(header))]
    lines = []
    for j, row in enumerate(cells):
        parts = [
            c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(row, widths, strict=True))
        ]
        lines.append("  ".join(parts))
        if j == 0:
            lines.append("  ".join("-" * w for w in widths))
    return "\n".join(lines)


def _cell(v: Any) -> str:
    if isinstance(v, float):
        if v != v:  # NaN
            return "-"
        a = abs(v)
        if a >= 1000:
            return f"{v:,.0f}"
        if a >= 100:
            return f"{v:.1f}"
        if a >= 1 or a == 0:
            return f"{v:.2f}"
        if a >= 1e-3:
            return f"{v:.4f}"
        return f"{v:.2e}"
    return "-" if v is None else str(v)


def machine() -> dict[str, Any]:
    """The CPU model, core count and library versions (for the report)."""
    import os
    import platform

    import torch

    model = platform.processor() or "unknown"
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    model = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return {
        "cpu": model,
        "cores": os.cpu_count(),
        "load_1min": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
        "python": platform.python_version(),
    }


# --------------------------------------------------------------------------------------------- LTC


def ltc_pair(model_cfg: ModelConfig, in_features: int = 80, seed: int = 0) -> tuple[Any, Any]:
    """ncps's LTC and the fast LTC with identical weights (perturbed off the initialisation)."""
    import torch
    from ncps.torch import LTC

    from common.agent.ltc import FastLTC
    from common.agent.models import make_wiring

    ref = LTC(in_features, make_wiring(model_cfg), batch_first=True, ode_unfolds=model_cfg.ode_unfolds)
    fast = FastLTC(in_features, make_wiring(model_cfg), batch_first=True, ode_unfolds=model_cfg.ode_unfolds)
    fast.load_state_dict(ref.state_dict())
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for a, b in zip(ref.parameters(), fast.parameters(), strict=True):
            if a.requires_grad:
                d = 0.1 * torch.randn(a.shape, generator=g)
                a += d
                b += d
    return ref, fast


def _ltc_outputs(module: Any, x: Any, h: Any, train: bool) -> list[Any]:
    import torch

    module.zero_grad(set_to_none=True)
    xi = x.clone().requires_grad_(train)
    with torch.set_grad_enabled(train):
        y, hn = module(xi, h)
    out = [y.detach(), hn.detach()]
    if train:
        (y.square().mean() + hn.mean()).backward()
        out += [p.grad for p in module.parameters() if p.requires_grad] + [xi.grad]
    return out


def ltc_benchmark(
    cfg: Config,
    inference_batches: Sequence[int] = (1, 2, 4, 8, 16),
    train_batch: int = 32,
    seq_lens: Sequence[int] | None = None,
    rounds: int = 5,
    round_s: float = 0.3,
) -> dict[str, Any]:
    """ncps's LTC against the fast LTC: one-step inference at each batch size (no gradients), and a
    training batch of ``train_batch`` sequences of each length, forward (recording the graph) and
    forward+backward. Each case also checks the two agree (max abs difference of outputs, final
    state and, for training, every parameter's and the input's gradient)."""
    import torch

    ref, fast = ltc_pair(cfg.model)
    s = ref.state_size
    seq_lens = list(seq_lens) if seq_lens else [cfg.replay.seq_len + 1]
    g = torch.Generator().manual_seed(1)
    cases: list[tuple[str, int, int]] = [("inference", b, 1) for b in inference_batches]
    for t in seq_lens:
        cases += [("train forward", train_batch, t), ("train forward+backward", train_batch, t)]
    rows: list[dict[str, Any]] = []
    for kind, b, t in cases:
        x = torch.rand(b, t, ref.sensory_size, generator=g)
        h = torch.rand(b, s, generator=g) * 2 - 1
        train = kind != "inference"
        check = [_ltc_outputs(m, x, h, train) for m in (ref, fast)]
        diff = max(float((a - c).abs().max()) for a, c in zip(*check, strict=True) if a.numel())

        def side(module: Any, kind: str = kind, x: Any = x, h: Any = h) -> Callable[[], Any]:
            if kind == "inference":

                def fn() -> Any:
                    with torch.no_grad():
                        return module(x, h)

            elif kind == "train forward":

                def fn() -> Any:
                    return module(x.requires_grad_(True), h)

            else:

                def fn() -> Any:
                    y, _ = module(x.requires_grad_(True), h)
                    y.sum().backward()

            return fn

        timing = interleave({"ncps": side(ref), "fast": side(fast)}, rounds=rounds, round_s=round_s)
        rows.append(
            {
                "case": kind,
                "batch": b,
                "seq_len": t,
                "ncps_ms": 1e3 * timing["ncps"].wall_s,
                "fast_ms": 1e3 * timing["fast"].wall_s,
                "ratio": timing["ncps"].wall_s / timing["fast"].wall_s,
                "cpu_ratio": timing["ncps"].cpu_s / timing["fast"].cpu_s,
                "max_abs_diff": diff,
            }
        )
    return {
        "name": "ltc",
        "cases": rows,
        "ratio": min(r["ratio"] for r in rows),
        "max_abs_diff": max(r["max_abs_diff"] for r in rows),
        "goal": {"ratio_at_least": 3.0, "max_abs_diff_at_most": 1e-5},
    }


def ltc_table(result: dict[str, Any]) -> str:
    header = ("case", "batch", "T", "ncps ms", "fast ms", "speed-up", "cpu speed-up", "max |diff|")
    rows = [
        (
            r["case"],
            r["batch"],
            r["seq_len"],
            r["ncps_ms"],
            r["fast_ms"],
            r["ratio"],
            r["cpu_ratio"],
            r["max_abs_diff"],
        )
        for r in result["cases"]
    ]
    return format_table(header, rows)


def reference_model(model: Any, model_cfg: ModelConfig) -> Any:
    """A copy of ``model`` (same weights) built from the reference layers this project replaced:
    ncps's LTC instead of :class:`~common.agent.ltc.FastLTC`, ``nn.Conv2d`` and ``nn.MaxPool2d`` instead of
    the CNN's fast paths. The 'before' side of an in-process before/after comparison."""
    import copy

    from ncps.torch import LTC
    from torch import nn

    from common.agent.models import make_wiring

    fast_ltc: tuple[type, ...]
    try:
        from common.agent.ltc import FastLTC

        fast_ltc = (FastLTC,)
    except ImportError:  # a checkout from before the fast LTC: its model is the reference already
        fast_ltc = ()

    ref = copy.deepcopy(model)
    layers = ref.cnn.layers
    for i, layer in enumerate(layers):
        if isinstance(layer, nn.Conv2d) and type(layer) is not nn.Conv2d:
            (kh, kw), (sh, sw) = layer.kernel_size, layer.stride
            plain = nn.Conv2d(layer.in_channels, layer.out_channels, (kh, kw), (sh, sw))
            plain.load_state_dict(layer.state_dict())
            layers[i] = plain
        elif isinstance(layer, nn.MaxPool2d) and type(layer) is not nn.MaxPool2d:
            layers[i] = nn.MaxPool2d(layer.kernel_size)
    rnn = getattr(ref, "rnn", None)
    if isinstance(rnn, fast_ltc):
        plain = LTC(
            rnn.input_size, make_wiring(model_cfg), batch_first=True, ode_unfolds=model_cfg.ode_unfolds
        )
        plain.load_state_dict(rnn.state_dict())
        ref.rnn = plain
    return ref.train(model.training)


# --------------------------------------------------------------------------------------------- ViZDoom


class RawDoom:
    """Bare ViZDoom: ``n_envs`` games of the basic scenario with the env's own settings (resolution,
    GRAY8, frame skip), random actions, reading each frame's screen buffer; no preprocessing, no model.
    :meth:`run` steps them for a while, in turn on one thread or (``parallel``) all at once, the first
    on the calling thread and the others on worker threads, as the actor steps its games
    (:class:`~common.agent.acting.EnvStepper`); it returns the rate. The games stay up between runs (idle
    engines cost nothing), so runs can alternate with another side."""

    def __init__(self, env_cfg: EnvConfig, n_envs: int, seed: int = 0) -> None:
        from common.env.doom import DoomEnv

        self._skip = env_cfg.frame_skip
        self._envs = [DoomEnv(env_cfg, seed=seed + i) for i in range(n_envs)]
        self._buttons = self._envs[0].buttons  # the scenario's one-hot actions (basic: BUTTONS)
        self._games = [e.game for e in self._envs]
        for game in self._games:
            game.new_episode()
        self._actions = np.random.default_rng(seed).integers(0, len(self._buttons), size=1 << 16)
        self._j = 0
        self._pool: ThreadPoolExecutor | None = None

    def _step(self, game: Any, action: int) -> None:
        game.make_action(self._buttons[action], self._skip)
        if game.is_episode_finished():
            game.new_episode()
        else:
            game.get_state().screen_buffer  # noqa: B018 (the frame is read, as the env does)

    def run(self, seconds: float, parallel: bool = False) -> dict[str, float]:
        games, actions = self._games, self._actions
        if parallel and len(games) > 1 and self._pool is None:
            self._pool = ThreadPoolExecutor(len(games) - 1, thread_name_prefix="raw-env")
        pool = self._pool if parallel else None
        steps, j = 0, self._j
        w0, c0 = time.perf_counter(), time.process_time()
        while True:
            if pool is None:
                for game in games:
                    self._step(game, int(actions[j & 0xFFFF]))
                    j += 1
            else:
                futures = [
                    pool.submit(self._step, game, int(actions[(j + i) & 0xFFFF]))
                    for i, game in enumerate(games[1:], start=1)
                ]
                self._step(games[0], int(actions[j & 0xFFFF]))
                for f in futures:
                    f.result()
                j += len(games)
            steps += len(games)
            if steps % 64 < len(games) and time.perf_counter() - w0 >= seconds:
                break
        self._j = j
        wall = time.perf_counter() - w0
        return {
            "steps": float(steps),
            "seconds": wall,
            "steps_per_s": steps / wall,
            "cpu_share": (time.process_time() - c0) / wall,
        }

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True)
        for e in self._envs:
            e.close()


def raw_vizdoom_rate(env_cfg: EnvConfig, n_envs: int, seconds: float, seed: int = 0) -> dict[str, float]:
    """One :class:`RawDoom` run of ``seconds`` (startup not timed)."""
    raw = RawDoom(env_cfg, n_envs, seed)
    try:
        return raw.run(seconds)
    finally:
        raw.close()


# --------------------------------------------------------------------------------------------- data


def synthetic_sequences(
    n: int, seq_len: int, frame_size: int, state_size: int, seed: int = 0, num_actions: int = 3
) -> list[Any]:
    """``n`` valid mid-episode sequences of random frames (the networks' cost does not depend on the
    pixels) and actions below ``num_actions``, for the learner and transport benchmarks."""
    from common.sequences import Sequence

    rng = np.random.default_rng(seed)
    t = seq_len
    return [
        Sequence(
            obs=rng.integers(0, 256, (t + 1, frame_size, frame_size), dtype=np.uint8),
            actions=rng.integers(0, num_actions, t).astype(np.uint8),
            rewards=(rng.normal(size=t) * 0.01).astype(np.float32),
            terminated=np.zeros(t, dtype=bool),
            truncated=np.zeros(t, dtype=bool),
            mask=np.ones(t, dtype=bool),
            state=(rng.random(state_size, dtype=np.float32) - 0.5),
            first=bool(i % 8 == 0),
            policy_version=0,  # no learner refuses a version at or below its own
        )
        for i in range(n)
    ]


# ------------------------------------------------------------------------------------------------
# The noise test's frame sources: how much noise reaches the network, and what the paper's state costs.


NOISE_SOURCES: dict[str, dict[str, Any]] = {
    "render clean": {"frame_source": "render"},
    "paper clean": {"frame_source": "paper"},
    "render sigma 50": {"frame_source": "render", "noise_sigma": 50.0},
    "paper sigma 50": {"frame_source": "paper", "noise_sigma": 50.0},
}


def _twin_frames(
    cfg_a: EnvConfig, cfg_b: EnvConfig, frames: int, seed: int
) -> Iterator[tuple[tuple[DoomEnv, np.ndarray], tuple[DoomEnv, np.ndarray]]]:
    """Two environments seeded alike and stepped with the same random actions: ``frames`` pairs of
    ((env a, its observation), (env b, its observation)) in the same game state."""
    from common.env.doom import DoomEnv

    a, b = DoomEnv(cfg_a, seed=seed), DoomEnv(cfg_b, seed=seed)
    actions = np.random.default_rng(seed)
    try:
        obs_a, _ = a.reset(seed=seed)
        obs_b, _ = b.reset(seed=seed)
        for _ in range(frames):
            yield (a, obs_a), (b, obs_b)
            action = int(actions.integers(len(a.buttons)))
            obs_a, _, t1, r1, _ = a.step(action)
            obs_b, _, t2, r2, _ = b.step(action)
            if t1 or r1 or t2 or r2:
                obs_a, _ = a.reset()
                obs_b, _ = b.reset()
    finally:
        a.close()
        b.close()


def noise_at_input(env_cfg: EnvConfig, frames: int, seed: int = 0) -> dict[str, float]:
    """Noise std on the 85x85 network input (noisy minus clean observation of the same game state,
    rounding and clipping included) and the noise std on the raw frame, over ``frames`` random-play
    steps; the same seeded game runs twice, once without noise through the same frame source."""
    from common.env.doom import noise_spec
    from common.env.preprocess import add_pixel_noise

    source = "paper" if noise_spec(env_cfg)["format"] == "RGB24" else "render"
    clean_cfg = env_cfg.model_copy(
        update={"noise_sigma": 0.0, "noise_sigma_max": 0.0, "frame_source": source}
    )
    rng = np.random.default_rng(seed + 1)
    at_input, raw = [], []
    for (clean, clean_obs), (_, noisy_obs) in _twin_frames(clean_cfg, env_cfg, frames, seed):
        at_input.append((noisy_obs.astype(np.float32) - clean_obs).ravel())
        frame = clean.clean_frame
        assert frame is not None  # every reset shows a frame
        drawn = add_pixel_noise(frame, env_cfg.noise_sigma, rng).astype(np.float32)
        raw.append((drawn - frame).ravel())
    return {
        "std_at_input": float(np.concatenate(at_input).std()),
        "std_on_raw_frame": float(np.concatenate(raw).std()),
        "frames": frames,
    }


def clean_shift(frames: int, seed: int = 0) -> float:
    """Mean |difference| (gray levels) between the clean 85x85 inputs of the two frame sources in the
    same game state: what changing the render alone does to the network's input."""
    pairs = _twin_frames(EnvConfig(frame_source="render"), EnvConfig(frame_source="paper"), frames, seed)
    return float(np.mean([np.abs(a.astype(np.float32) - b).mean() for (_, a), (_, b) in pairs]))


def noise_benchmark(frames: int = 400, rounds: int = 5, round_s: float = 0.5) -> dict[str, Any]:
    """The noise std that reaches the network per frame source (and the sigma on the 160x120 gray render
    that matches the paper's state at sigma 50), and each source's env step time side by side."""
    from common.env.doom import DoomEnv

    stds = {
        name: noise_at_input(EnvConfig(**kw), frames) for name, kw in NOISE_SOURCES.items() if "sigma" in name
    }
    target = stds["paper sigma 50"]["std_at_input"]
    calibrate = {}
    for sigma in (16.0, 18.0, 20.0, 22.0):
        calibrate[sigma] = noise_at_input(EnvConfig(frame_source="render", noise_sigma=sigma), frames // 2)[
            "std_at_input"
        ]
    sig = sorted(calibrate)
    matched = float(np.interp(target, [calibrate[s] for s in sig], sig))
    envs = {name: DoomEnv(EnvConfig(**kw), seed=3) for name, kw in NOISE_SOURCES.items()}
    rngs = {name: np.random.default_rng(0) for name in envs}

    def stepper(name: str) -> Callable[[], None]:
        env, rng = envs[name], rngs[name]
        env.reset()

        def step() -> None:
            _, _, term, trunc, _ = env.step(int(rng.integers(3)))
            if term or trunc:
                env.reset()

        return step

    try:
        timing = interleave({n: stepper(n) for n in envs}, rounds=rounds, round_s=round_s)
    finally:
        for env in envs.values():
            env.close()
    base = timing["render clean"].wall_s
    return {
        "name": "noise",
        "noise_std": stds,
        "render_sigma_matching_paper_50": round(matched, 1),
        "render_calibration": {f"{k:g}": v for k, v in calibrate.items()},
        "clean_shift_gray_levels": clean_shift(frames // 2),
        "step_ms": {n: t.wall_s * 1e3 for n, t in timing.items()},
        "step_ratio_to_render_clean": {n: t.wall_s / base for n, t in timing.items()},
        "ratio": timing["paper sigma 50"].wall_s / base,
    }


def noise_table(result: dict[str, Any]) -> str:
    rows = []
    for name in NOISE_SOURCES:
        std = result["noise_std"].get(name, {})
        rows.append(
            (
                name,
                f"{std['std_on_raw_frame']:.1f}" if std else "-",
                f"{std['std_at_input']:.2f}" if std else "-",
                f"{result['step_ms'][name]:.3f}",
                f"{result['step_ratio_to_render_clean'][name]:.2f}",
            )
        )
    header = (
        "frame source",
        "noise std on the raw frame (clipped)",
        "std at 85x85",
        "ms/step",
        "x render clean",
    )
    table = format_table(header, rows)
    return (
        f"{table}\nsigma on the 160x120 gray render that leaves the paper's std at the input: "
        f"{result['render_sigma_matching_paper_50']}; clean inputs of the two sources differ by "
        f"{result['clean_shift_gray_levels']:.2f} gray levels on average"
    )
