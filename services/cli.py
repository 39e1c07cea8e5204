"""The ``ncpdoom`` command: one entry point, one subcommand per job."""

from __future__ import annotations

import argparse
import json
import logging
import sys
from collections.abc import Callable, Sequence

from common.config import MODEL_NAMES, Config, ConfigError, load_config

Handler = Callable[[argparse.Namespace, Config], int]


def add_config_flags(parser: argparse.ArgumentParser) -> None:
    """Flags every subcommand shares: a config file and dotted overrides."""
    parser.add_argument("--config", metavar="FILE", help="TOML or JSON config file")
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="SECTION.FIELD=VALUE",
        help="override one config field (repeatable), e.g. --set learn.lr=3e-4",
    )
    parser.add_argument(
        "--scenario",
        metavar="NAME",
        default=None,
        help="ViZDoom scenario (`ncpdoom scenarios`), the same as --set env.scenario=NAME",
    )


def scenario_overrides(args: argparse.Namespace) -> list[str]:
    """``--scenario NAME`` as the override it stands for (after the --set ones: it wins over them)."""
    name = getattr(args, "scenario", None)
    return [] if name is None else [f"env.scenario={name}"]


def cmd_models(args: argparse.Namespace, cfg: Config) -> int:
    from common.agent.models import parameter_table

    rows = parameter_table(cfg.model, cfg.env.frame_size, cfg.env.num_actions)
    header = ("model", "head", "state", "cnn", "head params", "total", "synapses")
    widths = [max(len(str(r[i])) for r in [header, *rows]) for i in range(len(header))]
    for row in [header, *rows]:
        cells = [str(v).ljust(w) if i < 2 else str(v).rjust(w) for i, (v, w) in enumerate(zip(row, widths))]
        print("  ".join(cells))
    print(f"Scenario {cfg.env.scenario}: {cfg.env.num_actions} actions, one motor neuron / Q output each.")
    print("Trainable parameters only (ncps's frozen sparsity masks and BatchNorm statistics not counted).")
    return 0


def cmd_scenarios(args: argparse.Namespace, cfg: Config) -> int:
    from common import scenarios

    header = ("scenario", "actions (one-hot, from its .cfg)", "limit", "score", "success", "target", "random")
    try:
        rows = scenarios.table()
    except scenarios.ScenarioError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(len(header))]
    for row in [header, *rows]:
        print("  ".join(v.ljust(w) for v, w in zip(row, widths)).rstrip())
    print("Targets and sources: common/scenarios.py; random: docs/results/scenarios/random-policy.json.")
    print("Train or evaluate on one with --scenario NAME (the same as --set env.scenario=NAME).")
    return 0


def cmd_config(args: argparse.Namespace, cfg: Config) -> int:
    from common.config import config_sources

    overrides = [*args.overrides, *scenario_overrides(args)]
    flags = {"env.scenario": "--scenario"} if getattr(args, "scenario", None) is not None else {}
    rows = [(k, json.dumps(v), src) for k, v, src in config_sources(args.config, overrides, flags=flags)]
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
            max_steps=args.steps, max_minutes=args.max_minutes, until_score=args.until_score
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
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    parser.add_argument("--version", action="version", version=f"ncpdoom {installed_version()}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    handlers: dict[str, Handler] = {}

    from services import commands

    p = commands.add_parser(
        sub,
        "models",
        commands.Command(
            "",
            "trainable parameter counts per model (the paper's Table 3)",
            "Print the trainable parameters of every model's CNN and head (the paper's Table 3).",
            "ncpdoom models",
        ),
    )
    add_config_flags(p)
    handlers["models"] = cmd_models

    p = commands.add_parser(
        sub,
        "scenarios",
        commands.Command(
            "",
            "ViZDoom's standard scenarios: actions, limits, scoring, targets",
            "Print one row per standard ViZDoom scenario: its actions and episode limit read from its own "
            ".cfg, how it is scored, what counts as success, a target score and the random policy's score.",
            "ncpdoom scenarios",
        ),
    )
    add_config_flags(p)
    handlers["scenarios"] = cmd_scenarios

    p = commands.add_parser(
        sub,
        "serial",
        commands.Command(
            "",
            "train in one process (debugging; shares every line of the core)",
            "Train in one process, without Zenoh: the same actor, replay and learner code as the "
            "service, for debugging.",
            "ncpdoom serial --model ncp --max-minutes 5 --run-dir runs/serial",
        ),
    )
    add_config_flags(p)
    p.add_argument("--model", choices=MODEL_NAMES)
    p.add_argument("--run-dir", default=None, help="write checkpoints and config here")
    p.add_argument("--steps", type=int, default=None, help="stop after this many environment steps")
    p.add_argument("--max-minutes", type=float, default=None, help="stop after this wall time")
    p.add_argument("--until-score", type=float, default=None, help="stop once the greedy score reaches it")
    handlers["serial"] = cmd_serial

    p = commands.add_parser(
        sub,
        "config",
        commands.Command(
            "",
            "show the resolved config, each field with where its value came from",
            "Print the configuration every process would run with, after the file, the NCPDOOM__ "
            "environment variables and --set overrides, with the source of each field.",
            "ncpdoom config show --config deploy/ncpdoom.toml --set learn.lr=3e-4",
        ),
    )
    p.add_argument("action", choices=("show",), help="show: print every field, its value and its source")
    add_config_flags(p)
    handlers["config"] = cmd_config

    commands.register(sub, handlers, add_config_flags, only=command)
    return parser, handlers


def config_from_args(args: argparse.Namespace) -> Config:
    from services.bus import net_overrides

    overrides = [*getattr(args, "overrides", []), *scenario_overrides(args), *net_overrides(args)]
    if getattr(args, "model", None):
        overrides.append(f"model.name={args.model}")
    return load_config(getattr(args, "config", None), overrides)


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    command = next((a for a in argv if not a.startswith("-")), None)
    parser, handlers = build_parser(command)
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    try:
        cfg = config_from_args(args)
    except ConfigError as exc:
        print(f"ncpdoom: {exc}", file=sys.stderr)
        return 2
    from services.bus import BusError, check_login_first
    from services.procs import interrupted_exit_code, sigterm_as_interrupt

    try:
        check_login_first(args.command, cfg)
        with sigterm_as_interrupt():
            return handlers[args.command](args, cfg)
    except BusError as exc:  # one line, no traceback: a restart policy may print it again and again
        print(f"ncpdoom {args.command}: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt as exc:  # Ctrl-C, or SIGTERM before a service's own handler is in place
        return interrupted_exit_code(exc)
    except ModuleNotFoundError as exc:
        if exc.name in ("torch", "ncps"):
            print(
                f"ncpdoom {args.command}: needs {exc.name}; install the training extra: "
                "pip install 'ncpdoom[train]'",
                file=sys.stderr,
            )
            return 2
        raise


if __name__ == "__main__":
    sys.exit(main())
