"""Everything that touches Zenoh, in one place (keys live in common/wire/keys.py).

* :func:`zenoh_config` builds every ``zenoh.Config``: multicast scouting off, explicit endpoints, and the
  user/password login (``transport/auth/usrpwd``; a router: the user dictionary and access rules).
* :func:`open_session` opens a session from the run's :class:`~common.config.NetConfig`, waiting up to
  ``net.connect_timeout_s`` for a router (negative: as long as it takes), with a log line every
  ``net.connect_log_every_s`` saying what it waits for, so services may start before their router;
  logged in as ``net.user`` when it is set (password from ``net.password_file`` or
  ``NCPDOOM__NET__PASSWORD``). Its errors say which of three things went wrong, each with its own
  exit status (:data:`EXIT_NO_ROUTER`, :data:`EXIT_SECRET`, :data:`EXIT_LOGIN_REFUSED`): no router
  answered, the password cannot be read (:class:`SecretError`), or a router answers but refuses the
  login (:class:`LoginRefused`). A client's ``--timeout`` caps the wait; the process's stop event
  (SIGTERM, Ctrl-C) ends it within about a second (:class:`Stopped`).
* :func:`ask`: every reply to a query (or a liveliness query) within a timeout, or until a stop.
* :func:`bulk_publisher` (congestion control BLOCK: DROP loses big messages under load) and
  :func:`json_publisher` (JSON encoding, so the REST plugin shows the text, not base64).
* :class:`Presence`: a liveliness token plus application heartbeats, beaten from the main loop.
* :func:`free_tcp_endpoint`: an endpoint on a port free right now, for tests and benchmarks.

Zenoh only: the command line that fills ``net`` is services/flags.py, the bootstrap services/cli.py.

Zenoh is not fork-safe: open sessions only in processes started with spawn or exec, never before a fork.
"""

from __future__ import annotations

import contextlib
import ipaddress
import json
import logging
import os
import re
import signal
import socket
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, Literal

import zenoh

from common.config import ConfigError, NetConfig, TlsConfig
from common.wire import codec, keys, limits, schema

log = logging.getLogger(__name__)

Mode = Literal["client", "peer", "router"]
DEFAULT_ROUTER_ENDPOINT = "tcp/127.0.0.1:7447"
MSGPACK = zenoh.Encoding("application/msgpack")
JSON = zenoh.Encoding.APPLICATION_JSON


# Exit statuses of a service that cannot open its session (2: a bad configuration, services/cli.py;
# 4, 7, 8: a learner that cannot resume, whose run another holds, or whose checkpoint is of another
# model: common/rundir.py).
EXIT_NO_ROUTER = 3
EXIT_SECRET = 5
EXIT_LOGIN_REFUSED = 6
CONNECT_ATTEMPT_S = 2.0  # one zenoh.open try; a refused login is told apart after two of them
# One zenoh.open try while nothing accepts connections on the endpoints: how soon a stop (or the
# router's arrival) is seen. zenoh.open blocks in Rust for the whole try; the stop event is looked at
# between tries.
CONNECT_POLL_S = 0.5


class BusError(RuntimeError):
    """The Zenoh session cannot be opened (no router reachable, bad endpoint)."""

    exit_code = EXIT_NO_ROUTER


class SecretError(BusError):
    """``net.user``'s password cannot be had: its file is missing, unreadable or empty."""

    exit_code = EXIT_SECRET


class TlsError(BusError):
    """``net.tls`` cannot serve the session's ``tls/`` endpoints (a file missing, a pair incomplete)."""

    exit_code = 2


class LoginRefused(BusError):
    """A router accepts connections on the endpoint but opens no session for this login."""

    exit_code = EXIT_LOGIN_REFUSED


class Stopped(BusError):
    """The process's stop event (SIGTERM, Ctrl-C) ended the wait for a router. A service ends as it
    does when stopped later, with 0; a one-shot client with the signal's status
    (:func:`services.procs.stopped_exit_code`)."""

    exit_code = 0


def stop_name(stop: threading.Event) -> str:
    """``SIGTERM``, ``SIGINT``: the signal that set a :func:`services.procs.stop_event` (else "a stop")."""
    signum = getattr(stop, "signum", None)
    return signal.Signals(signum).name if signum is not None else "a stop"


