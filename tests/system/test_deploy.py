"""The compose deployment, checked without a Docker engine (docs/deployment.md says what is not checked).

* docker-compose.yml passes a real compose implementation's validation (Debian's ``docker-compose``);
* deploy/zenoh.json5 is a Zenoh config, stores exactly the metrics keys of common/wire/keys.py, and its
  login and access rules (on as shipped) let each role write only its own plane;
* the learner, actor and monitor run with the very entry point, commands, environment and healthchecks
  that docker-compose.yml and the Dockerfile give them, against a Python router-mode session started
  from deploy/zenoh.json5 standing in for the ``zenoh`` container; each "container" gets its own UTS
  namespace with a container-like hostname (where ``unshare`` is allowed), so the actors' ids are the
  ones ``--scale`` produces;
* an actor in its own network namespace, connected to the router over a veth pair, as if on another host.
"""

from __future__ import annotations

import contextlib
import ipaddress
import json
import os
import re
import secrets
import shutil
import socket
import subprocess
import sys
import time
import tomllib
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import yaml
import zenoh
from helpers import ending, spawn
from processes import stop_tree

from common.config import MonitorConfig
from common.metrics import run_metrics
from common.wire import codec, keys
from services import cli, health, watch
from services.bench.chaos import VethNamespace  # a namespace: another host, as far as TCP can tell
from services.bus import free_tcp_endpoint, process_id
from services.procs import can_run

REPO = Path(__file__).resolve().parents[2]
COMPOSE = REPO / "docker-compose.yml"
DOCKERFILE = REPO / "Dockerfile"
ROUTER_CONF = REPO / "deploy" / "zenoh.json5"
BIN = Path(sys.executable).parent  # the venv's bin: `ncpdoom` and `python`, as on the image's PATH
ROLES = ("learner", "actor", "monitor")  # the default services
PROFILED = {"infer": "remote"}  # services that start only with `--profile NAME`
THIN_ACTOR = "remote-actor"  # the remote profile's actors, on the thin image (an `actor` login)
LOCAL_OVERRIDE = REPO / "deploy" / "compose.local.yml"

# A Python router-mode session from deploy/zenoh.json5: the stand-in for the `zenoh` container.
ROUTER_SCRIPT = r"""
import signal, sys, threading, zenoh
conf = zenoh.Config.from_file(sys.argv[1])
conf.insert_json5("listen/endpoints", sys.argv[2])
conf.insert_json5("plugins_loading/enabled", "false")  # the REST plugin and storages exist in zenohd only
for item in sys.argv[3:]:
    key, _, value = item.partition("=")
    conf.insert_json5(key, value)
stop = threading.Event()
for sig in (signal.SIGTERM, signal.SIGINT):
    signal.signal(sig, lambda *_: stop.set())
with zenoh.open(conf):
    print("router ready", flush=True)
    stop.wait()
"""

# Small sizes for a short test; everything else comes from deploy/ncpdoom.toml and docker-compose.yml.
SMALL = {
    "NCPDOOM__REPLAY__CAPACITY": "256",
    "NCPDOOM__REPLAY__MIN_SIZE": "12",
    "NCPDOOM__LEARN__BATCH_SIZE": "4",
    "NCPDOOM__LEARN__PUBLISH_EVERY": "2",
    "NCPDOOM__LEARN__THREADS": "1",
    "NCPDOOM__ACTOR__ENVS": "1",
    "NCPDOOM__MONITOR__PERIOD_S": "0.5",
    "NCPDOOM__NET__CONNECT_TIMEOUT_S": "30",
}
# Monitor extras that exist in some versions of the config: no fixed port, no files beyond the summary.
if "http_port" in MonitorConfig.model_fields:
    SMALL["NCPDOOM__MONITOR__HTTP_PORT"] = "0"
if "tensorboard" in MonitorConfig.model_fields:
    SMALL["NCPDOOM__MONITOR__TENSORBOARD"] = "false"


# ------------------------------------------------------------------------------------ compose, parsed


def compose_spec() -> dict[str, Any]:
    return yaml.safe_load(COMPOSE.read_text())  # anchors and `<<` merges resolved, as compose does


def interpolate(value: str, variables: dict[str, str] | None = None, unescape: bool = True) -> str:
    """Compose's interpolation: ``${X:-d}`` is ``variables[X]`` if set, else ``d``; ``$$`` is ``$``
    (``unescape=False`` keeps ``$$``, as ``docker-compose config`` prints it)."""
    given = variables or {}

    def one(m: re.Match[str]) -> str:
        return given.get(m.group(1)) or m.group(2) or ""

    out = re.sub(r"(?<!\$)\$\{([A-Za-z_][A-Za-z0-9_]*)(?::?-([^}]*))?\}", one, value)
    return re.sub(r"\$\$", "$", out) if unescape else out


