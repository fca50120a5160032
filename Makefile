# safe_metarl: every entry point goes through this file. `make help` lists the targets.
SHELL := /bin/bash
PY_SYS ?= python3.11
VENV   ?= .venv
PY     := $(VENV)/bin/python
PIP    := $(VENV)/bin/pip
TORCH_VERSION ?= 2.13.0
STAMP  := $(VENV)/.install-stamp
ARGS   ?=
# pytest-xdist workers for `make test` (auto: one per core; the tests are single-threaded)
TEST_JOBS ?= auto

.DEFAULT_GOAL := help

help: ## list the targets
	@grep -hE '^[a-zA-Z_-]+:.*?## ' $(MAKEFILE_LIST) | awk 'BEGIN {FS = ":.*?## "}; {printf "  \033[36m%-12s\033[0m %s\n", $$1, $$2}'

$(STAMP): pyproject.toml
	@test -x $(PY) || $(PY_SYS) -m venv $(VENV) || python3 -m venv $(VENV)
	$(PIP) install -q --upgrade pip
	# torch first, pinned: the CPU build on this machine's disk; an unpinned torch pulls CUDA wheels
	$(PIP) install -q torch==$(TORCH_VERSION)
	$(PIP) install -q -e '.[test]'
	@touch $(STAMP)

install: $(STAMP) ## create .venv and install the package with test extras (cheap when done)

install-docs: $(STAMP) ## add the docs extras
	$(PIP) install -q -e '.[docs]'

train: install ## train the embedded default (cruise control, PPO + GRU) and print its evaluation row
	$(PY) -m safe_metarl.train $(ARGS)

test: install ## run the default (fast, CPU) test suite and lint
	$(VENV)/bin/ruff check --no-cache .
	$(PY) -m pytest -n $(TEST_JOBS) --dist worksteal $(ARGS)

test-slow: install ## run the slow tests too (short training runs)
	$(PY) -m pytest -n $(TEST_JOBS) --dist worksteal -m "not gpu" $(ARGS)

test-slurm: install ## the Slurm test: starts a single-node Slurm here (root; tools/slurm_local.sh) and runs the smoke grid on it
	$(PY) -m pytest -m slurm -rs $(ARGS)

lint: install ## ruff check and format check
	$(VENV)/bin/ruff check --no-cache .
	$(VENV)/bin/ruff format --check --no-cache .

format: install ## apply ruff's formatter and autofixes
	$(VENV)/bin/ruff format .
	$(VENV)/bin/ruff check --fix .

study: install ## run the CPU study (python -m safe_metarl.study): skips finished cells, resumes, 2 at a time, commits each
	$(PY) -m safe_metarl.study --jobs 2 --commit $(ARGS)

bench: install ## run the benchmarks (python -m safe_metarl.bench)
	$(PY) -m safe_metarl.bench $(ARGS)

report: install ## tables and figures from evaluated runs (ARGS: run directories, default multirun/paper outputs/eval/fixed)
	$(PY) -m safe_metarl.report $(or $(ARGS),multirun/paper outputs/eval/fixed) --out report

# KaTeX and iframe-worker ship with the site (copied from npm, pinned by the lock file), so
# the maths and the search work offline and from file://. DOCS_CHECK_ALLOW: comma-separated page globs whose
# unrendered markup is reported but does not fail (pages whose docstrings are still reST);
# empty means strict.
VENDOR     := docs/assets/vendor
KATEX_DIR  := $(VENDOR)/katex
ASSETS_NPM := tools/docs-assets
DOCS_CHECK_ALLOW ?=

$(KATEX_DIR)/katex.min.js: $(ASSETS_NPM)/package-lock.json
	npm ci --prefix $(ASSETS_NPM) --no-audit --no-fund --loglevel=error
	rm -rf $(KATEX_DIR) && mkdir -p $(KATEX_DIR)
	cp -r $(ASSETS_NPM)/node_modules/katex/dist/{katex.min.css,fonts} $(ASSETS_NPM)/node_modules/katex/LICENSE $(KATEX_DIR)/
	rm -rf $(VENDOR)/iframe-worker && mkdir -p $(VENDOR)/iframe-worker
	cp $(ASSETS_NPM)/node_modules/iframe-worker/shim/index.js $(VENDOR)/iframe-worker/shim.js
	cp $(ASSETS_NPM)/node_modules/iframe-worker/LICENSE $(VENDOR)/iframe-worker/
	cp $(ASSETS_NPM)/node_modules/katex/dist/katex.min.js $@

docs: install-docs $(KATEX_DIR)/katex.min.js ## build the docs site with --strict, then fail on unrendered markup (tools/check_site.py)
	rm -rf docs/img/report && mkdir -p docs/img/report && cp results/report/*.png docs/img/report/
	$(VENV)/bin/mkdocs build --strict
	DOCS_CHECK_ALLOW='$(DOCS_CHECK_ALLOW)' $(PY) tools/check_site.py site

clean: ## remove build outputs and run directories (keeps .venv)
	rm -rf build dist *.egg-info outputs multirun report site .pytest_cache .ruff_cache

.PHONY: help install install-docs train test test-slow test-slurm lint format study bench report docs clean
