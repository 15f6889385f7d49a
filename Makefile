# Set-up commands (see README): `make demo` and `make test`.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
# Tests that start ROS nodes must never reach the network: the whole suite runs in a user
# network namespace with only loopback up (SPEC 12).
NETNS := unshare -rn sh -c
ROS_ENV := ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST FASTRTPS_DEFAULT_PROFILES_FILE=$(CURDIR)/config/fastdds_large_clouds.xml
PYTEST_ARGS ?=
# The real ros2 command line and launch, for the CLI tests (SPEC: ../shared/ros2cli/README.md).
ROS2CLI := ../shared/ros2cli

.PHONY: install test lint demo bench clean

install: $(STAMP)

$(STAMP): requirements.txt requirements-dev.txt requirements-ros2cli.txt setup.py setup.cfg package.xml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -r requirements-dev.txt
	$(BIN)/pip install --quiet --no-deps -e .
	if [ -d $(ROS2CLI) ]; then $(BIN)/pip install --quiet --no-deps $(ROS2CLI)/*.whl && $(BIN)/pip install --quiet -r requirements-ros2cli.txt; fi
	touch $(STAMP)

test: install
	$(BIN)/ruff check --quiet mptf_ros test bench
	$(NETNS) 'ip link set lo up && $(ROS_ENV) $(BIN)/python -m pytest -q -p no:cacheprovider $(PYTEST_ARGS) test'

lint: install
	$(BIN)/ruff check mptf_ros test bench

demo: install
	$(BIN)/mptf demo --out demo_out

clean:
	rm -rf $(VENV) build install log demo_out