def interpolated(value: Any) -> Any:
    """``value`` (a compose field: str, list or mapping) as ``docker-compose config`` prints it."""
    if isinstance(value, str):
        return interpolate(value, unescape=False)
    if isinstance(value, list):
        return [interpolated(v) for v in value]
    if isinstance(value, dict):
        return {k: interpolated(v) for k, v in value.items()}
    return value


def image_entrypoint() -> list[str]:
    """The ENTRYPOINT every image of the Dockerfile shares (the full one and the thin actor)."""
    lines = {ln for ln in DOCKERFILE.read_text().splitlines() if ln.startswith("ENTRYPOINT ")}
    assert len(lines) == 1, "every stage of the Dockerfile needs the same ENTRYPOINT in exec form"
    return json.loads(lines.pop().removeprefix("ENTRYPOINT "))


def published_ports(service: dict[str, Any]) -> dict[str, str]:
    """``{"CONTAINER_PORT": host address}`` of a service's ports ("" for every interface)."""
    out = {}
    for spec in service["ports"]:
        *host, published, target = interpolate(spec).split(":")
        assert published == target, spec
        out[target] = host[0] if host else ""
    return out


def router_service(spec: dict[str, Any]) -> str:
    (name,) = [n for n, s in spec["services"].items() if str(s.get("image", "")).startswith("eclipse/zenoh")]
    return name


def router_port() -> int:
    conf = zenoh.Config.from_file(str(ROUTER_CONF))
    (endpoint,) = json.loads(conf.get_json("listen/endpoints"))
    return int(endpoint.rsplit(":", 1)[1])


def compose_router_endpoint(spec: dict[str, Any]) -> str:
    """Where the containers find the router: its service name and the port deploy/zenoh.json5 listens on."""
    return f"tcp/{router_service(spec)}:{router_port()}"


def secret_source(spec: dict[str, Any], name: str, variables: dict[str, str] | None = None) -> Path:
    """The host file behind the top-level compose secret ``name``."""
    source = Path(interpolate(spec["secrets"][name]["file"], variables))
    return source if source.is_absolute() else REPO / source


def make_secrets(directory: Path) -> dict[str, str]:
    """The deployment's secrets, made the way docker-compose.yml says; the variables that point at them."""
    done = subprocess.run(
        [sys.executable, "-m", "services.security", "--for-compose", str(directory)],
        cwd=REPO,
        capture_output=True,
        text=True,
    )
    assert done.returncode == 0, done.stderr
    return {"NCPDOOM_SECRETS": str(directory)}


class Service:
    """One compose service as a process here: its argv, environment and healthcheck, localised.

    ``variables`` are the shell's for compose's interpolation (NCPDOOM_SECRETS: where the secrets are)."""

    def __init__(
        self,
        spec: dict[str, Any],
        name: str,
        volumes_dir: Path,
        endpoint: str,
        variables: dict[str, str] | None = None,
    ) -> None:
        svc = spec["services"][name]
        self.name = name
        self.paths: dict[str, str] = {}  # container path -> path here
        for volume in svc.get("volumes", []):
            source, target = volume.split(":")[:2]
            host = REPO / source if source.startswith(".") else volumes_dir / source
            if not source.startswith("."):
                host.mkdir(parents=True, exist_ok=True)
            self.paths[target] = str(host)
        for secret in svc.get("secrets", []):  # short syntax: mounted at /run/secrets/NAME
            self.paths[f"/run/secrets/{secret}"] = str(secret_source(spec, secret, variables))
        self.router = compose_router_endpoint(spec)
        self.endpoint = endpoint
        entry = svc.get("entrypoint", image_entrypoint())
        self.argv = [self.localise(interpolate(a, variables)) for a in [*entry, *svc["command"]]]
        env = svc.get("environment", {})
        self.env = {k: self.localise(interpolate(str(v), variables)) for k, v in env.items()}
        test = svc["healthcheck"]["test"]
        assert test[0] == "CMD", f"{name}: healthcheck in exec form"
        self.health = [self.localise(interpolate(a, variables)) for a in test[1:]]

    def localise(self, text: str) -> str:
        text = text.replace(self.router, self.endpoint)
        for target, host in self.paths.items():
            text = text.replace(target, host)
        return text

    def path(self, container_path: str) -> Path:
        return Path(self.localise(container_path))


# ------------------------------------------------------------------------------- processes, namespaces


UTS_PROBLEM = can_run("unshare", "--uts", "sh", "-c", "hostname ncpdoom-probe")


def container_hostname() -> str:
    """Like Docker's: the first 12 hex digits of a container id."""
    return secrets.token_hex(6)


def in_container(argv: list[str], hostname: str | None, netns: str | None = None) -> list[str]:
    """argv run with its own hostname (a UTS namespace) and optionally in a network namespace."""
    if hostname is not None and UTS_PROBLEM is None:
        argv = ["unshare", "--uts", "sh", "-c", 'hostname "$0" && exec "$@"', hostname, *argv]
    if netns is not None:
        argv = ["ip", "netns", "exec", netns, *argv]
    return argv


