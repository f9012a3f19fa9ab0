# Every target sets up .venv on first use: torch==2.13.0 (the CPU build) goes in before the
# project so that the pin holds, then the project with its train and dev extras and the
# Stone Soup and GTSAM adapters' extras, whose tests run with the rest.
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: demo test test-all test-slow docs lint bench data pretrained

$(STAMP): pyproject.toml
	python3 -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet torch==2.13.0
	$(PY) -m pip install --quiet -e ".[train,dev,stonesoup,gtsam]"
	touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/zoo quickstart

# The fast tier: every command and every family, under 5 minutes on two cores. test-all adds
# the tests marked slow (subprocesses, interrupts, torchrun, end-to-end reproduce, large builds).
test: $(STAMP) lint
	$(PY) -m pytest -n auto --dist loadfile -m "not slow" --durations=15

test-all: $(STAMP) lint
	$(PY) -m pytest -n auto --dist loadfile

test-slow: $(STAMP)
	$(PY) -m pytest -n auto --dist loadfile -m slow

docs: $(STAMP)
	$(PY) -m mkdocs build --strict --site-dir site

lint: $(STAMP)
	$(PY) -m ruff check .
	$(PY) -m ruff format --check .

data: $(STAMP)
	for recipe in scalar-k1 scalar-k2 scalar-k6 param-k1 param-k2 image-k2; do \
		$(VENV)/bin/zoo build-data datasets/$$recipe.toml --workers 2 || exit 1; \
	done

bench: $(STAMP)
	$(PY) benchmarks/build_data.py

# The shipped models in pretrained/: cells of the paper's tables, each trained, scored, exported,
# timed and carded by `zoo reproduce`, then published under its model id. Hours of CPU: each
# cell's training time is in cards/results/. A published version never changes, so a retrained
# cell is published under a new version (VERSION=1.0.1).
VERSION ?= 1.0.0
SHIPPED := $(shell cat pretrained/cells.txt 2>/dev/null)
pretrained: $(STAMP)
	for cell in $(SHIPPED); do \
		set -- $$(echo $$cell | tr / ' '); \
		$(VENV)/bin/zoo reproduce $$1 --column $$2 --family $$3 || exit 1; \
		$(VENV)/bin/zoo publish runs/reproduce/$$2/$$3/export --registry pretrained \
			--version $(VERSION) --command "zoo reproduce $$1 --column $$2 --family $$3" || exit 1; \
	done