def zenoh_config(
    mode: Mode,
    connect: Sequence[str],
    listen: Sequence[str],
    *,
    connect_timeout_s: float | None = None,
    credentials: tuple[str, str] | None = None,
    users_file: str | os.PathLike[str] | None = None,
    access_control: Mapping[str, Any] | None = None,
    max_message_bytes: int | None = None,
) -> zenoh.Config:
    """A zenoh.Config with multicast scouting off and only the given endpoints.

    ``max_message_bytes`` is the largest message the session reassembles
    (``transport/link/rx/max_message_size``; Zenoh's default is 1 GiB): a router drops a larger one it
    receives and keeps the link. By default the run's limit under the default configuration
    (common/wire/limits.py); services pass their own configuration's.

    ``credentials`` (user, password) log this session in (``transport/auth/usrpwd``); a router also
    takes ``users_file`` (the ``name:password`` dictionary it checks clients against) and an
    ``access_control`` block (services/security.py). The password goes into the config only.
    """
    if mode not in ("client", "peer", "router"):
        raise ValueError(f"zenoh mode must be client, peer or router, got {mode!r}")
    if mode == "client" and not connect:
        raise ValueError("a client session needs at least one connect endpoint (e.g. tcp/127.0.0.1:7447)")
    for ep in [*connect, *listen]:
        if not isinstance(ep, str) or "/" not in ep:
            raise ValueError(f"zenoh endpoint {ep!r} should look like tcp/HOST:PORT")
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    if max_message_bytes is None:
        max_message_bytes = limits.default_session_max_message_bytes()
    conf.insert_json5("transport/link/rx/max_message_size", json.dumps(int(max_message_bytes)))
    if connect_timeout_s is not None and connect:
        ms = -1 if connect_timeout_s < 0 else int(connect_timeout_s * 1000)
        conf.insert_json5("connect/timeout_ms", json.dumps(ms))
    if credentials is not None:
        user, password = credentials
        conf.insert_json5("transport/auth/usrpwd/user", json.dumps(user))
        conf.insert_json5("transport/auth/usrpwd/password", json.dumps(password))
    if users_file is not None:
        conf.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(os.fspath(users_file)))
    if access_control is not None:
        conf.insert_json5("access_control", json.dumps(dict(access_control)))
    return conf


# Transports that never leave this machine, whatever their address says.
_LOCAL_PROTOCOLS = frozenset({"unixsock-stream", "unixpipe"})


def is_loopback(endpoint: str) -> bool:
    """True if ``endpoint`` can only be reached from this machine: a loopback address (127.0.0.0/8,
    ::1), ``localhost``, or a Unix socket. 0.0.0.0, ::, any other address or host name: False (a name
    is not resolved: it may point anywhere)."""
    proto, _, rest = endpoint.partition("/")
    if proto in _LOCAL_PROTOCOLS:
        return True
    host = re.split(r"[?#]", rest, maxsplit=1)[0].rpartition(":")[0].strip("[]")
    if host.lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.split("%", 1)[0]).is_loopback
    except ValueError:
        return False


def exposed(endpoints: Sequence[str]) -> list[str]:
    """The endpoints of ``endpoints`` that other machines may reach (see :func:`is_loopback`)."""
    return [ep for ep in endpoints if not is_loopback(ep)]


def _tls_file(field: str, path: str) -> str:
    if not Path(path).is_file():
        raise ValueError(f"net.tls.{field}: no such file {path}")
    return str(Path(path).resolve())


