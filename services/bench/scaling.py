"""``ncpdoom bench scaling``: ``ncpdoom up`` with 1, 2 and 4 actors in turn (env steps/s, the
learner's trained sequence-steps/s, the replay ratio achieved)."""

from __future__ import annotations

import argparse
import statistics
import tempfile
from pathlib import Path

from common.config import Config
from services import up
from services.bench.shared import Result, format_table, progress, run_up, with_fields


def bench(args: argparse.Namespace, cfg: Config) -> Result:
    """``ncpdoom up`` with 1, 2 and 4 actors in turn, each for ``--max-minutes``: total env steps/s and
    the learner's trained sequence-steps/s over the steady part of each run (after the first third),
    the replay ratio that makes (against ``learn.replay_ratio``) and the share of that time the
    learner's replay-ratio limiter held the actors."""
    counts = [int(c) for c in (args.actors or "1,2,4").split(",") if c.strip()]
    minutes = args.max_minutes or (0.4 if args.quick else 2.0)
    if args.quick:
        cfg = with_fields(cfg, replay={"min_size": 8, "capacity": 256})
    rows, runs = [], []
    with tempfile.TemporaryDirectory(prefix="ncpdoom-bench-") as tmp:
        for n in progress(counts, "bench scaling", "run"):
            samples: list[tuple[float, int, float, float | None]] = []

            def poll(summary: dict, samples: list = samples) -> None:
                ln = summary.get("learner") or {}
                held = ln.get("held_share")
                samples.append(
                    (summary["time"], int(summary["env_steps"]), float(ln.get("updates") or 0), held)
                )

            result_run = run_up(cfg, Path(tmp) / f"actors-{n}", n, minutes, [], poll)
            code, wall = result_run.code, result_run.wall_s
            steady = [s for s in samples if s[0] >= samples[0][0] + (samples[-1][0] - samples[0][0]) / 3]
            if len(steady) >= 2 and steady[-1][0] > steady[0][0]:
                dt = steady[-1][0] - steady[0][0]
                steps_s = (steady[-1][1] - steady[0][1]) / dt
                updates_s = (steady[-1][2] - steady[0][2]) / dt
            else:
                steps_s = updates_s = float("nan")
            trained_s = updates_s * cfg.learn.batch_size * cfg.replay.seq_len
            shares = [s[3] for s in steady if s[3] is not None]
            held_share = statistics.fmean(shares) if shares else float("nan")
            runs.append(
                {
                    "actors": n,
                    "exit_code": code,
                    "wall_s": wall,
                    "env_steps_per_s": steps_s,
                    "env_steps_per_s_per_actor": steps_s / n,
                    "learner_updates_per_s": updates_s,
                    "learner_seq_steps_per_s": trained_s,
                    "replay_ratio_achieved": trained_s / steps_s if steps_s else float("nan"),
                    "actors_held_share": held_share,
                }
            )
            rows.append(
                (n, steps_s, steps_s / n, updates_s, trained_s, runs[-1]["replay_ratio_achieved"], held_share)
            )
    base = runs[0]["env_steps_per_s"]
    nice_under_up, idle_under_up = up.actor_priority(cfg)
    result = {
        "name": "scaling",
        "minutes_per_run": minutes,
        "runs": runs,
        "replay_ratio_target": cfg.learn.replay_ratio,
        "rate_limit": cfg.learn.rate_limit,
        "pace_error_buffer": cfg.learn.pace_error_buffer,
        "actor_nice": cfg.actor.nice,
        "actor_nice_under_up": nice_under_up,
        "actor_idle_priority_under_up": idle_under_up,
        "ratio": runs[-1]["env_steps_per_s"] / base if base else float("nan"),
    }
    header = (
        "actors",
        "env steps/s",
        "per actor",
        "updates/s",
        "trained seq-steps/s",
        "replay ratio",
        "held share",
    )
    table = format_table(header, rows)
    table += (
        f"\nratio: env steps/s with {counts[-1]} actors over {counts[0]} "
        f"(target replay ratio {cfg.learn.replay_ratio:g})"
    )
    return result, table
