# hdfd developer targets.  `make install` builds .venv; `make test` installs when needed,
# then lints and runs the test suite.  The torch build is explicit: the CPU one, from
# PyTorch's CPU index where PyPI would pull a CUDA build.  Override it with e.g.
#   make install TORCH='torch==2.13.0' TORCH_INDEX=          # macOS, or PyPI's default
#   make install TORCH='torch==2.13.0+cu126' TORCH_INDEX=https://download.pytorch.org/whl/cu126
# The other packages are pinned by constraints.txt (CONSTRAINTS= lifts the pins).  An index
# that cannot be reached costs one retry (where a local wheel or PyPI has the build).
SHELL := bash
.SHELLFLAGS := -eu -o pipefail -c
.DELETE_ON_ERROR:
.SUFFIXES:
MAKEFLAGS += --no-builtin-rules

PYTHON ?= python3
TORCH ?= torch==2.13.0+cpu
TORCH_INDEX ?= https://download.pytorch.org/whl/cpu
CONSTRAINTS ?= constraints.txt
VENV ?= .venv
PY := $(VENV)/bin/python
# The stamp names the torch build, so `make install TORCH=...` on an existing venv installs it.
TORCH_TAG := $(shell printf '%s %s' '$(TORCH)' '$(TORCH_INDEX)' | cksum | cut -d' ' -f1)
STAMP := $(VENV)/.installed-$(TORCH_TAG)
PYTEST_ARGS ?=

.PHONY: install test test-fast lint format bench demo clean

install: $(STAMP)

# Re-install when the package metadata, the pins or the torch build (TORCH) change.
$(STAMP): pyproject.toml $(CONSTRAINTS)
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	rm -f $(VENV)/.installed-*
	$(PY) -m pip install -q --disable-pip-version-check --retries 1 --timeout 20 \
	    $(if $(TORCH_INDEX),--extra-index-url $(TORCH_INDEX)) '$(TORCH)'
	$(PY) -m pip install -q --disable-pip-version-check \
	    $(if $(CONSTRAINTS),-c $(CONSTRAINTS)) -e '.[dev]'
	touch $@

lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(VENV)/bin/mypy

format: $(STAMP)
	$(VENV)/bin/ruff format .

# Everything: lint, then every test (slow, fuzz and the shipped weights' quality gates too).
test: lint
	$(PY) -m pytest -q $(PYTEST_ARGS)

# What to run between edits (< 60 s on a 2-core CPU): no slow runs, no fuzzing, no quality
# gates (markers in pyproject.toml, see tests/conftest.py).
test-fast: $(STAMP)
	$(PY) -m pytest -q -m "not slow and not fuzz and not quality" $(PYTEST_ARGS)

# The whole path on generated data with the shipped models (< 3 min on a 2-core CPU):
# a simulated Lytro capture pair -> lf-extract -> triplet, a rendered test set with ground
# truth -> infer (shipped hybrid, the default) -> disparity maps and previews -> evaluation
# table + grid (hybrid against the paper's dfd, stereo, fusion and SGBM).  File targets: a
# second `make demo` only prints the table (each step writes to a temporary name first).
DEMO ?= build/demo
HDFD := $(PY) -m hdfd_cli
WEIGHTS := $(wildcard hdfd_cli/pretrained/*)
demo: $(DEMO)/table.md $(DEMO)/infer.done
	cat $(DEMO)/table.md
	@echo "demo outputs: $(DEMO)/infer/*/disparity_color.png, $(DEMO)/grid.png, $(DEMO)/table.md"

$(DEMO)/lytro/triplet/meta.json: $(STAMP) examples/lytro_demo.py
	$(PY) examples/lytro_demo.py --out $(DEMO)/lytro

$(DEMO)/data/manifest.json: $(STAMP)
	$(HDFD) synth --procedural --size 256x128 --max-disparity 32 --train 0 --test 4 --seed 7 \
	    --workers 2 --out $(DEMO)/data

$(DEMO)/infer.done: $(DEMO)/lytro/triplet/meta.json $(DEMO)/data/manifest.json $(WEIGHTS)
	$(HDFD) infer $(DEMO)/lytro/triplet $(DEMO)/data --out $(DEMO)/infer --legend-inside
	touch $@

# The table is shown once: evaluate's own on-screen copy is off (-q), `demo` prints the file.
$(DEMO)/table.md: $(DEMO)/data/manifest.json $(WEIGHTS)
	$(HDFD) -q evaluate $(DEMO)/data --model hybrid --model dfd --model stereo --model fusion \
	    --baseline sgbm --format markdown --figure $(DEMO)/grid.png > $@.tmp
	mv $@.tmp $@

bench: $(STAMP)
	for f in bench/*.py; do echo "== $$f"; $(PY) $$f; done

clean:
	rm -rf $(VENV) build dist *.egg-info .pytest_cache .ruff_cache .hypothesis .mypy_cache
