# The README's two commands: `make demo` (the simulated reproduction) and `make test`.
# Both create .venv if it is missing and install the project from its own files through `setup`.
VENV ?= .venv
PYTHON := $(VENV)/bin/python
STAMP := $(VENV)/.installed-stamp
RUN ?= runs/demo

.PHONY: setup demo quick test lint bench clean

setup: $(STAMP)

$(STAMP): pyproject.toml constraints.txt
	test -x $(PYTHON) || python3 -m venv $(VENV)
	$(PYTHON) -m pip install --quiet --disable-pip-version-check -c constraints.txt -e '.[sim,hardware,dev]'
	touch $(STAMP)

demo: setup
	$(VENV)/bin/ttnpb reproduce --out $(RUN)

quick: setup
	$(VENV)/bin/ttnpb reproduce --quick --out runs/quick

test: setup
	$(PYTHON) -m pytest -q

lint: setup
	$(VENV)/bin/ruff check .

bench: setup
	$(PYTHON) benchmarks/run_all.py

clean:
	rm -rf $(VENV) runs build *.egg-info src/*.egg-info
