import re

import pytest

from common.config import Config, ConfigError, load_config


def test_defaults_validate() -> None:
    cfg = load_config(environ={})
    assert isinstance(cfg, Config)
    assert cfg.model.name == "ncp" and cfg.env.frame_size == 85


def test_file_env_and_overrides_in_priority_order(tmp_path) -> None:
    path = tmp_path / "c.toml"
    path.write_text("[learn]\nlr = 0.1\nbatch_size = 8\n[env]\nframe_skip = 2\n")
    env = {"NCPDOOM__LEARN__LR": "0.2", "NCPDOOM__ENV__FRAME_SKIP": "3", "OTHER": "x"}
    cfg = load_config(path, ["learn.lr=0.3"], environ=env)
    assert cfg.learn.lr == 0.3  # override beats environment beats file
    assert cfg.env.frame_skip == 3
    assert cfg.learn.batch_size == 8


def test_bad_value_names_the_field() -> None:
    with pytest.raises(ConfigError, match=r"env\.frame_skip.*greater than or equal to 1.*got 0"):
        load_config(overrides=["env.frame_skip=0"], environ={})
    with pytest.raises(ConfigError, match=r"model\.name"):
        load_config(overrides={"model.name": "transformer"}, environ={})
    with pytest.raises(ConfigError, match=r"learn\.no_such_field"):
        load_config(overrides=["learn.no_such_field=1"], environ={})


def test_cross_field_check() -> None:
    with pytest.raises(ConfigError, match="burn_in"):
        load_config(overrides=["replay.burn_in=16", "replay.seq_len=16"], environ={})


def test_missing_and_broken_files(tmp_path) -> None:
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(tmp_path / "nope.toml", environ={})
    bad = tmp_path / "bad.toml"
    bad.write_text("[learn\n")
    with pytest.raises(ConfigError, match="does not parse"):
        load_config(bad, environ={})


def test_round_trip_through_json(tmp_path) -> None:
    cfg = load_config(overrides=["model.name=gru", "net.run=exp1"], environ={})
    cfg.save(tmp_path / "config.json")
    again = load_config(tmp_path / "config.json", environ={})
    assert again == cfg


def test_config_show_names_the_source_of_every_field(tmp_path, capsys) -> None:
    from common.config import config_sources
    from services.cli import main

    toml = tmp_path / "c.toml"
    toml.write_text("[learn]\nthreads = 2\nlr = 5e-4\n")
    env = {"NCPDOOM__LEARN__GAMMA": "0.9", "NCPDOOM__NET__USER": "viewer", "NCPDOOM__NET__PASSWORD": "s3cret"}
    rows = {k: (v, src) for k, v, src in config_sources(toml, ["learn.lr=3e-4"], env)}
    assert rows["learn.lr"] == (3e-4, "--set")  # --set wins over the file
    assert rows["learn.threads"] == (2, str(toml))
    assert rows["learn.gamma"] == (0.9, "NCPDOOM__LEARN__GAMMA")
    assert rows["learn.batch_size"] == (16, "default")
    assert "net.password" not in rows  # never shown, wherever it came from
    assert main(["config", "show", "--config", str(toml), "--set", "env.frame_skip=2"]) == 0
    out = capsys.readouterr().out
    assert re.search(r"^env\.frame_skip\s+2\s+--set$", out, re.M) and "s3cret" not in out


# -- the scenario and its settings layer -------------------------------------------------------------


def test_an_unknown_scenario_is_refused_naming_the_known_ones() -> None:
    known = r"env\.scenario: .*unknown scenario 'nope'; known: basic, defend_the_center"
    with pytest.raises(ConfigError, match=known):
        load_config(overrides=["env.scenario=nope"], environ={})


def test_the_scenario_settings_sit_between_the_defaults_and_the_file(tmp_path, monkeypatch) -> None:
    from dataclasses import replace

    from common import scenarios

    # a learning setting as the lead engineer would add one, to a real scenario's entry
    settings = {"env.timeout_tics": 2100, "learn.gamma": 0.99}
    entry = replace(scenarios.SCENARIOS["take_cover"], settings=settings)
    monkeypatch.setitem(scenarios.SCENARIOS, "take_cover", entry)
    cfg = load_config(overrides=["env.scenario=take_cover"], environ={})
    assert cfg.env.timeout_tics == 2100 and cfg.learn.gamma == 0.99  # the layer over the defaults
    toml = tmp_path / "c.toml"
    toml.write_text('[env]\nscenario = "take_cover"\n[learn]\ngamma = 0.9\n')
    assert load_config(toml, environ={}).learn.gamma == 0.9  # the file beats the layer
    env = {"NCPDOOM__LEARN__GAMMA": "0.8"}
    assert load_config(toml, environ=env).learn.gamma == 0.8  # the environment too
    assert load_config(toml, ["learn.gamma=0.7"], environ=env).learn.gamma == 0.7  # and --set
    # the layer follows the resolved scenario, wherever it was chosen
    assert load_config(environ={"NCPDOOM__ENV__SCENARIO": "take_cover"}).learn.gamma == 0.99
    assert load_config(toml, ["env.scenario=basic"], environ={}).env.timeout_tics == 300
    assert load_config(environ={}).learn.gamma == 0.97  # basic: no layer


