# The commands of the README: `make demo`, `make test` (and `make test-fast`).
# Each creates .venv, installs the project (and the Debian libraries its packages need), then runs.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
DEMO_DIR ?= demo-output

.PHONY: demo test test-fast install system-deps clean dagster

demo: install
	$(BIN)/bore demo --out $(DEMO_DIR)

test: install
	$(BIN)/python -m pytest -q

# everything but the slow tests and those needing PostgreSQL, S3 or Dagster (markers in pyproject.toml)
test-fast: install
	$(BIN)/python -m pytest -q -m "not slow and not postgres and not s3 and not dagster"

# The Dagster UI and daemon over ./dagster-local/{inbox,store,home}: drop runs into the inbox.
dagster: install
	mkdir -p dagster-local/inbox dagster-local/home
	DAGSTER_HOME=$(CURDIR)/dagster-local/home BORE_STORE=$(CURDIR)/dagster-local/store \
	BORE_INBOX=$(CURDIR)/dagster-local/inbox $(BIN)/dagster dev -m pipelines.dagster.definitions -h 127.0.0.1 -p 3000

install: $(STAMP)

$(STAMP): pyproject.toml | system-deps
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test]'
	touch $(STAMP)

# open3d loads libusb-1.0 at import time; install it from Debian when it is missing.
system-deps:
	@if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then \
		echo "installing Debian package libusb-1.0-0 (needed by open3d)"; \
		SUDO=$$( [ "$$(id -u)" = 0 ] || echo sudo ); \
		$$SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq libusb-1.0-0 >/dev/null; \
	fi

clean:
	rm -rf $(VENV) $(DEMO_DIR) bore-store .pytest_cache dagster-local
