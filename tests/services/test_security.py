"""Security: user/password login and access control on the router, secrets kept out of the
repository, the command lines and the saved configs.

* ``net.user`` / ``net.password_file`` / ``NCPDOOM__NET__PASSWORD``: where a password may come from, and
  where it may not (a config file, a ``--set``), and that no dump of the config holds it;
* services/security.py's rules are exactly the access_control block of deploy/zenoh.json5;
* ``ncpdoom up --secure``: fresh per-role passwords in RUN_DIR/secrets (0600), the router started with
  them and the rules, each child logged in with its own role's file only, and the whole service training;
  against it, clients without credentials or with wrong ones cannot connect at all, a client without the
  learner's credentials cannot get weights to the actors (its puts on ``ai/**`` are dropped, its fake
  weights queryable never answers an actor), and every role may read the summary.
"""

from __future__ import annotations

import contextlib
import json
import re
import stat
import time
from collections.abc import Iterator
from pathlib import Path

import msgpack
import pytest
import zenoh
from helpers import UpProcess, cheap, ending, set_args
from processes import REPO, Collector, child_env

from common.config import ConfigError, NetConfig, load_config
from common.wire import codec, keys
from services import bus, router, security

RUN = "sec"
CHEAP = cheap(RUN)
FORGED = 10**9  # the version of every forged weights message: far ahead of anything the learner publishes


# ------------------------------------------------------------------------------------- config


def test_credentials_come_from_a_file_or_the_environment(tmp_path: Path) -> None:
    secret = tmp_path / "actor.password"
    secret.write_text("s3cr3t-Pa55\n")
    cfg = load_config(overrides=["net.user=actor", f"net.password_file={secret}"], environ={})
    assert cfg.net.credentials() == ("actor", "s3cr3t-Pa55")
    env = {"NCPDOOM__NET__USER": "viewer", "NCPDOOM__NET__PASSWORD": "0123"}  # digits stay a string
    cfg_env = load_config(environ=env)
    assert cfg_env.net.credentials() == ("viewer", "0123")
    for c in (cfg, cfg_env):  # no dump, repr or saved file holds the secret
        c.save(tmp_path / "config.json")
        text = f"{c.to_dict()} {c!r} {c.net} {(tmp_path / 'config.json').read_text()}"
        assert "s3cr3t" not in text and "0123" not in text
    assert "password" not in cfg_env.to_dict()["net"] and NetConfig().credentials() is None


def test_a_password_is_never_taken_from_a_config_file_or_the_command_line(tmp_path: Path) -> None:
    toml = tmp_path / "ncpdoom.toml"
    toml.write_text('[net]\nuser = "actor"\npassword = "in-the-repo"\n')
    with pytest.raises(ConfigError, match="only from the environment"):
        load_config(toml, environ={})
    with pytest.raises(ConfigError, match="only from the environment"):
        load_config(overrides=["net.user=actor", "net.password=on-the-command-line"], environ={})
    with pytest.raises(ConfigError, match=r"needs net\.password_file"):
        load_config(overrides=["net.user=actor"], environ={})
    with pytest.raises(ConfigError, match=r"needs net\.user"):
        load_config(environ={"NCPDOOM__NET__PASSWORD": "x"})
    with pytest.raises(ConfigError, match="not both"):
        load_config(overrides=["net.user=a", "net.password_file=f"], environ={"NCPDOOM__NET__PASSWORD": "x"})
    missing = load_config(overrides=["net.user=actor", f"net.password_file={tmp_path / 'none'}"], environ={})
    with pytest.raises(ConfigError, match="cannot be read"):
        missing.net.credentials()
    (tmp_path / "empty").write_text("\n")
    empty = load_config(overrides=["net.user=actor", f"net.password_file={tmp_path / 'empty'}"], environ={})
    with pytest.raises(bus.BusError, match="non-empty line"):
        bus.open_session(empty.net)
    # The repository's own config files hold no secret at all.
    files = [p for p in REPO.glob("deploy/**/*") if p.is_file()]
    for path in [*files, *REPO.glob("*.yml"), *REPO.glob("common/*.toml")]:
        values = re.findall(r"password[ \t]*[=:][ \t]*([^\s,}]+)", path.read_text(), re.IGNORECASE)
        # A compose secret's name is no value, nor a path into the git-ignored secrets/ folder.
        assert all(v == "null" or v.strip('"').startswith("secrets/") for v in values), (path, values)