def base_env(extra: dict[str, str]) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("NCPDOOM__")}
    env["PATH"] = f"{BIN}{os.pathsep}{env.get('PATH', '')}"
    env["PYTHONUNBUFFERED"] = "1"
    return {**env, **extra}


class Procs:
    """Processes started by one test, each in its own process group, logging to a file."""

    def __init__(self, log_dir: Path) -> None:
        self.log_dir = log_dir
        log_dir.mkdir(parents=True, exist_ok=True)
        self.procs: dict[str, subprocess.Popen] = {}
        self.stopped: set[str] = set()

    def start(self, name: str, argv: list[str], env: dict[str, str]) -> subprocess.Popen:
        self.procs[name] = spawn(argv, self.log_dir / f"{name}.log", env, cwd=self.log_dir)
        return self.procs[name]

    def log(self, name: str) -> str:
        path = self.log_dir / f"{name}.log"
        return path.read_text(errors="replace") if path.is_file() else ""

    def logs(self) -> str:
        return "\n".join(f"--- {n}\n{self.log(n)[-2500:]}" for n in self.procs)

    def dead(self) -> list[str]:
        """Processes that exited without being stopped."""
        return [n for n, p in self.procs.items() if n not in self.stopped and p.poll() is not None]

    def stop(self, name: str, timeout: float = 30.0) -> int | None:
        self.stopped.add(name)
        return stop_tree(self.procs[name], timeout)  # with what it left in its group (ViZDoom engines)

    def stop_all(self) -> None:
        for name in reversed(list(self.procs)):
            self.stop(name)


@pytest.fixture
def procs(tmp_path: Path) -> Iterator[Procs]:
    yield from ending(Procs(tmp_path / "logs"), Procs.stop_all)


def start_router(procs: Procs, listen: list[str], users_file: Path, *settings: str) -> None:
    """deploy/zenoh.json5 as a Python router, with its login dictionary at ``users_file``."""
    users = f"transport/auth/usrpwd/dictionary_file={json.dumps(str(users_file))}"
    argv = [sys.executable, "-c", ROUTER_SCRIPT, str(ROUTER_CONF), json.dumps(listen), users, *settings]
    procs.start("router", argv, base_env({}))
    wait_for(lambda: "router ready" in procs.log("router"), "the router", 20, procs)


def wait_for(probe: Callable[[], Any], what: str, timeout: float, procs: Procs) -> Any:
    """Poll ``probe`` until it is truthy; fail at once (with the logs) when a process died."""
    deadline = time.monotonic() + timeout
    while True:
        value = probe()
        if value:
            return value
        if dead := procs.dead():
            raise AssertionError(f"{', '.join(dead)} exited while waiting for {what}\n{procs.logs()}")
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}\n{procs.logs()}")
        time.sleep(0.25)


def read_json(path: Path) -> dict[str, Any] | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def run_env(run: str) -> dict[str, str]:
    return {**SMALL, "NCPDOOM__NET__RUN": run}


# ------------------------------------------------------------------------------- static: the files


def docker_compose() -> tuple[str, dict[str, str]]:
    """Debian's docker-compose and a clean environment for it; the test is skipped where it is missing
    (.ci/run installs it, so CI always runs these tests)."""
    exe = shutil.which("docker-compose")
    if exe is None:
        pytest.skip("Debian's docker-compose is not installed (.ci/run installs it)")
    return exe, {k: v for k, v in os.environ.items() if not k.startswith(("COMPOSE_", "DOCKER_"))}


def test_compose_file_validates_with_docker_compose(tmp_path: Path) -> None:
    exe, env = docker_compose()
    done = subprocess.run([exe, "-f", str(COMPOSE), "config", "-q"], capture_output=True, text=True, env=env)
    assert done.returncode == 0, done.stderr
    # What compose resolves is what this file's tests run: the same commands, environment, checks.
    done = subprocess.run([exe, "-f", str(COMPOSE), "config"], capture_output=True, text=True, env=env)
    resolved = yaml.safe_load(done.stdout)["services"]
    mine = compose_spec()["services"]
    assert set(resolved) == {router_service(compose_spec()), *ROLES, *PROFILED, THIN_ACTOR}
    for name in [*ROLES, *PROFILED, THIN_ACTOR]:
        for field in ("command", "entrypoint", "environment", "restart", "profiles"):
            assert resolved[name].get(field) == interpolated(mine[name].get(field)), (name, field)
        assert [s["source"] for s in resolved[name]["secrets"]] == mine[name]["secrets"], name
        assert resolved[name]["healthcheck"]["test"] == mine[name]["healthcheck"]["test"], name
    # The validation can fail: a misspelt key is refused.
    broken = tmp_path / "docker-compose.yml"
    broken.write_text(COMPOSE.read_text().replace('    command: ["learner"', '    comand: ["learner"', 1))
    done = subprocess.run([exe, "-f", str(broken), "config", "-q"], capture_output=True, text=True, env=env)
    assert done.returncode != 0 and "comand" in done.stderr