def apply_tls(conf: zenoh.Config, tls: TlsConfig, listen: Sequence[str] = ()) -> zenoh.Config:
    """Zenoh's ``transport/link/tls`` from ``net.tls``, for the ``tls/`` endpoints of a session.

    A session listening on a ``tls/`` endpoint presents ``tls.certificate`` (required there); a client
    checks its router against ``tls.root_ca_certificate`` (the system's CAs without one) and, with
    ``tls.mtls``, presents its own certificate. ValueError naming the field if a file is missing.
    """
    base = "transport/link/tls"
    if tls.root_ca_certificate is not None:
        ca = _tls_file("root_ca_certificate", tls.root_ca_certificate)
        conf.insert_json5(f"{base}/root_ca_certificate", json.dumps(ca))
    listens_tls = any(ep.startswith("tls/") for ep in listen)
    if listens_tls and tls.certificate is None:
        raise ValueError("a tls/ listen endpoint needs net.tls.certificate and net.tls.private_key")
    if tls.mtls and tls.root_ca_certificate is None:
        raise ValueError(
            "net.tls.mtls needs net.tls.root_ca_certificate (the CA clients are checked against)"
        )
    if tls.certificate is not None and tls.private_key is not None:
        cert = _tls_file("certificate", tls.certificate)
        key = _tls_file("private_key", tls.private_key)
        if listens_tls:
            conf.insert_json5(f"{base}/listen_certificate", json.dumps(cert))
            conf.insert_json5(f"{base}/listen_private_key", json.dumps(key))
        if tls.mtls:
            conf.insert_json5(f"{base}/connect_certificate", json.dumps(cert))
            conf.insert_json5(f"{base}/connect_private_key", json.dumps(key))
    conf.insert_json5(f"{base}/enable_mtls", json.dumps(tls.mtls))
    return conf


def check_login(net: NetConfig) -> tuple[str, str] | None:
    """(user, password) for the session, or None without ``net.user``; :class:`SecretError` (naming the
    file and the user) when the password cannot be read."""
    try:
        return net.credentials()
    except ConfigError as exc:
        raise SecretError(f"cannot log in: {exc}") from None


def _host_port(endpoint: str) -> tuple[str, int] | None:
    """(host, port) of a ``tcp/`` or ``tls/`` endpoint (metadata and options cut off), else None."""
    proto, _, rest = endpoint.partition("/")
    if proto not in ("tcp", "tls"):
        return None
    host, _, port = re.split(r"[?#]", rest, maxsplit=1)[0].rpartition(":")
    try:
        return host.strip("[]"), int(port)
    except ValueError:
        return None


def accepting(endpoints: Sequence[str], timeout_s: float = 0.5) -> list[str]:
    """The endpoints whose TCP port accepts a connection now (something listens there)."""
    out = []
    for ep in endpoints:
        hp = _host_port(ep)
        if hp is None:
            continue
        try:
            socket.create_connection(hp, timeout=timeout_s).close()
        except OSError:
            continue
        out.append(ep)
    return out


def _refused(net: NetConfig, where: list[str], tries: int) -> LoginRefused:
    at = ", ".join(where)
    if any(ep.startswith("tls/") for ep in where):
        ca = net.tls.root_ca_certificate or "the system's CAs"
        return LoginRefused(
            f"the zenoh router at {at} accepts connections but opened no session in {tries} tries: its TLS "
            f"certificate is not signed by {ca} (net.tls.root_ca_certificate) or not for that address, it "
            "wants a client certificate (mtls), or it refused the login"
        )
    if net.user is None:
        return LoginRefused(
            f"the zenoh router at {at} accepts connections but opened no session in {tries} tries: it "
            "probably requires a login (set net.user and net.password_file), or it is not a zenoh router"
        )
    source = f"password file {net.password_file}" if net.password_file else "NCPDOOM__NET__PASSWORD"
    return LoginRefused(
        f"the zenoh router at {at} refused the login of user {net.user!r} ({tries} tries): check the "
        f"{source} against the router's user dictionary"
    )


