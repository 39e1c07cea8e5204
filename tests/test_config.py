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