def test_the_rules_are_one_definition_with_the_compose_router_config() -> None:
    conf = zenoh.Config.from_file(str(REPO / "deploy" / "zenoh.json5"))
    shipped = json.loads(conf.get_json("access_control"))
    ours = zenoh.Config()
    ours.insert_json5("access_control", json.dumps(security.access_control(enabled=True)))
    assert shipped == json.loads(ours.get_json("access_control"))  # normalised by zenoh alike
    acl = security.access_control()
    assert acl["enabled"] and acl["default_permission"] == "deny"
    writes = {r["id"]: r["key_exprs"] for r in acl["rules"] if r["id"].endswith("-write")}
    assert writes["actor-write"][0] == "ncpdoom/*/state/**"
    assert writes["learner-write"][0] == "ncpdoom/*/ai/**"
    assert writes["monitor-write"][0] == "ncpdoom/*/visualization/**"
    assert not any(
        k.startswith("ncpdoom/*/ai/")
        for r, ks in writes.items()
        if r != "learner-write"
        for k in ks
        if k != "ncpdoom/*/ai/*/action"
    )
    subjects = {s["id"]: s["usernames"] for s in acl["subjects"]}
    assert subjects == {r: [r] for r in security.ROLES}


def test_secrets_are_random_private_files(tmp_path: Path) -> None:
    made = security.generate_secrets(tmp_path / "secrets")
    again = security.generate_secrets(tmp_path / "again")
    assert stat.S_IMODE((tmp_path / "secrets").stat().st_mode) == 0o700
    passwords = {}
    for name, path in made.items():
        assert stat.S_IMODE(path.stat().st_mode) == 0o600, path
        if name != security.USERS_FILE:
            passwords[name] = path.read_text().strip()
            assert len(passwords[name]) >= 32 and passwords[name] != again[name].read_text().strip()
    users = dict(line.split(":", 1) for line in made[security.USERS_FILE].read_text().splitlines())
    assert users == passwords and set(users) == set(security.ROLES)
    assert len(set(passwords.values())) == len(passwords)


