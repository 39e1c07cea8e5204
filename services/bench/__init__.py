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
experience, runs of ``ncpdoom up``). Each prints a table and, with ``--json FILE`` (``-``: stdout),
writes ``{"name", ..., "ratio"}``. ``--quick`` shrinks every size so that a run takes seconds (what
tests/bench/test_bench.py runs); the real figures come from the default sizes. docs/performance.md has the
results and the commands.
"""

from __future__ import annotations

import argparse
import importlib
from typing import Any

from common.config import Config
from services import flags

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


# Every option after the benchmark's name and --json, as flag: (type, default, help); a bool is a switch.
# Most belong to one or two benchmarks, named at the head of their help. The parser prints each default;
# "unset:" says what each benchmark takes for an option left out.
OPTIONS: dict[str, tuple[type, Any, str]] = {
    "--quick": (bool, False, "tiny sizes: checks the plumbing in seconds"),
    "--seconds": (float, None, "measuring time per side and round"),
    "--rounds": (int, None, "alternating rounds per side"),
    "--actors": (
        str,
        None,
        "scaling, remote: actor counts (unset: 1,2,4); fleet: light actors (unset: 8,16,32,64)",
    ),
    "--sessions-per-process": (
        int,
        8,
        "fleet: light actors (Zenoh sessions) per spawned process",
    ),
    "--max-env-steps": (int, None, "remote: env steps per actor and run (`actor --max-env-steps`)"),
    "--device": (
        str,
        None,
        "learner: time the update on this device (auto, cpu, cuda[:N]) against the CPU, for --models",
    ),
    "--models": (str, "ncp,gru", "solve, learner --device: models"),
    "--seeds": (int, 3, "solve: seeds per model"),
    "--first-seed": (int, 0, "solve: the first seed (seeds count up from it)"),
    "--max-minutes": (float, None, "solve/scaling: wall time per run, in minutes"),
    "--until-score": (
        float,
        None,
        "solve, chaos: evaluation mean score to reach (unset: the scenario's target; basic: 70)",
    ),
    "--receivers": (int, 2, "transport: weight receivers ('actors')"),
    "--schedule-seed": (int, 0, "chaos: the seed of the fault schedule"),
    "--run-dir": (str, None, "chaos: keep up's run directory here (unset: temporary)"),
    "--no-partition": (bool, False, "chaos: no actor in a network namespace, no partition"),
    "--baseline": (str, None, "messages: git revision of the old decoders (unset: aad61b2)"),
}
# Where an option's destination is not its name (the benchmarks read args.score, args.steps).
DESTS = {"--until-score": "score", "--max-env-steps": "steps"}
ALIASES = {"--score": "--until-score", "--steps": "--max-env-steps"}  # old spellings, hidden, still parsed


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("name", choices=NAMES, help="which benchmark")
    flags.add_json_flag(parser, "the result")
    for flag, (kind, default, text) in OPTIONS.items():
        dest = DESTS.get(flag, flag.removeprefix("--").replace("-", "_"))
        if kind is bool:
            parser.add_argument(flag, action="store_true", help=text, dest=dest)
        else:
            parser.add_argument(flag, type=kind, default=default, help=text, dest=dest)
    for old, new in ALIASES.items():
        flags.add_alias(parser, old, new)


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
        flags.write_json(args.json, result)
    return 0