def test_local_override_changes_only_the_router() -> None:
    """deploy/compose.local.yml: the router runs the project's image on the same zenoh.json5; the rest
    of the resolved stack is docker-compose.yml's, field for field."""
    exe, env = docker_compose()
    plain, local = (
        yaml.safe_load(
            subprocess.run(
                [exe, *files, "config"], capture_output=True, text=True, env=env, check=True, cwd=REPO
            ).stdout
        )["services"]
        for files in (["-f", str(COMPOSE)], ["-f", str(COMPOSE), "-f", str(LOCAL_OVERRIDE)])
    )
    router = router_service(compose_spec())
    assert {n: s for n, s in local.items() if n != router} == {n: s for n, s in plain.items() if n != router}
    changed = {k for k in {*plain[router], *local[router]} if plain[router].get(k) != local[router].get(k)}
    assert changed == {"image", "entrypoint", "command", "healthcheck"}, changed
    assert local[router]["image"] == plain["learner"]["image"]
    argv = [*local[router]["entrypoint"], *local[router]["command"]]
    (conf,) = [v.split(":")[1] for v in local[router]["volumes"] if v.split(":")[1].endswith("zenoh.json5")]
    assert argv == ["ncpdoom", "router", "--zenoh-config", conf]
    assert (
        local[router]["secrets"] == plain[router]["secrets"]
        and local[router]["ports"] == plain[router]["ports"]
    )


def test_gpu_override_gives_the_learner_and_infer_a_gpu() -> None:
    exe, env = docker_compose()
    env["TORCH_INDEX"] = "https://download.pytorch.org/whl/cu128"
    files = ["-f", str(COMPOSE), "-f", str(REPO / "docker-compose.gpu.yml")]
    done = subprocess.run([exe, *files, "config"], capture_output=True, text=True, env=env)
    assert done.returncode == 0, done.stderr
    resolved = yaml.safe_load(done.stdout)["services"]
    for name, field in (("learner", "NCPDOOM__LEARN__DEVICE"), ("infer", "NCPDOOM__INFER__DEVICE")):
        (device,) = resolved[name]["deploy"]["resources"]["reservations"]["devices"]
        assert device["driver"] == "nvidia" and device["capabilities"] == ["gpu"]
        assert resolved[name]["environment"][field] == "cuda"
        assert resolved[name]["build"]["args"]["TORCH_INDEX"].endswith("/cu128")
        assert resolved[name]["environment"]["NCPDOOM__NET__USER"] == name  # the base file's login kept
    assert "deploy" not in resolved["actor"] or "resources" not in resolved["actor"]["deploy"]  # CPUs
    # The values it sets are valid config for those services.
    from common.config import Config

    for spec in ("cuda", "cuda:1", "auto", "cpu"):
        Config.model_validate({"learn": {"device": spec}, "infer": {"device": spec}})


def test_compose_services_are_deployable_as_described() -> None:
    spec = compose_spec()
    services = spec["services"]
    router = services[router_service(spec)]
    published = published_ports(router)
    # Other machines' actors: every interface, with no host address (an explicit 0.0.0.0 breaks podman).
    assert published[str(router_port())] == ""
    # The REST plugin takes PUT with no login: it listens on the router's own loopback, never published.
    rest = json.loads(zenoh.Config.from_file(str(ROUTER_CONF)).get_json("plugins/rest/http_port"))
    rest_host, rest_port = str(rest).rsplit(":", 1)
    assert ipaddress.ip_address(rest_host).is_loopback and rest_port not in published
    assert any(v.endswith(":/etc/zenoh/zenoh.json5:ro") for v in router["volumes"])
    for name in ROLES:
        svc = services[name]
        assert svc["restart"] in ("always", "unless-stopped", "on-failure")
        assert "container_name" not in svc and "hostname" not in svc  # either would break --scale
        # The entry point runs the service's ncpdoom subcommand with the shared config file.
        argv = " ".join([*svc.get("entrypoint", image_entrypoint()), *svc["command"]])
        assert f"ncpdoom {name} --config /etc/ncpdoom/ncpdoom.toml" in argv, argv
        assert "./deploy/ncpdoom.toml:/etc/ncpdoom/ncpdoom.toml:ro" in svc["volumes"]
        assert svc["environment"]["NCPDOOM__NET__CONNECT"] == json.dumps([compose_router_endpoint(spec)])
        assert svc["healthcheck"]["test"][1:4] == ["python", "-m", "services.health"]
        assert "health" in cli.SERVICES and "watch" in cli.SERVICES
    for name, profile in PROFILED.items():
        assert services[name]["profiles"] == [profile]
    # Secrets: each service logs in as its own role with a password file mounted from outside git.
    for name in [*ROLES, *PROFILED]:
        env = services[name]["environment"]
        assert env["NCPDOOM__NET__USER"] == name and "NCPDOOM__NET__PASSWORD" not in env
        (secret,) = services[name]["secrets"]  # its own password and nothing else
        assert env["NCPDOOM__NET__PASSWORD_FILE"] == f"/run/secrets/{secret}"
        assert interpolate(spec["secrets"][secret]["file"]) == f"./secrets/{name}.password"
    assert router["secrets"] == ["zenoh-users"]
    assert interpolate(spec["secrets"]["zenoh-users"]["file"]) == "./secrets/users"
    dictionary = json.loads(zenoh.Config.from_file(str(ROUTER_CONF)).get_json("transport/auth/usrpwd"))
    assert dictionary["dictionary_file"] == "/run/secrets/zenoh-users"
    ignored = subprocess.run(["git", "check-ignore", "-q", "secrets/users"], cwd=REPO)
    if ignored.returncode != 128:  # 128: not a git checkout (e.g. an unpacked tarball)
        assert ignored.returncode == 0, "secrets/ must be git-ignored"
    assert "!secrets" not in (REPO / ".dockerignore").read_text()  # and never copied into the image
    for name in ("learner", "monitor"):  # both keep their files in the named volume
        assert any(v.split(":")[0] in spec["volumes"] for v in services[name]["volumes"])
    assert "--id" not in " ".join(services["actor"]["command"])  # ids come from the hostname


