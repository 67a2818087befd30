# Self-bootstrapping targets: each one creates .venv from the project's own files when needed.
PYTHON ?= python3.11
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: demo serve test test-all lint openapi bench clean

$(STAMP): pyproject.toml
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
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
