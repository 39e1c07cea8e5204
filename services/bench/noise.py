"""``ncpdoom bench noise``: the noise test's frame sources, the noise std each leaves at the network's
input and the env step time of each."""

from __future__ import annotations

import argparse
from collections.abc import Callable, Iterator
from typing import TYPE_CHECKING, Any

import numpy as np

from common.config import Config, EnvConfig
from services.bench.shared import Result, format_table, interleave, sizes

if TYPE_CHECKING:
    from common.env.doom import DoomEnv

# What the noise test compares: how much noise reaches the network, and what the paper's state costs.
NOISE_SOURCES: dict[str, dict[str, Any]] = {
    "render clean": {"frame_source": "render"},
    "paper clean": {"frame_source": "paper"},
    "render sigma 50": {"frame_source": "render", "noise_sigma": 50.0},
    "paper sigma 50": {"frame_source": "paper", "noise_sigma": 50.0},
}


def bench(args: argparse.Namespace, cfg: Config) -> Result:
    """The noise test's frame sources: noise std at the network's input, and the env step time."""
    round_s, rounds = sizes(args, 0.5, 5, 0.02, 1)
    result = noise_benchmark(frames=20 if args.quick else 400, rounds=rounds, round_s=round_s)
    return result, noise_table(result)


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
