# Two entry points for a fresh machine: `make run` and `make test`.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
DEVSTAMP := $(VENV)/.installed-dev

.PHONY: run test docs bench clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip

$(STAMP): pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install -q -e '.[plot]'
	$(BIN)/python -m lmdp._warmup
	touch $@

$(DEVSTAMP): pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install -q -e '.[dev]'
	$(BIN)/python -m lmdp._warmup
	touch $(STAMP) $@

## run: the essay's experiment on the built-in `paper` map: results/paper.md, paper.json, figures
run: $(STAMP)
	mkdir -p results
	$(BIN)/lmdp solve paper | tee results/solve.txt
	$(BIN)/lmdp paper --out results --runs 100
	@echo "report: results/paper.md (table), results/fig5_*.png (figures), results/solve.txt"

## test: the whole test suite, then the documentation (strict: any warning fails)
test: $(DEVSTAMP)
	$(BIN)/python -m pytest -q
	$(MAKE) --no-print-directory docs

## docs: the API reference, tutorial and essay-to-API map (mkdocs, warnings are errors) into build/site
docs: $(DEVSTAMP)
	$(BIN)/mkdocs build --strict -d build/site

## bench: every benchmark script (an hour or more: bench_peers caps each peer configuration at 60 s; installs the peers)
bench: $(DEVSTAMP)
	$(BIN)/python -m pip install -q -e '.[dev,bench]'
	for f in benchmarks/bench_*.py; do echo "== $$f"; $(BIN)/python $$f || exit 1; done

clean:
	rm -rf $(VENV) results build src/*.egg-info .pytest_cache
