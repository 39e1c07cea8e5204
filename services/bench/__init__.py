"""``ncpdoom bench NAME``: benchmarks that measure a ratio side by side in one run.

One module per benchmark, each with ``bench(args, cfg) -> (result, table)``:

* :mod:`.ltc`: the fast LTC against ncps's.
* :mod:`.actor`: the full actor process against bare ViZDoom.
* :mod:`.learner`: the learner's update loop against the bare model forward+backward (``--device``:
  the update on a GPU against the CPU).
* :mod:`.transport`: codec + Zenoh against raw Zenoh bytes; weights broadcast latency.
* :mod:`.scaling`: 1, 2, 4 actors through ``ncpdoom up``.
* :mod:`.solve`: wall time and steps until the evaluation score reaches 70, per seed and model.
* :mod:`.remote`: thin actors with ``ncpdoom infer`` against actors that run the model themselves.
* :mod:`.noise`: the noise std each frame source leaves on the network's input; its env step time.
* :mod:`.messages`: the message decoders (msgspec) against the hand-written ones they replaced and pydantic.
* :mod:`.fleet`: 8 to 64 light actors (recorded experience at a real actor's rate) against one router,
  learner and monitor: ingest, drops, the weights' fan-out latency, memory; where it saturates.
* :mod:`.chaos`: ``ncpdoom up`` under a seeded schedule of faults (a soak: no ratio, its checks).

:mod:`.shared` holds what several of them use (the side-by-side timing, the table, synthetic
experience, runs of ``ncpdoom up``). Each prints a table and, with ``--json OUT``, writes
``{"name", ..., "ratio"}``. ``--quick`` shrinks every size so that a run takes seconds (what
tests/test_bench.py runs); the real figures come from the default sizes. docs/performance.md has the
results and the commands.
"""

from __future__ import annotations

import argparse
import importlib
import json
from pathlib import Path

from common.atomic import write_text_atomic
from common.config import Config

NAMES = (
    "ltc",
    "actor",
    "learner",
    "transport",
    "scaling",
    "solve",
    "remote",
    "noise",
    "messages",
    "fleet",
    "chaos",
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("name", choices=NAMES, help="which benchmark")
    parser.add_argument("--json", metavar="OUT", help="write the result as JSON here")
    parser.add_argument("--quick", action="store_true", help="tiny sizes: checks the plumbing in seconds")
    parser.add_argument("--seconds", type=float, default=None, help="measuring time per side and round")
    parser.add_argument("--rounds", type=int, default=None, help="alternating rounds per side")
    parser.add_argument(
        "--actors",
        default=None,
        help="scaling, remote: actor counts (default 1,2,4); fleet: light actors (default 8,16,32,64)",
    )
    parser.add_argument(
        "--sessions-per-process",
        type=int,
        default=8,
        help="fleet: light actors (Zenoh sessions) per spawned process (default 8)",
    )
    parser.add_argument("--steps", type=int, default=None, help="remote: env steps per actor and run")
    parser.add_argument(
        "--device",
        default=None,
        help="learner: time the update on this device (auto, cpu, cuda[:N]) against the CPU, for --models",
    )
    parser.add_argument(
        "--models", default="ncp,gru", help="solve, learner --device: models (default ncp,gru)"
    )
    parser.add_argument("--seeds", type=int, default=3, help="solve: seeds per model (default 3)")
    parser.add_argument(
        "--first-seed", type=int, default=0, help="solve: the first seed (default 0; seeds count up from it)"
    )
    parser.add_argument("--max-minutes", type=float, default=None, help="solve/scaling: wall time per run")
    parser.add_argument(
        "--score",
        type=float,
        default=None,
        help="solve: evaluation mean score to reach (default: the scenario's target; basic: 70)",
    )
    parser.add_argument("--receivers", type=int, default=2, help="transport: weight receivers ('actors')")
    parser.add_argument(
        "--schedule-seed", type=int, default=0, help="chaos: the seed of the fault schedule (default 0)"
    )
    parser.add_argument(
        "--run-dir", default=None, help="chaos: keep up's run directory here (default: temporary)"
    )
    parser.add_argument(
        "--no-partition", action="store_true", help="chaos: no actor in a network namespace, no partition"
    )
    parser.add_argument(
        "--baseline",
        default=None,
        help="messages: git revision of the old decoders (default aad61b2)",
    )


def run(args: argparse.Namespace, cfg: Config) -> int:
    """Run benchmark ``args.name`` (only its module is imported), print its table, write its JSON."""
    import torch

    from services.bench.shared import machine

    torch.set_num_threads(cfg.learn.threads)
    result, table = importlib.import_module(f"{__name__}.{args.name}").bench(args, cfg)
    result["machine"] = machine()
    result["quick"] = bool(args.quick)
    result["config"] = {"model": cfg.model.name, "ltc_impl": cfg.model.ltc_impl, "envs": cfg.actor.envs}
    print(table)
    print(f"{args.name}: ratio {result['ratio']:.3f}" if result.get("ratio") is not None else args.name)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        write_text_atomic(args.json, json.dumps(result, indent=2, default=float) + "\n")
    return 0
