# The commands of the README: `make demo`, `make test` (and `make test-fast`, `make test-soak`).
# Each creates .venv, installs the project (and the Debian libraries its packages need), then runs.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
DEMO_DIR ?= demo-output
# pytest-xdist workers of `make test` and `make test-soak`: many tests wait (subprocesses, servers,
# timeouts) rather than compute, so a third worker fills the two cores of a small laptop. `--dist
# loadfile` keeps each file in one worker (its module fixtures are built once). TEST_WORKERS=0 runs
# in this process, one test at a time.
TEST_WORKERS ?= 3
# --no-loadscope-reorder: the files in the order tests/conftest.py gives (the heaviest first), not
# xdist's (the most tests first, which left the long Celery and Dagster files to the end)
xdist = $(if $(filter 0,$(1)),,-n $(1) --dist loadfile --no-loadscope-reorder)
XDIST = $(call xdist,$(TEST_WORKERS))
# `make test-fast` computes rather than waits: two workers for two cores (46 s against 51 s with three,
# one quiet sitting, 2026-12-24)
FAST_WORKERS ?= 2
XDIST_FAST = $(call xdist,$(FAST_WORKERS))

.PHONY: demo test test-fast test-soak warm-kernels bytecode install system-deps clean dagster deploy-init

demo: install bytecode
	$(BIN)/bore demo --out $(DEMO_DIR)

# everything but the long soaks (`make test-soak`; .ci/run runs both)
test: install warm-kernels
	$(BIN)/python -m pytest -q $(XDIST) -m "not soak"

# the edit loop: the numeric core, the sensors and the accuracy guard; without the end-to-end tests
# (a store or the `bore` command), the slow ones and those needing PostgreSQL, S3, Dagster or the
# loopback Celery deployment (markers in pyproject.toml)
test-fast: install warm-kernels
	$(BIN)/python -m pytest -q $(XDIST_FAST) -m "not e2e and not slow and not soak and not postgres and not s3 and not dagster and not distributed"

# the long soaks: 20 kill -9 during ingests, every fuzz variant, five Dagster runs at once, ten rounds
# of concurrent ingests on S3, ten rounds of concurrent ingests of one new run, 400 reads during
# replace-writes
test-soak: install warm-kernels
	$(BIN)/python -m pytest -q $(XDIST) -m soak

# compile the numba kernels into their cache beside the sources once, before the workers start (with
# a warm cache: a few seconds), instead of in every worker
warm-kernels: install bytecode
	$(BIN)/python -m tests.warm_kernels

# the project's own modules byte-compiled beside their sources (pip compiles the installed packages,
# not an editable project's). Where PYTHONDONTWRITEBYTECODE is set, as in many containers and CI
# images, Python otherwise compiles the ~25,000 lines again in every process: 0.11 s of each `bore`
# command's start-up (0.43 -> 0.32 s to import the core), and the suite starts hundreds. Up to date: 0.2 s.
bytecode: install
	$(BIN)/python -m compileall -q -j 0 analytics sensors storage pipelines tests >/dev/null

# The Dagster UI, daemon and code server over ./dagster-local/{inbox,store,home}: drop runs into the
# inbox. Three processes without `dagster dev`'s code-server proxy (pipelines/dagster/local.py; for
# editing the code, `dagster dev -m pipelines.dagster.definitions` reloads it). The home's dagster.yaml
# (when it has none): warm run workers that are the run queue, no unused daemons (docs/deployment.md;
# pipelines/bench/live.py's MAKE_DAGSTER_ARGS is this line).
dagster: install bytecode
	mkdir -p dagster-local/inbox dagster-local/home
	test -f dagster-local/home/dagster.yaml || cp pipelines/dagster/dagster-dev.yaml dagster-local/home/dagster.yaml
	DAGSTER_HOME=$(CURDIR)/dagster-local/home BORE_STORE=$(CURDIR)/dagster-local/store \
	BORE_INBOX=$(CURDIR)/dagster-local/inbox $(BIN)/python -m pipelines.dagster.local -h 127.0.0.1 -p 3000

# The compose deployment's secrets: .env (mode 0600, never overwritten) and deploy/secrets/ (the proxy's
# htpasswd and TLS certificate). Needs only python3 and openssl: no install (docs/security.md).
deploy-init:
	$(PYTHON) -m pipelines.deploy init

install: $(STAMP)

$(STAMP): pyproject.toml | system-deps
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test,distributed]'
	touch $(STAMP)

# From Debian, when missing: libusb-1.0 (open3d loads it at import time); redis-server and postgresql
# (the loopback Celery deployment of tests/test_distributed.py and the PostgreSQL tests start them);
# nginx and openssl (tests/test_deploy_security.py runs the proxy's config in nginx, with a certificate
# made by openssl; Debian starts no nginx service where policy-rc.d forbids it, as in containers:
# elsewhere stop it, `systemctl disable --now nginx`, the tests start their own); chromium,
# cloudcompare and nodejs/npm (tests/test_export_viewers.py opens the exports in three.js and
# CloudCompare; npm installs three.js and the glTF validator into .cache/). Without them those
# tests skip and say why, so a failed install does not stop the build.
system-deps:
	@SUDO=$$( [ "$$(id -u)" = 0 ] || echo sudo ); PKGS=""; \
	ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0' || PKGS="$$PKGS libusb-1.0-0"; \
	command -v redis-server >/dev/null || PKGS="$$PKGS redis-server"; \
	ls /usr/lib/postgresql/*/bin/initdb >/dev/null 2>&1 || PKGS="$$PKGS postgresql"; \
	command -v nginx >/dev/null || [ -x /usr/sbin/nginx ] || PKGS="$$PKGS nginx"; \
	command -v openssl >/dev/null || PKGS="$$PKGS openssl"; \
	test -x /usr/bin/chromium || PKGS="$$PKGS chromium"; \
	command -v CloudCompare >/dev/null || PKGS="$$PKGS cloudcompare"; \
	command -v npm >/dev/null || PKGS="$$PKGS nodejs npm"; \
	if [ -n "$$PKGS" ] && command -v apt-get >/dev/null; then \
		echo "installing Debian packages:$$PKGS"; \
		$$SUDO apt-get update -qq || true; \
		DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq $$PKGS >/dev/null 2>&1 || \
		for p in $$PKGS; do DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq $$p >/dev/null \
			|| echo "note: could not install $$p; the tests that need it will say so and skip"; done; \
	fi; \
	ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0' || { echo "libusb-1.0-0 is needed by open3d"; exit 1; }

clean:
	rm -rf $(VENV) $(DEMO_DIR) bore-store .pytest_cache dagster-local .cache
