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
	$(BIN)/pip install -q -e '.[dev]'
	touch $@

demo: $(BIN)/sidechannel
	$(BIN)/sidechannel models --problem 2d-block-v1

test: $(BIN)/sidechannel
	$(BIN)/pytest -q

clean:
	rm -rf $(VENV) build src/*.egg-info