def test_dockerfile_builds_cpu_torch_by_default_and_runs_unprivileged() -> None:
    text = DOCKERFILE.read_text()
    args = dict(re.findall(r"^ARG (\w+)=(\S+)$", text, re.MULTILINE))
    assert args["TORCH_INDEX"] == "https://download.pytorch.org/whl/cpu"
    make_torch = re.search(r"^TORCH_SPEC \?= (\S+)$", (REPO / "Makefile").read_text(), re.MULTILINE)
    assert make_torch is not None and f"torch=={args['TORCH_VERSION']}" == make_torch.group(1)
    assert args["ZENOH_VERSION"] in str(compose_spec()["services"][router_service(compose_spec())]["image"])
    assert re.search(
        r'pip install \$\{TORCH_INDEX:\+--index-url "\$TORCH_INDEX"\} "torch==\$TORCH_VERSION"', text
    )
    users = re.findall(r"^USER (\S+)$", text, re.MULTILINE)
    assert users and users[-1] not in ("root", "0")
    # Every COPY source exists and the whitelist in .dockerignore lets it in (COPY --from: from a stage).
    allowed = [
        ln[1:].rstrip("/") for ln in (REPO / ".dockerignore").read_text().splitlines() if ln[:1] == "!"
    ]
    assert re.findall(r"^COPY --from=(\S+) ", text, re.MULTILINE) == ["code", "code"]  # one copy of the code
    for line in re.findall(r"^COPY (?!--from=)(.+)$", text, re.MULTILINE):
        for source in line.split()[:-1]:
            assert (REPO / source).exists(), source
            assert source in allowed, f"{source} is not let in by .dockerignore"
    # The dependency layers install exactly pyproject's dependencies: the core alone in the thin actor,
    # the core and the `train` extra (torch, ncps, ...) in the full image.
    joined = text.replace("\\\n", "")  # as Docker reads continued lines
    snippets = re.findall(r'^RUN python -c "(.+?)"\s+> /tmp/requirements.txt', joined, re.MULTILINE)
    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    core, train = project["dependencies"], project["optional-dependencies"]["train"]
    installed = [
        subprocess.run(
            [sys.executable, "-c", snippet], cwd=REPO, capture_output=True, text=True, check=True
        ).stdout.split("\n")[:-1]
        for snippet in snippets
    ]
    assert installed == [core, core + train]
    assert not any(d.startswith(("torch", "ncps")) for d in core) and any(d.startswith("ncps") for d in train)
    stages = re.findall(r"^FROM \S+ AS (\S+)$", text, re.MULTILINE)
    assert stages[-1] == "full" and "actor-thin" in stages  # `docker build .` gives the full image


def test_router_config_loads_and_stores_the_metrics_keys() -> None:
    conf = zenoh.Config.from_file(str(ROUTER_CONF))
    assert json.loads(conf.get_json("mode")) == "router"
    storages = json.loads(conf.get_json("plugins/storage_manager/storages"))
    stored = [zenoh.KeyExpr(s["key_expr"]) for s in storages.values()]
    assert {s["volume"] for s in storages.values()} == {"memory"}
    for run in ("default", "exp-2", "a.b_c"):
        metrics = [keys.summary(run), keys.stats(run)]
        for key in metrics:  # each metrics key has its latest value stored...
            assert sum(ke.includes(zenoh.KeyExpr(key)) for ke in stored) == 1, key
        for ke in stored:  # ...and each storage holds metrics only: never experience or weights
            assert any(ke.includes(zenoh.KeyExpr(k)) for k in metrics)
            others = [
                keys.weights(run),
                keys.experience(run, "actor-1"),
                keys.episode(run, "actor-1"),
                keys.heartbeat(run, "actor", "a"),
                keys.alive(run, "learner", "learner"),
            ]
            assert not any(ke.intersects(zenoh.KeyExpr(k)) for k in others), ke
    # The access rules ship switched on, default deny.
    assert json.loads(conf.get_json("access_control/enabled")) is True
    assert json.loads(conf.get_json("access_control/default_permission")) == "deny"


