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

# Debian packages the Python wheels need at run time (open3d loads libusb).
system-packages:
	@ldconfig -p | grep -q 'libusb-1.0.so.0' || { \
		echo "installing libusb-1.0-0 with apt" >&2; \
		apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0 >/dev/null; }

$(STAMP): requirements.txt requirements.lock setup.py
	@test -x $(PY) || $(PYTHON_BOOTSTRAP) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -r requirements.txt -c requirements.lock
	$(PY) -m pip install -q --no-deps --no-build-isolation -e .
	@touch $(STAMP)

venv: system-packages $(STAMP)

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