def test_config_show_names_the_scenario_as_a_source(capsys) -> None:
    from common.config import config_sources
    from services.cli import main

    rows = {k: (v, src) for k, v, src in config_sources(None, ["env.scenario=defend_the_line"], {})}
    assert rows["env.timeout_tics"] == (2100, "scenario defend_the_line")
    assert rows["env.scenario"] == ("defend_the_line", "--set")
    rows = {k: (v, src) for k, v, src in config_sources(None, ["env.scenario=health_gathering"], {})}
    assert rows["env.timeout_tics"] == (2100, "health_gathering.cfg")
    assert main(["config", "show", "--scenario", "take_cover"]) == 0
    out = capsys.readouterr().out
    assert re.search(r"^env\.timeout_tics\s+2100\s+scenario take_cover$", out, re.M)
    assert re.search(r'^env\.scenario\s+"take_cover"\s+--scenario$', out, re.M)


def test_the_scenario_flag_is_the_same_as_its_override() -> None:
    from services.cli import build_parser, config_from_args

    def resolve(argv: list[str]) -> Config:
        parser, _ = build_parser(argv[0])
        return config_from_args(parser.parse_args(argv))

    for command in ("up", "serial", "eval", "compare", "explain", "bench"):
        extra = {"explain": ["--checkpoint", "x.pt", "--out", "d"], "compare": ["--out", "d"]}
        base = [command, *extra.get(command, ["solve"] if command == "bench" else [])]
        flag = resolve([*base, "--scenario", "defend_the_center"])
        override = resolve([*base, "--set", "env.scenario=defend_the_center"])
        assert flag == override and flag.env.scenario == "defend_the_center", command
        assert flag.env.timeout_tics == 2100 and flag.env.num_actions == 3
    with pytest.raises(ConfigError, match="unknown scenario 'nope'"):
        resolve(["serial", "--scenario", "nope"])


def test_up_hands_the_scenario_to_its_children(tmp_path) -> None:
    from services.cli import build_parser, config_from_args
    from services.up import plan

    parser, _ = build_parser("up")
    args = parser.parse_args(["up", "--scenario", "take_cover", "--actors", "2", "--run-dir", str(tmp_path)])
    cfg = config_from_args(args)
    path = tmp_path / "up-config.json"
    cfg.save(path)  # what `up` does before it starts them
    children = plan(args, cfg, path, tmp_path)
    for child in children:  # the router too: its maximum message size follows from the config
        assert child.argv[child.argv.index("--config") + 1] == str(path), child.name
    again = load_config(path, environ={})  # what each child resolves
    assert again.env.scenario == "take_cover" and again.env.timeout_tics == 2100 and again == cfg


@pytest.mark.parametrize(
    ("extra", "lowest", "in_file"),
    [
        ([], True, (0, False)),
        (["--set", "actor.nice=4"], False, (4, False)),
        (["--set", "actor.idle_priority=false"], False, (0, False)),
    ],
)
def test_up_starts_its_actors_at_the_lowest_priority_unless_the_config_sets_one(
    tmp_path, extra: list[str], lowest: bool, in_file: tuple[int, bool]
) -> None:
    """On one machine the learner sets the pace: `up` runs the actors (eval actor included) at nice 19
    and SCHED_IDLE; a user's actor.nice or actor.idle_priority is left to the config file, which every
    child reads."""
    from services.cli import build_parser, config_from_args
    from services.up import plan

    parser, _ = build_parser("up")
    args = parser.parse_args(["up", "--actors", "2", "--eval-actor", "--run-dir", str(tmp_path), *extra])
    cfg = config_from_args(args)
    path = tmp_path / "up-config.json"
    cfg.save(path)
    for child in plan(args, cfg, path, tmp_path):
        sets = [child.argv[i + 1] for i, a in enumerate(child.argv) if a == "--set"]
        expected = ["actor.nice=19", "actor.idle_priority=true"] if child.role == "actor" and lowest else []
        assert sets == expected, child.name
    own = load_config(path, environ={}).actor
    assert (own.nice, own.idle_priority) == in_file