def _client(endpoint: str, user: str, password: str) -> zenoh.Session:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("connect/timeout_ms", "3000")
    conf.insert_json5("transport/auth/usrpwd/user", json.dumps(user))
    conf.insert_json5("transport/auth/usrpwd/password", json.dumps(password))
    return zenoh.open(conf)


def test_router_access_rules(tmp_path: Path, procs: Procs) -> None:
    """deploy/zenoh.json5 as shipped, with a user dictionary: each role writes its own plane."""
    users = {"actor": "pa", "learner": "pl", "monitor": "pm", "viewer": "pv"}
    dictionary = tmp_path / "users.txt"
    dictionary.write_text("".join(f"{u}:{p}\n" for u, p in users.items()))
    endpoint = free_tcp_endpoint()
    start_router(procs, [endpoint], dictionary)
    run = "acl"
    with contextlib.ExitStack() as stack:
        s = {u: stack.enter_context(_client(endpoint, u, p)) for u, p in users.items()}
        writer = stack.enter_context(_client(endpoint, "viewer", "pv"))  # not the subscriber's own session
        got: list[tuple[str, str]] = []
        sub = s["viewer"].declare_subscriber(
            "ncpdoom/**", lambda x: got.append((str(x.key_expr), x.payload.to_string()))
        )
        tokens: list[str] = []
        live = (
            s["viewer"]
            .liveliness()
            .declare_subscriber("ncpdoom/**", lambda x: tokens.append(str(x.key_expr)))
        )
        probe = keys.weights("acl-probe")  # the learner's own plane in another run: left out below

        def subscribed() -> bool:
            s["learner"].put(probe, "probe")
            return (probe, "probe") in got

        wait_for(subscribed, "the viewer's subscriber at the router", 20, procs)
        s["learner"].put(keys.weights(run), "learner")
        s["actor"].put(keys.weights(run), "actor")  # only the learner writes ai/**
        s["actor"].put("ncpdoom/**", "wildcard")  # not even through a wildcard
        s["actor"].put(keys.episode(run, "a1"), "actor")
        s["learner"].put(keys.episode(run, "a1"), "learner")  # only actors write state/**
        s["monitor"].put(keys.summary(run), "monitor")
        writer.put(keys.summary(run), "viewer")  # a viewer only reads
        t_own = s["actor"].liveliness().declare_token(keys.alive(run, "actor", "a1"))
        t_fake = s["actor"].liveliness().declare_token(keys.alive(run, "learner", "learner"))
        q_fake = s["actor"].declare_queryable(
            keys.weights(run), lambda q: q.reply(keys.weights(run), "actor")
        )
        q_real = s["learner"].declare_queryable(
            keys.weights(run), lambda q: q.reply(keys.weights(run), "learner")
        )
        allowed = [
            (keys.weights(run), "learner"),
            (keys.episode(run, "a1"), "actor"),
            (keys.summary(run), "monitor"),
        ]
        own = keys.alive(run, "actor", "a1")
        wait_for(
            lambda: all(a in got for a in allowed) and own in tokens, "the allowed puts and token", 20, procs
        )

        def answered() -> list[str]:  # the learner's queryable reached the router (and nothing else answers)
            replies = [
                r.ok.payload.to_string() for r in s["viewer"].get(keys.weights(run), timeout=3) if r.ok
            ]
            return replies if "learner" in replies else []

        replies = wait_for(answered, "the learner's weights queryable", 20, procs)
        time.sleep(1.0)  # the window in which nothing refused may arrive: an absence is what is checked
        assert sorted(x for x in got if x[0] != probe) == sorted(allowed), got
        assert tokens == [own]
        assert replies == ["learner"]
        for entity in (sub, live, t_own, t_fake, q_fake, q_real):
            entity.undeclare()
    with pytest.raises(zenoh.ZError):
        _client(endpoint, "learner", "wrong").close()  # a wrong password does not even connect


def test_health_matches_only_the_default_ids_made_on_this_host() -> None:
    host = process_id().rsplit("-", 1)[0]
    mine = health.this_host_pattern()
    assert health.matches(f"actor-{host}-12", None, mine)  # an actor's default id here
    assert health.matches(f"{host}-7", None, mine)  # a monitor's
    for other in (f"actor-x{host}-12", f"actor-{host}x-12", f"actor-{host}-", "learner", f"{host}-7-a"):
        assert not health.matches(other, None, mine), other
    assert health.matches("actor-3", "actor-*", None) and not health.matches("eval-0", "actor-*", None)


