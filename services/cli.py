"""The ``ncpdoom`` command and every ``python -m services.<name>``: one bootstrap for all of them.

:func:`main` runs ``ncpdoom COMMAND ...``; :func:`service_main` runs one service on its own,
``python -m services.<name> ...``, with the same flags as ``ncpdoom <name>``. Both go through
:func:`bootstrap`: logging, the configuration from the flags (services/flags.py), the password read
first for the services of :data:`LOGIN_FIRST`, SIGTERM as an interrupt until the service's own stop
handler takes over, and one line plus an exit status for the errors a restart policy may print again
and again (a bad configuration: 2; no router, no password, a refused login: services/bus.py).

:data:`SERVICES` is the table of the commands that live in their own module; each such module exposes
``add_arguments(parser)`` and ``run(args, cfg)``. Only the command about to run is imported, so a thin
install without torch can still run ``ncpdoom actor --inference remote``. The commands without a
module of their own (models, scenarios, serial, config) are defined here.
"""

from __future__ import annotations

import argparse
import importlib
import json
import logging
import sys
import textwrap
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from common.config import MODEL_NAMES, Config, ConfigError
from services.bus import BusError, check_login
from services.flags import (
    HelpFormatter,
    add_alias,
    add_config_flags,
    add_json_flag,
    add_net_flags,
    config_from_args,
    json_on_stdout,
    name_budgets,
    scenario_overrides,
    verbosity,
    write_json,
)
from services.procs import interrupted_exit_code, sigterm_as_interrupt

Handler = Callable[[argparse.Namespace, Config], int]
AddArguments = Callable[[argparse.ArgumentParser], None]


@dataclass(frozen=True)
class Command:
    module: str  # the module with add_arguments(parser) and run(args, cfg); "" for those defined here
    help: str  # the line in `ncpdoom --help`
    description: str  # the first paragraph of `ncpdoom NAME --help`
    example: str
    scenario: bool = True  # --scenario: only where the scenario acts
    net: bool = True  # the Zenoh flags: only where the command opens a session itself
    endpoints: bool = True  # --connect/--listen: not where the command sets them for its children


SERVICES = {
    "router": Command(
        "services.router",
        "a Zenoh router (a Python session in router mode)",
        "Run a Zenoh router for local runs: a Python Zenoh session in router mode that every other "
        "process connects to.",
        "ncpdoom router --listen tcp/127.0.0.1:7447",
        scenario=False,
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
        scenario=False,
    ),
    "watch": Command(
        "services.watch",
        "follow a run's summary live from any host (Ctrl-C stops)",
        "Follow a run's summary from any host, one line per summary, until Ctrl-C.",
        "ncpdoom watch --connect tcp/ROUTER_HOST:7447 --once",
        scenario=False,
    ),
    "up": Command(
        "services.up",
        "router + learner + N actors + monitor as separate processes (the main job)",
        "Run the whole service on this machine, each part its own process: a router, the learner, N "
        "actors and the monitor, supervised and stopped in order.",
        "ncpdoom up --actors 2 --model ncp --until-score 70 --run-dir runs/demo",
        endpoints=False,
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
        "ncpdoom compare --models ncp,gru --max-updates 800 --seeds 3 --out runs/compare",
        net=False,
    ),
    "explain": Command(
        "services.experiments.explain",
        "NCP neuron potentials for monster left/front/right",
        "Show the NCP's neuron potentials when the monster is left, in front of or right of the player "
        "(the paper's Table 4), with the wiring and neuron traces.",
        "ncpdoom explain --checkpoint runs/demo/checkpoints/latest.pt --out runs/demo/explain",
        net=False,
    ),
    "bench": Command(
        "services.bench",
        "benchmarks: ltc, actor, learner, transport, scaling, solve, remote, noise, messages, fleet, "
        "chaos (JSON)",
        "Run one benchmark that measures two things side by side in one run and reports their ratio.",
        "ncpdoom bench learner --json learner.json",
        endpoints=False,  # every benchmark starts its own routers on free ports
    ),
}


