# One-command entry points. `make test` and `make demo` set everything up first.
SHELL := /bin/bash
PY ?= python3
VENV := .venv
STAMP := $(VENV)/.installed
ENV := . ./env.sh

.PHONY: setup build demo test lint bags bench clean

setup: $(STAMP) build

$(STAMP): requirements.txt constraints.txt
	test -x $(VENV)/bin/python || $(PY) -m venv $(VENV)
	set -o pipefail; $(VENV)/bin/pip install -q -r requirements.txt -c constraints.txt 2>&1 \
	  | { grep -v 'is ignored: it is neither a file nor a directory' || true; }
	touch $(STAMP)

build: $(STAMP)
	mkdir -p log
	source $(VENV)/bin/activate && colcon --log-base log build --base-paths . --packages-select virtual_gyro --event-handlers console_direct- >/dev/null 2>log/colcon-build.err \
	  || { cat log/colcon-build.err; exit 1; }
	@echo "installed: install/virtual_gyro/lib/virtual_gyro/"

# The main job on the bundled data: calibrate the static 4-gyro bag, fuse it, print before/after.
demo: setup
	mkdir -p out
	. ./env.sh && calibration_node bags/static4 --output out/static4_cal.yaml --plot out/static4_allan.png --quiet
	. ./env.sh && fuse_bag bags/static4 out/static4_fused --calibration out/static4_cal.yaml \
	  --report out/static4_report.md --plot out/static4_fused.png --no-progress
	@echo "outputs in out/: calibration YAML, Allan plot, fused bag, report"

test: setup
	$(ENV) && python -m pytest -q test

lint: setup
	$(VENV)/bin/ruff check virtual_gyro test bench

bags: setup
	$(ENV) && bash bags/make_bags.sh

# Regenerates every table and plot of docs/RESULTS.md (about 15 min on 2 cores); the README quotes its
# headline figures, checked by test/test_readme.py.
bench: setup
	$(ENV) && bash bench/run_all.sh && python bench/splice_results.py

clean:
	rm -rf build install log
