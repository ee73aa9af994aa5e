# mhems: setup / test / bench / demo.
#
#   make setup   .venv with the pinned packages (requirements.lock), the project
#                installed editable, and ros2_ws built with colcon into .venv
#                (idempotent: stamp files under .stamps/, a no-op re-run takes ~1 s)
#   make check   setup, then ruff and the fast tests (not slow, ros or bench) in parallel: <= 90 s
#   make test    setup, then every test but the benchmarks (in parallel, then the real-time runs)
#   make bench   setup, then pytest -m bench -s tests, then every bench/*.py script
#   make demo    setup, then .venv/bin/mhems demo $(DEMO_ARGS)
#   make docs    setup, then regenerate the figure tables of docs/DP.md, docs/CAUSAL.md and
#                README.md from the commands that measure them (slow: tens of minutes)
#   make lock    re-resolve requirements.in in a throw-away venv -> requirements.lock
#   make clean   remove .venv, the colcon build/install/log dirs, stamps, logs, caches
#
# Nothing has to be sourced: the interface package is installed into the venv prefix
# (its libraries land in .venv/lib, which the ros-wheels-bootstrapper .pth puts on
# LD_LIBRARY_PATH of every .venv/bin/python).

SHELL := /bin/bash
.SHELLFLAGS := -eu -o pipefail -c
.DEFAULT_GOAL := help
.DELETE_ON_ERROR:

PYTHON ?= python3
VENV := $(CURDIR)/.venv
PY := $(VENV)/bin/python
PIP := $(PY) -m pip
STAMPS := $(CURDIR)/.stamps
WS := $(CURDIR)/ros2_ws
LOCK := requirements.lock
CMAKE_FIX := $(CURDIR)/cmake/fix_wheel_exports.cmake

PYTEST_TIMEOUT ?= 300
BENCH_TIMEOUT ?= 3600
PYTEST_ARGS ?=
DEMO_ARGS ?=

# --- environment of every command -------------------------------------------------
# Fast DDS discovery must never leave the host.
export ROS_AUTOMATIC_DISCOVERY_RANGE := LOCALHOST
# rcl writes a log file per rclpy.init: keep them out of ~/.ros (tests use a temp dir).
export ROS_LOG_DIR ?= $(CURDIR)/.ros_log
# A bootstrap guard inherited from another venv's python would stop .venv/bin/python
# from putting its own ROS libraries on LD_LIBRARY_PATH.
unexport _ROS_WHEELS_BOOTSTRAP_COMPLETE
export PIP_DISABLE_PIP_VERSION_CHECK := 1
# This machine's pip config adds local file indexes; drop pip's per-package
# "Location 'file:...' is ignored" warnings (sed keeps pip's exit status via pipefail).
PIP_FILTER := sed -u "/^WARNING: Location 'file:/d"

