"""Who may write what on the Zenoh router, and the secrets a secured run needs.

:func:`access_control` is the one definition of the router's rules: ``ncpdoom router --secure`` applies
it, and ``deploy/zenoh.json5`` (the zenohd config of the compose deployment) carries the same block,
which tests/services/test_security.py checks stays equal to it. Every process logs in with its role's user
name (``transport/auth/usrpwd``): actors write only ``state/**``, only the learner writes ``ai/**``,
only the monitor ``visualization/**``, the inference service its per-step replies and the experience
it builds for remote actors, and each role only its own ``heartbeat/<role>/**`` and ``alive/<role>/**``;
everyone logged in (the ``viewer`` user too) may read: subscribe, query, follow liveliness. Anything
else is denied, a wildcard put too.

:func:`generate_secrets` writes a random password per role (``DIR/<role>.password``) and the router's
``name:password`` dictionary (``DIR/users``), each 0600 in a 0700 directory; ``ncpdoom up --secure``
does it in ``RUN_DIR/secrets`` and hands each child only its own role's file. No secret is ever in
the repository, a command line or a saved config (docs/reliability.md, "Bad input and security").

:func:`write_viewer_config` adds ``DIR/viewer.json5``: a zenoh client config (JSON5) logged in as the
read-only ``viewer``, which zenoh clients load as it is (``zenoh.Config.from_file`` in Python,
``-c FILE`` in zenoh's examples) to read the run's metrics. It holds the viewer's password, so it is
a secret like the others (0600). ``make secrets`` points it at the router port compose publishes on this
host (``NCPDOOM_ZENOH_PUBLISH``, 7447 by default); ``ncpdoom up --secure`` at its own router.
"""

from __future__ import annotations

import argparse
import json
import os
import secrets
import sys
from pathlib import Path
from typing import Any

from common.atomic import write_text_atomic

ROLES: tuple[str, ...] = ("actor", "learner", "monitor", "infer", "viewer")
WRITERS: tuple[str, ...] = ("actor", "learner", "monitor", "infer")  # the viewer only reads
USERS_FILE = "users"
VIEWER_CONFIG = "viewer.json5"
VIEWER = "viewer"
# The variable docker-compose.yml publishes the router's port with ("[HOST_IP:]PORT", 7447 by default).
PUBLISH_VAR = "NCPDOOM_ZENOH_PUBLISH"
DEFAULT_PUBLISH = "7447"

_READ = ["declare_subscriber", "query", "declare_liveliness_subscriber", "liveliness_query"]
_DELIVER = [
    "put",
    "delete",
    "declare_subscriber",
    "query",
    "declare_queryable",
    "reply",
    "liveliness_token",
    "declare_liveliness_subscriber",
    "liveliness_query",
]
_PUBLISH = ["put", "delete"]
_SERVE = ["put", "delete", "declare_queryable", "reply"]  # publish, and answer queries on the same keys

# role -> (messages it may send, the keys it may send them on), beyond its own heartbeat and token.
_WRITES: dict[str, tuple[list[str], list[str]]] = {
    # Actors write only their state plane (experience, episodes, previews, observations).
    "actor": (_PUBLISH, ["ncpdoom/*/state/**"]),
    # Only the learner writes the ai plane: weights (published and answered as a query) and stats.
    "learner": (_SERVE, ["ncpdoom/*/ai/**"]),
    # Only the monitor writes the visualization plane (the summary, published and answered).
    "monitor": (_SERVE, ["ncpdoom/*/visualization/**"]),
    # The remote-inference service answers actors' observations with actions, and publishes the
    # sequences it builds for them on their experience keys.
    "infer": (_SERVE, ["ncpdoom/*/ai/*/action", "ncpdoom/*/state/*/obs", "ncpdoom/*/state/*/experience"]),
}


def _rule(id: str, flow: str, messages: list[str], key_exprs: list[str]) -> dict[str, Any]:
    return {"id": id, "permission": "allow", "flows": [flow], "messages": messages, "key_exprs": key_exprs}


