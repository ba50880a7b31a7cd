# UltraDP: `make run` runs the main headless job, `make test` the default test suite.
# Every target sets up what it needs from nothing (Debian packages, .venv) and is idempotent.

SHELL := /bin/bash
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
# EGL for MuJoCo's headless rendering; PostgreSQL for the console's persistence tests; dicom3tools'
# dciodvfy for the DICOM export's test; Chromium (and its driver) for the web console's browser tests.
DEB_PACKAGES := libegl1 libegl-mesa0 libgl1-mesa-dri postgresql dicom3tools chromium chromium-driver
SUDO := $(shell [ "$$(id -u)" = 0 ] || echo sudo)

export MUJOCO_GL := egl
export PYOPENGL_PLATFORM := egl

.PHONY: run test test-slow screenshots test-reliability bench reproduce reproduce-quick lint deb venv clean

deb:
	@missing=$$(for p in $(DEB_PACKAGES); do dpkg-query -W -f='$${Status}' $$p 2>/dev/null | grep -q 'install ok installed' || echo $$p; done); \
	if [ -n "$$missing" ]; then \
		echo "installing Debian packages: $$missing"; \
		$(SUDO) apt-get update -qq && DEBIAN_FRONTEND=noninteractive $(SUDO) apt-get install -y -qq --no-install-recommends $$missing; \
	fi

$(STAMP): pyproject.toml
	[ -x $(PY) ] || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[dev]'
	touch $(STAMP)

venv: $(STAMP)

# The console on embedded defaults: SQLite and recordings in var/console, the bundled product
# policy (ultradp-wide), 127.0.0.1:8000. It prints where the API and the first start's tokens are.
run: deb venv
	$(PY) -m ultradp.cli serve

# Two pytest workers (pytest-xdist), one per core: the suite's processes wait on each other often.
test: deb venv
	$(PY) -m pytest -q -n 2

test-slow: deb venv
	$(PY) -m pytest -q -m slow

# The console's screenshots for docs/console.md, from its browser tests (a plain `make test` leaves them alone).
screenshots: deb venv
	ULTRADP_SCREENSHOTS=docs/console $(PY) -m pytest -q tests/test_web_console.py

# The reliability campaign (docs/reliability-plan.md): every scenario, 3 seeds, closed loop with the default
# policy (lockstep, or through a live paced console), the fuzzing and security rows, the load test and the
# 20-scan soak, into docs/reliability.md and docs/reliability.json (≈ 1.5 h on two idle cores; as root, for
# disk-full's tmpfs).
test-reliability: deb venv
	$(PY) -m reliability

# The paper's tables and the large and shifted protocols into docs/results.md (hours; it prints its
# expected wall time first and resumes an interrupted run). reproduce-quick: the reduced plan.
reproduce: deb venv
	$(PY) -m ultradp.cli reproduce

reproduce-quick: deb venv
	$(PY) -m ultradp.cli reproduce --quick --docs runs/reproduce-quick/docs

bench: deb venv
	$(PY) benchmarks/sim_speed.py

lint: venv
	$(VENV)/bin/ruff check .

clean:
	rm -rf $(VENV) out .pytest_cache .ruff_cache