WS_SOURCES := $(shell find $(WS)/src -type f -not -path '*/__pycache__/*' -not -name '*.pyc' 2>/dev/null)
PKG_INITS := $(wildcard $(CURDIR)/src/*/__init__.py $(CURDIR)/offline/*/__init__.py $(CURDIR)/app/*/__init__.py)

# A venv removed by hand invalidates every stamp.
ifeq ($(wildcard $(PY)),)
  $(shell rm -rf $(STAMPS))
endif

.PHONY: help setup lint check test bench demo docs lock clean

help:
	@sed -n '3,14p' $(firstword $(MAKEFILE_LIST)) | sed 's/^# \{0,1\}//'

setup: $(STAMPS)/ros2_ws $(STAMPS)/project

# 1. venv + pinned packages. A changed lock rebuilds the venv from scratch (and so the
#    workspace, which is installed into it).
$(STAMPS)/venv: $(LOCK)
	@echo "== creating $(VENV) from $(LOCK)"
	@$(PYTHON) -c 'import sys; assert sys.version_info[:2] == (3, 11), "need Python 3.11, got " + sys.version'
	rm -rf $(VENV) $(WS)/build $(WS)/install $(STAMPS)
	$(PYTHON) -m venv $(VENV)
	$(PIP) install -q "$$(grep -E '^pip==' $(LOCK))" 2>&1 | $(PIP_FILTER)
	$(PIP) install -q --no-deps -r $(LOCK) 2>&1 | $(PIP_FILTER)
	$(PIP) check
	@mkdir -p $(STAMPS) $(ROS_LOG_DIR)
	@touch $@

# 2. the project itself, editable (src/mhems, offline/mhems_offline, app/mhems_app). Re-done when
#    pyproject.toml changes or a top-level package appears.
$(STAMPS)/project: $(STAMPS)/venv pyproject.toml $(PKG_INITS)
	@echo "== pip install -e . (no deps: they are in $(LOCK))"
	$(PIP) install -q --no-deps --no-build-isolation -e . 2>&1 | $(PIP_FILTER)
	@touch $@

# 3. ros2_ws with colcon, installed into the venv prefix (merge install), mhems_ros afresh.
#    -DCMAKE_PROJECT_INCLUDE fixes the wheels' broken CMake exports at configure time.
$(STAMPS)/ros2_ws: $(STAMPS)/venv $(WS_SOURCES) $(CMAKE_FIX) Makefile
	@echo "== colcon build ros2_ws -> $(VENV)"
	@# the ROS package is copied, not linked: a module moved or removed must not stay behind
	rm -rf "$$($(PY) -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')/mhems_ros" $(WS)/build/mhems_ros
	cd $(WS) && env -u MAKEFLAGS -u MFLAGS -u MAKELEVEL $(VENV)/bin/colcon --log-base log \
	  build --base-paths src --build-base build --install-base $(VENV) --merge-install \
	  --event-handlers desktop_notification- status- \
	  --cmake-args -DCMAKE_BUILD_TYPE=Release -DBUILD_TESTING=OFF \
	    -DCMAKE_PREFIX_PATH=$(VENV) -DPython3_EXECUTABLE=$(PY) \
	    -DCMAKE_PROJECT_INCLUDE=$(CMAKE_FIX)
	cd / && $(PY) -c 'import mhems_interfaces.msg, mhems_interfaces.srv, mhems_ros, rclpy'
	@touch $@

# The tiers (markers in pyproject.toml): `slow` (a test over ~10 s), `ros` (rclpy and the
# nodes), `realtime` (a run on the wall clock), `serial` (needs the machine to itself: counts
# or removes files in /dev/shm, machine-wide), `bench` (benchmarks). `make check` is the
# edit-test loop: lint, the layer contract and every test that is neither slow nor ros nor
# bench, on $(JOBS) workers. `make test` is everything but bench, in three parts: the parallel
# tier on $(JOBS) workers (lockstep runs are exact whatever the load) and, at the same time,
# the real-time lane, its tests one at a time (the plant and the EMS of a real-time run take
# SCHED_FIFO, so the tier's load costs them no deadline: measured, docs/EMULATION.md); then
# the serial tests alone. The two concurrent sessions get domain ids of their own
# ($$MHEMS_TEST_DOMAINS); the lane's output is printed after the tier's. Every part always
# runs, and the slowest tests of each are listed (--durations). Before them, every compiled
# kernel is built once into numba's cache (scripts/warm_jit.py): a fresh clone would
# otherwise compile the same kernels in every worker and pool process at once.
JOBS ?= $(shell n=$$(nproc 2>/dev/null || echo 1); [ $$n -gt 1 ] && echo $$n || echo 0)
DURATIONS ?= 25
RUFF_PATHS := src offline app ros2_ws/src tests scripts
LANE_LOG := .cache/test-realtime-lane.log

lint: setup
	$(VENV)/bin/ruff check $(RUFF_PATHS)

check: lint
	$(PY) -m pytest -q -m "not slow and not ros and not bench" -n $(JOBS) --dist loadfile --timeout=$(PYTEST_TIMEOUT) \
	  --durations=10 $(PYTEST_ARGS) tests

test: setup
	$(PY) scripts/warm_jit.py
	@mkdir -p $(dir $(LANE_LOG)); rc=0; \
	MHEMS_TEST_DOMAINS=80-101 $(PY) -m pytest -p no:cacheprovider -m "realtime and not serial and not bench" \
	  --timeout=$(PYTEST_TIMEOUT) --durations=$(DURATIONS) $(PYTEST_ARGS) tests > $(LANE_LOG) 2>&1 & lane=$$!; \
	MHEMS_TEST_DOMAINS=0-79 $(PY) -m pytest -m "not realtime and not serial and not bench" -n $(JOBS) --dist loadfile \
	  --timeout=$(PYTEST_TIMEOUT) --durations=$(DURATIONS) $(PYTEST_ARGS) tests || rc=$$?; \
	wait $$lane || rc=$$((rc ? rc : $$?)); \
	echo "== the real-time lane (ran beside the tests above; $(LANE_LOG))"; cat $(LANE_LOG); \
	$(PY) -m pytest -m "serial and not bench" --timeout=$(PYTEST_TIMEOUT) --durations=$(DURATIONS) \
	  $(PYTEST_ARGS) tests || rc=$$((rc ? rc : $$?)); \
	exit $$rc

# pytest exit code 5 (no bench test collected yet) is not a failure here. Then every
# bench/*.py script, if that folder exists, is run with the venv python.
bench: setup
	@rc=0; $(PY) -m pytest -m bench -s --timeout=$(BENCH_TIMEOUT) $(PYTEST_ARGS) tests || rc=$$?; \
	if [ $$rc -eq 5 ]; then echo "make bench: no @pytest.mark.bench test collected"; rc=0; fi; \
	exit $$rc
	@shopt -s nullglob; for f in bench/*.py; do echo "== $(PY) $$f"; $(PY) "$$f"; done

demo: setup
	$(VENV)/bin/mhems demo $(DEMO_ARGS)

# Every figure table of the docs sits between <!-- mhems-report:NAME:begin --> / end markers
# and is written by the command that measures it (--report-into), headed by the commit, the
# solver version and the date (tests/offline/studies/test_docs_report.py refuses a stale solver version).
# The runs' own outputs go to $(DOCS_OUT). Not part of `make test`.
DOCS_OUT ?= .cache/docs
docs: setup
	$(VENV)/bin/mhems paper --out $(DOCS_OUT)/paper --force --report-into docs/DP.md --report-into README.md
	$(VENV)/bin/mhems converge --cycle nedc --setting hybrid-cold --levels 3 --report-into docs/DP.md
	$(VENV)/bin/mhems converge --cycle jc08 --setting hybrid-cold --levels 3 --report-into docs/DP.md
	$(VENV)/bin/mhems causal --out $(DOCS_OUT)/causal --force --report-into docs/CAUSAL.md

# Re-resolve requirements.in from the index in a throw-away venv and write the lock.
lock:
	tmp=$$(mktemp -d); trap 'rm -rf "$$tmp"' EXIT; \
	$(PYTHON) -m venv "$$tmp/venv"; \
	"$$tmp/venv/bin/python" -m pip install -q "$$(grep -E '^pip==' requirements.in)" 2>&1 | $(PIP_FILTER); \
	"$$tmp/venv/bin/python" -m pip install -q -r requirements.in 2>&1 | $(PIP_FILTER); \
	"$$tmp/venv/bin/python" -m pip check; \
	"$$tmp/venv/bin/python" scripts/write_lock.py $(LOCK)

clean:
	rm -rf $(VENV) $(STAMPS) $(WS)/build $(WS)/install $(WS)/log $(CURDIR)/.ros_log \
	  $(CURDIR)/.pytest_cache
	find $(CURDIR) -path $(CURDIR)/.git -prune -o \
	  \( -name __pycache__ -o -name '*.egg-info' \) -type d -print0 | xargs -0 rm -rf
