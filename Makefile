# Two commands for a newcomer: `make up` (train) and `make test` (the whole suite).
# Both set up .venv/ first; `make setup` is idempotent and a no-op when nothing changed. Neither installs
# system packages: a test whose system tool is missing skips, saying which (.ci/run installs them).
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.ncpdoom-installed
# The CPU build of PyTorch. Set TORCH_SPEC= (empty) to keep whatever torch is already installed.
TORCH_SPEC ?= torch==2.13.0
UP_ARGS ?= --actors 2 --model ncp --run-dir runs/default --until-score 70 --max-minutes 20
# More pytest arguments for `make test`, e.g. PYTEST_ARGS='-m "not containers"' leaves out the container
# test where an engine is installed (about 10 minutes).
PYTEST_ARGS ?=

.PHONY: setup test lint typecheck up results secrets images compose-test clean

setup: $(STAMP)

$(STAMP): pyproject.toml Makefile
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	@if [ -n "$(TORCH_SPEC)" ] && ! $(PY) -c "import torch" 2>/dev/null; then \
		echo "installing $(TORCH_SPEC) (CPU build)"; \
		$(PY) -m pip install -q --disable-pip-version-check "$(TORCH_SPEC)"; \
	fi
	$(PY) -m pip install -q --disable-pip-version-check -e '.[train,test,video]'
	@touch $(STAMP)

test: setup
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(MAKE) --no-print-directory typecheck
	$(VENV)/bin/python -m pytest -q -ra $(PYTEST_ARGS)

lint: setup
	$(VENV)/bin/ruff check . && $(VENV)/bin/ruff format --check .

# mypy with the pydantic plugin over what [tool.mypy] in pyproject.toml names (common/, services/, tests/).
typecheck: setup
	$(VENV)/bin/mypy

up: setup
	$(VENV)/bin/ncpdoom up $(UP_ARGS)

# Every report and figure under docs/results/ redrawn from what is committed (nothing is trained), and
# docs/performance.md with the README's and docs/deployment.md's performance figures from docs/perf/*.json.
results: setup
	bash docs/results/redraw.sh
	$(PY) docs/perf/report.py

# The compose deployment's passwords (docker-compose.yml), and viewer.json5: the read-only viewer's zenoh
# client config for reading the metrics. Stdlib only, kept if they exist. Compose reads them from the same
# NCPDOOM_SECRETS folder.
NCPDOOM_SECRETS ?= secrets
secrets:
	$(PYTHON) -m services.security --for-compose $(NCPDOOM_SECRETS)

# Every image the compose stack needs (deploy/images.sh): the full image and the thin actor, on a local
# Debian base where no registry answers. A second run takes seconds.
images:
	bash deploy/images.sh

# The compose stack in real containers (tests/system/test_containers.py): installs podman where it is
# missing (deploy/podman/engine.sh install: Debian packages, as root), then the test starts it, builds the
# images, brings the stack up, trains, scales, breaks and removes it (about 10 minutes).
compose-test: setup
	bash deploy/podman/engine.sh install
	$(VENV)/bin/python -m pytest -q -ra -s tests/system/test_containers.py

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache .mypy_cache
