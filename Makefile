# The two commands: `make demo` and `make test`. Both create .venv if missing,
# install torch==2.13.0 first (a CPU wheel of that exact version is on disk; any
# other version pulls a multi-GB CUDA build), then the package with its extras.
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.prefopt-installed
OUT    ?= prefopt-out

export OMP_NUM_THREADS ?= 1

.PHONY: setup browser demo test lint typecheck pytest clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --upgrade pip
	$(BIN)/python -m pip install torch==2.13.0
	$(BIN)/python -m pip install -e ".[all]"
	touch $(STAMP)

setup: $(STAMP)

demo: setup
	$(BIN)/prefopt demo --out $(OUT)/demo

lint: setup
	$(BIN)/ruff check prefopt tests benchmarks notebooks

typecheck: setup
	$(BIN)/mypy

# The browser tests drive Debian's Chromium through Playwright (which cannot
# download its own browsers here); install it when it is missing and apt is there.
browser:
	@command -v chromium >/dev/null 2>&1 || command -v chromium-browser >/dev/null 2>&1 || \
	  { command -v apt-get >/dev/null 2>&1 && [ "$$(id -u)" = 0 ] && \
	    { apt-get update -qq && apt-get install -y -qq chromium; } ; } || \
	  echo "chromium not found: the browser tests will skip (install: apt-get install -y chromium)"

pytest: setup browser
	PREFOPT_SMOKE_TEST=1 $(BIN)/python -m pytest

test: lint typecheck pytest

clean:
	rm -rf $(VENV) $(OUT) .pytest_cache .mypy_cache .ruff_cache
