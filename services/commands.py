"""The service subcommands of ``ncpdoom``: actor, learner, monitor, router and up.

Each service module exposes ``add_arguments(parser)`` and ``run(args, cfg)``; for the services (router,
learner, actor, monitor, infer, health, watch, up, bench) the same functions back
``python -m services.<name>``.
"""

from __future__ import annotations

import argparse
import importlib
import textwrap
from collections.abc import Callable
from dataclasses import dataclass

from services.bus import add_net_flags, net_overrides


@dataclass(frozen=True)
class Command:
    module: str
    help: str  # the line in `ncpdoom --help`
    description: str  # the first paragraph of `ncpdoom NAME --help`
    example: str


SERVICES = {
    "router": Command(
        "services.router",
        "a Zenoh router (a Python session in router mode)",
        "Run a Zenoh router for local runs: a Python Zenoh session in router mode that every other "
        "process connects to.",
        "ncpdoom router --listen tcp/127.0.0.1:7447",
    ),
    "learner": Command(
        "services.learner.service",
        "the DRQN learner: experience in, weights out",
        "Run the learner: take the actors' experience into replay, train the CNN + recurrent Q-network "
        "on sequences, publish weights and write checkpoints.",
        "ncpdoom learner --run-dir runs/demo --connect tcp/127.0.0.1:7447",
    ),
    "actor": Command(
        "services.actor.service",
        "an actor: ViZDoom environments, experience and episodes out",
        "Run an actor: step ViZDoom environments with the learner's latest weights (or with remote "
        "inference), and publish experience sequences and finished episodes.",
        "ncpdoom actor --id actor-0 --connect tcp/127.0.0.1:7447",
    ),
    "monitor": Command(
        "services.monitor.service",
        "the monitor: rolling success rate, the summary",
        "Run the monitor: turn episodes, learner statistics and heartbeats into the rolling summary, "
        "the live dashboard and TensorBoard scalars.",
        "ncpdoom monitor --run-dir runs/demo --connect tcp/127.0.0.1:7447",
    ),
    "infer": Command(
        "services.infer.service",
        "central batched inference for remote actors (--inference remote)",
        "Run batched inference for thin actors: one forward pass for the frames of many actors, each "
        "actor's recurrent state kept here.",
        "ncpdoom infer --connect tcp/127.0.0.1:7447",
    ),
    "health": Command(
        "services.health",
        "exit 0 if a process's Zenoh session is up, as its router sees it",
        "Exit 0 when a process's Zenoh session is up as its router sees it, else 1 (a container "
        "healthcheck).",
        "ncpdoom health --role learner --connect tcp/127.0.0.1:7447",
    ),
    "watch": Command(
        "services.watch",
        "follow a run's summary live from any host (Ctrl-C stops)",
        "Follow a run's summary from any host, one line per summary, until Ctrl-C.",
        "ncpdoom watch --connect tcp/ROUTER_HOST:7447 --once",
    ),
    "up": Command(
        "services.up",
        "router + learner + N actors + monitor as separate processes (the main job)",
        "Run the whole service on this machine, each part its own process: a router, the learner, N "
        "actors and the monitor, supervised and stopped in order.",
        "ncpdoom up --actors 2 --model ncp --until-score 70 --run-dir runs/demo",
    ),
    "eval": Command(
        "services.experiments.eval",
        "the paper's performance/noise test (5 x 30 episodes), video",
        "Run the paper's performance test (tests of greedy episodes) and, with --noise-sigma, its noise "
        "test on a checkpoint or on the live learner's weights.",
        "ncpdoom eval --checkpoint runs/demo/checkpoints/latest.pt --noise-sigma 50 --json eval.json",
    ),
    "compare": Command(
        "services.experiments.compare",
        "train every head through `up`, evaluate, write a report",
        "Train every recurrent head through ncpdoom up with the same seeds and budget, test each clean "
        "and with noise, and write a report with Welch's t-tests.",
        "ncpdoom compare --models ncp,gru --budget-updates 800 --seeds 3 --out runs/compare",
    ),
    "explain": Command(
        "services.experiments.explain",
        "NCP neuron potentials for monster left/front/right",
        "Show the NCP's neuron potentials when the monster is left, in front of or right of the player "
        "(the paper's Table 4), with the wiring and neuron traces.",
        "ncpdoom explain --checkpoint runs/demo/checkpoints/latest.pt --out runs/demo/explain",
    ),
    "bench": Command(
        "services.bench",
        "benchmarks: ltc, actor, learner, transport, scaling, solve, remote, noise, messages, fleet, "
        "chaos (JSON)",
        "Run one benchmark that measures two things side by side in one run and reports their ratio.",
        "ncpdoom bench learner --json learner.json",
    ),
}


def add_parser(sub: argparse._SubParsersAction, name: str, command: Command) -> argparse.ArgumentParser:
    """A subcommand's parser: its one-line help, its description wrapped, its example on one line."""
    return sub.add_parser(
        name,
        help=command.help,
        description=textwrap.fill(command.description, 78, break_on_hyphens=False),
        epilog=f"example:\n  {command.example}",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )


def register(
    sub: argparse._SubParsersAction,
    handlers: dict[str, Callable],
    add_config_flags: Callable[[argparse.ArgumentParser], None],
    only: str | None = None,
) -> None:
    """Add every service's subcommand; only ``only`` (the one being run) imports its module, so a
    thin install without torch can still run ``ncpdoom actor --inference remote``."""
    for name, command in SERVICES.items():
        if name != only:
            sub.add_parser(name, help=command.help)
            continue
        module = importlib.import_module(command.module)
        parser = add_parser(sub, name, command)
        add_config_flags(parser)
        module.add_arguments(parser)
        add_net_flags(parser)
        handlers[name] = module.run


__all__ = ["SERVICES", "Command", "add_parser", "net_overrides", "register"]
