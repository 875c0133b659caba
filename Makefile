# Himalaya Cooker: set-up, cook, test, bench. Every target installs what it needs.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
SAMPLE_GLTF := build/samples/sample_scene.gltf
SAMPLE_OUT := build/samples/sample_scene.hscene

.PHONY: venv system-deps shaders headers cook test bench fuzz lint clean

venv: $(STAMP)

$(STAMP): pyproject.toml
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[dev]'
	@touch $(STAMP)

system-deps:
	@bash scripts/system-deps.sh

cook: venv
	@test -f $(SAMPLE_GLTF) || $(PY) samples/make_sample_scene.py $(SAMPLE_GLTF)
	$(VENV)/bin/himalaya-cook cook $(SAMPLE_GLTF) -o $(SAMPLE_OUT)
	$(VENV)/bin/himalaya-cook inspect $(SAMPLE_OUT)

# pytest exits 5 when it collected no test: that is a failure here, not a pass.
test: venv system-deps
	@$(PY) -m pytest $(PYTEST_ARGS); rc=$$?; \
	  if [ $$rc -eq 5 ]; then echo "make test: pytest collected no tests" >&2; exit 1; fi; exit $$rc

bench: venv system-deps
	$(PY) -m benchmarks.run --out build/bench

fuzz: venv
	$(PY) -m tests.support.fuzz --cases 100000
	$(PY) -m tests.support.fuzz --family json-values --cases 20000
	$(PY) -m tests.support.fuzz --family compressed --cases 20000
	$(PY) -m tests.support.scene_fuzz --cases 20000

shaders: venv
	$(PY) -m runtime.rt_pipeline

# The C header and reader and the GLSL include, generated from runtime/format.py (checked in;
# tests/test_codegen.py fails when they differ from what the module says).
headers: venv
	$(PY) -m runtime.format --emit-c
	$(PY) -m runtime.format --emit-glsl

lint: venv
	$(VENV)/bin/ruff check cooker runtime tests samples benchmarks

clean:
	rm -rf build
