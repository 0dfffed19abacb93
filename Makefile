# inalign: make setup | make demo | make test  (each bootstraps the environment on first use)
SHELL := /bin/bash
.SHELLFLAGS := -eo pipefail -c
.DEFAULT_GOAL := help

ROOT := $(abspath $(dir $(lastword $(MAKEFILE_LIST))))
VENV := $(ROOT)/.venv
WS := $(ROOT)/ros2_ws
PYTHON ?= python3
SYSTEM_ROS := $(wildcard /opt/ros/jazzy/setup.bash)
# With ROS 2 Jazzy from apt, the venv sees the system packages and takes no ROS wheels.
VENV_FLAGS := $(if $(SYSTEM_ROS),--system-site-packages,)
REQ_FILTER := $(if $(SYSTEM_ROS),grep -v '^ros-jazzy-',cat)
ACTIVATE := . $(WS)/activate
PACKAGE_FILES := $(shell find $(ROOT)/src -type f \( -name '*.py' -o -name 'package.xml' \
	-o -name 'setup.cfg' -o -name '*.yaml' -o -name 'py.typed' \) -not -path '*/test/*' \
	-not -path '*/__pycache__/*' | sort)

.PHONY: help setup demo figures test lint typecheck pytest bench clean

help:
	@echo "make setup   create .venv, install ros2_ws/requirements.txt, colcon build"
	@echo "make demo    setup, then emulated GX2 -> the three nodes -> recording -> replays ->"
	@echo "             report, in out/demo/ (DEMO_ARGS='--speed 1 --seed 3 ...')"
	@echo "make test    setup, then ruff, mypy and pytest over src/*/test and test/"
	@echo "make bench   setup, then the benchmarks: bench/results.md and bench/results.json"
	@echo "make figures a fresh demo, then its table into README.md and figures into docs/figures/"

setup: $(VENV)/.installed $(WS)/install/.built

$(VENV)/.installed: $(WS)/requirements.txt $(WS)/constraints.txt
	@test -x $(VENV)/bin/python || $(PYTHON) -m venv $(VENV_FLAGS) $(VENV)
	@echo "installing the Python environment into .venv: the ROS 2 wheels, numpy, scipy, numba," \
		"matplotlib, the test tools (a fresh machine: about 1.5 min; log in .venv/pip.log)"
	@$(REQ_FILTER) $(WS)/requirements.txt > $(VENV)/requirements.effective.txt
	@$(VENV)/bin/python -m pip install --disable-pip-version-check \
		-r $(VENV)/requirements.effective.txt -c $(WS)/constraints.txt > $(VENV)/pip.log 2>&1 \
		|| { grep -v '^WARNING: Location' $(VENV)/pip.log | tail -n 30; exit 1; }
	@touch $@

$(WS)/install/.built: $(VENV)/.installed $(PACKAGE_FILES)
	@echo "colcon build"
	@mkdir -p $(WS)/log && cd $(ROOT) && $(ACTIVATE) && colcon --log-base $(WS)/log build \
		--base-paths src --build-base $(WS)/build --install-base $(WS)/install \
		--event-handlers console_cohesion- summary+ status- > $(WS)/log/make-build.log 2>&1 \
		|| { cat $(WS)/log/make-build.log; exit 1; }
	@grep '^Summary' $(WS)/log/make-build.log
	@echo "compiling the filter kernels into numba's cache" \
		"(a fresh machine: about 1.5 min; later runs: seconds)"
	@$(ACTIVATE) && python -c "from inalign_core import navigation; navigation.warm_up()"
	@touch $@

demo: setup
	@$(ACTIVATE) && cd $(ROOT) && inalign_demo $(DEMO_ARGS)

# The README's demo table and figures, regenerated from a fresh demo run with the default
# arguments (the figures committed in docs/figures).
figures: setup
	@$(ACTIVATE) && cd $(ROOT) && inalign_demo --readme $(ROOT)/README.md
	@mkdir -p $(ROOT)/docs/figures
	@cd $(ROOT)/out/demo/report && cp alignment.png position.png attitude.png $(ROOT)/docs/figures/
	@echo "README.md (the demo table) and docs/figures/{alignment,position,attitude}.png updated"

lint: setup
	@$(ACTIVATE) && cd $(ROOT) && ruff check src test bench conftest.py \
		&& ruff format --check --quiet src test bench conftest.py

typecheck: setup
	@$(ACTIVATE) && cd $(ROOT) && mypy --no-error-summary src/inalign_core/inalign_core \
		&& mypy --no-error-summary src/gx2_driver/gx2_driver src/inalign_nodes/inalign_nodes

pytest: setup
	@$(ACTIVATE) && cd $(ROOT) && python -m pytest -q -ra

test: lint typecheck pytest

bench: setup
	@$(ACTIVATE) && cd $(ROOT) && python bench/run.py $(BENCH_ARGS)

clean:
	rm -rf $(WS)/build $(WS)/install $(WS)/log