def add_parser(sub: argparse._SubParsersAction, name: str, command: Command) -> argparse.ArgumentParser:
    """A subcommand's parser: its one-line help, its description wrapped, its example on one line,
    ``-v`` (after the subcommand as before it)."""
    return sub.add_parser(name, parents=[verbosity(top=False)], **_texts(command))


def _texts(command: Command) -> dict[str, Any]:
    return {
        "help": command.help,
        "description": textwrap.fill(command.description, 78, break_on_hyphens=False),
        "epilog": f"example:\n  {command.example}",
        "formatter_class": HelpFormatter,
    }


def _service_flags(parser: argparse.ArgumentParser, command: Command, add_arguments: AddArguments) -> None:
    """A service's flags, the same under ``ncpdoom NAME`` and ``python -m services.NAME``."""
    add_config_flags(parser, scenario=command.scenario)
    add_arguments(parser)
    name_budgets(parser)
    if command.net:
        add_net_flags(parser, endpoints=command.endpoints)


def register(sub: argparse._SubParsersAction, handlers: dict[str, Handler], only: str | None = None) -> None:
    """Add every service's subcommand; only ``only`` (the one being run) imports its module."""
    for name, command in SERVICES.items():
        if name != only:
            sub.add_parser(name, help=command.help, parents=[verbosity(top=False)])
            continue
        module = importlib.import_module(command.module)
        _service_flags(add_parser(sub, name, command), command, module.add_arguments)
        handlers[name] = module.run


def cmd_models(args: argparse.Namespace, cfg: Config) -> int:
    from common.agent.models import parameter_table

    rows = parameter_table(cfg.model, cfg.env.frame_size, cfg.env.num_actions)
    header = ("model", "head", "state", "cnn", "head params", "total", "synapses")
    if args.json:
        keys = ("model", "head", "state_size", "cnn_params", "head_params", "total_params", "synapses")
        models = [dict(zip(keys, row)) for row in rows]
        write_json(
            args.json, {"scenario": cfg.env.scenario, "num_actions": cfg.env.num_actions, "models": models}
        )
    widths = [max(len(str(r[i])) for r in [header, *rows]) for i in range(len(header))]
    for row in [header, *rows]:
        cells = [str(v).ljust(w) if i < 2 else str(v).rjust(w) for i, (v, w) in enumerate(zip(row, widths))]
        print("  ".join(cells))
    print(f"Scenario {cfg.env.scenario}: {cfg.env.num_actions} actions, one motor neuron / Q output each.")
    print("Trainable parameters only (ncps's frozen sparsity masks and BatchNorm statistics not counted).")
    return 0


def scenario_records() -> list[dict[str, Any]]:
    """``ncpdoom scenarios --json``: the figures of its table, as numbers where they are numbers."""
    from common import scenarios

    out = []
    for s in scenarios.SCENARIOS.values():
        sp = scenarios.spec(s.name)
        out.append(
            {
                "scenario": s.name,
                "actions": list(sp.buttons),
                "episode_timeout_tics": sp.episode_timeout_tics or None,
                "timeout_cap_tics": s.settings.get("env.timeout_tics"),
                "scoring": s.scoring,
                "success": s.success,
                "target": s.target,
                "random_score": s.random_score,
            }
        )
    return out


RANDOM_SOURCE = "docs/results/scenarios/random-policy.json"


def cmd_scenarios(args: argparse.Namespace, cfg: Config) -> int:
    from common import scenarios

    header = ("scenario", "actions (one-hot, from its .cfg)", "limit", "score", "success", "target", "random")
    try:
        rows = scenarios.table()
    except scenarios.ScenarioError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.json:
        write_json(args.json, {"scenarios": scenario_records(), "random_source": RANDOM_SOURCE})
    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(len(header))]
    for row in [header, *rows]:
        print("  ".join(v.ljust(w) for v, w in zip(row, widths)).rstrip())
    print(f"Targets and sources: common/scenarios.py; random: {RANDOM_SOURCE}.")
    print("Train or evaluate on one with --scenario NAME (the same as --set env.scenario=NAME).")
    return 0


