# The README's two commands: `make demo` (the simulated reproduction) and `make test`.
# Both create .venv if it is missing and install the project from its own files through `setup`.
VENV ?= .venv
PYTHON := $(VENV)/bin/python
STAMP := $(VENV)/.installed-stamp
RUN ?= runs/demo

.PHONY: setup system-deps demo quick test lint bench bench-smoke bench-sim-mujoco clean

setup: $(STAMP)

$(STAMP): pyproject.toml constraints.txt
	test -x $(PYTHON) || python3 -m venv $(VENV)
	$(PYTHON) -m pip install --quiet --disable-pip-version-check -c constraints.txt -e '.[sim,hardware,cluster,dev]'
	touch $(STAMP)

# Debian packages for the report's browser check (chromium) and offscreen pictures (OSMesa; EGL from Mesa
# is used first where present). Installed when running as root with apt-get; elsewhere the tests that need
# them are skipped with a message saying so.
SYSTEM_PACKAGES := chromium libosmesa6
system-deps:
	@if command -v chromium >/dev/null 2>&1 && ldconfig -p | grep -q libOSMesa; then :; \
	elif [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then \
		(apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $(SYSTEM_PACKAGES) >/dev/null) \
		|| echo "note: could not install $(SYSTEM_PACKAGES); the browser check will be skipped"; \
	else echo "note: $(SYSTEM_PACKAGES) not installed (needs root); the browser check will be skipped"; fi

demo: setup
	$(VENV)/bin/ttnpb reproduce --out $(RUN)

quick: setup
	$(VENV)/bin/ttnpb reproduce --quick --out runs/quick

test: setup system-deps
	$(VENV)/bin/lint-imports
	$(PYTHON) -m pytest -q

# ruff, and the import layering of docs/architecture.md (contracts in pyproject.toml)
lint: setup
	$(VENV)/bin/ruff check .
	$(VENV)/bin/lint-imports

# speed figures (never asserted in tests); run on a quiet machine. bench_train collects data/train.h5 first
# if it is missing (the paper-scale set, a few minutes). benchmarks/README.md says what each one measures.
bench: setup
	taskset -c 0 $(PYTHON) benchmarks/bench_sim.py
	$(PYTHON) benchmarks/bench_control_step.py --threads 1
	$(PYTHON) benchmarks/bench_collect.py --workers 2
	test -f data/train.h5 || $(VENV)/bin/ttnpb collect --surfaces desk,foam,plastic,paper,cardboard \
		--sigmas both --steps 1000 --workers 2 --out data/train.h5
	$(PYTHON) benchmarks/bench_train.py data/train.h5 --threads 2
	PYTHONPATH=tests $(PYTHON) benchmarks/bench_hardware.py
	taskset -c 0 $(PYTHON) benchmarks/bench_lstm_backward.py
	taskset -c 0 $(PYTHON) benchmarks/bench_compile.py
	$(PYTHON) benchmarks/bench_twin.py --steps 100
	taskset -c 0 $(PYTHON) benchmarks/bench_estimators.py --breakdown
	$(PYTHON) benchmarks/bench_curved.py --out runs/bench_curved
	$(PYTHON) benchmarks/bench_ray.py

# the simulator against MuJoCo 4.0.1, the version before today's pin, in a second environment with the
# project's other dependencies (bench_sim runs its reference there, in a worker with this checkout's src)
MUJOCO_REFERENCE := 4.0.1
REFERENCE_VENV := .venv-mujoco-$(MUJOCO_REFERENCE)
$(REFERENCE_VENV)/.installed-stamp: pyproject.toml constraints.txt
	test -x $(REFERENCE_VENV)/bin/python || python3 -m venv $(REFERENCE_VENV)
	sed 's/^mujoco==.*/mujoco==$(MUJOCO_REFERENCE)/' constraints.txt > $(REFERENCE_VENV)/constraints.txt
	$(REFERENCE_VENV)/bin/python -m pip install --quiet --disable-pip-version-check \
		-c $(REFERENCE_VENV)/constraints.txt mujoco==$(MUJOCO_REFERENCE) $$(python3 -c "import tomllib; \
		p = tomllib.load(open('pyproject.toml', 'rb'))['project']; \
		print(' '.join(r for r in p['dependencies'] + p['optional-dependencies']['sim'] \
		if not r.startswith('mujoco')))")
	touch $@

bench-sim-mujoco: setup $(REFERENCE_VENV)/.installed-stamp
	taskset -c 0 $(PYTHON) benchmarks/bench_sim.py --runs 3 --steps 150 --fidelity \
		--reference-python $(REFERENCE_VENV)/bin/python

# every benchmark for a few steps (what tests/test_benchmarks.py runs): checks that they still run
bench-smoke: setup
	for script in benchmarks/bench_*.py; do PYTHONPATH=tests $(PYTHON) $$script --smoke || exit 1; done

clean:
	rm -rf $(VENV) $(REFERENCE_VENV) runs build *.egg-info src/*.egg-info
