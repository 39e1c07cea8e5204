"""deploy/k8s, the kustomize base for Kubernetes, checked without a cluster (none runs here).

* The kustomization is rendered by ``kubectl kustomize`` (the tests that need kubectl skip with one line
  where it is not installed), the base and the base with its Components, and every resource is
  validated against the Kubernetes OpenAPI schemas of pinned versions, offline, with
  ``kubernetes-validate`` (it ships the schemas; strict: an unknown field fails).
  Every file in deploy/k8s must be used by a kustomization: kustomize fails without any one of them.
* The manifests name the same images, commands, ports, router endpoint, key space, users, password
  files, secrets and config files as docker-compose.yml, and the copies of deploy/zenoh.json5 and
  deploy/ncpdoom.toml that kustomize needs (it loads no file from above its folder) equal the originals.
* Secrets made by `make secrets`' command become, through the documented ``kubectl create secret``
  commands (client-side dry run), exactly the Secrets the pods mount.
* An actor pod's container (its command with Kubernetes' ``$(VAR)`` expansion, its environment with the
  pod name from the downward API, its mounts) runs as a process against a router from deploy/k8s's
  zenoh.json5 with the login on: its id is the pod name, and its probe passes for that pod only.
"""

from __future__ import annotations

import base64
import copy
import fnmatch
import functools
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import tomllib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import kubernetes_validate
import pytest
import yaml
import zenoh
from helpers import ending

from common.config import MonitorConfig
from common.wire import keys
from services import security

REPO = Path(__file__).resolve().parents[2]
K8S = REPO / "deploy" / "k8s"
COMPONENTS = (K8S / "remote",)  # the Components in deploy/k8s, rendered on top of the base
COMPOSE = REPO / "docker-compose.yml"
DOCKERFILE = REPO / "Dockerfile"
# The Kubernetes versions whose schemas every manifest must satisfy: the oldest one the manifests are
# meant for (StatefulSet.serviceName still required there) and a recent one.
K8S_VERSIONS = ("1.30.0", "1.35.0")
# The copies kustomize needs, and their originals.
COPIES = {
    K8S / "zenoh.json5": REPO / "deploy" / "zenoh.json5",
    K8S / "ncpdoom.toml": REPO / "deploy" / "ncpdoom.toml",
}
NCPDOOM_ROLES = ("learner", "actor", "monitor", "infer")  # the compose services built from the ncpdoom image
WORKLOADS = ("Deployment", "StatefulSet")

Resource = dict[str, Any]


# ------------------------------------------------------------------------------ rendered by kustomize


def kubectl() -> str:
    """kubectl's path; the one skip of every test that needs it (kustomize renders, dry runs)."""
    exe = shutil.which("kubectl")
    if exe is None:
        pytest.skip("kubectl is not installed: deploy/k8s is not rendered (kubectl kustomize) nor dry-run")
    return exe


