# Two commands do all the set-up: `make demo` and `make test` (both run `make setup` first).
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
DEPS_STAMP := $(VENV)/.deps-installed
PKG_STAMP := $(VENV)/.package-installed
# The interface package shape_estimator_msgs (ament_cmake), built with plain cmake against the
# ROS 2 wheels and installed into the venv prefix (its build tree lives in the venv too).
MSGS := shape_estimator_msgs
MSGS_BUILD := $(VENV)/build/$(MSGS)
MSGS_STAMP := $(VENV)/.msgs-installed
MSGS_SOURCES := $(wildcard $(MSGS)/msg/*.msg) $(MSGS)/CMakeLists.txt $(MSGS)/package.xml
PACKAGE_SOURCES := $(shell find shape_estimator msg_adapters config resource launch hook -type f -not -name '*.pyc' -not -path '*/__pycache__/*' 2>/dev/null) setup.py setup.cfg package.xml
# The venv prefix holds share/ament_index, so ament_index_python finds the installed package.
# One BLAS thread per process: the matrices are small, and a second OpenBLAS thread per
# process doubled the node's CPU per frame here without making it faster.
RUN_ENV := AMENT_PREFIX_PATH=$(CURDIR)/$(VENV)$${AMENT_PREFIX_PATH:+:$$AMENT_PREFIX_PATH} \
	OPENBLAS_NUM_THREADS=$${OPENBLAS_NUM_THREADS:-1} \
	ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST \
	FASTRTPS_DEFAULT_PROFILES_FILE=$(CURDIR)/config/fastdds_localhost.xml \
	MPLBACKEND=Agg

.PHONY: setup test demo bench clean

setup: $(PKG_STAMP) $(MSGS_STAMP)

$(DEPS_STAMP): requirements.txt
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --disable-pip-version-check -r requirements.txt
	touch $@

# Non-editable install: `pip install -e .` would skip data_files (resource marker, package.xml, config/).
$(PKG_STAMP): $(DEPS_STAMP) $(PACKAGE_SOURCES)
	$(PY) -m pip install -q --disable-pip-version-check --no-deps --no-build-isolation .
	touch $@

# Needs cmake and a C/C++ compiler on the machine (no ROS install); about 20 s, log in the build tree.
$(MSGS_STAMP): $(DEPS_STAMP) $(MSGS_SOURCES)
	@command -v cmake >/dev/null && command -v c++ >/dev/null || \
		{ echo "make setup: building $(MSGS) needs cmake and a C/C++ compiler (e.g. apt-get install cmake g++)" >&2; exit 1; }
	@mkdir -p $(MSGS_BUILD)
	@echo "building $(MSGS) into $(VENV) (log: $(MSGS_BUILD)/build.log)"
	@{ cmake -S $(MSGS) -B $(MSGS_BUILD) -DCMAKE_BUILD_TYPE=Release -DBUILD_TESTING=OFF \
		-DCMAKE_INSTALL_PREFIX=$(CURDIR)/$(VENV) -DCMAKE_PREFIX_PATH=$(CURDIR)/$(VENV) \
		-DPython3_EXECUTABLE=$(CURDIR)/$(PY) -DPython3_FIND_VIRTUALENV=ONLY \
		&& cmake --build $(MSGS_BUILD) --parallel 2 && cmake --install $(MSGS_BUILD); } \
		> $(MSGS_BUILD)/build.log 2>&1 || { tail -n 40 $(MSGS_BUILD)/build.log >&2; exit 1; }
	$(RUN_ENV) $(PY) -c 'import $(MSGS).msg'
	touch $@

test: setup
	$(RUN_ENV) $(PY) -m pytest -q test

demo: setup
	$(RUN_ENV) $(PY) -m shape_estimator.cli.demo_pipeline

bench: setup
	$(RUN_ENV) $(PY) bench/run_all.py

clean:
	rm -rf $(VENV) build *.egg-info