def access_control(enabled: bool = True) -> dict[str, Any]:
    """The router's ``access_control`` block (zenoh 1.x schema), default deny."""
    rules = [
        _rule("read", "ingress", _READ, ["ncpdoom/**"]),
        # What the router forwards to a client is what it already let in: deliver all of it.
        _rule("deliver", "egress", _DELIVER, ["ncpdoom/**"]),
    ]
    for role, (messages, key_exprs) in _WRITES.items():
        beat, token = f"ncpdoom/*/heartbeat/{role}/**", f"ncpdoom/*/alive/{role}/**"
        rules.append(_rule(f"{role}-write", "ingress", messages, [*key_exprs, beat]))
        rules.append(_rule(f"{role}-presence", "ingress", ["liveliness_token"], [token]))
    policies = [{"id": "everyone-reads", "rules": ["read", "deliver"], "subjects": list(ROLES)}]
    policies += [
        {"id": role, "rules": [f"{role}-write", f"{role}-presence"], "subjects": [role]} for role in WRITERS
    ]
    return {
        "enabled": enabled,
        "default_permission": "deny",
        "rules": rules,
        "subjects": [{"id": role, "usernames": [role]} for role in ROLES],
        "policies": policies,
    }


def password_path(secrets_dir: str | Path, role: str) -> Path:
    return Path(secrets_dir) / f"{role}.password"


def users_path(secrets_dir: str | Path) -> Path:
    return Path(secrets_dir) / USERS_FILE


def _write_private(path: Path, text: str, mode: int = 0o600) -> None:
    """Create ``path`` with ``mode`` from the start (never briefly more open), then move it into place."""
    write_text_atomic(path, text, mode=mode)


def secret_files(secrets_dir: str | Path, roles: tuple[str, ...] = ROLES) -> dict[str, Path]:
    """role -> its password file, plus ``"users"`` -> the router's dictionary (whether they exist or not)."""
    out = {role: password_path(secrets_dir, role) for role in roles}
    out[USERS_FILE] = users_path(secrets_dir)
    return out


def generate_secrets(
    secrets_dir: str | Path,
    roles: tuple[str, ...] = ROLES,
    for_compose: bool = False,
    viewer_endpoint: str | None = None,
) -> dict[str, Path]:
    """A fresh random password per role (``<role>.password``) and the router's dictionary (``users``).

    The directory is made 0700 and every file 0600; earlier secrets there are replaced. ``for_compose``
    makes the files 0644 instead: Compose mounts a file secret with its host owner and mode (a bind
    mount; its ``uid``/``mode`` options are ignored outside Swarm), and the image's user (uid 10001) must
    read it. The 0700 directory still keeps them from everyone else on the host. With
    ``viewer_endpoint``, the viewer's client config dialing it too (:func:`write_viewer_config`). Returns
    :func:`secret_files`.
    """
    root = Path(secrets_dir)
    root.mkdir(parents=True, exist_ok=True)
    root.chmod(0o700)
    mode = 0o644 if for_compose else 0o600
    passwords = {role: secrets.token_urlsafe(24) for role in roles}  # 192 bits, [A-Za-z0-9_-]
    out = secret_files(root, roles)
    for role, password in passwords.items():
        _write_private(out[role], password + "\n", mode)
    _write_private(out[USERS_FILE], "".join(f"{role}:{pw}\n" for role, pw in passwords.items()), mode)
    if viewer_endpoint is not None and VIEWER in roles:
        write_viewer_config(root, viewer_endpoint)
    return out


def viewer_config_path(secrets_dir: str | Path) -> Path:
    return Path(secrets_dir) / VIEWER_CONFIG


def dialable(endpoint: str) -> str:
    """``endpoint`` as a client on this host dials it: a router listening on every interface
    (0.0.0.0, ::) is reached on the loopback."""
    proto, _, rest = endpoint.partition("/")
    host, sep, port = rest.rpartition(":")
    if sep and host in ("0.0.0.0", "[::]", "::"):
        host = "[::1]" if ":" in host else "127.0.0.1"
        return f"{proto}/{host}:{port}"
    return endpoint


