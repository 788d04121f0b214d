# The two commands of the README: `make demo` and `make test` (both install first).
# `make test` runs `make lint` first: a lint, format or type error fails it before any test runs.
# `make test-fast` leaves out the tests marked slow (processes, networks, builds): for edit-test loops.
PYTHON ?= python3

.PHONY: demo test test-fast lint install proto docker-demo

install: .installed

.installed: pyproject.toml requirements/lock.txt requirements/torch.txt scripts/install.sh
	PYTHON=$(PYTHON) ./scripts/install.sh
	touch .installed

demo: install
	cvfl launch --vehicles 10 --rounds 5 --out runs/demo --force

# ruff's lint (pyflakes, import order, bugbear, ...), ruff's format check, and mypy on cvfl/ (cvfl/v1 generated):
# the configuration of each is pyproject.toml's [tool.ruff] and [tool.mypy]; the tools are the test extra's pins
lint: install
	$(PYTHON) -m ruff check .
	$(PYTHON) -m ruff format --check .
	$(PYTHON) -m mypy

# scripts/test.sh: the tests marked `waits` (a clock's time, hardly any CPU) in a lane of their own beside the
# others on TEST_JOBS pytest-xdist workers (tests that share the machine's docker or namespaces keep to one);
# -rs: why each skipped test was skipped; --durations=15: the slowest tests
TEST_JOBS ?= 2
test: install lint
	PYTHON=$(PYTHON) TEST_JOBS=$(TEST_JOBS) ./scripts/test.sh -rs --durations=15

# lint too: about 30 s of CPU on a fresh checkout and 2 s once mypy's cache is warm (an edit-test loop's case),
# and the loop is where a style or type error is cheapest to fix; `make test` would refuse it later anyway
test-fast: install lint
	$(PYTHON) -m pytest -n $(TEST_JOBS) --dist loadgroup -rs -m "not slow"

# docker/compose.yaml on this machine, offline (VEHICLES, ROUNDS: default 10, 5); outputs in runs/docker-demo
docker-demo: install
	$(PYTHON) scripts/docker_demo.py
