# Two commands do all the set-up: `make demo` and `make test` (both run `make setup` first).
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
DEPS_STAMP := $(VENV)/.deps-installed
PKG_STAMP := $(VENV)/.package-installed
PACKAGE_SOURCES := $(shell find shape_estimator msg_adapters config resource -type f -not -name '*.pyc' -not -path '*/__pycache__/*' 2>/dev/null) setup.py setup.cfg package.xml
# The venv prefix holds share/ament_index, so ament_index_python finds the installed package.
# One BLAS thread per process: the matrices are small, and a second OpenBLAS thread per
# process doubled the node's CPU per frame here without making it faster.
RUN_ENV := AMENT_PREFIX_PATH=$(CURDIR)/$(VENV)$${AMENT_PREFIX_PATH:+:$$AMENT_PREFIX_PATH} \
	OPENBLAS_NUM_THREADS=$${OPENBLAS_NUM_THREADS:-1} \
	ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST \
	FASTRTPS_DEFAULT_PROFILES_FILE=$(CURDIR)/config/fastdds_localhost.xml \
	MPLBACKEND=Agg

.PHONY: setup test demo bench clean

setup: $(PKG_STAMP)

$(DEPS_STAMP): requirements.txt
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --disable-pip-version-check -r requirements.txt
	touch $@

# Non-editable install: `pip install -e .` would skip data_files (resource marker, package.xml, config/).
$(PKG_STAMP): $(DEPS_STAMP) $(PACKAGE_SOURCES)
	$(PY) -m pip install -q --disable-pip-version-check --no-deps --no-build-isolation .
	touch $@

test: setup
	$(RUN_ENV) $(PY) -m pytest -q test

demo: setup
	$(RUN_ENV) $(PY) -m shape_estimator.cli.demo_pipeline

bench: setup
	$(RUN_ENV) $(PY) bench/run_all.py

clean:
	rm -rf $(VENV) build *.egg-info