def cmd_config(args: argparse.Namespace, cfg: Config) -> int:
    from common.config import config_sources

    overrides = [*args.overrides, *scenario_overrides(args)]
    flags = {"env.scenario": "--scenario"} if getattr(args, "scenario", None) is not None else {}
    sources = config_sources(args.config, overrides, flags=flags)
    if args.json:
        write_json(args.json, {"fields": [{"key": k, "value": v, "source": src} for k, v, src in sources]})
    rows = [(k, json.dumps(v), src) for k, v, src in sources]
    width = max(len(k) for k, _, _ in rows)
    vwidth = min(40, max(len(v) for _, v, _ in rows))
    for key, value, source in rows:
        print(f"{key:<{width}}  {value:<{vwidth}}  {source}")
    return 0


def cmd_serial(args: argparse.Namespace, cfg: Config) -> int:
    from common.learning.serial import SerialTrainer
    from common.rundir import EXIT_LOCKED, RunDirLock, RunDirLocked

    lock = RunDirLock(args.run_dir, "ncpdoom serial") if args.run_dir else None
    try:
        if lock is not None:
            lock.acquire()  # it writes a checkpoint there: one writer per run directory
    except RunDirLocked as exc:
        print(f"ncpdoom serial: {exc}; give it another --run-dir", file=sys.stderr)
        return EXIT_LOCKED
    try:
        result = SerialTrainer(cfg, run_dir=args.run_dir, progress=True).run(
            max_steps=args.max_env_steps, max_minutes=args.max_minutes, until_score=args.until_score
        )
    finally:
        if lock is not None:
            lock.release()
    print(result.describe())
    return 0


def installed_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("ncpdoom")
    except PackageNotFoundError:  # run from a source tree that was never installed
        return "(not installed)"


