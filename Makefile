# Two commands do all the set-up on a fresh machine:
#   make run   - builds the environment when needed, then runs the main job
#   make test  - builds the environment when needed, then runs the test suite
# The virtual environment lives in .venv/ and is rebuilt only when the pinned requirements change.

PYTHON_BOOTSTRAP ?= python3.11
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
PYTEST_ARGS ?=

.PHONY: run test venv system-packages lint bench clean-cache

# Debian packages: open3d loads libusb at run time; the interface packages (interfaces/) are
# compiled with gcc/g++ against the python3.11 headers.
system-packages:
	@missing=""; \
	ldconfig -p | grep -q 'libusb-1.0.so.0' || missing="$$missing libusb-1.0-0"; \
	command -v gcc >/dev/null || missing="$$missing gcc"; \
	command -v g++ >/dev/null || missing="$$missing g++"; \
	test -f /usr/include/python3.11/Python.h || missing="$$missing python3.11-dev"; \
	if [ -n "$$missing" ]; then \
		echo "installing$$missing with apt" >&2; \
		apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $$missing >/dev/null; \
	fi

$(STAMP): requirements.txt requirements.lock setup.py
	@test -x $(PY) || $(PYTHON_BOOTSTRAP) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -r requirements.txt -c requirements.lock
	$(PY) -m pip install -q --no-deps --no-build-isolation -e .
	@touch $(STAMP)

# The ROS 2 interface packages of interfaces/ (tf2_msgs from its upstream definitions, which has
# no wheel, and the project's own), built with rosidl and installed into the venv, the wheels'
# ament prefix. A failed build prints its log.
INTERFACES := tf2_msgs underground_ros_interfaces
INTERFACE_STAMP := $(VENV)/.interfaces
INTERFACE_SOURCES := $(shell find interfaces -type f)
VENV_ABS := $(abspath $(VENV))

$(INTERFACE_STAMP): $(STAMP) $(INTERFACE_SOURCES)
	@for pkg in $(INTERFACES); do \
		build=build/interfaces/$$pkg; mkdir -p $$build; \
		echo "building interface package $$pkg" >&2; \
		{ PATH="$(VENV_ABS)/bin:$$PATH" cmake -S interfaces/$$pkg -B $$build -G Ninja -Wno-dev \
			-DCMAKE_INSTALL_PREFIX=$(VENV_ABS) -DCMAKE_PREFIX_PATH=$(VENV_ABS) \
			-DPython3_EXECUTABLE=$(VENV_ABS)/bin/python -DBUILD_TESTING=OFF \
		&& PATH="$(VENV_ABS)/bin:$$PATH" cmake --build $$build \
		&& PATH="$(VENV_ABS)/bin:$$PATH" cmake --install $$build; } > $$build.log 2>&1 \
		|| { tail -40 $$build.log >&2; echo "interface package $$pkg failed to build: $$build.log" >&2; exit 1; }; \
	done
	@touch $@

venv: system-packages $(STAMP) $(INTERFACE_STAMP)

# The chamber demo: the whole node graph flies from the chamber's default start (its task 0's
# start) to DEMO_GOAL [m; map frame], records a bag and analyses it. The combined controller
# needs the shipped tunnels model (chamber's training pair); without it the safety controller flies.
DEMO_GOAL ?= 16.4 24.4 5.9
DEMO_CONTROLLER ?= $(shell test -f models/tunnels/manifest.json && echo combined || echo safety)

run: venv
	rm -rf out/chamber_bag out/chamber_plots
	$(PY) scripts/bringup.py --world chamber --controller $(DEMO_CONTROLLER) --goal $(DEMO_GOAL) \
		--record out/chamber_bag --exit-on-done --timeout 1800
	$(PY) scripts/analyze_bag.py out/chamber_bag --plots out/chamber_plots --json
	@echo "bag: out/chamber_bag, pictures: out/chamber_plots/" >&2

test: venv
	$(PY) -m pytest $(PYTEST_ARGS)

lint: venv
	$(VENV)/bin/ruff check underground_ros scripts test

bench: venv
	$(PY) scripts/bench_speed.py --json

clean-cache:
	rm -rf $${UNDERGROUND_ROS_CACHE:-$${XDG_CACHE_HOME:-$$HOME/.cache}/underground_ros}
