"""Where the service leaves the machine: a router other machines reach needs ``--secure`` (or an explicit
``--insecure``), ``tls/`` endpoints encrypt and authenticate the router (and, with ``net.tls.mtls``, the
clients), and the REST plugin is never reachable from another machine.

The certificates are made here, per test session, by the ``openssl`` command (two unrelated CAs, a
router certificate for 127.0.0.1 and localhost from each, a client certificate from the first); none is
committed. The live tests run a real router, learner and actor over TLS on loopback.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import shutil
import socket
import subprocess
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
import zenoh
from helpers import Feeds, UpProcess, cheap, set_args
from processes import REPO, Collector, Procs, assert_all_gone, wait_for

from common.config import ConfigError, NetConfig, TlsConfig, load_config
from common.wire import codec, keys
from services import bus, router, security, up

RUN = "tls"
OPENSSL = shutil.which("openssl")
needs_openssl = pytest.mark.skipif(OPENSSL is None, reason="no openssl command to make test certificates")


@dataclass(frozen=True)
class Pki:
    """Test certificates: CA ``a`` signs the router's and a client's, CA ``b`` an impostor router's."""

    ca: Path
    router_cert: Path
    router_key: Path
    client_cert: Path
    client_key: Path
    other_ca: Path
    other_cert: Path
    other_key: Path

    def router_tls(self, *, mtls: bool = False) -> TlsConfig:
        return TlsConfig(
            root_ca_certificate=str(self.ca),
            certificate=str(self.router_cert),
            private_key=str(self.router_key),
            mtls=mtls,
        )


