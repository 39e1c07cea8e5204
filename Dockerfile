# One image for every ncpdoom service: `docker run IMAGE learner|actor|monitor|watch|health ...`.
#
#   docker build -t ncpdoom .                                   CPU PyTorch (the default)
#   docker build -t ncpdoom:cuda --build-arg TORCH_INDEX=https://download.pytorch.org/whl/cu128 .
#       (PyTorch's CUDA wheels bring their CUDA libraries; the host needs the NVIDIA container toolkit.
#        BASE_IMAGE may also name a CUDA image that has python3 >= 3.11, e.g. an Ubuntu 24.04 one.)
#
# Layers go from the least to the most often changed: system libraries, torch, the other dependencies
# (read from pyproject.toml), then the source, so editing the code rebuilds only the last small layers.
ARG BASE_IMAGE=python:3.11-slim-bookworm
FROM ${BASE_IMAGE}

ARG TORCH_INDEX=https://download.pytorch.org/whl/cpu
ARG TORCH_VERSION=2.13.0
ARG ZENOH_VERSION=1.10.2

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

# torch first and from its own index (the CPU wheel by default: a plain `pip install torch` pulls a
# multi-GB CUDA build), so the `torch>=2.3` of pyproject.toml is already satisfied below.
RUN pip install --index-url "$TORCH_INDEX" "torch==$TORCH_VERSION"

WORKDIR /opt/ncpdoom
COPY pyproject.toml README.md ./
# The dependencies, and those of the `train` extra where pyproject.toml has one (the learner's).
RUN python -c "import tomllib; p = tomllib.load(open('pyproject.toml', 'rb'))['project']; \
print('\n'.join(p['dependencies'] + p.get('optional-dependencies', {}).get('train', [])))" \
        > /tmp/requirements.txt \
    && pip install -r /tmp/requirements.txt "eclipse-zenoh==$ZENOH_VERSION" \
    && rm /tmp/requirements.txt

COPY common ./common
COPY services ./services
# Editable: the package is this read-only tree, data files (the dashboard's) included. `ncpdoom --help`
# imports every subcommand: a dependency missing from pyproject.toml fails the build, not a container.
RUN pip install --no-deps -e . && ncpdoom --help >/dev/null

# An unprivileged user; the run directory (a volume in compose) is the only place it writes, besides /tmp.
RUN useradd --system --uid 10001 --create-home --home-dir /home/ncpdoom ncpdoom \
    && mkdir -p /var/lib/ncpdoom/run /etc/ncpdoom \
    && chown -R ncpdoom:ncpdoom /var/lib/ncpdoom
COPY deploy/ncpdoom.toml /etc/ncpdoom/ncpdoom.toml
USER ncpdoom
WORKDIR /home/ncpdoom
# The engine runs headless as this user: start basic, play one action, quit.
RUN cd "$(mktemp -d)" && python -c "import os, vizdoom as v; g = v.DoomGame(); \
g.load_config(os.path.join(v.scenarios_path, 'basic.cfg')); g.set_window_visible(False); g.init(); \
g.new_episode(); g.make_action([1, 0, 0]); print('ViZDoom headless: ok'); g.close()" && rm -rf "$PWD"

ENTRYPOINT ["ncpdoom"]
CMD ["--help"]
