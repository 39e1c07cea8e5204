#!/usr/bin/env bash
# A real container engine where no Docker engine runs: podman with runc, netavark/aardvark-dns for
# service-name DNS, catatonit for compose's `init: true`, its Docker-compatible API socket, and Debian's
# docker-compose talking to it. Everything uses this folder's containers.conf (CONTAINERS_CONF), so the
# machine's own settings stay as they are.
#
#   deploy/podman/engine.sh install          the Debian packages, when one is missing (root, apt)
#   deploy/podman/engine.sh check            can this machine run a container? (one line why not; exit 1)
#   deploy/podman/engine.sh start SOCKET     the API socket, in the background; prints its pid
#   deploy/podman/engine.sh stop PID         stops the API socket started above
#
# Then: DOCKER_HOST=unix://SOCKET CONTAINERS_CONF=deploy/podman/containers.conf docker-compose ...
set -euo pipefail
HERE=$(cd "$(dirname "$0")" && pwd)
export CONTAINERS_CONF=${CONTAINERS_CONF:-$HERE/containers.conf}
# iptables: netavark sets up its bridge with it; without it a build fails "netavark: No such file or
# directory (os error 2)" (a clean Debian here has none).
PACKAGES=(podman runc netavark aardvark-dns catatonit iptables docker-compose debootstrap)
COMMANDS=(podman runc /usr/lib/podman/netavark /usr/lib/podman/aardvark-dns /usr/libexec/podman/catatonit iptables
    docker-compose debootstrap)

missing() {
    local c
    for c in "${COMMANDS[@]}"; do
        if [[ $c == /* ]]; then [ -x "$c" ] || return 0; else command -v "$c" >/dev/null || return 0; fi
    done
    return 1
}

case "${1:-}" in
    install)
        missing || exit 0
        if [ "$(id -u)" != 0 ] || ! command -v apt-get >/dev/null; then
            echo "engine: podman and friends are missing, and only root with apt-get can install them" >&2
            exit 1
        fi
        apt-get update -qq
        DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${PACKAGES[@]}" >/dev/null
        ;;
    check)
        if missing; then echo "engine: not installed (deploy/podman/engine.sh install)"; exit 1; fi
        if [ "$(id -u)" != 0 ]; then echo "engine: rootful podman needs root here"; exit 1; fi
        out=$(podman info --format '{{.Host.OCIRuntime.Name}} {{.Host.NetworkBackend}}' 2>&1) \
            || { echo "engine: podman info failed: ${out##*$'\n'}"; exit 1; }
        [ "$out" = "runc netavark" ] || { echo "engine: expected runc and netavark, podman has: $out"; exit 1; }
        # A bridge left by an earlier CNI podman on the same subnet takes the containers' replies (seen
        # here: cni-podman0 beside netavark's podman0, both 10.88.0.0/16, and no DNS in builds).
        if command -v ip >/dev/null; then
            # The bridge itself, before netavark's podman0 exists to clash with it (podman0 comes with
            # the first container or build, by when a check at start has passed).
            if ip link show cni-podman0 >/dev/null 2>&1; then
                echo "engine: cni-podman0, a CNI bridge from a podman run without deploy/podman/containers.conf," \
                    "clashes with netavark's podman0 on 10.88.0.0/16: remove it (ip link delete cni-podman0)"
                exit 1
            fi
            twice=$(ip route show | awk '$2 == "dev" { print $1 }' | sort | uniq -d | head -n 1)
            if [ -n "$twice" ]; then
                echo "engine: two interfaces route $twice ($(ip route show "$twice" | awk '{ print $3 }' \
                    | xargs)): remove the stale one, e.g. ip link delete cni-podman0"
                exit 1
            fi
        fi
        ;;
    start)
        socket=${2:?usage: engine.sh start SOCKET}
        mkdir -p "$(dirname "$socket")"
        rm -f "$socket"
        podman system service --time=0 "unix://$socket" >"$socket.log" 2>&1 &
        pid=$!
        for _ in $(seq 100); do
            [ -S "$socket" ] && { echo "$pid"; exit 0; }
            kill -0 "$pid" 2>/dev/null || break
            sleep 0.1
        done
        echo "engine: the API socket did not come up: $(tail -n 3 "$socket.log")" >&2
        kill "$pid" 2>/dev/null || true
        exit 1
        ;;
    stop)
        pid=${2:?usage: engine.sh stop PID}
        kill "$pid" 2>/dev/null || exit 0
        for _ in $(seq 50); do kill -0 "$pid" 2>/dev/null || exit 0; sleep 0.1; done
        kill -9 "$pid" 2>/dev/null || true
        ;;
    *)
        sed -n '2,12p' "$0" >&2
        exit 2
        ;;
esac
