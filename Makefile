# Set-up is two commands: `make demo` (the main job) and `make test`.
# Both create .venv on first use; torch is pinned here for the local install only
# (pyproject declares a range so users can bring their own build).
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
TORCH_PIN ?= torch==2.13.0

.PHONY: demo test unit docs bench gpu-check clean

$(BIN)/sidechannel: pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q $(TORCH_PIN)
	$(BIN)/pip install -q -e '.[dev,onnx,ray,tune,docs]'  # the export tests need onnx; comparison and tuning tests run on a local Ray instance; docs builds the site
	touch $@

# The main job: every architecture on 2D Block under the quick budget, then the report
# in runs/compare__2d-block-v1__quick__0/report.md. Running it again resumes or reuses it.
demo: $(BIN)/sidechannel
	$(BIN)/sidechannel compare 2d-block --preset quick

# Lint and format first (seconds); then the unit tests on two test processes (the CI machine
# has two cores); then the tests that run end to end through real processes (signals,
# kill -9, Ray, DDP, spawned runs: the `processes` marker) and whole multi-run studies on the
# toy problems (reproduce, tune, scaling, recipes: the `studies` marker), the Ray tests going
# to one worker; then the documentation site, strictly: a broken link or API reference fails.
# `make unit` is the first two steps alone, for the edit-test loop.
test: unit
	$(BIN)/pytest -q -n 2 --dist loadgroup --maxschedchunk 1 -m "processes or studies"
	NO_MKDOCS_2_WARNING=1 $(BIN)/mkdocs build --strict -q -d build/site

unit: $(BIN)/sidechannel
	$(BIN)/ruff check . && $(BIN)/ruff format --check .  # the whole tree: the Markdown pages' code blocks too
	$(BIN)/pytest -q -n 2 --dist loadgroup --maxschedchunk 1 -m "not processes and not studies"

# The documentation site (docs/, mkdocs.yml) at http://127.0.0.1:8000, rebuilt on every change.
docs: $(BIN)/sidechannel
	NO_MKDOCS_2_WARNING=1 $(BIN)/mkdocs serve

# Speed and memory measurements (minutes; not part of the tests).
bench: $(BIN)/sidechannel
	$(BIN)/python benchmarks/generators.py
	$(BIN)/python benchmarks/generators_ii.py
	$(BIN)/python benchmarks/model_sizes.py
	$(BIN)/python benchmarks/kernel_speed.py
	$(BIN)/python benchmarks/inference_speed.py
	$(BIN)/python benchmarks/preset_steps.py
	$(BIN)/python benchmarks/batch_order.py
	$(BIN)/python benchmarks/page_faults.py

# On a machine with one CUDA GPU (and a CUDA build of torch in .venv): the precision and CUDA
# tests, steps per second of every architecture in bf16 and fp32, and a paper-length 2D Block
# run, in under 10 minutes; benchmarks/results/gpu_check.json. Without a GPU it says so and stops.
gpu-check: $(BIN)/sidechannel
	$(BIN)/python benchmarks/gpu_check.py

clean:
	rm -rf $(VENV) build src/*.egg-info
