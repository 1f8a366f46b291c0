# One entry point per job. The first use creates .venv and installs the project into it,
# so a fresh machine with Python >= 3.11 needs nothing else.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo static check test test-slow compose-test fuzz docs bench clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[test]'
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/swarmshare run --scenario scenarios/paper.toml --out runs/paper

# Lint, format check, types over protocol/, services/ and tests/, and the import layers
# (pyproject.toml's [tool.importlinter]). Types and layers are read as the installed package
# is named, swarmshare.protocol and swarmshare.services: .pkg/swarmshare links to the folders.
static: $(STAMP) .pkg/swarmshare
	$(BIN)/ruff check protocol services tests
	$(BIN)/ruff format --check protocol services tests
	$(BIN)/mypy
	PYTHONPATH=.pkg $(BIN)/lint-imports

.pkg/swarmshare:
	mkdir -p $@
	ln -sfn ../../protocol $@/protocol
	ln -sfn ../../services $@/services

# The everyday loop: static checks and every test that starts no process network, on every
# core (about 5 minutes on 2 cores).
check: static
	$(BIN)/pytest -q -n auto -m "not system and not compose and not slow"

# `check`, then the system tests one at a time (they time real missions), but those marked
# slow (about 8 minutes more here: with the install, 17 minutes on a fresh clone of a loaded
# day; 13.7 on a quiet one).
test: check
	$(BIN)/pytest -q -m "system and not slow"

# The slow tests: crashes in the setup, restarts, replays, floods, loss on every key, and the
# costliest in-memory runs (about 24 minutes here). `.ci/run` runs them after `make test`.
test-slow: $(STAMP)
	$(BIN)/pytest -q -m "slow and not compose"

# The paper mission from docker-compose.yml on a Docker engine (started here if none runs):
# installs Docker, docker-compose and debootstrap if missing, builds the image, flies, tears down.
compose-test: $(STAMP)
	$(BIN)/python -m tests.tools --install docker dockerd docker-compose debootstrap
	$(BIN)/pytest -q -m compose --timeout 1800 tests/compose

# The malformed-input fuzz suites at full size (over 100 000 cases; `make test` runs them small).
fuzz: $(STAMP)
	SWARMSHARE_FUZZ=1 $(BIN)/pytest -q --timeout 3600 --hypothesis-show-statistics \
		tests/protocol/test_fuzz_wire.py tests/protocol/test_fuzz_crypto.py \
		tests/protocol/test_fuzz_rounds.py tests/services/test_fuzz_handlers.py

# The configuration reference in docs/configuration.md, from the settings' declarations.
docs: $(STAMP)
	$(BIN)/python -c 'from pathlib import Path; from swarmshare.services.config.writing import write_reference; write_reference(Path("docs/configuration.md"))'

bench: $(STAMP)
	$(BIN)/swarmshare run --scenario scenarios/paper.toml --out runs/paper --json

clean:
	rm -rf $(VENV) .pkg .pytest_cache .mypy_cache .ruff_cache
