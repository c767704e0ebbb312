# The commands of the README: `make demo`, `make test` and `make test-fast` (no slow tests). Each creates .venv when missing.
VENV ?= .venv
PYTHON ?= python3
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed-stamp
DEMO_OUT ?= demo-output

.PHONY: demo test test-fast lint typecheck pytest pytest-fast install clean-demo

$(STAMP): pyproject.toml Makefile
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --disable-pip-version-check -e '.[dev]'
	# nuscenes-devkit and av2 pin old numpy/shapely: their real dependencies come with the dev extras
	# above, the devkits themselves without their pins.
	$(BIN)/pip install -q --disable-pip-version-check --no-deps nuscenes-devkit==1.2.0 av2==0.3.6
	touch $(STAMP)

install: $(STAMP)

lint: $(STAMP)
	$(BIN)/ruff check src tests bench
	$(BIN)/ruff format --check src tests bench

typecheck: $(STAMP)
	$(BIN)/mypy src

pytest: $(STAMP)
	$(BIN)/pytest -q

pytest-fast: $(STAMP)
	$(BIN)/pytest -q -m "not slow"

test: lint typecheck pytest

test-fast: lint typecheck pytest-fast

demo: $(STAMP)
	$(BIN)/trajbackdoor demo --out $(DEMO_OUT)

clean-demo:
	rm -rf $(DEMO_OUT)
