# idf: every target depends on `install`, which creates or updates .venv.
SHELL := /bin/bash
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
DATA ?= data/panda-6M.npz
TEST_DATA ?= data/panda-test-300k.npz
MODEL ?= services/idf_server/models/panda.npz

.PHONY: install test rust-client data test-data train eval demo demo-mppi bench bench-kernels bench-scaleout bench-hol bench-cancel bench-self-collision bench-self-distance proto exp-qpik exp-mppi clean

install: $(STAMP)

$(STAMP): pyproject.toml
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	@$(PY) -m pip install -q uv==0.13.15 || true
	@if [ -x $(VENV)/bin/uv ]; then \
	  $(VENV)/bin/uv pip install -q --python $(PY) -e '.[dev]'; \
	else \
	  $(PY) -m pip install -q -e '.[dev]'; \
	fi
	@touch $(STAMP)

test: install
	$(PY) -m pytest -q tests

# The shipped model's recipe (trained on an H200 with tools/device/train.sh; see README).
data: $(DATA)

test-data: $(TEST_DATA)

$(DATA): | $(STAMP)
	$(VENV)/bin/idf-data --samples 6000000 --seed 0 --out $(DATA)

$(TEST_DATA): | $(STAMP)
	$(VENV)/bin/idf-data --samples 300000 --seed 1 --out $(TEST_DATA)

train: install $(DATA) $(TEST_DATA)
	$(VENV)/bin/idf-train --data $(DATA) --test-data $(TEST_DATA) --out $(MODEL) \
	  --checkpoint data/panda.ckpt.pt --resume auto --epochs 200 --batch-size 8192 --lr 2e-3 --near-weight 9

eval: install $(TEST_DATA)
	$(VENV)/bin/idf-eval --model $(MODEL) --data $(TEST_DATA)

demo: install
	$(PY) -m services.demo

# The same scene with the sampling MPC (eq. 4 on): seconds on a GPU host, a few minutes on a CPU.
demo-mppi: install
	$(PY) -m services.demo --controller mppi --rrd demo-mppi.rrd

bench: install
	$(PY) -m bench.server --device $(or $(DEVICE),cpu)

bench-scaleout: install
	$(PY) -m bench.scaleout

bench-hol: install
	$(PY) -m bench.head_of_line --device $(or $(DEVICE),cpu)

bench-cancel: install
	$(PY) -m bench.cancel --device $(or $(DEVICE),cpu)

bench-self-collision: install
	$(PY) -m bench.self_collision

bench-self-distance: install
	$(PY) -m bench.self_distance --device $(or $(DEVICE),cpu)

bench-kernels: install
	$(PY) -m bench.kernels --device $(or $(DEVICE),cpu)

# The Rust client (clients/rust): idf-query and the idf_client library.
rust-client:
	cd clients/rust && cargo build --release --locked

proto: install
	$(PY) -m protocol.generate

exp-qpik: install
	$(PY) -m services.controller.experiments qp-ik --trials 100 --out bench/results/exp-qpik.json

exp-mppi: install
	$(PY) -m services.controller.experiments mppi --trials 100 --jobs $(or $(JOBS),1) --out bench/results/exp-mppi.json

clean:
	rm -rf $(VENV) build *.egg-info
