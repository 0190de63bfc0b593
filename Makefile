VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
RAY_STAMP := $(VENV)/.installed-ray

.PHONY: install demo test lint format bench

$(STAMP): pyproject.toml constraints.txt
	test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install -q -c constraints.txt torch==2.13.0
	$(PY) -m pip install -q -c constraints.txt -e ".[test]"
	$(PY) -c "from beacon_rl.transforms.fused_filter import main; main()"  # the filter's C++ kernel, now, not at first use
	touch $(STAMP)

install: $(STAMP)

# the suite also tests `beacon reproduce --backend ray`: the test install adds the optional extra
$(RAY_STAMP): $(STAMP)
	$(PY) -m pip install -q -c constraints.txt -e ".[ray]"
	touch $(RAY_STAMP)

demo: $(STAMP)
	$(VENV)/bin/beacon demo

lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

format: $(STAMP)
	$(VENV)/bin/ruff check --fix .
	$(VENV)/bin/ruff format .

test: lint $(RAY_STAMP)
	$(PY) -m pytest

bench: $(STAMP)
	$(PY) benchmarks/belief_update.py
