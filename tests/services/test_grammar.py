"""One grammar for every command, checked on the real parser tree of services/cli.py: a report is
``--json FILE`` (``-``: stdout), a budget ``--max-minutes``/``--max-updates``/``--max-env-steps``, a
target ``--until-score``; ``-v`` before or after the subcommand; every visible option has help and no
default typed by hand; the old spellings hidden but still parsed to the same destination. Then the
listings' ``--json -`` run for real and print JSON with the figures of their text."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import warnings
from pathlib import Path

import pytest

from services.cli import SERVICES, build_parser
from services.flags import BUDGETS, STDOUT

REPO = Path(__file__).resolve().parents[2]
NAMES = ["models", "scenarios", "serial", "config", *SERVICES]
# The commands that write a report; watch's --json may still be given without FILE (its old switch).
REPORTS = {"models", "scenarios", "config", "eval", "bench", "watch", "actor", "infer", "health", "compare"}
# (command, old spelling, new spelling): each old one hidden, parsed to the new one's destination.
ALIASES = [
    ("compare", "--budget-minutes", "--max-minutes"),
    ("compare", "--budget-updates", "--max-updates"),
    ("bench", "--score", "--until-score"),
    ("serial", "--steps", "--max-env-steps"),
    ("actor", "--max-steps", "--max-env-steps"),
    ("actor", "--report", "--json"),
    ("bench", "--steps", "--max-env-steps"),
    ("infer", "--report", "--json"),
]
OLD = {"--budget-minutes", "--budget-updates", "--score", "--report", "--steps", "--max-steps"}
# The arguments a subcommand needs to parse at all.
REQUIRED = {
    "config": ["show"],
    "bench": ["ltc"],
    "health": ["--role", "learner"],
    "compare": ["--out", "x"],
    "explain": ["--checkpoint", "c.pt", "--out", "x"],
}
# Flags only where they act.
NO_SCENARIO = {"router", "health", "watch"}
NO_ZENOH = {"compare", "explain", "models", "scenarios", "serial", "config"}
NO_ENDPOINTS = {"up", "bench"}


def top_and_sub(name: str) -> tuple[argparse.ArgumentParser, argparse.ArgumentParser]:
    parser, _ = build_parser(name)
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return parser, sub.choices[name]


def visible(parser: argparse.ArgumentParser) -> list[argparse.Action]:
    return [a for a in parser._actions if a.option_strings and a.help != argparse.SUPPRESS]


def flags_of(parser: argparse.ArgumentParser, hidden: bool = False) -> set[str]:
    actions = parser._actions if hidden else visible(parser)
    return {flag for a in actions for flag in a.option_strings}


def parse(name: str, *argv: str) -> argparse.Namespace:
    parser, _ = top_and_sub(name)
    return parser.parse_args([name, *REQUIRED.get(name, []), *argv])


@pytest.mark.parametrize("name", NAMES)
def test_every_visible_option_has_help_and_no_default_typed_by_hand(name: str) -> None:
    _, sub = top_and_sub(name)
    for action in sub._actions:
        if action.help == argparse.SUPPRESS:
            continue
        assert action.help, f"{name} {action.option_strings or action.dest}: no help"
        assert "(default" not in action.help.lower(), f"{name} {action.option_strings}: {action.help!r}"
    # the parser itself prints the defaults it has
    text = sub.format_help()
    for action in visible(sub):
        if isinstance(action.default, (int, float, str)) and action.default not in (False, argparse.SUPPRESS):
            assert f"(default: {action.default})" in " ".join(text.split()), (name, action.option_strings)


@pytest.mark.parametrize("name", NAMES)
def test_reports_are_json_file_and_no_old_spelling_shows(name: str) -> None:
    _, sub = top_and_sub(name)
    shown = flags_of(sub)
    assert not shown & OLD, f"{name} shows {shown & OLD}"
    assert not {f for f in shown if f.startswith("--budget")}
    assert ("--json" in shown) == (name in REPORTS), name
    if name in REPORTS:
        action = sub._option_string_actions["--json"]
        assert action.metavar == "FILE" and action.dest == "json"
        assert action.nargs == ("?" if name == "watch" else None)
        assert "'-': stdout" in (action.help or "")
        assert parse(name, "--json", STDOUT).json == STDOUT
        assert parse(name, "--json", "out.json").json == "out.json"
        assert parse(name).json is None


@pytest.mark.parametrize("name", NAMES)
def test_budgets_and_targets_have_one_spelling(name: str) -> None:
    _, sub = top_and_sub(name)
    for action in visible(sub):
        for flag in action.option_strings:
            words = (action.help or "").lower()
            if flag.startswith("--max-") and flag != "--max-age":
                assert flag in ("--max-minutes", "--max-updates", "--max-env-steps"), (name, flag)
            if flag in BUDGETS:
                assert action.metavar == BUDGETS[flag], (name, flag, action.metavar)
            assert flag not in ("--until", "--target", "--score"), (name, flag)
            if "score to reach" in words or "score reaches" in words:
                assert flag == "--until-score", (name, flag)


@pytest.mark.parametrize("name", NAMES)
def test_verbose_and_quiet_parse_before_and_after_the_subcommand(name: str) -> None:
    parser, _ = top_and_sub(name)
    rest = REQUIRED.get(name, [])
    assert parser.parse_args([name, *rest]).verbose is False
    assert parser.parse_args(["-v", name, *rest]).verbose is True  # not undone by the subcommand
    assert parser.parse_args([name, "-v", *rest]).verbose is True
    assert parser.parse_args([name, *rest, "--verbose"]).verbose is True
    assert parser.parse_args([name, *rest]).quiet is False
    assert parser.parse_args(["-q", name, *rest]).quiet is True
    assert parser.parse_args([name, *rest, "--quiet"]).quiet is True


@pytest.mark.parametrize(("name", "old", "new"), ALIASES)
def test_an_old_spelling_is_hidden_but_parses_to_the_new_destination(name: str, old: str, new: str) -> None:
    _, sub = top_and_sub(name)
    assert old not in flags_of(sub) and new in flags_of(sub)
    assert old not in sub.format_help()
    action = sub._option_string_actions[new]
    value = "7"
    with pytest.warns(DeprecationWarning, match=new):
        via_old = parse(name, old, value)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the new spelling says nothing
        via_new = parse(name, new, value)
    convert = action.type if callable(action.type) else str
    assert getattr(via_old, action.dest) == getattr(via_new, action.dest) == convert(value)


def test_watch_json_alone_is_still_stdout() -> None:
    with pytest.warns(DeprecationWarning, match="--json -"):
        args = parse("watch", "--json", "--once")
    assert args.json == STDOUT and args.once


@pytest.mark.parametrize("name", NAMES)
def test_flags_only_where_they_act(name: str) -> None:
    _, sub = top_and_sub(name)
    shown = flags_of(sub, hidden=True)
    assert ("--scenario" in shown) == (name not in NO_SCENARIO), name
    assert ("--run" in shown) == (name not in NO_ZENOH), name
    assert ("--connect" in shown) == ("--listen" in shown) == (name not in NO_ZENOH | NO_ENDPOINTS), name


def ncpdoom(*argv: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "services.cli", *argv], cwd=REPO, capture_output=True, text=True, timeout=300
    )


def test_scenarios_json_on_stdout_has_the_figures_of_the_table() -> None:
    text, out = ncpdoom("scenarios"), ncpdoom("scenarios", "--json", "-")
    assert text.returncode == out.returncode == 0, out.stderr
    rows = json.loads(out.stdout)["scenarios"]
    assert out.stderr.startswith(text.stdout)  # the table moved to stderr, the same
    basic = next(r for r in rows if r["scenario"] == "basic")
    assert isinstance(basic["random_score"], float) and isinstance(basic["target"], float)
    for row in rows:
        line = next(ln for ln in text.stdout.splitlines() if ln.split()[0] == row["scenario"])
        assert f"{row['target']:g}" in line.split() and f"{row['random_score']:g}" in line.split()


def test_config_show_json_on_stdout_names_each_source(tmp_path: Path) -> None:
    argv = ["--set", "learn.lr=0.0005", "--scenario", "defend_the_center", "--json", "-"]
    out = ncpdoom("config", "show", *argv)
    assert out.returncode == 0, out.stderr
    fields = {f["key"]: f for f in json.loads(out.stdout)["fields"]}
    assert fields["learn.lr"]["value"] == 0.0005 and fields["learn.lr"]["source"] == "--set"
    scenario = {"key": "env.scenario", "value": "defend_the_center", "source": "--scenario"}
    assert fields["env.scenario"] == scenario
    # to a file, and the text still on stdout
    path = tmp_path / "sub" / "config.json"
    again = ncpdoom("config", "show", "--json", str(path))
    assert again.returncode == 0 and "learn.lr" in again.stdout
    assert json.loads(path.read_text())["fields"]


def test_models_json_on_stdout_counts_the_parameters_of_the_table() -> None:
    out = ncpdoom("models", "--json", "-", "-v")
    assert out.returncode == 0, out.stderr
    got = json.loads(out.stdout)
    models = {m["model"]: m for m in got["models"]}
    assert set(models) == {"ncp", "cfc", "lstm", "gru", "rnn", "rowwise"}
    for m in models.values():
        assert m["total_params"] == m["cnn_params"] + m["head_params"] > 0
        line = next(ln for ln in out.stderr.splitlines() if ln.split()[:1] == [m["model"]])
        assert str(m["total_params"]) in line.split()


def test_an_old_spelling_still_runs_and_says_so(tmp_path: Path) -> None:
    """``serial --steps`` (now --max-env-steps) in a real run: the same budget, and one line says so."""
    old = ncpdoom("serial", "--steps", "16", "--run-dir", str(tmp_path / "old"))
    new = ncpdoom("serial", "--max-env-steps", "16", "--run-dir", str(tmp_path / "new"))
    assert old.returncode == new.returncode == 0, old.stderr + new.stderr
    assert "16 env steps" in old.stdout and "16 env steps" in new.stdout
    assert "--steps is deprecated" in old.stderr and "use --max-env-steps" in old.stderr
    assert "deprecated" not in new.stderr
    bad = ncpdoom("bench", "--score", "70", "nonesuch")  # an alias keeps its type and says it is old
    assert bad.returncode == 2 and "--score is deprecated" in bad.stderr and "use --until-score" in bad.stderr


def test_health_json_says_unhealthy_when_no_router_answers(tmp_path: Path) -> None:
    from services.bus import free_tcp_endpoint

    path = tmp_path / "health.json"
    argv = ["--role", "learner", "--timeout", "1", "--connect", free_tcp_endpoint(), "-q", f"--json={path}"]
    out = ncpdoom("health", *argv)
    assert out.returncode == 1 and out.stdout == ""
    got = json.loads(path.read_text())
    assert got["healthy"] is False and got["role"] == "learner" and got["beating"] == []
    assert got["message"].startswith("unhealthy:")


def test_watch_json_file_holds_one_object_a_line_and_the_text_stays(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from common.metrics import run_metrics
    from common.wire import codec
    from services import watch

    path = tmp_path / "summaries.jsonl"
    path.write_text("left from before\n")
    printer = watch.Printer(json_out=str(path))
    metrics = run_metrics.RunMetrics("r", 10, start_time=100.0)
    built = [metrics.build_summary(t) for t in (101.0, 102.0)]
    for summary in built:
        got = printer.decode(codec.encode_summary(summary))
        assert got is not None and printer.show(got)
    lines = path.read_text().splitlines()
    assert [json.loads(line)["time"] for line in lines] == [s["time"] for s in built]
    assert capsys.readouterr().out == "".join(run_metrics.format_line(s) + "\n" for s in built)