def test_the_router_refuses_to_run_half_secured(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    cfg = load_config(environ={})
    for argv in (
        ["--secure"],
        ["--credentials", str(tmp_path)],
        ["--secure", "--credentials", str(tmp_path)],
    ):
        parser = __import__("argparse").ArgumentParser()
        router.add_arguments(parser)
        assert router.run(parser.parse_args(argv), cfg) == 2
    assert "--secure needs --credentials" in capsys.readouterr().err


def test_up_secure_gives_each_child_its_own_role_only(tmp_path: Path) -> None:
    import argparse

    from services import up

    parser = argparse.ArgumentParser()
    up.add_arguments(parser)
    args = parser.parse_args(["--secure", "--inference", "remote", "--eval-actor", "--actors", "2"])
    children = up.plan(args, load_config(environ={}), tmp_path / "up-config.json", tmp_path)
    secrets_dir = tmp_path / "secrets"
    roles = {}
    for child in children:
        argv = child.argv
        if child.role == "router":
            assert argv[-3:] == ["--secure", "--credentials", str(secrets_dir)]
            continue
        i = argv.index("--user")
        assert argv[i : i + 4] == [
            "--user",
            child.role,
            "--password-file",
            str(secrets_dir / f"{child.role}.password"),
        ]
        assert sum(a.endswith(".password") for a in argv) == 1 and argv.count("--user") == 1
        roles[child.name] = child.role
    assert roles == {
        "learner": "learner",
        "infer": "infer",
        "actor-0": "actor",
        "actor-1": "actor",
        "eval-0": "actor",
        "monitor": "monitor",
    }
    plain = up.plan(parser.parse_args([]), load_config(environ={}), tmp_path / "c.json", tmp_path)
    assert not any("--user" in c.argv or "--secure" in c.argv for c in plain)


# ------------------------------------------------------------------------------------- live


class SecureUp(UpProcess):
    """``ncpdoom up --secure`` on its own port and run directory; stopped, and checked gone, at the end."""

    def start(self) -> None:
        env = {k: v for k, v in child_env(self.tag).items() if not k.startswith("NCPDOOM__")}
        args = ["--secure", "--actors", "1", "--print-every", "1", "--max-minutes", "5", *set_args(CHEAP)]
        self.launch(*args, env=env)

    def secret(self, role: str) -> Path:
        return security.password_path(self.run_dir / "secrets", role)

    def net(self, role: str | None, password_file: Path | None = None, timeout: float = 20.0) -> NetConfig:
        if role is None:
            return NetConfig(run=RUN, connect=[self.endpoint], connect_timeout_s=timeout)
        pw = str(password_file or self.secret(role))
        return NetConfig(
            run=RUN, connect=[self.endpoint], user=role, password_file=pw, connect_timeout_s=timeout
        )


@pytest.fixture
def secure_up(tmp_path: Path) -> Iterator[SecureUp]:
    yield from ending(SecureUp(tmp_path), SecureUp.close)


@pytest.mark.timeout(300)
def test_up_secure_lets_each_role_write_only_its_plane(secure_up: SecureUp) -> None:
    u = secure_up
    u.start()
    u.wait(lambda: (u.run_dir / "secrets" / security.USERS_FILE).is_file(), "the secrets")
    with contextlib.ExitStack() as stack:
        sessions = {
            role: stack.enter_context(bus.open_session(u.net(role))) for role in security.ROLES
        }  # every role logs in (the router is up once `up` started it)
        # The observer is a login of its own: a session's subscribers see its own puts locally, so the
        # sessions that try to write must not be the one that watches.
        viewer = stack.enter_context(bus.open_session(u.net("viewer")))
        weights: list[tuple[str, int]] = []

        def on_weights(sample: zenoh.Sample) -> None:
            try:
                msg = codec.decode_weights(sample.payload.to_bytes(), model_name="ncp")
            except codec.WireError:
                return
            weights.append((str(sample.key_expr), msg.version))

        beats = Collector(codec.decode_heartbeat)
        summaries = {role: Collector(codec.decode_summary) for role in security.ROLES}
        observed = Collector(codec.decode_summary)
        entities: list[zenoh.Subscriber | zenoh.Queryable] = [
            viewer.declare_subscriber("ncpdoom/**/ai/weights", on_weights),
            viewer.declare_subscriber(keys.summary(RUN), observed),
            viewer.declare_subscriber(keys.heartbeat_all(RUN), beats),
            *(s.declare_subscriber(keys.summary(RUN), summaries[r]) for r, s in sessions.items()),
        ]
        stack.callback(lambda: [e.undeclare() for e in entities])

        # The service trains with every process logged in as its own role.
        u.wait(lambda: len([v for k, v in weights if k == keys.weights(RUN)]) >= 3, "the learner's weights")
        u.wait(
            lambda: (b := [x for x in beats.values() if x.role == "actor"]) and b[-1].policy_version >= 2,
            "the actor acting with the learner's weights",
        )
        u.wait(
            lambda: all((s := c.latest()) and s["learner"]["updates"] for c in summaries.values()),
            "every role reading the summary",
        )
        # Each child got its own role's password file and nothing else; no secret on a command line.
        secrets = {r: u.secret(r).read_text().strip() for r in security.ROLES}
        for path in (u.run_dir / "secrets").iterdir():
            assert stat.S_IMODE(path.stat().st_mode) == 0o600, path
        # The viewer's zenoh client config dials this router and reads the summary, as it is.
        with zenoh.open(zenoh.Config.from_file(str(security.viewer_config_path(u.run_dir / "secrets")))) as z:
            assert any(r.ok is not None for r in z.get(keys.summary(RUN), timeout=5))
        children = [p for p in u.snapshot()[1:] if "services." in " ".join(p.cmdline())]
        roles_seen = set()
        for p in children:
            line = " ".join(p.cmdline())
            assert not any(pw in line for pw in secrets.values()), line
            role = line.split("-m services.", 1)[1].split()[0]
            if role == "router":
                assert "--secure" in line and f"--credentials {u.run_dir / 'secrets'}" in line
                continue
            roles_seen.add(role)
            assert f"--user {role} --password-file {u.secret(role)}" in line, line
            assert line.count(".password") == 1, line
        assert roles_seen == {"learner", "actor", "monitor"}
        for path in [*u.run_dir.glob("*.json"), *(u.run_dir / "logs").glob("*.log")]:
            text = path.read_text(errors="replace")
            assert not any(pw in text for pw in secrets.values()), path

        # Forged weights: the real ones re-versioned far ahead, with a digest that fits: any actor
        # would take them. Only the learner's login may put them on ai/**, or answer a weights query.
        reply = next(iter(viewer.get(keys.weights(RUN), timeout=5))).ok
        assert reply is not None, "the weights query got an error"
        real = reply.payload.to_bytes()
        tree_ = msgpack.unpackb(real)
        tree_["version"] = FORGED
        forged = msgpack.packb(tree_)
        assert codec.decode_weights(forged, model_name="ncp").version == FORGED
        for role in ("actor", "monitor", "infer", "viewer"):
            sessions[role].put(keys.weights(RUN), forged)
            sessions[role].put("ncpdoom/**", forged)  # not through a wildcard either
        attacker = stack.enter_context(
            bus.open_session(u.net("actor"))
        )  # an actor's login, not the learner's
        fake = attacker.declare_queryable(keys.weights(RUN), lambda q: q.reply(keys.weights(RUN), forged))
        entities.append(fake)
        sessions["learner"].put("ncpdoom/other/ai/weights", forged)  # the control: the learner's put arrives
        u.wait(lambda: ("ncpdoom/other/ai/weights", FORGED) in weights, "the learner's own put")
        time.sleep(1.0)  # the window in which no forged put may arrive: an absence is what is checked
        assert all(v < FORGED for k, v in weights if k == keys.weights(RUN)), weights
        for role in ("actor", "infer", "viewer"):  # an actor asking for the latest weights: the learner only
            got = [
                codec.decode_weights(r.ok.payload.to_bytes(), model_name="ncp").version
                for r in sessions[role].get(
                    keys.weights(RUN),
                    target=zenoh.QueryTarget.ALL,
                    consolidation=zenoh.ConsolidationMode.NONE,
                    timeout=3,
                )
                if r.ok is not None
            ]
            assert got and all(v < FORGED for v in got), (role, got)
        # The real actor never ran them (heartbeats only from the actor's own login can arrive).
        u.wait(
            lambda: beats.latest() and max(b.time for b in beats.values()) > time.time() - 2, "fresh beats"
        )
        assert all(b.policy_version < FORGED for b in beats.values())
        # Nobody but the monitor writes the summary, nobody but actors the state plane.
        fake_summary = codec.encode_summary({"run": RUN, "forged": True})
        for role in ("actor", "learner", "viewer"):
            sessions[role].put(keys.summary(RUN), fake_summary)
        for role in ("learner", "monitor", "viewer"):
            sessions[role].put(keys.episode(RUN, "actor-0"), b"forged")
        time.sleep(1.0)  # the window in which no forged summary or episode may arrive (an absence)
        last = observed.latest()
        assert last is not None
        assert not any(s.get("forged") for s in observed.values()) and last["time"] > time.time() - 2
        assert last["rejected_messages"] == 0  # the forged episodes never reached the monitor either

    # No credentials, a wrong password, an unknown user: no connection at all.
    wrong = u.run_dir / "wrong.password"
    wrong.write_text("not-the-password\n")
    for net in (
        u.net(None, timeout=3),
        u.net("learner", wrong, timeout=3),
        u.net("intruder", wrong, timeout=3),
    ):
        with pytest.raises(bus.BusError):
            bus.open_session(net).close()
    # The environment variable is as good as the file.
    env = {"NCPDOOM__NET__USER": "viewer", "NCPDOOM__NET__PASSWORD": secrets["viewer"]}
    env["NCPDOOM__NET__CONNECT"] = json.dumps([u.endpoint])
    with bus.open_session(load_config(environ=env).net) as s:
        assert any(r.ok is not None for r in s.get(keys.summary(RUN), timeout=5))