def kustomize(target: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([kubectl(), "kustomize", str(target)], capture_output=True, text=True, timeout=120)


def overlay(base: Path, components: tuple[Path, ...], where: Path) -> Path:
    """An overlay in ``where`` (outside ``base``: inside it would be a cycle): ``base`` plus
    ``components``, paths relative to the overlay as kustomize wants them."""
    where.mkdir(parents=True, exist_ok=True)
    rel = [os.path.relpath(p, where) for p in (base, *components)]
    (where / "kustomization.yaml").write_text(yaml.safe_dump({"resources": rel[:1], "components": rel[1:]}))
    return where


@functools.cache
def _rendered(components: tuple[Path, ...]) -> str:
    with tempfile.TemporaryDirectory() as tmp:
        target = overlay(K8S, components, Path(tmp) / "overlay") if components else K8S
        done = kustomize(target)
    assert done.returncode == 0, done.stderr
    return done.stdout


def render(components: tuple[Path, ...] = ()) -> list[Resource]:
    """``kubectl kustomize deploy/k8s``, with ``components`` added as an overlay adds them (parsed anew
    on each call: a test may change what it gets)."""
    return [d for d in yaml.safe_load_all(_rendered(components)) if d is not None]


def load_docs(path: Path) -> list[Resource]:
    return [d for d in yaml.safe_load_all(path.read_text()) if d is not None]


def by_key(resources: list[Resource]) -> dict[tuple[str, str], Resource]:
    out = {(r["kind"], r["metadata"]["name"]): r for r in resources}
    assert len(out) == len(resources), "two resources of one kind share a name"
    return out


GENERATED = {
    g["name"] for g in yaml.safe_load((K8S / "kustomization.yaml").read_text())["configMapGenerator"]
}


# the base, and the base with its Components (rendered in the test, so that a missing kubectl skips
# from one place)
RENDERINGS = pytest.mark.parametrize("components", [(), COMPONENTS], ids=["base", "base+remote"])


# ----------------------------------------------------------------------- 1: schemas, and the renderings


def test_every_file_in_deploy_k8s_is_used_by_a_kustomization(tmp_path: Path) -> None:
    """kustomize fails without any one of deploy/k8s's files (the base and its Components), and renders
    the copy with them all."""
    tree = tmp_path / "k8s"
    shutil.copytree(K8S, tree)
    components = tuple(tree / c.relative_to(K8S) for c in COMPONENTS)
    target = overlay(tree, components, tmp_path / "overlay")
    assert kustomize(target).returncode == 0
    for path in sorted(p for p in tree.rglob("*") if p.is_file()):
        kept = path.read_bytes()
        path.unlink()
        try:
            assert kustomize(target).returncode != 0, f"{path.relative_to(tree)} is used by no kustomization"
        finally:
            path.write_bytes(kept)
    # every kustomization folder is the base or a Component rendered here
    dirs = {p.parent for p in K8S.rglob("kustomization.yaml")}
    assert dirs == {K8S, *COMPONENTS}


@RENDERINGS
def test_generated_configmaps_are_named_by_their_content(components: tuple[Path, ...]) -> None:
    """The generated ConfigMaps carry kustomize's hash suffix, and the pods mount them by that name."""
    rendered = render(components)
    names = {r["metadata"]["name"] for r in rendered if r["kind"] == "ConfigMap"}
    assert len(names) == len(GENERATED)
    for gen in GENERATED:
        assert any(re.fullmatch(rf"{re.escape(gen)}-[a-z0-9]{{10}}", n) for n in names), gen
    for pod in workloads(rendered).values():
        for kind, name, _ in mounted_files(pod).values():
            if kind == "configMap":
                assert name in names, name


@RENDERINGS
def test_every_manifest_passes_the_kubernetes_schemas_offline(components: tuple[Path, ...]) -> None:
    rendered = render(components)
    kinds = {r["kind"] for r in rendered}
    assert {"ConfigMap", "Service", "Deployment", "StatefulSet", "NetworkPolicy"} <= kinds
    for version in K8S_VERSIONS:
        for res in rendered:
            try:
                kubernetes_validate.validate(res, version, strict=True)
            except kubernetes_validate.ValidationError as exc:
                raise AssertionError(f"{res['kind']}/{res['metadata']['name']} on {version}: {exc}") from exc


def test_the_validator_rejects_what_a_cluster_would() -> None:
    """The schema check is not vacuous: a misspelt field, a wrong type, a missing one all fail it."""
    actor = by_key(render())["Deployment", "actor"]
    container = actor["spec"]["template"]["spec"]["containers"][0]
    kubernetes_validate.validate(actor, K8S_VERSIONS[0], strict=True)
    broken = []
    misspelt = copy.deepcopy(actor)
    misspelt["spec"]["template"]["spec"]["containers"][0]["livenesProbe"] = container["livenessProbe"]
    broken.append(misspelt)
    wrong_type = copy.deepcopy(actor)
    wrong_type["spec"]["replicas"] = "two"
    broken.append(wrong_type)
    missing = copy.deepcopy(actor)
    del missing["spec"]["selector"]
    broken.append(missing)
    learner = copy.deepcopy(by_key(render())["StatefulSet", "learner"])
    del learner["spec"]["serviceName"]  # required before Kubernetes 1.33
    broken.append(learner)
    for res in broken:
        with pytest.raises(kubernetes_validate.ValidationError):
            kubernetes_validate.validate(res, K8S_VERSIONS[0], strict=True)


# ------------------------------------------------------------------------------- 2: the same as compose


def compose_spec() -> dict[str, Any]:
    return yaml.safe_load(COMPOSE.read_text())


def compose_default(value: str) -> str:
    """Compose's interpolation with nothing set: ``${X:-d}`` is ``d``, ``$$`` is ``$``."""
    value = re.sub(r"(?<!\$)\$\{[A-Za-z_][A-Za-z0-9_]*(?::?-([^}]*))?\}", lambda m: m.group(1) or "", value)
    return value.replace("$$", "$")


def workloads(resources: list[Resource]) -> dict[str, Resource]:
    """component label -> its Deployment or StatefulSet."""
    out = {}
    for res in resources:
        if res["kind"] in WORKLOADS:
            out[res["metadata"]["labels"]["app.kubernetes.io/component"]] = res
    return out


def container(res: Resource) -> dict[str, Any]:
    (c,) = res["spec"]["template"]["spec"]["containers"]
    return c


def env_of(c: dict[str, Any]) -> dict[str, str]:
    return {e["name"]: e["value"] for e in c.get("env", []) if "value" in e}


def mounted_files(res: Resource) -> dict[str, tuple[str, str, str]]:
    """Path in the container -> (volume kind, source name, key) for each ConfigMap and Secret file."""
    spec = res["spec"]["template"]["spec"]
    volumes = {v["name"]: v for v in spec.get("volumes", [])}
    out = {}
    for mount in container(res).get("volumeMounts", []):
        vol = volumes.get(mount["name"])
        if vol is None:
            continue
        sources = (
            [{"configMap": vol["configMap"]}]
            if "configMap" in vol
            else vol.get("projected", {}).get("sources", [])
        )
        for source in sources:
            for kind in ("configMap", "secret"):
                if kind in source:
                    name = source[kind]["name"]
                    items = source[kind].get("items")
                    assert items, f"{res['metadata']['name']}: mount {kind} {name} by items, key by key"
                    for item in items:
                        out[f"{mount['mountPath']}/{item['path']}"] = (kind, name, item["key"])
    return out


def configmap_data(resources: list[Resource], name: str) -> dict[str, str]:
    (cm,) = [r for r in resources if r["kind"] == "ConfigMap" and r["metadata"]["name"] == name]
    return cm["data"]


def test_the_copies_kustomize_loads_equal_deploy_originals() -> None:
    for copy_path, original in COPIES.items():
        assert copy_path.read_bytes() == original.read_bytes(), (
            f"{copy_path.relative_to(REPO)} differs from {original.relative_to(REPO)}: "
            f"cp {original.relative_to(REPO)} {copy_path.relative_to(REPO)}"
        )


def test_same_images_commands_and_health_checks_as_compose() -> None:
    spec, res = compose_spec(), render(COMPONENTS)
    services, pods = spec["services"], workloads(res)
    assert set(pods) == {"router", *NCPDOOM_ROLES}
    router = container(pods["router"])
    assert router["image"] == compose_default(services["zenoh"]["image"]) == "eclipse/zenoh:1.10.2"
    assert router["args"] == services["zenoh"]["command"]
    assert env_of(router)["RUST_LOG"] == compose_default(services["zenoh"]["environment"]["RUST_LOG"])
    entrypoint = json.loads(
        next(ln for ln in DOCKERFILE.read_text().splitlines() if ln.startswith("ENTRYPOINT "))[11:]
    )
    for role in NCPDOOM_ROLES:
        # Rendered with the remote component: its actors are compose's `remote-actor` (the thin image).
        svc = services["remote-actor" if role == "actor" else role]
        c = container(pods[role])
        assert c["image"] == compose_default(svc["image"]), role
        assert c["image"] == ("ncpdoom-actor:latest" if role == "actor" else "ncpdoom:latest"), role
        assert c["imagePullPolicy"] == "IfNotPresent", role  # a `latest` tag would pull Always
        health = svc["healthcheck"]["test"]
        probes = [c[p]["exec"]["command"] for p in ("startupProbe", "livenessProbe")]
        if role == "actor":
            # compose runs `ncpdoom actor` through sh with a seed hashed from the hostname; here the id and
            # the seed come from the pod name, and so does the probe's --id (instead of --this-host)
            assert c["command"] == svc["entrypoint"] == ["/bin/sh", "-c"]
            (script,) = c["args"]
            compose_script = compose_default(svc["command"][0])
            assert compose_script.startswith(
                "exec ncpdoom actor --config /etc/ncpdoom/ncpdoom.toml --inference "
            )
            assert script.startswith("exec ncpdoom actor --config /etc/ncpdoom/ncpdoom.toml --inference ")
            assert "| cksum | cut -d ' ' -f 1)" in compose_script and "| cksum | cut -d ' ' -f 1)" in script
            assert health[-1] == "--this-host"
            for probe in probes:
                assert probe[:2] == ["/bin/sh", "-c"]
                assert probe[2].split() == ["exec", *health[1:-1], "--id", '"$POD_NAME"']
        else:
            assert "command" not in c, role  # the image's entry point, as compose
            assert [*entrypoint, *c["args"]] == [*entrypoint, *svc["command"]], role
            for probe in probes:
                assert probe == health[1:], role
        assert svc["healthcheck"]["test"][0] == "CMD"


def test_same_ports_endpoint_and_key_space_as_compose() -> None:
    spec, res = compose_spec(), render(COMPONENTS)
    services, pods = spec["services"], workloads(res)
    svcs = {r["metadata"]["name"]: r for r in res if r["kind"] == "Service"}
    router_labels = pods["router"]["spec"]["template"]["metadata"]["labels"]

    # The router's ports: compose publishes 7447 (Zenoh) only; zenoh.json5 listens on 7447 (and the REST
    # plugin on the router's loopback only: it takes PUT with no login).
    compose_ports = {int(compose_default(p).rsplit(":", 1)[1]) for p in services["zenoh"]["ports"]}
    router_service = svcs["zenoh"]  # compose's service name: the endpoint stays tcp/zenoh:7447
    assert {p["port"] for p in router_service["spec"]["ports"]} == compose_ports == {7447}
    assert router_service["spec"]["selector"].items() <= router_labels.items()
    zconf = zenoh.Config.from_file(str(K8S / "zenoh.json5"))
    (listen,) = json.loads(zconf.get_json("listen/endpoints"))
    assert int(listen.rsplit(":", 1)[1]) == 7447
    container_ports = {p["containerPort"] for p in container(pods["router"])["ports"]}
    assert container_ports == compose_ports

    # Every ncpdoom pod connects where compose's containers do: the router Service, by name and port.
    compose_connect = services["learner"]["environment"]["NCPDOOM__NET__CONNECT"]
    (endpoint,) = json.loads(compose_connect)
    for role in NCPDOOM_ROLES:
        env = env_of(container(pods[role]))
        assert env["NCPDOOM__NET__CONNECT"] == services[role]["environment"]["NCPDOOM__NET__CONNECT"], role
        assert json.loads(env["NCPDOOM__NET__CONNECT"]) == [f"tcp/{router_service['metadata']['name']}:7447"]
        assert endpoint == f"tcp/{router_service['metadata']['name']}:7447"
        # the key space: the run comes from the same ncpdoom.toml, overridden by neither
        assert not any(k.startswith("NCPDOOM__NET__RUN") for k in env), role
        assert not any(k.startswith("NCPDOOM__NET__RUN") for k in services[role]["environment"]), role
        # every variable compose sets, set here to the same value
        for name, value in services[role]["environment"].items():
            assert env.get(name) == compose_default(str(value)), (role, name)

    # The router's probe asks the REST plugin for the run's summary key from inside the pod (the plugin
    # listens on its loopback), as compose's healthcheck does.
    run = tomllib.loads(COPIES[K8S / "ncpdoom.toml"].read_text())["net"]["run"]
    compose_test = services["zenoh"]["healthcheck"]["test"]
    rest = json.loads(zconf.get_json("plugins/rest/http_port"))
    assert rest == "127.0.0.1:8000"
    for probe in ("readinessProbe", "livenessProbe"):
        command = container(pods["router"])[probe]["exec"]["command"]
        assert command == [*compose_test[1:-1], f"http://{rest}/{keys.summary(run)}"]
        assert fnmatch.fnmatchcase(command[-1], compose_test[-1])

    # The dashboard: compose's 8080, the monitor's default port (ncpdoom.toml does not move it).
    compose_dash = {int(compose_default(p).rsplit(":", 1)[1]) for p in services["monitor"]["ports"]}
    assert "http_port" not in tomllib.loads(COPIES[K8S / "ncpdoom.toml"].read_text()).get("monitor", {})
    assert compose_dash == {MonitorConfig().http_port} == {8080}
    monitor = svcs["monitor"]
    assert [p["port"] for p in monitor["spec"]["ports"]] == [8080]
    assert [p["containerPort"] for p in container(pods["monitor"])["ports"]] == [8080]
    assert (
        monitor["spec"]["selector"].items()
        <= pods["monitor"]["spec"]["template"]["metadata"]["labels"].items()
    )
    assert container(pods["monitor"])["readinessProbe"]["httpGet"] == {"path": "/healthz", "port": "http"}


def test_same_users_secrets_and_config_files_as_compose() -> None:
    spec, res = compose_spec(), render(COMPONENTS)
    services, pods = spec["services"], workloads(res)
    users = {}
    for role in NCPDOOM_ROLES:
        env, files = env_of(container(pods[role])), mounted_files(pods[role])
        compose_env = services[role]["environment"]
        users[role] = env["NCPDOOM__NET__USER"]
        assert env["NCPDOOM__NET__USER"] == compose_env["NCPDOOM__NET__USER"] == role
        # the password file compose mounts (/run/secrets/NAME), from a Secret of that same NAME, and that
        # Secret's only file in this pod: no pod sees another role's password
        (secret_name,) = services[role]["secrets"]
        password_file = env["NCPDOOM__NET__PASSWORD_FILE"]
        assert password_file == compose_env["NCPDOOM__NET__PASSWORD_FILE"] == f"/run/secrets/{secret_name}"
        assert files[password_file] == ("secret", secret_name, "password"), role
        assert [f for f, (kind, _, _) in files.items() if kind == "secret"] == [password_file], role
        # the config: deploy/ncpdoom.toml where compose mounts it, the path --config names
        config_path = "/etc/ncpdoom/ncpdoom.toml"
        assert f"./deploy/ncpdoom.toml:{config_path}:ro" in services[role]["volumes"], role
        kind, cm, key = files[config_path]
        assert kind == "configMap" and configmap_data(res, cm)[key] == COPIES[K8S / key].read_text()
        assert config_path in " ".join(container(pods[role]).get("args", [])), role
    # the users are the roles of services/security.py that run as services; `viewer` is for people
    assert sorted(users.values()) == sorted(security.WRITERS)
    assert set(security.ROLES) - set(security.WRITERS) == {"viewer"}

    # The router: deploy/zenoh.json5 where compose mounts it; its login dictionary where zenoh.json5 says.
    files = mounted_files(pods["router"])
    kind, cm, key = files["/etc/zenoh/zenoh.json5"]
    assert "./deploy/zenoh.json5:/etc/zenoh/zenoh.json5:ro" in services["zenoh"]["volumes"]
    assert kind == "configMap" and configmap_data(res, cm)[key] == COPIES[K8S / "zenoh.json5"].read_text()
    dictionary = json.loads(
        zenoh.Config.from_file(str(K8S / "zenoh.json5")).get_json("transport/auth/usrpwd/dictionary_file")
    )
    (compose_secret,) = services["zenoh"]["secrets"]
    assert dictionary == f"/run/secrets/{compose_secret}"
    assert files[dictionary] == ("secret", compose_secret, "users")
    assert [f for f, (k, _, _) in files.items() if k == "secret"] == [dictionary]
    assert Path(compose_default(spec["secrets"][compose_secret]["file"])).name == security.USERS_FILE


def test_pods_run_as_the_images_user_with_their_volumes_and_limits() -> None:
    spec, res = compose_spec(), render(COMPONENTS)
    services, pods = spec["services"], workloads(res)
    useradd = re.search(r"useradd [^\n]*--uid (\d+)", DOCKERFILE.read_text())
    assert useradd is not None, "the Dockerfile adds no user"
    uid = int(useradd.group(1))
    for role, pod in pods.items():
        pspec, c = pod["spec"]["template"]["spec"], container(pod)
        ctx = pspec["securityContext"]
        assert ctx["runAsNonRoot"] is True and ctx["runAsUser"] == uid == 10001, role
        assert ctx["seccompProfile"] == {"type": "RuntimeDefault"}, role
        # /run/secrets is a volume here: the API token's mount (/var/run/secrets/...) must not land in it
        assert pspec["automountServiceAccountToken"] is False, role
        assert pspec["shareProcessNamespace"] is True, role  # compose's `init: true`: PID 1 reaps
        assert c["securityContext"]["allowPrivilegeEscalation"] is False, role
        assert c["securityContext"]["capabilities"] == {"drop": ["ALL"]}, role
        for what in ("cpu", "memory"):
            request, limit = c["resources"]["requests"][what], c["resources"]["limits"][what]
            assert quantity(request) <= quantity(limit), (role, what)
        for probe in ("readinessProbe", "livenessProbe"):
            assert probe in c, (role, probe)
        if role != "router":
            assert "startupProbe" in c, role
    # the run directory: a claim per learner and per monitor, at compose's volume path
    for role in ("learner", "monitor"):
        pod = pods[role]
        assert pod["kind"] == "StatefulSet" and pod["spec"]["replicas"] == 1
        (claim,) = pod["spec"]["volumeClaimTemplates"]
        (compose_volume,) = [v for v in services[role]["volumes"] if not v.startswith(".")]
        name, path = compose_volume.split(":")
        assert claim["metadata"]["name"] == name == "run"
        assert {"name": name, "mountPath": path} in container(pod)["volumeMounts"]
        assert pod["spec"]["serviceName"] in {r["metadata"]["name"] for r in res if r["kind"] == "Service"}
    learner = pods["learner"]["spec"]["template"]["spec"]
    assert f"{learner['terminationGracePeriodSeconds']}s" == services["learner"]["stop_grace_period"]
    actor = pods["actor"]
    assert actor["spec"]["replicas"] == services["actor"]["deploy"]["replicas"]
    (shm,) = [v for v in actor["spec"]["template"]["spec"]["volumes"] if v["name"] == "shm"]
    assert shm["emptyDir"]["medium"] == "Memory"
    assert quantity(shm["emptyDir"]["sizeLimit"]) == quantity(
        services["actor"]["shm_size"].replace("m", "Mi")
    )
    assert {"name": "shm", "mountPath": "/dev/shm"} in container(actor)["volumeMounts"]
    # the router and infer are never two at once
    for role in ("router", "infer"):
        assert pods[role]["spec"]["replicas"] == 1 and pods[role]["spec"]["strategy"] == {"type": "Recreate"}


def quantity(text: str | int) -> float:
    """A Kubernetes quantity (cpu or bytes) as a number."""
    m = re.fullmatch(r"([0-9.]+)(m|Ki|Mi|Gi|Ti)?", str(text))
    assert m, text
    scale = {None: 1, "m": 1e-3, "Ki": 2**10, "Mi": 2**20, "Gi": 2**30, "Ti": 2**40}[m.group(2)]
    return float(m.group(1)) * scale


def test_the_remote_component_switches_the_actors_and_adds_infer() -> None:
    base, remote = workloads(render()), workloads(render(COMPONENTS))
    assert "infer" not in base and set(remote) == set(base) | {"infer"}
    assert env_of(container(base["actor"]))["NCPDOOM_INFERENCE"] == "local"
    assert env_of(container(remote["actor"]))["NCPDOOM_INFERENCE"] == "remote"
    assert '--inference "$NCPDOOM_INFERENCE"' in container(remote["actor"])["args"][0]
    services = compose_spec()["services"]
    assert "--inference local" in compose_default(services["actor"]["command"][0])
    assert "--inference remote" in compose_default(services["remote-actor"]["command"][0])
    # The remote actors run compose's thin image, the base's the full one.
    assert container(remote["actor"])["image"] == compose_default(services["remote-actor"]["image"])
    assert container(base["actor"])["image"] == compose_default(services["actor"]["image"])
    assert services["infer"]["profiles"] == services["remote-actor"]["profiles"] == ["remote"]


# ------------------------------------------------------------------- 3: the documented kubectl commands

DOCS = REPO / "docs" / "deployment.md"


def cluster_section() -> str:
    text = DOCS.read_text()
    start = text.index("## On a cluster")
    end = text.find("\n## ", start + 1)
    return text[start : end if end > 0 else len(text)]


def documented_lines(first: str, last: str) -> str:
    """The lines of the "On a cluster" section's code from the one starting ``first`` to ``last``."""
    lines = cluster_section().splitlines()
    i = next(n for n, ln in enumerate(lines) if ln.startswith(first))
    j = next(n for n in range(i, len(lines)) if lines[n].startswith(last))
    return "\n".join(lines[i : j + 1])


def kubectl_dry_run(script: str, cwd: Path) -> list[Resource]:
    """``script`` run by bash with every ``kubectl`` call a client-side dry run, printing its objects."""
    wrapper = f'kubectl() {{ {kubectl()} "$@" --dry-run=client -o yaml && echo ---; }}\nset -e\n{script}\n'
    env = {**os.environ, "KUBECONFIG": str(cwd / "no-kubeconfig")}  # never the user's cluster
    done = subprocess.run(
        ["bash", "-c", wrapper], cwd=cwd, capture_output=True, text=True, env=env, timeout=120
    )
    assert done.returncode == 0, done.stderr
    return [d for d in yaml.safe_load_all(done.stdout) if d is not None]


def make_secrets(cwd: Path) -> Path:
    """`make secrets`' command (the Makefile's), run in ``cwd``."""
    (line,) = [ln for ln in (REPO / "Makefile").read_text().splitlines() if "services.security" in ln]
    argv = line.strip().replace("$(PYTHON)", sys.executable).replace("$(NCPDOOM_SECRETS)", "secrets").split()
    done = subprocess.run(
        argv, cwd=cwd, capture_output=True, text=True, env={**os.environ, "PYTHONPATH": str(REPO)}
    )
    assert done.returncode == 0, done.stderr
    return cwd / "secrets"


def test_documented_secret_commands_make_the_secrets_the_pods_mount(tmp_path: Path) -> None:
    secrets_dir = make_secrets(tmp_path)
    made = kubectl_dry_run(documented_lines("kubectl create secret", "done"), tmp_path)
    assert made and all(r["kind"] == "Secret" for r in made)
    for res in made:
        kubernetes_validate.validate(res, K8S_VERSIONS[0], strict=True)
    got = {
        (r["metadata"]["name"], key): base64.b64decode(value).decode()
        for r in made
        for key, value in r["data"].items()
    }
    mounted = set()
    for pod in workloads(render(COMPONENTS)).values():
        mounted |= {(name, key) for kind, name, key in mounted_files(pod).values() if kind == "secret"}
    assert set(got) == mounted  # every Secret a pod mounts, and nothing else
    assert got["zenoh-users", "users"] == (secrets_dir / security.USERS_FILE).read_text()
    for role in security.WRITERS:
        assert got[f"{role}-password", "password"] == security.password_path(secrets_dir, role).read_text()
    # the router's dictionary holds every role's login, the viewer's included
    users = dict(line.split(":", 1) for line in got["zenoh-users", "users"].splitlines())
    assert set(users) == set(security.ROLES)


def test_actors_in_another_cluster_need_only_the_documented_objects(tmp_path: Path) -> None:
    """`kubectl apply -f deploy/k8s/actor.yaml` without kustomize: the ConfigMap and the Secret the docs
    create are the only objects it refers to, under those names and keys."""
    (tmp_path / "deploy").mkdir()
    shutil.copy(REPO / "deploy" / "ncpdoom.toml", tmp_path / "deploy" / "ncpdoom.toml")
    make_secrets(tmp_path)
    made = kubectl_dry_run(
        documented_lines("kubectl create configmap", "kubectl create secret generic actor"), tmp_path
    )
    objects = {(r["kind"], r["metadata"]["name"]): r for r in made}
    (actor,) = load_docs(K8S / "actor.yaml")
    kubernetes_validate.validate(actor, K8S_VERSIONS[0], strict=True)
    kinds = {"configMap": "ConfigMap", "secret": "Secret"}
    needed = {(kinds[kind], name): key for kind, name, key in mounted_files(actor).values()}
    assert set(needed) == set(objects)
    for (kind, name), key in needed.items():
        assert key in objects[kind, name]["data"], (kind, name, key)
    assert (
        objects["ConfigMap", "ncpdoom-config"]["data"]["ncpdoom.toml"]
        == (REPO / "deploy" / "ncpdoom.toml").read_text()
    )
    set_env = documented_lines("kubectl set env deployment/actor", "kubectl set env deployment/actor")
    assert "NCPDOOM__NET__CONNECT='[\"tcp/ROUTER_ADDRESS:7447\"]'" in set_env
    assert "NCPDOOM__NET__CONNECT" in env_of(container(actor))


# ------------------------------------------------------------- 4: an actor pod's container, as a process


def k8s_expand(text: str, env: dict[str, str]) -> str:
    """Kubernetes' expansion of a container's command and args: ``$(VAR)`` is VAR's value when VAR is
    set (left as it is otherwise), ``$$`` is ``$``."""

    def one(m: re.Match[str]) -> str:
        if m.group(0) == "$$":
            return "$"
        return env.get(m.group(1), m.group(0))

    return re.sub(r"\$\$|\$\(([^)]*)\)", one, text)


def test_k8s_expansion_keeps_the_shells_substitution() -> None:
    env = {"POD_NAME": "actor-1"}
    assert k8s_expand("--id $(POD_NAME) $(UNSET) $$(uname -n) $$POD_NAME", env) == (
        "--id actor-1 $(UNSET) $(uname -n) $POD_NAME"
    )


@pytest.fixture
def pod_procs(tmp_path: Path) -> Iterator[Any]:
    from test_deploy import Procs

    yield from ending(Procs(tmp_path / "logs"), Procs.stop_all)


def test_an_actor_pod_is_an_actor_named_after_its_pod(tmp_path: Path, pod_procs: Any) -> None:
    """The actor Deployment's container, run as a process against a router from deploy/k8s/zenoh.json5
    (login on): its command after Kubernetes' expansion, its environment with the pod name from the
    downward API, its ConfigMap and Secret files. The id in the key space is the pod name, the seed a
    hash of it, and the probes pass for this pod and for no other."""
    from test_deploy import ROUTER_SCRIPT, SMALL, base_env, in_container, wait_for

    from services.bus import free_tcp_endpoint

    secrets_dir = make_secrets(tmp_path)
    endpoint = free_tcp_endpoint()
    users = f"transport/auth/usrpwd/dictionary_file={json.dumps(str(secrets_dir / security.USERS_FILE))}"
    router = [sys.executable, "-c", ROUTER_SCRIPT, str(K8S / "zenoh.json5"), json.dumps([endpoint]), users]
    pod_procs.start("router", router, base_env({}))
    wait_for(lambda: "router ready" in pod_procs.log("router"), "the router", 20, pod_procs)

    resources = render()
    actor = workloads(resources)["actor"]
    c = container(actor)
    # the pod's files, where the process can read them
    paths = {}
    for target, (kind, name, key) in mounted_files(actor).items():
        local = tmp_path / "pod" / target.lstrip("/")
        local.parent.mkdir(parents=True, exist_ok=True)
        if kind == "configMap":
            local.write_text(configmap_data(resources, name)[key])
        else:  # the Secret made by the documented command: `<role>-password`, key `password`
            local.write_text(security.password_path(secrets_dir, name.removesuffix("-password")).read_text())
        paths[target] = str(local)

    def localise(text: str) -> str:
        text = text.replace("tcp/zenoh:7447", endpoint)
        for target, local in paths.items():
            text = text.replace(target, local)
        return text

    pod = "actor-6d4cf56db6-x2kqp"  # a Deployment's pod name: <deployment>-<template hash>-<5 chars>
    assert keys.check_name("actor", pod) == pod
    field_refs = {"metadata.name": pod}
    env = {e["name"]: e.get("value") or field_refs[e["valueFrom"]["fieldRef"]["fieldPath"]] for e in c["env"]}
    env = {k: localise(v) for k, v in env.items()}
    run = f"k8s-{os.getpid()}"
    env.update({**SMALL, "NCPDOOM__NET__RUN": run})
    argv = [localise(k8s_expand(a, env)) for a in [*c["command"], *c["args"]]]
    proc = pod_procs.start("actor", in_container(argv, pod), base_env(env))

    (startup,) = [localise(a) for a in c["startupProbe"]["exec"]["command"][2:]]
    assert c["livenessProbe"]["exec"]["command"] == c["readinessProbe"]["exec"]["command"]

    def probe(pod_name: str) -> int:
        probe_env = base_env({**env, "POD_NAME": pod_name})
        done = subprocess.run(["/bin/sh", "-c", startup], env=probe_env, capture_output=True, timeout=60)
        return done.returncode

    wait_for(lambda: probe(pod) == 0, f"the startup probe of pod {pod}", 120, pod_procs)
    assert probe("actor-6d4cf56db6-other") == 1  # another pod's probe does not see this actor

    # the process the container runs: the shell exec'd ncpdoom with the pod's id and a numeric seed
    cmdline = Path(f"/proc/{proc.pid}/cmdline").read_bytes().decode().split("\0")
    assert cmdline[cmdline.index("--id") + 1] == pod
    seed = cmdline[cmdline.index("--seed") + 1]
    hashed = subprocess.run(["cksum"], input=pod, capture_output=True, text=True).stdout.split()[0]
    assert seed == hashed
