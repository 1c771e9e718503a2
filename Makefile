# needle_planner — two commands: `make demo` and `make test` (both set everything up first).
#
#   make setup   .venv from PyPI (pinned by constraints.txt) + colcon build of msg_defs/ and .
#                + the numba kernels compiled into .numba_cache/ (first plan in seconds)
#   make test    setup, then the whole test suite (scripts/run_tests.sh: pytest test/)
#   make demo    setup, then both ROS 2 nodes + a client on the default scene (PNG in out/)
#   make lint    ruff over the tree
#   make clean   remove build/ install/ log/ and stamps (keeps .venv)
#
# Set-up is idempotent and keyed on content: the venv stamp carries the hash of
# constraints.txt and requirements/*.txt, the build stamp depends on the package sources
# that colcon installs (Python modules are symlinked, so editing them needs no rebuild).

SHELL := /bin/bash
.SHELLFLAGS := -eu -o pipefail -c
.DEFAULT_GOAL := test

PYTHON ?= python3.11
VENV := .venv
STAMPS := .stamps
REQUIREMENTS := constraints.txt $(sort $(wildcard requirements/*.txt))
REQ_HASH := $(shell cat $(REQUIREMENTS) | sha256sum | cut -c1-16)
VENV_STAMP := $(STAMPS)/venv-$(REQ_HASH)
BUILD_STAMP := $(STAMPS)/build
# colcon --symlink-install links the package: edits are live; only the list of Python files
# (rewritten when it changes) and the installed data files trigger a rebuild
PY_FILES := $(sort $(shell find needle_planner -name '*.py'))
$(shell mkdir -p $(STAMPS) && (echo '$(PY_FILES)' | cmp -s - $(STAMPS)/py-files \
	|| echo '$(PY_FILES)' > $(STAMPS)/py-files))
BUILD_INPUTS := $(shell find msg_defs -type f -not -name '*~') package.xml setup.py setup.cfg \
	resource/needle_planner $(STAMPS)/py-files \
	$(wildcard config/*.yaml config/scenes/*.yaml launch/*.launch.py rviz/*.rviz)

# Every ROS process started from here keeps DDS on this machine unless the user chose a
# discovery range; ROS_DOMAIN_ID is the user's when set, else claimed per run by the test
# conftest and the demo (needle_planner/nodes/dds_isolation.py).
export ROS_AUTOMATIC_DISCOVERY_RANGE ?= LOCALHOST
# numba checks only a cached function's own file, not the kernels it calls from other modules:
# the cache lives in a directory keyed on the core's sources (scripts/numba_cache_dir.sh, the
# rule scripts/env.sh uses too), so an edit anywhere recompiles; `setup` fills it.
export NUMBA_CACHE_DIR ?= $(shell scripts/numba_cache_dir.sh)
KERNEL_STAMP := $(STAMPS)/kernels-$(notdir $(NUMBA_CACHE_DIR))
export PYTHONNOUSERSITE := 1
export PIP_DISABLE_PIP_VERSION_CHECK := 1
export PYTHON

# A stamp whose product was removed by hand is stale.
ifeq ($(wildcard $(VENV)/bin/python),)
$(shell rm -f $(STAMPS)/venv-*)
endif
ifeq ($(wildcard install/local_setup.bash),)
$(shell rm -f $(BUILD_STAMP))
endif

RUN := scripts/run_in_env.sh
PYTEST_ARGS ?=
# processes for the tests outside test/ros (pytest-xdist; 0: in one process), see
# scripts/run_tests.sh; the node tests always run in one process after them
PYTEST_WORKERS ?= 2

.PHONY: setup venv build test demo lint clean

setup: $(BUILD_STAMP) $(KERNEL_STAMP)

venv: $(VENV_STAMP)

$(VENV_STAMP): $(REQUIREMENTS)
	scripts/setup_venv.sh
	mkdir -p $(STAMPS)
	rm -f $(STAMPS)/venv-*
	touch $@

$(BUILD_STAMP): $(VENV_STAMP) $(BUILD_INPUTS)
	scripts/build.sh
	touch $@

# compile the numba kernels once per core version, so the first plan or node start after
# `make setup` loads them instead of compiling (see scripts/warm_kernels.py)
$(KERNEL_STAMP): $(BUILD_STAMP)
	$(RUN) python scripts/warm_kernels.py
	rm -f $(STAMPS)/kernels-*
	touch $@

test: setup
	PYTEST_WORKERS=$(PYTEST_WORKERS) $(RUN) scripts/run_tests.sh $(PYTEST_ARGS)

demo: setup
	$(RUN) python scripts/demo.py

lint: venv
	$(VENV)/bin/ruff check .

clean:
	rm -rf build install log $(STAMPS)