def published_endpoint(publish: str | None = None) -> str:
    """The router endpoint on this host from compose's port spec ``[HOST_IP:]PORT`` (the value of
    ``NCPDOOM_ZENOH_PUBLISH``): ``7447`` -> ``tcp/127.0.0.1:7447``. ValueError if it is no such spec."""
    spec = (DEFAULT_PUBLISH if publish is None else publish).strip()
    host, _, port = spec.rpartition(":")
    if not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"{PUBLISH_VAR}={spec!r}: expected [HOST_IP:]PORT, e.g. 7447 or 127.0.0.1:7447")
    return dialable(f"tcp/{host or '127.0.0.1'}:{port}")


def viewer_config_text(password: str, endpoint: str) -> str:
    """The viewer's zenoh client config (JSON5): one router endpoint, the ``viewer`` login."""
    quoted = json.dumps(password)  # JSON strings are JSON5 strings
    return f"""// A zenoh client config logged in as `viewer`: it may read the run's metrics (subscribe,
// query, follow liveliness on ncpdoom/**) and write nothing. It holds the viewer's password: keep it private.
// Written by `python3 -m services.security` (make secrets) or `ncpdoom up --secure`; delete it and run
// that again to rewrite it from viewer.password. Load it with zenoh.Config.from_file("viewer.json5")
// or zenoh's examples' `-c viewer.json5`; from another machine, change the endpoint to the router's.
{{
  mode: "client",
  connect: {{ endpoints: [{json.dumps(endpoint)}] }},
  scouting: {{ multicast: {{ enabled: false }}, gossip: {{ enabled: false }} }},
  transport: {{ auth: {{ usrpwd: {{ user: "{VIEWER}", password: {quoted} }} }} }},
}}
"""


def write_viewer_config(secrets_dir: str | Path, endpoint: str, mode: int = 0o600) -> Path:
    """``DIR/viewer.json5`` from ``DIR/viewer.password``, dialing ``endpoint``; returns its path.

    ``mode`` is 0600: no container mounts it, only people and their tools read it."""
    password = password_path(secrets_dir, VIEWER).read_text().strip()
    path = viewer_config_path(secrets_dir)
    _write_private(path, viewer_config_text(password, dialable(endpoint)), mode)
    return path


def _report_viewer(path: Path, endpoint: str) -> None:
    print(f"{VIEWER_CONFIG:8} {path} (a zenoh client config: the viewer's login, router {endpoint})")


def main(argv: list[str] | None = None) -> int:
    """``python3 -m services.security DIR``: a password per role and the router's dictionary.

    Standard library only: it runs from a checkout with any Python 3.11, nothing installed. It also
    writes ``DIR/viewer.json5`` (:func:`write_viewer_config`) for the router port compose publishes
    here (``NCPDOOM_ZENOH_PUBLISH``), where that file is missing.
    """
    parser = argparse.ArgumentParser(prog="python3 -m services.security", description=main.__doc__)
    parser.add_argument("dir", help="where to write ROLE.password files and the router's `users` dictionary")
    parser.add_argument(
        "--for-compose",
        action="store_true",
        help="files 0644 in a 0700 folder, so the containers' unprivileged user can read their secret",
    )
    parser.add_argument("--force", action="store_true", help="replace secrets that exist (log everyone out)")
    args = parser.parse_args(argv)
    try:
        endpoint = published_endpoint(os.environ.get(PUBLISH_VAR) or None)
    except ValueError as exc:
        print(f"python3 -m services.security: {exc}", file=sys.stderr)
        return 2
    files = secret_files(args.dir)
    existing = [p for p in files.values() if p.exists()]
    viewer = viewer_config_path(args.dir)
    if existing and not args.force:
        if len(existing) == len(files):
            print(f"{args.dir} already holds every secret; kept (--force replaces them)", file=sys.stderr)
            if not viewer.exists():  # the passwords stay: the viewer's config is made from its file
                _report_viewer(write_viewer_config(args.dir, endpoint), endpoint)
            return 0
        missing = sorted(set(files.values()) - set(existing))
        print(
            f"{args.dir} holds some secrets but not {', '.join(p.name for p in missing)}; "
            "--force writes a complete new set (then restart the router and every service)",
            file=sys.stderr,
        )
        return 1
    made = generate_secrets(args.dir, for_compose=args.for_compose)
    for name, path in made.items():
        print(f"{name:8} {path}")
    _report_viewer(write_viewer_config(args.dir, endpoint), endpoint)
    return 0


if __name__ == "__main__":
    sys.exit(main())