def open_session(
    net: NetConfig,
    mode: Mode = "client",
    max_message_bytes: int | None = None,
    *,
    stop: threading.Event | None = None,
    timeout_s: float | None = None,
    timeout_name: str = "--timeout",
) -> zenoh.Session:
    """Open a session on the run's endpoints, waiting for a router as ``net.connect_timeout_s`` says.

    Tries ``zenoh.open`` for :data:`CONNECT_POLL_S` at a time while nothing accepts connections on the
    endpoints, :data:`CONNECT_ATTEMPT_S` once something does, and logs every
    ``net.connect_log_every_s`` while none answers. ``timeout_s`` is a client's bound on its whole wait
    (its ``--timeout``, named ``timeout_name`` in the error): the shorter of it and a non-negative
    ``net.connect_timeout_s`` holds. ``stop`` (the process's :func:`services.procs.stop_event`) is looked
    at between tries: once set, :class:`Stopped`. Raises :class:`SecretError` if the password cannot be
    read, :class:`LoginRefused` when a router's port accepts connections but two full tries in a row
    (or the last before the deadline) opened no session, :class:`BusError` when nothing answered in time.
    """
    zenoh.try_init_log_from_env()  # RUST_LOG=debug shows zenoh's own logs
    credentials = check_login(net)
    connect, listen = list(net.connect), list(net.listen)
    try:
        apply_tls(zenoh.Config(), net.tls, listen)  # its files checked once, before any wait
    except ValueError as exc:
        raise TlsError(f"cannot open a zenoh session: {exc}") from None

    def attempt(timeout_s: float | None) -> zenoh.Session:
        conf = zenoh_config(
            mode,
            connect,
            listen,
            connect_timeout_s=timeout_s,
            credentials=credentials,
            max_message_bytes=max_message_bytes,
        )
        return zenoh.open(apply_tls(conf, net.tls, listen))

    if not connect:  # nothing to wait for: a peer or router that only listens
        try:
            return attempt(None)
        except zenoh.ZError as exc:
            raise BusError(f"cannot open a zenoh {mode} session (listen {listen}): {exc}") from None
    bounds = [] if net.connect_timeout_s < 0 else [(net.connect_timeout_s, "net.connect_timeout_s")]
    if timeout_s is not None:
        bounds.append((max(0.0, timeout_s), timeout_name))
    limit = min(bounds, key=lambda b: b[0]) if bounds else None  # a tie: net.connect_timeout_s
    start = time.monotonic()
    deadline = None if limit is None else start + limit[0]
    next_log = start + net.connect_log_every_s
    refused = 0
    waited = False
    short = True  # nothing known to accept connections yet: a short try

    def check_stop() -> None:
        if stop is not None and stop.is_set():
            raise Stopped(
                f"stopped by {stop_name(stop)} while waiting for a zenoh router at {', '.join(connect)} "
                f"({time.monotonic() - start:.0f} s)"
            )

    while True:
        check_stop()
        t0 = time.monotonic()
        length = CONNECT_POLL_S if short else CONNECT_ATTEMPT_S
        per_try = length if deadline is None else max(0.0, min(length, deadline - t0))
        try:
            session = attempt(per_try)
        except zenoh.ZError as exc:
            error = str(exc).split(" at /", 1)[0]  # zenoh appends the Rust source location
        else:
            if waited:
                log.info("connected to the zenoh router at %s after %.0f s", ", ".join(connect), t0 - start)
            return session
        check_stop()  # a stop during the try: no waiting line after it
        now = time.monotonic()
        answering = accepting(connect)
        # a short try says nothing about the login (a handshake may take longer): only full ones count
        refused = (refused + (0 if short else 1)) if answering else 0
        short = not answering
        over = deadline is not None and now >= deadline
        if refused >= 2 or (answering and over):
            raise _refused(net, answering, max(refused, 1))
        if over:
            assert limit is not None
            login = f", as user {net.user!r}" if net.user else ""
            why = limit[1] + (
                "; negative waits as long as it takes" if limit[1] == "net.connect_timeout_s" else ""
            )
            raise BusError(
                f"no zenoh router answered at {', '.join(connect)}{login} in {limit[0]:g} s ({why}): {error}"
            )
        if now >= next_log:
            log.warning(
                "waiting for a zenoh router at %s: %s (%.0f s so far; %s)",
                ", ".join(connect),
                "it accepts connections but opened no session yet"
                if answering
                else "nothing accepts connections there yet",
                now - start,
                "no time limit" if limit is None else f"giving up after {limit[0]:g} s",
            )
            next_log = now + net.connect_log_every_s
            waited = True
        pause = max(0.0, 0.5 - (time.monotonic() - t0))  # a try that failed at once: do not spin
        if stop is not None:
            stop.wait(pause)
        else:
            time.sleep(pause)


