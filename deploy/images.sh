#!/usr/bin/env bash
# `make images`: every image the compose stack needs, from the repository's one Dockerfile.
#
#   ncpdoom:latest         the full image (target `full`): learner, local actors, monitor, infer, router
#   ncpdoom-actor:latest   the thin actor (target `actor-thin`): remote-inference actors, no torch
#
# It uses the normal base image (python:3.11-slim-bookworm) where it is present or can be pulled. Where no
# registry answers, it makes a local Debian base with Python 3.11 once, with debootstrap from the Debian
# mirror apt already uses here, and builds on that. On podman, pip inside the build gets what the
# machine's own pip uses (its CA bundle, local wheel folders, extra file indexes): read from `pip config`
# at run time, mounted read-only for the build only. Nothing about this machine is written anywhere.
# Idempotent: the base is made once, and the engine's layer cache rebuilds only what changed.
#
# Variables: ENGINE (podman|docker; default: podman if installed), BASE_IMAGE (skip the choice above),
# TORCH_INDEX, ZENOH_VERSION, IMAGE (ncpdoom:latest), THIN_IMAGE (ncpdoom-actor:latest).
set -euo pipefail
cd "$(dirname "$0")/.."

ENGINE=${ENGINE:-$(command -v podman >/dev/null && echo podman || echo docker)}
IMAGE=${IMAGE:-ncpdoom:latest}
THIN_IMAGE=${THIN_IMAGE:-ncpdoom-actor:latest}
UPSTREAM_BASE=python:3.11-slim-bookworm
LOCAL_BASE=localhost/ncpdoom-base:bookworm
if [ "$ENGINE" = podman ]; then
    export CONTAINERS_CONF=${CONTAINERS_CONF:-$PWD/deploy/podman/containers.conf}
fi

say() { printf 'images: %s\n' "$*" >&2; }

have_image() { "$ENGINE" image inspect "$1" >/dev/null 2>&1; }

