# The two commands: `make demo` and `make test`. Both set up .venv first.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: setup demo test lint bench extension clean

setup: $(STAMP)

# Refreshed whenever pyproject.toml changes; re-running is a no-op otherwise.
$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test]'
	touch $(STAMP)

demo: setup
	$(PY) -m trainer demo --out demo_out

test: setup
	$(PY) -m ruff check .
	$(PY) -m pytest -q

lint: setup
	$(PY) -m ruff check .

bench: setup
	$(PY) benchmarks/bench_dfmf_sampling.py
	$(PY) benchmarks/bench_neural.py
	$(PY) benchmarks/bench_render.py --resolution 64 --samples 4 36 --rounds 3
	$(PY) benchmarks/sweep.py --minutes 1.0

# The installable extension zip, dist/neural_btf-VERSION.zip, built with Blender's own tool (the bpy module's
# copy of blender_ext.py); dist/ is created first, which the tool does not do.
BLENDER_EXT = $(PY) -c "import os, bpy; print(os.path.join(bpy.utils.resource_path('LOCAL'), 'scripts', \
	'addons_core', 'bl_pkg', 'cli', 'blender_ext.py'))"

extension: setup
	mkdir -p dist
	$(PY) "$$($(BLENDER_EXT))" build --source-dir . --output-dir dist

clean:
	rm -rf demo_out build dist *.egg-info
