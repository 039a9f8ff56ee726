# The newcomer's commands: `make demo` and `make test` work from a fresh clone.
# Everything runs in the project's own virtualenv .venv (created on first use
# with the python3 on PATH), into which the project is installed editable.

PYTHON ?= python3
VENV := .venv
VPY := $(VENV)/bin/python
INSTALLED := $(VENV)/.installed
WARMED := $(VENV)/.warmed
KERNEL_SOURCES := $(wildcard pam_hybrid_control/*/*.py pam_hybrid_sim/*.py)

# DDS stays on this machine; tests choose their own ROS_DOMAIN_ID. What starts nodes (demo,
# experiment, tests, soak) adds the Fast DDS profile itself: pam_hybrid_control/config/dds.py.
export ROS_AUTOMATIC_DISCOVERY_RANGE := LOCALHOST

.PHONY: setup test lint demo bench compare experiment clean

setup: $(WARMED)

# Also redone when a file installed as a copy (data files) changes.
$(INSTALLED): setup.py setup.cfg pyproject.toml package.xml config/pam_hybrid.yaml \
		$(wildcard scripts/*) resource/pam_hybrid
	@test -x $(VPY) || { echo "creating $(VENV) with $$(command -v $(PYTHON))"; \
		$(PYTHON) -m venv $(VENV); }
	$(VPY) -m pip install --quiet --quiet -e '.[test]'
	@touch $@

# Compiles the numba kernels into their cache once, so that later processes
# (tests, nodes) start fast; redone when the kernels' sources change.
$(WARMED): $(INSTALLED) $(KERNEL_SOURCES) config/pam_hybrid.yaml
	$(VPY) -m pam_hybrid_control.tools.warmup
	@touch $@

test: setup
	$(VPY) -m pytest -q test

lint: setup
	$(VENV)/bin/ruff check .
	$(VENV)/bin/lint-imports

demo: setup
	$(VENV)/bin/pam-hybrid demo

bench: setup
	$(VPY) benchmarks/run.py

# Endurance and fault scripts through the real nodes (~25 minutes); see docs/reliability.md.
# Their short versions are part of `make test` (test/reliability/).
.PHONY: soak
soak: setup
	$(VPY) benchmarks/soak.py

compare: setup
	$(VENV)/bin/pam-hybrid compare --plot runs/compare.png

# The paper's hardware experiment in simulation (docs/experiment.md); a few minutes.
experiment: setup
	$(VENV)/bin/pam-hybrid experiment

clean:
	rm -rf $(VENV) build install log *.egg-info .pytest_cache .ruff_cache .hypothesis
	find . -name __pycache__ -type d -prune -exec rm -rf {} +