def test_watch_prints_each_summary_once_and_skips_malformed_ones(capsys: pytest.CaptureFixture) -> None:
    built = run_metrics.RunMetrics("r", 10, start_time=100.0).build_summary(101.0)
    printer = watch.Printer(json_out=None)
    first = printer.decode(codec.encode_summary(built))
    assert first is not None and printer.show(first)
    again = printer.decode(codec.encode_summary(built))  # the same one, from the query and the subscription
    assert again is not None and not printer.show(again)
    assert printer.decode(b'{"v": 1, "kind": "summary", "run": "r"}') is None  # fields missing
    assert printer.decode(b"not json") is None
    assert printer.rejects.total == 2 and printer.printed == 1
    assert capsys.readouterr().out == run_metrics.format_line(built) + "\n"


# ------------------------------------------------------------------------------ dynamic: the services


def _summary_ok(path: Path, actor_ids: list[str], need_updates: bool) -> dict[str, Any] | None:
    summary = read_json(path)
    if summary is None:
        return None
    actors = summary.get("actors", {})
    if not all(actors.get(a, {}).get("episodes", 0) > 0 for a in actor_ids):
        return None
    if need_updates and not (summary["learner"].get("updates") or 0) > 0:
        return None
    return summary


def test_compose_services_train_against_a_local_router(tmp_path: Path, procs: Procs) -> None:
    spec = compose_spec()
    endpoint = free_tcp_endpoint()
    variables = make_secrets(tmp_path / "secrets")
    start_router(procs, [endpoint], secret_source(spec, "zenoh-users", variables))
    volumes = tmp_path / "volumes"
    env = run_env(f"deploy-{secrets.token_hex(3)}")
    services = {name: Service(spec, name, volumes, endpoint, variables) for name in ROLES}
    hosts = {"learner": container_hostname(), "monitor": container_hostname()}
    actor_hosts = [container_hostname(), container_hostname()]  # `--scale actor=2`

    def start(name: str, svc: Service, host: str) -> subprocess.Popen:
        return procs.start(name, in_container(svc.argv, host), base_env({**svc.env, **env}))

    start("learner", services["learner"], hosts["learner"])
    start("monitor", services["monitor"], hosts["monitor"])
    pids = [start(f"actor-{i}", services["actor"], h).pid for i, h in enumerate(actor_hosts)]
    # The scaling scheme: actor-HOSTNAME-PID, the pid being the service's own (sh and unshare exec it).
    if UTS_PROBLEM is None:
        actor_ids = [f"actor-{h}-{pid}" for h, pid in zip(actor_hosts, pids)]
    else:
        actor_ids = [f"actor-{socket.gethostname()}-{pid}" for pid in pids]
    summary_path = services["monitor"].path("/var/lib/ncpdoom/run") / "summary.json"
    summary = wait_for(
        lambda: _summary_ok(summary_path, actor_ids, need_updates=True),
        "episodes of both actors and learner updates in the summary",
        150,
        procs,
    )
    assert summary["learner"]["alive"] and summary["train"]["episodes"] > 0
    assert summary["actors_alive"] == 2, summary["actors"]
    # The actors' games are seeded from their hostnames: the seed expression differs between replicas.
    (seed,) = re.findall(r"--seed (\"\$\(.+?\)\")", " ".join(services["actor"].argv))
    if UTS_PROBLEM is None:
        seeds = {
            subprocess.run(
                in_container(["sh", "-c", f"echo {seed}"], h), capture_output=True, text=True
            ).stdout
            for h in actor_hosts
        }
        assert len(seeds) == 2 and all(x.strip().isdigit() for x in seeds), seeds

    # The compose healthchecks, run as Docker runs them: inside each container, with its environment.
    def health(name: str, svc: Service, host: str, *extra: str) -> subprocess.CompletedProcess:
        argv = in_container([*svc.health, *extra], host)
        return subprocess.run(
            argv, env=base_env({**svc.env, **env}), capture_output=True, text=True, timeout=60, cwd=tmp_path
        )

    for name, host in [*hosts.items(), *(("actor", h) for h in actor_hosts)]:
        done = health(name, services[name], host)
        assert done.returncode == 0, (name, done.stdout, done.stderr)
    missing = health("learner", services["learner"], hosts["learner"], "--id", "nobody", "--timeout", "2")
    assert missing.returncode == 1

    # `ncpdoom watch` from "another host", logged in as the read-only viewer: the latest summary, as JSON.
    viewer = str(tmp_path / "secrets" / "viewer.password")
    watch_argv = [str(BIN / "ncpdoom"), "watch", "--connect", endpoint, "--run", env["NCPDOOM__NET__RUN"]]
    watch_argv += ["--once", "--json", "-", "--user", "viewer", "--password-file", viewer]
    watch = subprocess.run(watch_argv, env=base_env({}), capture_output=True, text=True, timeout=90)
    assert watch.returncode == 0, watch.stderr
    watched = json.loads(watch.stdout.splitlines()[-1])
    assert watched["run"] == env["NCPDOOM__NET__RUN"] and set(actor_ids) <= set(watched["actors"])
    # Without a login the router lets no one in, not even to read.
    anonymous = subprocess.run(
        [*watch_argv[:-4], "--timeout", "5"],
        env=base_env({"NCPDOOM__NET__CONNECT_TIMEOUT_S": "3"}),
        capture_output=True,
        text=True,
        timeout=90,
    )
    assert anonymous.returncode != 0

    # A restarted learner container resumes from the checkpoint in its volume.
    assert procs.stop("learner") == 0
    run_dir = services["learner"].path("/var/lib/ncpdoom/run")
    assert any((run_dir / "checkpoints").iterdir())
    start("learner-restarted", services["learner"], hosts["learner"])
    wait_for(lambda: "resumed from" in procs.log("learner-restarted"), "the learner to resume", 60, procs)