def build_parser(command: str | None = None) -> tuple[argparse.ArgumentParser, dict[str, Handler]]:
    """The parser; ``command`` (the subcommand about to run) is the only service module imported."""
    parser = argparse.ArgumentParser(
        prog="ncpdoom",
        description="Train and study Neural Circuit Policy agents on ViZDoom, distributed over Zenoh.",
        parents=[verbosity(top=True)],
        formatter_class=HelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"ncpdoom {installed_version()}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    handlers: dict[str, Handler] = {}

    p = add_parser(
        sub,
        "models",
        Command(
            "",
            "trainable parameter counts per model (the paper's Table 3)",
            "Print the trainable parameters of every model's CNN and head (the paper's Table 3).",
            "ncpdoom models",
        ),
    )
    add_config_flags(p)
    add_json_flag(p, "the table")
    handlers["models"] = cmd_models

    p = add_parser(
        sub,
        "scenarios",
        Command(
            "",
            "ViZDoom's standard scenarios: actions, limits, scoring, targets",
            "Print one row per standard ViZDoom scenario: its actions and episode limit read from its own "
            ".cfg, how it is scored, what counts as success, a target score and the random policy's score.",
            "ncpdoom scenarios",
        ),
    )
    add_config_flags(p)
    add_json_flag(p, "the table")
    handlers["scenarios"] = cmd_scenarios

    p = add_parser(
        sub,
        "serial",
        Command(
            "",
            "train in one process (debugging; shares every line of the core)",
            "Train in one process, without Zenoh: the same actor, replay and learner code as the "
            "service, for debugging.",
            "ncpdoom serial --model ncp --max-minutes 5 --run-dir runs/serial",
        ),
    )
    add_config_flags(p)
    p.add_argument("--model", choices=MODEL_NAMES, help="recurrent head (unset: model.name)")
    p.add_argument("--run-dir", default=None, help="write checkpoints and config here")
    p.add_argument(
        "--max-env-steps",
        type=int,
        default=None,
        metavar="N",
        help="stop after N environment steps in all (every env of the process counted)",
    )
    p.add_argument("--max-minutes", type=float, default=None, help="stop after this many wall minutes")
    p.add_argument("--until-score", type=float, default=None, help="stop once the greedy score reaches it")
    add_alias(p, "--steps", "--max-env-steps")
    name_budgets(p)
    handlers["serial"] = cmd_serial

    p = add_parser(
        sub,
        "config",
        Command(
            "",
            "show the resolved config, each field with where its value came from",
            "Print the configuration every process would run with, after the file, the NCPDOOM__ "
            "environment variables and --set overrides, with the source of each field.",
            "ncpdoom config show --config deploy/ncpdoom.toml --set learn.lr=3e-4",
        ),
    )
    p.add_argument("action", choices=("show",), help="show: print every field, its value and its source")
    add_config_flags(p)
    add_json_flag(p, "every field, its value and its source")
    handlers["config"] = cmd_config

    register(sub, handlers, only=command)
    return parser, handlers


# The services that read net.user's password before anything else. Not the router (it needs one only to
# connect to other routers, and says so itself), not health (an unreadable one is "unhealthy", exit 1).
LOGIN_FIRST = frozenset({"learner", "actor", "monitor", "infer", "watch"})


def check_login_first(command: str, cfg: Config) -> None:
    """For the services of :data:`LOGIN_FIRST`, read the password before they do anything else (load a
    model, start games): an unreadable one is then their only output. :class:`SecretError` if so."""
    if command in LOGIN_FIRST and cfg.net.user is not None:
        check_login(cfg.net)


def bootstrap(command: str, handler: Handler, args: argparse.Namespace, who: str) -> int:
    """Run one parsed command: logging, its configuration, then ``handler(args, cfg)``; its exit status.

    ``who`` starts every line this prints (``ncpdoom learner``, or ``learner`` on its own)."""
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.WARNING if args.quiet else logging.INFO,
        format=f"%(asctime)s %(levelname)s {command}[%(process)d] %(name)s: %(message)s",
    )
    try:
        cfg = config_from_args(args)
    except ConfigError as exc:
        print(f"{who}: {exc}", file=sys.stderr)
        return 2
    try:
        check_login_first(command, cfg)
        # until the service's own stop handler (procs.stop_event) replaces it; with --json -, stdout
        # holds the JSON alone
        with sigterm_as_interrupt(), json_on_stdout(getattr(args, "json", None)):
            return handler(args, cfg)
    except BusError as exc:  # one line, no traceback: a restart policy may print it again and again
        print(f"{who}: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt as exc:  # Ctrl-C, or SIGTERM before a service's own handler is in place
        return interrupted_exit_code(exc)
    except ModuleNotFoundError as exc:
        if exc.name in ("torch", "ncps"):
            print(
                f"{who}: needs {exc.name}; install the training extra: pip install 'ncpdoom[train]'",
                file=sys.stderr,
            )
            return 2
        raise


def main(argv: Sequence[str] | None = None) -> int:
    """``ncpdoom [-v|-q] COMMAND [-v|-q] ...``."""
    argv = list(sys.argv[1:] if argv is None else argv)
    command = next((a for a in argv if not a.startswith("-")), None)
    parser, handlers = build_parser(command)
    args = parser.parse_args(argv)
    return bootstrap(args.command, handlers[args.command], args, f"ncpdoom {args.command}")


def service_main(
    name: str, add_arguments: AddArguments, run: Handler, argv: Sequence[str] | None = None
) -> int:
    """``python -m services.<name> [-v] [--config F] [--set K=V] [net flags] ...``: one service on its own,
    with the same flags and help as ``ncpdoom <name>``."""
    return bootstrap(name, run, service_parser(name, add_arguments).parse_args(argv), name)


def service_parser(name: str, add_arguments: AddArguments) -> argparse.ArgumentParser:
    """The parser of ``python -m services.<name>``: ``ncpdoom <name>``'s, with ``-v`` of its own."""
    texts = _texts(SERVICES[name])
    texts.pop("help")
    parser = argparse.ArgumentParser(
        prog=f"python -m services.{name}", parents=[verbosity(top=True)], **texts
    )
    _service_flags(parser, SERVICES[name], add_arguments)
    return parser


if __name__ == "__main__":
    sys.exit(main())