def ask(
    get: Callable[..., object],
    selector: str,
    timeout_s: float,
    stop: threading.Event | None = None,
    **options: Any,
) -> list[zenoh.Reply]:
    """Every reply to ``get(selector, ...)`` (``session.get`` or ``session.liveliness().get``, with
    ``options``) that came within ``timeout_s``; once ``stop`` is set, at once those that came so far
    (the query cancelled). Iterating zenoh's own reply channel would block in Rust until the timeout."""
    done = threading.Event()
    replies: list[zenoh.Reply] = []
    cancel = zenoh.CancellationToken()
    get(
        selector,
        zenoh.handlers.Callback(replies.append, done.set),
        timeout=max(0.0, timeout_s),
        cancellation_token=cancel,
        **options,
    )
    try:
        while not done.wait(0.05):
            if stop is not None and stop.is_set():
                cancel.cancel()
                break
    except BaseException:  # SIGTERM or Ctrl-C raised while waiting (services.procs.sigterm_as_interrupt)
        cancel.cancel()
        raise
    return list(replies)


def bulk_publisher(session: zenoh.Session, key: str) -> zenoh.Publisher:
    """For experience and weights: BLOCK, because the default DROP loses big messages under load."""
    return session.declare_publisher(key, encoding=MSGPACK, congestion_control=zenoh.CongestionControl.BLOCK)


def json_publisher(session: zenoh.Session, key: str, *, block: bool = False) -> zenoh.Publisher:
    """JSON-encoded publisher; ``block=True`` for messages that must not be lost (episodes)."""
    cc = zenoh.CongestionControl.BLOCK if block else zenoh.CongestionControl.DROP
    return session.declare_publisher(key, encoding=JSON, congestion_control=cc)


def process_id(prefix: str = "") -> str:
    """A default process id, ``[prefix-]host-pid``, made safe as a key chunk."""
    host = re.sub(r"[^A-Za-z0-9_.\-]", "-", socket.gethostname())[:48] or "host"
    return keys.check_name("id", f"{prefix + '-' if prefix else ''}{host}-{os.getpid()}")


# The figures a process reports in its heartbeat: every field but the ones Presence fills in itself.
_HEARTBEAT_TYPES = {
    k: v for k, v in schema.field_types(schema.Heartbeat).items() if k not in ("role", "id", "time")
}


class Presence:
    """A process's liveliness token and its heartbeats.

    Call :meth:`beat` from the main loop, never from a timer thread: the point of a heartbeat is to
    stop when the main loop hangs (a hung process keeps its session, hence its token).
    """

    def __init__(self, session: zenoh.Session, run: str, role: str, id: str, period_s: float = 1.0) -> None:
        self.role, self.id, self.period_s = role, id, period_s
        self._token = session.liveliness().declare_token(keys.alive(run, role, id))
        self._pub = json_publisher(session, keys.heartbeat(run, role, id))
        self._last = -float("inf")

    def beat(self, *, force: bool = False, **figures: Any) -> bool:
        """Publish a heartbeat if ``period_s`` has passed (or ``force``); True if one was sent.

        ``figures`` are :class:`common.wire.schema.Heartbeat` fields (``env_steps=``, ``held=``, ...; role,
        id and time are this process's), each made its field's plain type (a numpy count is fine)."""
        now = time.monotonic()
        if not force and now - self._last < self.period_s:
            return False
        self._last = now
        if unknown := sorted(set(figures) - set(_HEARTBEAT_TYPES)):
            raise TypeError(f"beat() got fields a heartbeat does not have: {unknown}")
        plain = {name: _HEARTBEAT_TYPES[name](value) for name, value in figures.items()}
        self._pub.put(codec.encode_heartbeat(schema.Heartbeat(role=self.role, id=self.id, **plain)))
        return True

    def close(self) -> None:
        for entity in (self._pub, self._token):
            with contextlib.suppress(zenoh.ZError):  # the session may be closed already
                entity.undeclare()


def free_tcp_endpoint(host: str = "127.0.0.1") -> str:
    """``tcp/HOST:PORT`` on a port free right now (for tests)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return f"tcp/{host}:{s.getsockname()[1]}"
