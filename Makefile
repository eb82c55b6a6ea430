# The two set-up commands of the README: `make demo` and `make test`. Both build .venv
# through `make setup` when it is missing; every step is idempotent.
PY := .venv/bin/python
STAMP := .venv/.osp-setup
EXT_STAMP := .venv/.osp-ext
ONNX_STAMP := .venv/.osp-onnx
export OMP_NUM_THREADS ?= 2

.PHONY: setup ext onnx interfaces demo test test-fast test-portable lint fmt clean-venv

setup: $(STAMP) $(EXT_STAMP)

$(STAMP): setup.py pyproject.toml package.xml scripts/setup_venv.sh
	bash scripts/setup_venv.sh .venv
	touch $(STAMP)

# The fused attention extension, compiled ahead of time into the venv (about 20 s with gcc;
# never at import or in a test). Without a compiler it warns and osp runs the hit path.
ext: $(EXT_STAMP)

$(EXT_STAMP): $(STAMP) $(wildcard osp_model/csrc/*.cpp osp_model/csrc/*.h) osp_model/fused_attention.py
	$(PY) -m osp_model.fused_attention build
	touch $(EXT_STAMP)

# The exported model's runtimes (`osp export-onnx`, model.runtime onnxruntime / openvino):
# onnx, onnxruntime, openvino, ~280 MB installed and ~40 s, so not in `setup`; the tests need them.
onnx: $(ONNX_STAMP)

$(ONNX_STAMP): $(STAMP) setup.py
	$(PY) -m pip install --quiet -e '.[onnx]'
	touch $(ONNX_STAMP)

# Idempotent (a source hash): rebuilds osp_interfaces into the venv only when it changed.
interfaces: $(STAMP)
	bash scripts/build_interfaces.sh .venv

demo: interfaces ext
	$(PY) -m osp_ros.cli demo --out out

test: interfaces ext onnx
	$(PY) -m pytest -q tests

# The model, data, conversions and sync without ROS processes or long runs (under a minute).
test-fast: interfaces ext onnx
	$(PY) -m pytest -q tests -m "not ros and not slow"

# The fast tests (and those marked portability) once more as a CPU of the other family would
# run them: its OpenBLAS kernel, torch's AVX2 kernels, one thread (scripts/other_cpu_env.sh).
# A float compared bit for bit that only holds on this CPU fails here.
test-portable: interfaces ext onnx
	env $$(bash scripts/other_cpu_env.sh) $(PY) -m pytest -q tests -m "(not ros and not slow) or portability"

# One tool for both (settings in pyproject.toml): ruff's formatter and its linter.
lint: $(STAMP)
	$(PY) -m ruff format --check .
	$(PY) -m ruff check .

fmt: $(STAMP)
	$(PY) -m ruff format .
	$(PY) -m ruff check --fix .

clean-venv:
	rm -rf .venv
