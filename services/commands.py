"""The service subcommands of ``ncpdoom``: actor, learner, monitor, router and up.

Each service module exposes ``add_arguments(parser)`` and ``run(args, cfg)``; the same functions back
``python -m services.<name>``, so both spellings take the same flags.
"""

from __future__ import annotations

import argparse
import importlib
from collections.abc import Callable

from services.bus import add_net_flags, net_overrides

SERVICES = {
    "router": ("services.router", "a Zenoh router (a Python session in router mode)"),
    "learner": ("services.learner.service", "the DRQN learner: experience in, weights out"),
    "actor": ("services.actor.service", "an actor: ViZDoom environments, experience and episodes out"),
    "monitor": ("services.monitor.service", "the monitor: rolling success rate, the summary"),
    "infer": ("services.infer.service", "central batched inference for remote actors (--inference remote)"),
    "health": ("services.health", "exit 0 if a process's Zenoh session is up, as its router sees it"),
    "watch": ("services.watch", "follow a run's summary live from any host (Ctrl-C stops)"),
    "up": ("services.up", "router + learner + N actors + monitor as separate processes (the main job)"),
    "eval": ("services.experiments.eval", "the paper's performance/noise test (5 x 30 episodes), video"),
    "compare": ("services.experiments.compare", "train every head through `up`, evaluate, write a report"),
    "explain": ("services.experiments.explain", "NCP neuron potentials for monster left/front/right"),
    "bench": ("services.bench", "benchmarks: ltc, actor, learner, transport, scaling, solve (ratios, JSON)"),
}


def register(
    sub: argparse._SubParsersAction,
    handlers: dict[str, Callable],
    add_config_flags: Callable[[argparse.ArgumentParser], None],
    only: str | None = None,
) -> None:
    """Add every service's subcommand; only ``only`` (the one being run) imports its module, so a
    thin install without torch can still run ``ncpdoom actor --inference remote``."""
    for name, (module_name, help_text) in SERVICES.items():
        if name != only:
            sub.add_parser(name, help=help_text)
            continue
        module = importlib.import_module(module_name)
        parser = sub.add_parser(name, help=help_text, description=(module.__doc__ or "").split("\n")[0])
        add_config_flags(parser)
        module.add_arguments(parser)
        add_net_flags(parser)
        handlers[name] = module.run


__all__ = ["SERVICES", "net_overrides", "register"]
