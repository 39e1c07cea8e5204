# One Dockerfile for every ncpdoom image: `docker run IMAGE learner|actor|monitor|watch|health ...`.
#
#   docker build -t ncpdoom .                                   the full image, CPU PyTorch (the default)
#   docker build -t ncpdoom-actor --target actor-thin .         the thin actor: no torch, no ncps
#   docker build -t ncpdoom:cuda --build-arg TORCH_INDEX=https://download.pytorch.org/whl/cu128 .
#       (PyTorch's CUDA wheels bring their CUDA libraries; the host needs the NVIDIA container toolkit.
#        BASE_IMAGE may also name a CUDA image that has python3 >= 3.11, e.g. an Ubuntu 24.04 one.)
#   make images                                                 both, on a machine with no registry too
#
# Stages: `system` (libraries, an unprivileged user, the venv), `code` (what both images copy in), then
# `actor-thin` (what a remote-inference actor needs: the game and the wire, no torch) and, last so it is
# the default target, `full` (torch, ncps and the training extras). Layers go from the least to the most
# often changed, so editing the code rebuilds only the last small layers.
ARG BASE_IMAGE=python:3.11-slim-bookworm
# pip settings a machine may need to reach its package index (`make images` passes them on podman,
# with the files they name mounted read-only for the build): a CA bundle, local wheel folders, extra
# indexes. Empty by default; build-time only, never in the image's environment.
ARG PIP_CERT=""
ARG PIP_FIND_LINKS=""
ARG PIP_EXTRA_INDEX_URL=""
ARG ZENOH_VERSION=1.10.2
# The engine runs headless as the service user: start basic, play one action, quit.
ARG VIZDOOM_CHECK="import os, vizdoom as v; g = v.DoomGame(); \
g.load_config(os.path.join(v.scenarios_path, 'basic.cfg')); g.set_window_visible(False); g.init(); \
g.new_episode(); g.make_action([1, 0, 0]); print('ViZDoom headless: ok'); g.close()"

FROM ${BASE_IMAGE} AS system

ENV PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    VIRTUAL_ENV=/opt/venv \
    PATH=/opt/venv/bin:$PATH

# ViZDoom ships its engine and its own SDL2/boost in the wheel; at run time the engine process maps
# only libstdc++, zlib and libudev besides glibc (checked with ldd and /proc/PID/maps). No X server:
# the games run with the window hidden. python3 is installed only when the base image lacks it.
RUN set -eux; \
    apt-get update; \
    apt-get install -y --no-install-recommends libstdc++6 zlib1g libudev1 ca-certificates; \
    if ! command -v python3 >/dev/null; then \
        apt-get install -y --no-install-recommends python3 python3-venv; \
    fi; \
    rm -rf /var/lib/apt/lists/*; \
    python3 -m venv "$VIRTUAL_ENV"

# An unprivileged user; the run directory (a volume in compose) is the only place it writes, besides /tmp.
RUN useradd --system --uid 10001 --create-home --home-dir /home/ncpdoom ncpdoom \
    && mkdir -p /var/lib/ncpdoom/run /etc/ncpdoom \
    && chown -R ncpdoom:ncpdoom /var/lib/ncpdoom
WORKDIR /opt/ncpdoom

# ---------------------------------------------------------------------------------------------- code
# The code and its config file, as both images take them (one COPY --from each, after their dependency
# layers: an edit to the code, or to README.md, which pyproject names, rebuilds none of those).
FROM scratch AS code
COPY common /opt/ncpdoom/common
COPY services /opt/ncpdoom/services
COPY README.md /opt/ncpdoom/
COPY deploy/ncpdoom.toml /etc/ncpdoom/ncpdoom.toml

# ---------------------------------------------------------------------------------------- actor-thin
FROM system AS actor-thin
ARG PIP_CERT PIP_FIND_LINKS PIP_EXTRA_INDEX_URL ZENOH_VERSION VIZDOOM_CHECK
# The core dependencies of pyproject.toml only: `ncpdoom actor --inference remote` and the health check.
COPY pyproject.toml ./
RUN python -c "import tomllib; p = tomllib.load(open('pyproject.toml', 'rb'))['project']; \
print('\n'.join(p['dependencies']))" > /tmp/requirements.txt \
    && pip install -r /tmp/requirements.txt "eclipse-zenoh==$ZENOH_VERSION" \
    && rm /tmp/requirements.txt
COPY --from=code / /
# Fails the build if the thin actor's code path imports torch or ncps (they are not installed here).
RUN pip install --no-deps -e . \
    && ! python -c "import torch" 2>/dev/null \
    && ncpdoom actor --help >/dev/null && python -m services.health --help >/dev/null
USER ncpdoom
WORKDIR /home/ncpdoom
RUN cd "$(mktemp -d)" && python -c "$VIZDOOM_CHECK" && rm -rf "$PWD"
ENTRYPOINT ["ncpdoom"]
CMD ["actor", "--help"]


# ---------------------------------------------------------------------------------------------- full
FROM system AS full
ARG PIP_CERT PIP_FIND_LINKS PIP_EXTRA_INDEX_URL ZENOH_VERSION VIZDOOM_CHECK
ARG TORCH_INDEX=https://download.pytorch.org/whl/cpu
ARG TORCH_VERSION=2.13.0
# torch first and from its own index (the CPU wheel by default: a plain `pip install torch` pulls a
# multi-GB CUDA build), so the torch requirement of pyproject.toml is already satisfied below. An empty
# TORCH_INDEX means pip's own indexes (`make images` does that where a local CPU wheel is passed in).
RUN pip install ${TORCH_INDEX:+--index-url "$TORCH_INDEX"} "torch==$TORCH_VERSION"
# The dependencies, and those of the `train` extra (the learner's: ncps, TensorBoard, plotting).
# pyproject.toml after torch: a change to it leaves the torch layer cached.
COPY pyproject.toml ./
RUN python -c "import tomllib; p = tomllib.load(open('pyproject.toml', 'rb'))['project']; \
print('\n'.join(p['dependencies'] + p.get('optional-dependencies', {}).get('train', [])))" \
        > /tmp/requirements.txt \
    && pip install -r /tmp/requirements.txt "eclipse-zenoh==$ZENOH_VERSION" \
    && rm /tmp/requirements.txt
COPY --from=code / /
# Editable: the package is this read-only tree, data files (the dashboard's) included. `ncpdoom --help`
# imports every subcommand: a dependency missing from pyproject.toml fails the build, not a container.
RUN pip install --no-deps -e . && ncpdoom --help >/dev/null
USER ncpdoom
WORKDIR /home/ncpdoom
RUN cd "$(mktemp -d)" && python -c "$VIZDOOM_CHECK" && rm -rf "$PWD"
ENTRYPOINT ["ncpdoom"]
CMD ["--help"]
