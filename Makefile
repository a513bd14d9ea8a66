# Set-up is two commands: `make demo` (the main job) and `make test`.
# Both create .venv on first use; torch is pinned here for the local install only
# (pyproject declares a range so users can bring their own build).
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
TORCH_PIN ?= torch==2.13.0

.PHONY: demo test bench clean

$(BIN)/sidechannel: pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q $(TORCH_PIN)
	$(BIN)/pip install -q -e '.[dev,onnx,ray,tune]'  # the export tests need onnx; comparison and tuning tests run on a local Ray instance
	touch $@

# The main job: every architecture on 2D Block under the quick budget, then the report
# in runs/compare__2d-block-v1__quick__0/report.md. Running it again resumes or reuses it.
demo: $(BIN)/sidechannel
	$(BIN)/sidechannel compare 2d-block --preset quick

# Lint and format first (seconds); then two test processes (the CI machine has two cores),
# the Ray tests going to one of them.
test: $(BIN)/sidechannel
	$(BIN)/ruff check src tests benchmarks && $(BIN)/ruff format --check src tests benchmarks
	$(BIN)/pytest -q -n 2 --dist loadgroup

# Speed and memory measurements (minutes; not part of the tests).
bench: $(BIN)/sidechannel
	$(BIN)/python benchmarks/generators.py
	$(BIN)/python benchmarks/generators_ii.py
	$(BIN)/python benchmarks/model_sizes.py
	$(BIN)/python benchmarks/kernel_speed.py
	$(BIN)/python benchmarks/inference_speed.py
	$(BIN)/python benchmarks/preset_steps.py

clean:
	rm -rf $(VENV) build src/*.egg-info