def _openssl(*args: str) -> None:
    assert OPENSSL is not None
    done = subprocess.run([OPENSSL, *args], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr


def _ca(folder: Path, name: str) -> tuple[Path, Path]:
    pem, key = folder / f"{name}-ca.pem", folder / f"{name}-ca.key"
    _openssl(
        "req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes", "-days", "2",
        "-subj", f"/CN=ncpdoom test CA {name}", "-keyout", str(key), "-out", str(pem),
        "-addext", "basicConstraints=critical,CA:TRUE", "-addext", "keyUsage=critical,keyCertSign",
    )  # fmt: skip
    return pem, key


def _issue(folder: Path, name: str, ca: tuple[Path, Path], extensions: str) -> tuple[Path, Path]:
    pem, key, csr, ext = (folder / f"{name}{s}" for s in (".pem", ".key", ".csr", ".ext"))
    _openssl(
        "req", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes", "-subj", f"/CN={name}",
        "-keyout", str(key), "-out", str(csr),
    )  # fmt: skip
    ext.write_text(f"basicConstraints=CA:FALSE\n{extensions}\n")
    _openssl(
        "x509", "-req", "-in", str(csr), "-CA", str(ca[0]), "-CAkey", str(ca[1]), "-CAcreateserial",
        "-days", "2", "-extfile", str(ext), "-out", str(pem),
    )  # fmt: skip
    key.chmod(0o600)
    return pem, key


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> Pki:
    if OPENSSL is None:
        pytest.skip("no openssl command to make test certificates")
    folder = tmp_path_factory.mktemp("pki")
    server = "subjectAltName=IP:127.0.0.1,DNS:localhost\nextendedKeyUsage=serverAuth"
    a, b = _ca(folder, "a"), _ca(folder, "b")
    router_cert, router_key = _issue(folder, "router", a, server)
    client_cert, client_key = _issue(
        folder, "client", a, "subjectAltName=DNS:client\nextendedKeyUsage=clientAuth"
    )
    other_cert, other_key = _issue(folder, "impostor", b, f"{server},clientAuth")
    return Pki(a[0], router_cert, router_key, client_cert, client_key, b[0], other_cert, other_key)


def tls_endpoint() -> str:
    return "tls/" + bus.free_tcp_endpoint().removeprefix("tcp/")


def tls_env(tls: TlsConfig) -> dict[str, str]:
    """``net.tls`` as NCPDOOM__NET__TLS__* variables (how a container or a pod would set it)."""
    out = {}
    for name, value in tls.model_dump().items():
        if value is not None:
            out[f"NCPDOOM__NET__TLS__{name.upper()}"] = (
                json.dumps(value) if isinstance(value, bool) else value
            )
    return out


def refused(net: NetConfig) -> str:
    """The error of a session that must not open on ``net`` (AssertionError if it opens)."""
    try:
        session = bus.open_session(net)
    except bus.BusError as exc:
        return str(exc)
    session.close()
    raise AssertionError(f"a session opened on {net.connect} with {net.tls}")


@pytest.fixture
def procs(tmp_path: Path) -> Iterator[Procs]:
    p = Procs(tmp_path / "logs")
    try:
        yield p
    finally:
        p.stop_all()
    assert_all_gone(p.seen, str(tmp_path), tag=p.tag)


def start_router(procs: Procs, endpoint: str, *extra: str, env: dict[str, str] | None = None) -> None:
    procs.start("router", "-m", "services.router", "--listen", endpoint, *extra, env=env)
    wait_for(
        lambda: "router listening on" in procs.log("router") or procs.procs["router"].poll() is not None,
        "the router",
        30,
        procs.logs,
    )
    assert procs.procs["router"].poll() is None, procs.logs()


# ------------------------------------------------------------------------ who may listen where


@pytest.mark.parametrize(
    ("endpoint", "local"),
    [
        ("tcp/127.0.0.1:7447", True),
        ("tcp/127.3.4.5:7447", True),
        ("tcp/[::1]:7447", True),
        ("tls/localhost:7447", True),
        ("tcp/LOCALHOST:7447#iface=lo", True),
        ("unixsock-stream//tmp/zenoh.sock", True),
        ("tcp/0.0.0.0:7447", False),
        ("tcp/[::]:7447", False),
        ("tls/192.168.1.20:7447", False),
        ("tcp/10.0.0.1:7447?prio=1-7", False),
        ("tcp/router.example.org:7447", False),
        ("tcp/localhost.example.org:7447", False),
        ("udp/0.0.0.0:7447", False),
        ("quic/[fe80::1%eth0]:7447", False),
    ],
)
def test_loopback_is_told_from_what_other_machines_reach(endpoint: str, local: bool) -> None:
    assert bus.is_loopback(endpoint) is local
    assert bus.exposed([endpoint]) == ([] if local else [endpoint])


def _router_args(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    router.add_arguments(parser)
    return parser.parse_args(list(argv))


def test_the_router_refuses_an_open_listen_without_secure(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    for endpoint in ("tcp/0.0.0.0:7447", "tcp/[::]:7447", "tcp/192.0.2.1:7447", "tcp/zenoh:7447"):
        cfg = load_config(overrides=[f"net.listen={json.dumps([endpoint])}"], environ={})
        assert router.run(_router_args(), cfg) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith(
            f"router: refusing to listen on {endpoint} without --secure"
        )
        assert "--insecure" in err[0]
    # Asking for both is refused too; a router from a file is judged by the file's login and rules.
    security.generate_secrets(tmp_path / "secrets")
    both = _router_args("--secure", "--insecure", "--credentials", str(tmp_path / "secrets"))
    assert router.run(both, load_config(environ={})) == 2
    assert "contradict" in capsys.readouterr().err
    open_file = tmp_path / "open.json5"
    open_file.write_text('{ mode: "router", listen: { endpoints: ["tcp/0.0.0.0:7447"] } }')
    assert router.run(_router_args("--zenoh-config", str(open_file)), load_config(environ={})) == 2
    assert "refusing to listen on tcp/0.0.0.0:7447" in capsys.readouterr().err
    # The secured deploy/zenoh.json5 listens on 0.0.0.0 and is let through (login and rules on).
    router.check_exposure(["tcp/0.0.0.0:7447"], secured=True, insecure=False)
    router.check_exposure(["tcp/0.0.0.0:7447"], secured=False, insecure=True)
    router.check_exposure(["tcp/127.0.0.1:7447", "tls/localhost:7448"], secured=False, insecure=False)


def test_up_refuses_an_open_router_before_starting_anything(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    parser = argparse.ArgumentParser()
    up.add_arguments(parser)
    run_dir = tmp_path / "run"
    args = parser.parse_args(["--router", "tcp/0.0.0.0:7447", "--run-dir", str(run_dir)])
    assert up.run(args, load_config(environ={})) == 2
    assert "refusing a router on tcp/0.0.0.0:7447 without --secure" in capsys.readouterr().err
    assert not run_dir.exists()  # nothing written, nothing started
    insecure = parser.parse_args(["--router", "tcp/0.0.0.0:7447", "--insecure"])
    (r, *_) = up.plan(insecure, load_config(environ={}), tmp_path / "c.json", tmp_path)
    assert r.role == "router" and r.argv[-1] == "--insecure" and "--secure" not in r.argv
    (plain, *_) = up.plan(parser.parse_args([]), load_config(environ={}), tmp_path / "c.json", tmp_path)
    assert "--insecure" not in plain.argv and plain.argv[plain.argv.index("--config") + 1] == str(
        tmp_path / "c.json"
    )


def test_an_open_router_process_exits_at_once_and_insecure_starts_it(procs: Procs) -> None:
    port = bus.free_tcp_endpoint().rsplit(":", 1)[1]
    endpoint = f"tcp/0.0.0.0:{port}"
    proc = procs.start("refused", "-m", "services.router", "--listen", endpoint)
    assert proc.wait(60) == 2
    (line,) = procs.log("refused").strip().splitlines()
    assert line.startswith(f"router: refusing to listen on {endpoint} without --secure")
    start_router(procs, endpoint, "--insecure")
    assert "--insecure: listening on" in procs.log("router") and "unencrypted" in procs.log("router")
    with bus.open_session(NetConfig(connect=[f"tcp/127.0.0.1:{port}"], connect_timeout_s=10)):
        pass  # it is a working router, open as asked


# ------------------------------------------------------------------------------------ config


def test_tls_settings_are_checked_before_any_session(tmp_path: Path, pki: Pki) -> None:
    with pytest.raises(ConfigError, match="go together"):
        load_config(overrides=[f"net.tls.certificate={json.dumps(str(pki.router_cert))}"], environ={})
    env = tls_env(pki.router_tls(mtls=True))
    assert load_config(environ=env).net.tls == pki.router_tls(mtls=True)  # NCPDOOM__NET__TLS__* work
    listen = [tls_endpoint()]
    with pytest.raises(ValueError, match=r"needs net\.tls\.certificate"):
        bus.apply_tls(zenoh.Config(), TlsConfig(root_ca_certificate=str(pki.ca)), listen)
    with pytest.raises(ValueError, match=r"net\.tls\.root_ca_certificate: no such file"):
        bus.apply_tls(zenoh.Config(), TlsConfig(root_ca_certificate=str(tmp_path / "none.pem")))
    with pytest.raises(ValueError, match="mtls needs"):
        bus.apply_tls(
            zenoh.Config(),
            TlsConfig(certificate=str(pki.router_cert), private_key=str(pki.router_key), mtls=True),
        )
    conf = bus.apply_tls(zenoh.Config(), pki.router_tls(), listen)
    got = json.loads(conf.get_json("transport/link/tls"))
    assert got["root_ca_certificate"] == str(pki.ca) and got["listen_certificate"] == str(pki.router_cert)
    assert got["listen_private_key"] == str(pki.router_key) and got["enable_mtls"] is False
    missing = NetConfig(connect=listen, tls=TlsConfig(root_ca_certificate=str(tmp_path / "none.pem")))
    with pytest.raises(bus.TlsError, match="no such file") as caught:
        bus.open_session(missing)
    assert caught.value.exit_code == 2
    # A router asked for a tls/ listener without a certificate says so in one line, exit status 2.
    cfg = load_config(overrides=[f"net.listen={json.dumps(listen)}"], environ={})
    assert router.run(_router_args(), cfg) == 2


# ------------------------------------------------------------------------------------- live


@needs_openssl
@pytest.mark.timeout(420)
def test_training_over_tls_and_other_clients_refused(tmp_path: Path, pki: Pki, procs: Procs) -> None:
    endpoint = tls_endpoint()
    port = endpoint.rsplit(":", 1)[1]
    start_router(procs, endpoint, env=tls_env(pki.router_tls()))  # net.tls from the environment
    assert f"TLS certificate {pki.router_cert}" in procs.log("router")
    trust = TlsConfig(root_ca_certificate=str(pki.ca))
    settings = cheap(RUN, net={"tls": trust.model_dump(exclude_none=True)})  # and from --set
    common = ["--connect", endpoint, *set_args(settings)]
    feeds = Feeds()
    session = bus.open_session(NetConfig(run=RUN, connect=[endpoint], connect_timeout_s=30, tls=trust))
    try:
        feeds.subscribe(session, RUN)
        procs.start("learner", "-m", "services.learner", *common, "--run-dir", str(tmp_path / "run"))
        actor = ["--id", "actor-0", "--index", "0", "--num-actors", "1"]
        procs.start("actor", "-m", "services.actor", *common, *actor)

        def alive() -> bool:
            """False while every process runs (AssertionError, with the logs, once one died)."""
            dead = {n: p.poll() for n, p in procs.procs.items() if p.poll() is not None}
            assert not dead, f"died: {dead}\n{procs.logs()}"
            return False

        def updates(at_least: int) -> int | None:
            alive()
            s = feeds.stats.latest()
            return s.updates if s is not None and s.updates >= at_least else None

        first = wait_for(lambda: updates(1), "the learner's first updates over TLS", 240, procs.logs)
        wait_for(lambda: updates(first + 4), "the learner's updates rising over TLS", 180, procs.logs)
        wait_for(
            lambda: alive() or len([e for e in feeds.episodes.values() if e.actor == "actor-0"]) >= 2,
            "the actor's episodes over TLS",
            180,
            procs.logs,
        )
        wait_for(
            lambda: (
                (b := [x for x in feeds.beats.values() if x.role == "actor"]) and b[-1].policy_version >= 1
            ),
            "the actor acting with weights received over TLS",
            120,
            procs.logs,
        )
        assert not feeds.stats.errors and not feeds.episodes.errors
    finally:
        feeds.unsubscribe()
        session.close()

    # On the same port: a plain TCP client, a client trusting another CA, a client trusting the
    # system's public CAs: none of them gets a session.
    plain = refused(NetConfig(run=RUN, connect=[f"tcp/127.0.0.1:{port}"], connect_timeout_s=3))
    assert "opened no session" in plain
    other = refused(
        NetConfig(
            run=RUN,
            connect=[endpoint],
            connect_timeout_s=3,
            tls=TlsConfig(root_ca_certificate=str(pki.other_ca)),
        )
    )
    assert str(pki.other_ca) in other and "certificate" in other
    assert "system's CAs" in refused(NetConfig(run=RUN, connect=[endpoint], connect_timeout_s=3))
    # What the plain client sends never reaches a subscriber: only TLS clients exchange data.
    with bus.open_session(NetConfig(run=RUN, connect=[endpoint], connect_timeout_s=10, tls=trust)) as watcher:
        seen = Collector(bytes)
        sub = watcher.declare_subscriber(keys.episode(RUN, "intruder"), seen)
        with socket.create_connection(("127.0.0.1", int(port)), timeout=3) as raw:
            raw.sendall(b"\x00" * 64 + codec.encode_summary({"run": RUN}))  # not a TLS handshake
            raw.settimeout(3)
            with contextlib.suppress(TimeoutError, OSError):
                raw.recv(1024)
        time.sleep(1.0)  # the window in which nothing may arrive (an absence is what is checked)
        assert seen.values() == []
        sub.undeclare()
    assert procs.procs["router"].poll() is None  # none of it hurt the router


@needs_openssl
@pytest.mark.timeout(360)
def test_up_runs_every_service_over_tls(tmp_path: Path, pki: Pki) -> None:
    """``ncpdoom up --router tls/...`` with net.tls: its router presents the certificate, every child
    checks it, and the run trains to its budget (a loopback TLS router needs no --secure)."""
    u = UpProcess(tmp_path)
    u.endpoint = tls_endpoint()
    tls = pki.router_tls().model_dump(exclude_none=True)
    try:
        args = ["--actors", "1", "--max-updates", "6", "--final-eval-tests", "0", "--print-every", "1"]
        u.launch(*args, *set_args(cheap(RUN, net={"tls": tls})))
        assert u.finish(timeout=300) == 0, u.logs()
        assert "--max-updates 6 reached" in u.output()
        assert f"TLS certificate {pki.router_cert}" in u.log("router")
    finally:
        u.close()


@needs_openssl
@pytest.mark.timeout(120)
def test_mutual_tls_admits_only_clients_with_a_certificate_of_the_ca(procs: Procs, pki: Pki) -> None:
    endpoint = tls_endpoint()
    start_router(procs, endpoint, env=tls_env(pki.router_tls(mtls=True)))
    assert "client certificates required (mtls)" in procs.log("router")
    ca = str(pki.ca)

    def net(tls: TlsConfig) -> NetConfig:
        return NetConfig(run=RUN, connect=[endpoint], connect_timeout_s=3, tls=tls)

    refused(net(TlsConfig(root_ca_certificate=ca)))  # no client certificate
    impostor = TlsConfig(
        root_ca_certificate=ca, certificate=str(pki.other_cert), private_key=str(pki.other_key), mtls=True
    )
    refused(net(impostor))  # a certificate, of another CA
    good = TlsConfig(
        root_ca_certificate=ca, certificate=str(pki.client_cert), private_key=str(pki.client_key), mtls=True
    )
    good_net = net(good).model_copy(update={"connect_timeout_s": 10})
    with bus.open_session(good_net) as a, bus.open_session(good_net) as b:
        got = Collector(codec.decode_summary)
        sub = a.declare_subscriber(keys.summary(RUN), got)
        wait_for(
            lambda: b.put(keys.summary(RUN), codec.encode_summary({"run": RUN, "n": 1})) or got.latest(),
            "a message between two mTLS clients",
            10,
        )
        sub.undeclare()


# ------------------------------------------------------------------------------- REST plugin


def test_the_rest_plugin_never_listens_where_other_machines_reach_it() -> None:
    """zenohd's REST plugin takes PUT on any key with no login and no access rules, so each shipped
    zenohd config binds it to the router's loopback; compose publishes no port for it, k8s opens none."""
    for path in (REPO / "deploy" / "zenoh.json5", REPO / "deploy" / "k8s" / "zenoh.json5"):
        rest = json.loads(zenoh.Config.from_file(str(path)).get_json("plugins/rest/http_port"))
        assert isinstance(rest, str) and bus.is_loopback(f"tcp/{rest}"), (path, rest)


def test_the_python_router_serves_no_rest_at_all(tmp_path: Path, procs: Procs) -> None:
    """``ncpdoom router --zenoh-config deploy/zenoh.json5`` (compose.local.yml's router): plugins off, so
    nothing answers HTTP on the file's REST port, on any address: no PUT can go that way."""
    rest_port = int(bus.free_tcp_endpoint().rsplit(":", 1)[1])
    endpoint = bus.free_tcp_endpoint()
    secrets_dir = tmp_path / "secrets"
    security.generate_secrets(secrets_dir)
    text = (REPO / "deploy" / "zenoh.json5").read_text()
    text = text.replace('"tcp/0.0.0.0:7447"', json.dumps(endpoint))
    text = text.replace('"127.0.0.1:8000"', json.dumps(f"0.0.0.0:{rest_port}"))  # even if asked for all
    text = text.replace("/run/secrets/zenoh-users", str(security.users_path(secrets_dir)))
    conf = tmp_path / "zenoh.json5"
    conf.write_text(text)
    assert (
        json.loads(zenoh.Config.from_file(str(conf)).get_json("plugins/rest/http_port"))
        == f"0.0.0.0:{rest_port}"
    )
    procs.start("router", "-m", "services.router", "--zenoh-config", str(conf))
    wait_for(lambda: "router listening on" in procs.log("router"), "the router", 30, procs.logs)
    assert "plugins off: no REST" in procs.log("router")
    with pytest.raises(OSError):
        socket.create_connection(("127.0.0.1", rest_port), timeout=2).close()
