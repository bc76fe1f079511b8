# idf: every target depends on `install`, which creates or updates .venv.
SHELL := /bin/bash
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
DATA ?= data/panda-3M.npz
TEST_DATA ?= data/panda-test-200k.npz
MODEL ?= services/idf_server/models/panda.npz

.PHONY: install test data test-data train eval demo bench proto exp-qpik exp-mppi clean

install: $(STAMP)

$(STAMP): pyproject.toml
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	@$(PY) -m pip install -q uv || true
	@if [ -x $(VENV)/bin/uv ]; then \
	  $(VENV)/bin/uv pip install -q --python $(PY) -e '.[dev]'; \
	else \
	  $(PY) -m pip install -q -e '.[dev]'; \
	fi
	@touch $(STAMP)

test: install
	$(PY) -m pytest -q tests

data: install
	$(VENV)/bin/idf-data --samples 3000000 --seed 0 --out $(DATA)

test-data: install
	$(VENV)/bin/idf-data --samples 200000 --seed 1 --out $(TEST_DATA)

train: install
	$(VENV)/bin/idf-train --data $(DATA) --out $(MODEL)

eval: install
	$(VENV)/bin/idf-eval --model $(MODEL) --data $(TEST_DATA)

demo: install
	$(PY) -m services.demo

bench: install
	$(PY) -m bench.server

proto: install
	$(PY) -m protocol.generate

exp-qpik: install
	$(PY) -m services.controller.experiments qp-ik --trials 100 --out bench/results/exp-qpik.json

exp-mppi: install
	$(PY) -m services.controller.experiments mppi --trials 100 --out bench/results/exp-mppi.json

clean:
	rm -rf $(VENV) build *.egg-info
