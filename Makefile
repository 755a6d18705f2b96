# Two commands do all the set-up: `make demo` and `make test`. Both create .venv themselves.
# the first Python >= 3.11 on PATH (override: make PYTHON=/path/to/python)
PYTHON ?= $(shell for p in python3.13 python3.12 python3.11 python3; do \
	if command -v $$p >/dev/null 2>&1 && $$p -c 'import sys; sys.exit(sys.version_info < (3, 11))' 2>/dev/null; then \
	echo $$p; break; fi; done)
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

export TI_SKIP_VERSION_CHECK := ON
export ENABLE_TAICHI_HEADER_PRINT := 0

.PHONY: demo test check bench verify clean

$(STAMP): pyproject.toml
	@test -n "$(PYTHON)" || { echo "error: no Python >= 3.11 found; run make PYTHON=/path/to/python3.11"; exit 2; }
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[test,verify]'
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/mtled demo --out out/demo

test: $(STAMP)
	$(BIN)/python -m pytest -q

# the fast part (no test marked slow), for a quick check while editing
check: $(STAMP)
	$(BIN)/python -m pytest -q -m "not slow"

bench: $(STAMP)
	$(BIN)/mtled bench --out out/bench

verify: $(STAMP)
	$(BIN)/mtled verify --out out/verify

clean:
	rm -rf $(VENV) out
