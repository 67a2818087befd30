# Self-bootstrapping targets: each one creates .venv from the project's own files when needed.
PYTHON ?= python3.11
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
# PyPI's torch for Linux x86_64 is a CUDA build of several GB. This team's machines find the CPU build of
# the pinned release on disk; elsewhere `make TORCH_INDEX=https://download.pytorch.org/whl/cpu test` installs
# it from the CPU index first (the Dockerfile does the same). Keep TORCH_PIN equal to pyproject.toml's pin.
TORCH_INDEX ?=
TORCH_PIN   := torch==2.13.0

.PHONY: demo serve test test-all openapi clean

$(STAMP): pyproject.toml
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(if $(TORCH_INDEX),$(BIN)/python -m pip install -q '$(TORCH_PIN)' --index-url $(TORCH_INDEX))
	$(BIN)/python -m pip install -q -e '.[dev]'
	@touch $(STAMP)

demo: $(STAMP)            ## the end-to-end demo: service + simulated robot with revisits
	$(BIN)/cctnet demo

serve: $(STAMP)           ## the service with the bundled model on the embedded store (./data)
	$(BIN)/cctnet serve

test: $(STAMP)            ## lint + the fast test suite (what CI runs)
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -m "not slow" -q

test-all: $(STAMP)        ## everything, slow tests included
	$(BIN)/python -m pytest -q

openapi: $(STAMP)         ## regenerate the committed OpenAPI contract
	$(BIN)/cctnet openapi --out openapi/openapi.json

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache
