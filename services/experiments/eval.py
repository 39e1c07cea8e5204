"""``ncpdoom eval``: the paper's performance and noise tests on a checkpoint or the live learner.

``--tests`` tests of ``--episodes`` greedy episodes (the paper: 5 x 30), Gaussian noise of
``--noise-sigma`` added to the raw frames inside the environment (the paper's noise test: 50). Prints a
table per test and overall ± the sample std of the test means; ``--json`` writes the figures (JSON Schema:
docs/eval.schema.json, from ``common.agent.eval_json``), ``--plot`` a PNG, ``--video`` one episode.
The model and its config come from the checkpoint; with ``--connect ENDPOINT [--run NAME]`` the
weights come from the running learner instead (the rest of the config from ``--config``/``--set``).
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path

from common.agent.evaluation import EvalReport, ModelPolicy, check_eval_json, run_tests
from common.config import Config, ConfigError, EnvConfig
from common.env.doom import noise_spec
from common.learning.checkpoint import CheckpointError
from common.wire.codec import WireError
from services import flags
from services.experiments import sources
from services.flags import scenario_overrides

log = logging.getLogger("ncpdoom.eval")
DEFAULT_SEED = 12345


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoint", metavar="PATH", help="e.g. RUN_DIR/checkpoints/latest.pt")
    parser.add_argument("--tests", type=int, default=5, help="tests (5: the paper's; 0: video only)")
    parser.add_argument("--episodes", type=int, default=30, help="episodes per test")
    parser.add_argument(
        "--noise-sigma", type=float, default=0.0, help="pixel noise std on the raw frame (noise test: 50)"
    )
    parser.add_argument(
        "--frame-source",
        choices=("auto", "paper", "render"),
        default="auto",
        help="the frame the noise goes on: 'paper', the paper's State-node frame (320x240 RGB24, then gray "
        "and the resize); 'render', the training render (160x120 GRAY8 by default: the old noise test); "
        "'auto': 'paper' with noise, else 'render'",
    )
    parser.add_argument("--seed", type=int, default=DEFAULT_SEED, help="test i plays seed+i")
    flags.add_json_flag(parser, "the figures")
    parser.add_argument("--plot", metavar="OUT.png", help="write a figure of the tests")
    parser.add_argument("--video", metavar="OUT", help="record one episode at 35 frames/s (.mp4 or .gif)")
    parser.add_argument("--video-scale", type=int, default=None, help="upscaling (unset: 4 mp4, 2 gif)")
    parser.add_argument(
        "--weights-timeout", type=float, default=10.0, help="with --connect: seconds to wait for the learner"
    )
    parser.add_argument(
        "--no-progress", action="store_true", help="no progress bar (there is one only on a terminal)"
    )


def load(args: argparse.Namespace, cfg: Config) -> sources.LoadedPolicy:
    """The policy to test: the live learner's (``--connect``) or a checkpoint's, noise set as asked."""
    # The exact sigma asked for: a training-time noise range stored in the checkpoint is switched off.
    noise = [
        f"env.noise_sigma={args.noise_sigma}",
        "env.noise_sigma_max=0",
        f"env.frame_source={args.frame_source}",
    ]
    if getattr(args, "connect", None):
        loaded = sources.from_live_learner(cfg, args.weights_timeout)
        loaded.cfg = loaded.cfg.model_copy(
            update={
                "env": loaded.cfg.env.model_copy(
                    update={
                        "noise_sigma": args.noise_sigma,
                        "noise_sigma_max": 0.0,
                        "frame_source": args.frame_source,
                    }
                )
            }
        )
        return loaded
    if not args.checkpoint:
        raise ConfigError("give --checkpoint PATH, or --connect ENDPOINT [--run NAME] for the live learner")
    return sources.from_checkpoint(args.checkpoint, [*args.overrides, *scenario_overrides(args), *noise])


def noise_text(env_cfg: EnvConfig) -> str:
    spec = noise_spec(env_cfg)
    if spec["sigma"] <= 0:
        return "none"
    return f"sigma {spec['sigma']:g} on the {spec['width']}x{spec['height']} {spec['format']} frame"


def evaluate_loaded(
    loaded: sources.LoadedPolicy,
    *,
    tests: int = 5,
    episodes: int = 30,
    seed: int = DEFAULT_SEED,
    progress: bool = True,
) -> EvalReport:
    started = time.monotonic()
    report = run_tests(
        loaded.cfg.env,
        ModelPolicy(loaded.model, loaded.cfg.model.name),
        tests=tests,
        episodes=episodes,
        seed=seed,
        checkpoint=loaded.source,
        model=loaded.cfg.model.name,
        progress=progress,
        extra={"checkpoint_counters": loaded.meta},
    )
    report.extra["wall_s"] = round(time.monotonic() - started, 2)
    return report


def write_json(report: EvalReport, path: str | Path) -> dict:
    """The report, checked against its schema, to ``path`` (``-``: stdout)."""
    obj = report.to_json()
    check_eval_json(obj)
    flags.write_json(path, obj)
    return obj


def run(args: argparse.Namespace, cfg: Config) -> int:
    try:
        loaded = load(args, cfg)
    except (CheckpointError, ConfigError, WireError) as exc:
        print(f"eval: {exc}", file=sys.stderr)
        return 2
    if args.tests < 0 or args.episodes < 1:
        print("eval: --tests must be >= 0 and --episodes >= 1", file=sys.stderr)
        return 2
    print(
        f"eval: {loaded.source} (model {loaded.cfg.model.name}, frame_skip {loaded.cfg.env.frame_skip}, "
        f"noise {noise_text(loaded.cfg.env)}), {args.tests} tests x {args.episodes} episodes"
    )
    if args.tests:
        report = evaluate_loaded(
            loaded, tests=args.tests, episodes=args.episodes, seed=args.seed, progress=not args.no_progress
        )
        print(report.table())
        obj = report.to_json()
        check_eval_json(obj)
        if args.json:
            write_json(report, args.json)
            if args.json != flags.STDOUT:
                print(f"eval: wrote {args.json}")
        if args.plot:
            from services.experiments.plots import eval_figure

            eval_figure(obj, args.plot)
            print(f"eval: wrote {args.plot}")
    if args.video:
        from services.experiments.video import record_episode

        scale = args.video_scale or (2 if args.video.lower().endswith(".gif") else 4)
        policy = ModelPolicy(loaded.model, loaded.cfg.model.name)
        try:
            info = record_episode(loaded.cfg.env, policy, args.video, seed=args.seed, scale=scale)
        except (RuntimeError, ValueError) as exc:
            print(f"eval: {exc}", file=sys.stderr)
            return 2
        print(
            f"eval: wrote {args.video}: {info['frames']} frames at {info['fps']} fps, "
            f"{info['steps']} steps, score {info['score']:+.0f}, success {info['success']}"
        )
    return 0
