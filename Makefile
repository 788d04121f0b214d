# The two commands of the README: `make demo` and `make test` (both install first).
PYTHON ?= python3

.PHONY: demo test install proto

install: .installed

.installed: pyproject.toml scripts/install.sh
	PYTHON=$(PYTHON) ./scripts/install.sh
	touch .installed

demo: install
	cvfl launch --vehicles 10 --rounds 5 --out runs/demo

test: install
	$(PYTHON) -m pytest
