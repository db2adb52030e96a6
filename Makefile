# Two commands on a fresh machine: `make serve` and `make test`.
PYTHON ?= python3
VENV ?= .venv
SERVE_VENV ?= .venv-serve
# A CPU build of torch lies on this kind of machine's disk; unpinned, pip pulls CUDA.
TORCH ?= torch==2.13.0
HOST ?= 127.0.0.1
PORT ?= 8000
DOCS_PORT ?= 8080

.PHONY: serve test docs lint setup setup-serve clean proto

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(VENV)/bin/pip install -q --upgrade pip
	$(VENV)/bin/pip install -q $(TORCH)
	$(VENV)/bin/pip install -q -e '.[train,serve,client,dev,sweep]'
	touch $@

$(SERVE_VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(SERVE_VENV)
	$(SERVE_VENV)/bin/pip install -q --upgrade pip
	$(SERVE_VENV)/bin/pip install -q -e '.[serve]'
	touch $@

setup: $(VENV)/.installed
setup-serve: $(SERVE_VENV)/.installed

## Serve the shipped models (the serving install has no torch).
serve: $(SERVE_VENV)/.installed
	$(SERVE_VENV)/bin/uvicorn service.app:app --host $(HOST) --port $(PORT) --timeout-keep-alive 5

## Run the test suite; pytest's "no tests collected" (exit 5) is a failure. The docs site
## is built strictly: a broken link or a page missing from the nav fails.
test: $(VENV)/.installed
	$(VENV)/bin/ruff check .
	NO_MKDOCS_2_WARNING=1 $(VENV)/bin/mkdocs build --strict --quiet
	$(VENV)/bin/pytest -q; rc=$$?; \
	if [ $$rc -eq 5 ]; then echo "error: pytest collected no tests" >&2; exit 1; fi; exit $$rc

## Serve the docs site with live reload on http://$(HOST):$(DOCS_PORT).
docs: $(VENV)/.installed
	NO_MKDOCS_2_WARNING=1 $(VENV)/bin/mkdocs serve --dev-addr $(HOST):$(DOCS_PORT)

lint: $(VENV)/.installed
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

## Compile protocol/grpc_predict_v2.proto into the descriptor set the service and clients load.
proto: $(VENV)/.installed
	$(VENV)/bin/python -m grpc_tools.protoc -I. --descriptor_set_out=protocol/grpc_predict_v2.binpb \
		protocol/grpc_predict_v2.proto

clean:
	rm -rf $(VENV) $(SERVE_VENV) .pytest_cache .ruff_cache site
