# Two commands do everything on a fresh machine: `make run` and `make test`.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
CAD60_DIR ?= $(abspath ../shared/data/cad60)
export CAD60_DIR
# caches of a checkout stay in it (installed elsewhere: HARSIM_CACHE or the user cache folder)
export HARSIM_CACHE ?= $(abspath .cache)
export NUMBA_CACHE_DIR ?= $(abspath .cache/numba)
export MPLBACKEND ?= Agg
export MUJOCO_GL ?= egl

.PHONY: venv run test bench results clean

venv: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test,ray]'
	touch $(STAMP)

run: venv
	$(BIN)/harsim demo --out out
	@if [ -d "$(CAD60_DIR)" ]; then \
	  $(BIN)/recognizer evaluate --data "$(CAD60_DIR)" --approach 2 --classifier de-forest \
	    --json out/cad60-approach2-de-forest.json --plots out/plots --quiet; \
	else \
	  echo "(CAD-60 not found at $(CAD60_DIR): skipped the CAD-60 evaluation;"; \
	  echo " put data1..data4 there or run: make run CAD60_DIR=/path/to/cad60)"; \
	fi

# the kernels first, on every core (harsim warmup): the suite would compile them one after another
test: venv
	$(BIN)/harsim warmup --quiet
	$(BIN)/python -m pytest -q

# rerun the README's CAD-60 figures and write its table (docs/results.md, docs/results.json)
results: venv
	$(BIN)/python -m recognizer.results --data "$(CAD60_DIR)"

bench: venv
	mkdir -p out
	$(BIN)/python bench/forest.py --data $(CAD60_DIR) --json out/bench-forest.json
	$(BIN)/python bench/retarget.py --data $(CAD60_DIR) --json out/bench-retarget.json
	$(BIN)/python bench/generate.py --json out/bench-generate.json
	$(BIN)/python bench/online.py --json out/bench-online.json
	$(BIN)/python bench/env.py --json out/bench-env.json
	$(BIN)/python bench/compile.py --json out/bench-compile.json

clean:
	rm -rf $(VENV) .cache build *.egg-info
