# Two commands are the whole set-up on a fresh machine: `make test` and `make demo`.
# Both create .venv when it is missing and install the package with its dev and ray extras.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: test test-slow demo env-demo lint format bench clean

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e ".[dev,ray]"
	$(PY) -c "import torchrl.data as d; d.PrioritizedSampler(8, 0.6, 0.4)"
	touch $(STAMP)

lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

test: lint
	$(PY) -m pytest -q -m "not slow"

test-slow: $(STAMP)
	$(PY) -m pytest -q -m slow

# A short ACE-D run on VMAS with one change (~1 min on 2 cores); prints each phase's returns.
demo: $(STAMP)
	rm -rf demo_out/ace-d
	$(VENV)/bin/ace-torchrl train --preset ablation --method ace-d --backend vmas \
		--episodes 12000 --run-dir demo_out/ace-d keep_checkpoints=false

# The dynamic environment alone: random actions through one scheduled change, phases drawn.
env-demo: $(STAMP)
	$(PY) examples/dynamic_env_demo.py --preset ablation --backend vmas --episodes 64 --out demo_out

bench: $(STAMP)
	$(PY) benchmarks/bench_envs.py --json
	$(PY) benchmarks/bench_samplers.py --json
	$(PY) benchmarks/bench_train.py --json

format: $(STAMP)
	$(VENV)/bin/ruff format .
	$(VENV)/bin/ruff check --fix .

clean:
	rm -rf $(VENV) demo_out .pytest_cache .ruff_cache
