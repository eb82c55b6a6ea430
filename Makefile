# The two set-up commands of the README: `make demo` and `make test`. Both build .venv
# through `make setup` when it is missing; every step is idempotent.
PY := .venv/bin/python
STAMP := .venv/.osp-setup
export OMP_NUM_THREADS ?= 2

.PHONY: setup interfaces demo test test-fast lint fmt clean-venv

setup: $(STAMP)

$(STAMP): setup.py pyproject.toml package.xml scripts/setup_venv.sh
	bash scripts/setup_venv.sh .venv
	touch $(STAMP)

# Idempotent (a source hash): rebuilds osp_interfaces into the venv only when it changed.
interfaces: $(STAMP)
	bash scripts/build_interfaces.sh .venv

demo: interfaces
	$(PY) -m osp_ros.cli demo --out out

test: interfaces
	$(PY) -m pytest -q tests

# The model, data, conversions and sync without ROS processes or long runs (under a minute).
test-fast: interfaces
	$(PY) -m pytest -q tests -m "not ros and not slow"

# One tool for both (settings in pyproject.toml): ruff's formatter and its linter.
lint: $(STAMP)
	$(PY) -m ruff format --check .
	$(PY) -m ruff check .

fmt: $(STAMP)
	$(PY) -m ruff format .
	$(PY) -m ruff check --fix .

clean-venv:
	rm -rf .venv
