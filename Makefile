# One command sets up and runs the main job (`make demo`), one sets up and passes the tests
# (`make test`). Both create .venv if missing; torch is pinned here (the project itself asks
# only torch>=2.4) because an unpinned torch pulls a multi-GB CUDA build.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
TORCH  := torch==2.13.0
# ruff pinned too: a newer one may lint differently, and `make test` runs it
RUFF   := ruff==0.17.7
export RAY_USAGE_STATS_ENABLED := 0

.PHONY: install demo lint test test-fast bench clean

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q $(TORCH)
	$(PY) -m pip install -q -e '.[dev]' $(RUFF)
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/snnsweep grid cartpole --preset quick

# lint only: ruff's formatter (black style) puts every argument of a long signature or call on its
# own line, and the tree's compact hanging-indent style is kept instead
lint: $(STAMP)
	$(VENV)/bin/ruff check .

test: lint
	$(PY) -m pytest -q

test-fast: $(STAMP)
	$(PY) -m pytest -q -m "not slow"

bench: $(STAMP)
	$(PY) benchmarks/run_all.py

clean:
	rm -rf $(VENV) build *.egg-info