# The first Debian mirror in apt's sources (deb822 .sources or one-line .list), e.g. for debootstrap.
debian_mirror() {
    local f
    for f in /etc/apt/sources.list.d/*.sources /etc/apt/sources.list /etc/apt/sources.list.d/*.list; do
        [ -r "$f" ] || continue
        awk '
            /^URIs:/ { for (i = 2; i <= NF; i++) if ($i !~ /security/) { print $i; exit } }
            /^deb[ \t]/ { for (i = 2; i <= NF; i++) if ($i ~ /^[a-z]+:\/\//) { if ($i !~ /security/) { print $i; exit } } }
        ' "$f"
    done | head -n 1
}

make_local_base() {
    local mirror root
    command -v debootstrap >/dev/null || { say "no registry and no debootstrap: apt-get install debootstrap"; exit 1; }
    mirror=$(debian_mirror)
    [ -n "$mirror" ] || { say "no Debian mirror found in apt's sources for debootstrap"; exit 1; }
    root=$(mktemp -d)
    say "making $LOCAL_BASE with debootstrap (Debian bookworm, Python 3.11; about a minute)"
    debootstrap --variant=minbase --include=python3,python3-venv,ca-certificates bookworm "$root" "$mirror" \
        >"$root.log" 2>&1 || { tail -n 20 "$root.log" >&2; rm -f "$root.log"; exit 1; }
    rm -f "$root.log"
    rm -rf "$root"/var/cache/apt/archives/*.deb "$root"/var/lib/apt/lists/*
    tar -C "$root" -c . | "$ENGINE" import -q --change 'CMD ["/bin/bash"]' - "$LOCAL_BASE" >/dev/null
    rm -rf "$root"
}

choose_base() {
    if [ -n "${BASE_IMAGE:-}" ]; then echo "$BASE_IMAGE"; return; fi
    if have_image "$UPSTREAM_BASE" || "$ENGINE" pull -q "$UPSTREAM_BASE" >/dev/null 2>&1; then
        echo "$UPSTREAM_BASE"; return
    fi
    have_image "$LOCAL_BASE" || make_local_base
    echo "$LOCAL_BASE"
}

# `--build-arg`/`-v` pairs that give pip in the build what the machine's pip uses (podman only: docker
# build has no mounts, and a machine with docker and a registry needs none of this).
pip_passthrough() {
    [ "$ENGINE" = podman ] || return 0
    command -v python3 >/dev/null || return 0
    local config cert links extra n=0 path url out_links="" out_extra=""
    config=$(python3 -m pip config list 2>/dev/null || true)
    value() { printf '%s\n' "$config" | sed -n "s/^[^.]*\.$1='\(.*\)'$/\1/p" | tail -n 1; }
    cert=${PIP_CERT:-$(value cert)}
    links=${PIP_FIND_LINKS:-$(value find-links)}
    extra=${PIP_EXTRA_INDEX_URL:-$(value extra-index-url)}
    if [ -n "$cert" ] && [ -f "$cert" ]; then
        printf '%s\n' -v "$cert:/run/ncpdoom-build/ca.pem:ro" --build-arg PIP_CERT=/run/ncpdoom-build/ca.pem
    fi
    for path in $links; do
        [ -d "$path" ] || continue
        n=$((n + 1))
        printf '%s\n' -v "$path:/run/ncpdoom-build/links-$n:ro"
        out_links="$out_links /run/ncpdoom-build/links-$n"
    done
    for url in $extra; do  # a file index links its files relative to it (../../files/...): mount its parent
        path=${url#file://}
        path=${path%/}
        [ "$path" != "${url%/}" ] && [ -d "$path" ] || continue
        n=$((n + 1))
        printf '%s\n' -v "$(dirname "$path"):/run/ncpdoom-build/index-$n:ro"
        out_extra="$out_extra file:///run/ncpdoom-build/index-$n/$(basename "$path")"
    done
    [ -z "$out_links" ] || printf '%s\n' --build-arg "PIP_FIND_LINKS=${out_links# }"
    [ -z "$out_extra" ] || printf '%s\n' --build-arg "PIP_EXTRA_INDEX_URL=${out_extra# }"
}

torch_index_answers() {  # the Dockerfile's default TORCH_INDEX, within 5 s
    local url
    url=$(sed -n 's/^ARG TORCH_INDEX=//p' Dockerfile | head -n 1)
    command -v curl >/dev/null && curl -fsS -o /dev/null --max-time 5 "$url/torch/" 2>/dev/null
}

local_cpu_torch() {  # a CPU wheel of the Dockerfile's TORCH_VERSION in a wheel folder passed to the build
    local version path
    version=$(sed -n 's/^ARG TORCH_VERSION=//p' Dockerfile | head -n 1)
    for path in "${passthrough[@]}"; do
        case "$path" in
            *:/run/ncpdoom-build/links-*:ro) compgen -G "${path%%:*}/torch-$version+cpu-*.whl" >/dev/null && return 0 ;;
        esac
    done
    return 1
}

base=$(choose_base)
mapfile -t passthrough < <(pip_passthrough)
args=(--build-arg "BASE_IMAGE=$base" --build-arg "ZENOH_VERSION=${ZENOH_VERSION:-1.10.2}")
if [ -n "${TORCH_INDEX+set}" ]; then
    args+=(--build-arg "TORCH_INDEX=$TORCH_INDEX")
elif ! torch_index_answers && local_cpu_torch; then
    # The Dockerfile's PyTorch index does not answer here, but the CPU wheel lies in a local wheel folder
    # that the build sees: an empty TORCH_INDEX makes pip take it (and torch's own dependencies) from the
    # indexes pip uses on this machine.
    say "PyTorch's index does not answer: the CPU torch from this machine's wheel folder"
    args+=(--build-arg "TORCH_INDEX=")
fi
[ "$ENGINE" = podman ] && args+=(--layers)

build() {  # target tag: the build's steps as it goes, its last lines if it fails
    local start=$SECONDS log
    log=$(mktemp)
    say "building $2 (target $1, base $base)"
    if ! "$ENGINE" build "${args[@]}" "${passthrough[@]}" --target "$1" -t "$2" . 2>&1 | tee "$log" \
            | grep --line-buffered -E '(STEP|Step) [0-9]' | sed -u 's/^/  /' >&2; then
        tail -n 30 "$log" >&2
        rm -f "$log"
        say "building $2 failed"
        exit 1
    fi
    rm -f "$log"
    say "$2: $((SECONDS - start)) s, $("$ENGINE" image inspect --format '{{.Size}}' "$2" \
        | awk '{ printf "%.0f MB", $1 / 1e6 }')"
}
build full "$IMAGE"
build actor-thin "$THIN_IMAGE"
