# cstwm-torchrl: the two commands a user needs are `make demo` and `make test`.
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.cstwm-setup

.PHONY: setup demo test test-slow bench clean

# Idempotent: virtual environment, CPU torch pin (no NVIDIA driver), `pip install -e .[dev]`,
# and Mesa lavapipe from bookworm-backports when SAPIEN finds no Vulkan device.
setup:
	@VENV=$(VENV) bash scripts/setup.sh

# Until the world-model demo exists: expert and PID tracker on held-out scenes.
demo: setup
	$(PY) recipes/run_episodes.py --policy expert --family apartment --split test --protocol standard --episodes 3 --out results/demo/expert_standard
	$(PY) recipes/run_episodes.py --policy pid --family apartment --split test --protocol standard --episodes 3 --out results/demo/pid_standard
	$(PY) recipes/run_episodes.py --policy expert --family hall --split test --protocol long_occlusion --episodes 3 --out results/demo/expert_long_occlusion
	$(PY) recipes/run_episodes.py --policy pid --family hall --split test --protocol long_occlusion --episodes 3 --out results/demo/pid_long_occlusion

test: setup
	$(PY) -m pytest -q

test-slow: setup
	$(PY) -m pytest -q -m slow

bench: setup
	$(PY) benchmarks/bench_env.py --out benchmarks/results/bench_env.json

clean:
	rm -rf $(VENV) results .pytest_cache
