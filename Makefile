VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
RAY_STAMP := $(VENV)/.installed-ray
KERNELS := $(VENV)/.kernels

.PHONY: install demo test lint format bench

$(STAMP): pyproject.toml constraints.txt
	test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install -q -c constraints.txt torch==2.13.0
	$(PY) -m pip install -q -c constraints.txt -e ".[test]"
	touch $(STAMP)

# the particle filter's C++ kernels, built now rather than at first use (again when their source or the
# code that builds, records and verifies them changes)
$(KERNELS): $(STAMP) $(wildcard beacon_rl/fast/fused_*.cpp beacon_rl/fast/fused_*.py)
	$(PY) -c "from beacon_rl.fast.fused_filter import main; main()"
	touch $(KERNELS)

install: $(STAMP) $(KERNELS)

# the suite also tests `beacon reproduce --backend ray`: the test install adds the optional extra
$(RAY_STAMP): $(STAMP)
	$(PY) -m pip install -q -c constraints.txt -e ".[ray]"
	touch $(RAY_STAMP)

demo: install
	$(VENV)/bin/beacon demo

lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

format: $(STAMP)
	$(VENV)/bin/ruff check --fix .
	$(VENV)/bin/ruff format .

test: lint $(RAY_STAMP) $(KERNELS)
	$(PY) -m pytest

bench: install
	$(PY) benchmarks/belief_update.py
