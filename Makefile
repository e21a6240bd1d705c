# Two commands do all the set-up on a fresh machine:
#   make repro   install into .venv and regenerate every result (`dvc repro`)
#   make test    install into .venv and run the whole test suite
PYTHON ?= python3.11
VENV := .venv
export PATH := $(CURDIR)/$(VENV)/bin:$(PATH)
export MLFLOW_DISABLE_TELEMETRY := true
export DVC_NO_ANALYTICS := 1
export MPLBACKEND := Agg
export PYGAME_HIDE_SUPPORT_PROMPT := 1

.PHONY: install repro test ui bench

$(VENV)/.installed: pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(VENV)/bin/pip install --quiet torch==2.13.0 -c constraints.txt
	$(VENV)/bin/pip install --quiet -c constraints.txt -e '.[test,cluster]'
	touch $@

install: $(VENV)/.installed

repro: install
	python -m icil.params params.yaml
	dvc repro

ENGINE_TESTS = tests/test_methods_contract.py tests/test_training.py tests/test_baselines.py tests/test_icil.py \
	tests/test_image_networks.py tests/test_accel.py tests/test_ebm.py

test: install  # the whole suite (end-to-end modules first), then the engine's tests with our CPU operators off
	pytest -n auto --dist loadfile --durations=15
	ICIL_OPERATORS=torch pytest -q -n auto --dist loadfile $(ENGINE_TESTS)

UI_HOST ?= 127.0.0.1
UI_PORT ?= 5000

ui: install  # make ui UI_PORT=5001 (UI_HOST=0.0.0.0 to serve beyond this machine)
	@echo "MLflow: http://$(UI_HOST):$(UI_PORT)/#/experiments?workflowType=machine_learning"
	mlflow ui --backend-store-uri sqlite:///$(CURDIR)/mlflow.db --host $(UI_HOST) --port $(UI_PORT)

bench: install
	python benchmarks/train_throughput.py
	python benchmarks/rollout_speed.py
	python benchmarks/cnn_throughput.py
	python benchmarks/mimic_memory.py
	python benchmarks/ray_overhead.py