def test_compose_remote_profile_plays_through_the_inference_service(tmp_path: Path, procs: Procs) -> None:
    """`docker compose --profile remote up --scale actor=0`: thin actors, the `infer` service."""
    spec = compose_spec()
    thin = spec["services"]["remote-actor"]
    assert thin["profiles"] == ["remote"] and thin["build"]["target"] == "actor-thin"
    assert thin["image"] != spec["services"]["actor"]["image"]  # the small image, no torch
    assert thin["environment"]["NCPDOOM__NET__USER"] == "actor" and thin["secrets"] == ["actor-password"]
    endpoint = free_tcp_endpoint()
    variables = make_secrets(tmp_path / "secrets")
    start_router(procs, [endpoint], secret_source(spec, "zenoh-users", variables))
    env = run_env(f"remote-{secrets.token_hex(3)}")
    names = ("learner", "infer", "monitor", "remote-actor")
    services = {n: Service(spec, n, tmp_path / "volumes", endpoint, variables) for n in names}
    services["actor"] = services.pop("remote-actor")
    assert "--inference remote" in " ".join(services["actor"].argv)
    hosts = {n: container_hostname() for n in services}
    pids = {
        n: procs.start(n, in_container(s.argv, hosts[n]), base_env({**s.env, **env})).pid
        for n, s in services.items()
    }
    actor_id = f"actor-{hosts['actor'] if UTS_PROBLEM is None else socket.gethostname()}-{pids['actor']}"
    summary_path = services["monitor"].path("/var/lib/ncpdoom/run") / "summary.json"
    wait_for(
        lambda: _summary_ok(summary_path, [actor_id], need_updates=True),
        f"episodes of the remote actor {actor_id} and learner updates in the summary",
        150,
        procs,
    )
    wait_for(lambda: "remote inference over" in procs.log("actor"), "the actor's remote mode", 10, procs)
    svc = services["infer"]
    done = subprocess.run(
        in_container(svc.health, hosts["infer"]),
        env=base_env({**svc.env, **env}),
        capture_output=True,
        text=True,
        timeout=60,
        cwd=tmp_path,
    )
    assert done.returncode == 0, (done.stdout, done.stderr)


@pytest.fixture
def veth() -> Iterator[VethNamespace]:
    net = VethNamespace()
    problem = net.create()
    if problem is not None:
        pytest.skip(problem)
    try:
        yield net
    finally:
        net.delete()


def test_actor_on_another_host_reaches_the_monitor(tmp_path: Path, veth: VethNamespace, procs: Procs) -> None:
    # `veth` before `procs`: fixtures are torn down in reverse, so the processes stop before the link goes.
    spec = compose_spec()
    local, remote = free_tcp_endpoint(), free_tcp_endpoint(veth.host_ip)
    variables = make_secrets(tmp_path / "secrets")
    start_router(procs, [local, remote], secret_source(spec, "zenoh-users", variables))
    env = run_env(f"netns-{secrets.token_hex(3)}")
    monitor = Service(spec, "monitor", tmp_path / "volumes", local, variables)
    actor = Service(spec, "actor", tmp_path / "volumes", remote, variables)  # connects to the veth address
    assert json.loads(actor.env["NCPDOOM__NET__CONNECT"]) == [remote]
    # Inside the namespace the router's loopback address leads nowhere: only the veth pair gets out.
    host, port = local.removeprefix("tcp/").rsplit(":", 1)
    probe = f"import socket; socket.create_connection(({host!r}, {port}), timeout=2)"
    assert can_run("ip", "netns", "exec", veth.ns, sys.executable, "-c", probe) is not None
    procs.start("monitor", in_container(monitor.argv, container_hostname()), base_env({**monitor.env, **env}))
    name = container_hostname()
    pid = procs.start("actor", in_container(actor.argv, name, veth.ns), base_env({**actor.env, **env})).pid
    actor_id = f"actor-{name if UTS_PROBLEM is None else socket.gethostname()}-{pid}"
    summary_path = monitor.path("/var/lib/ncpdoom/run") / "summary.json"
    summary = wait_for(
        lambda: _summary_ok(summary_path, [actor_id], need_updates=False),
        f"episodes of {actor_id} (over the veth pair) in the monitor's summary",
        90,
        procs,
    )
    assert summary["actors"][actor_id]["alive"]
