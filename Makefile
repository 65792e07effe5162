# procab — the two commands a fresh clone needs are `make run` and `make test`.
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed-stamp
WEB    := app/web
HOST   ?= 127.0.0.1
PORT   ?= 8000

.PHONY: install run test bench lint openapi clean

# The map page's libraries come from the npm registry at build time (package-lock.json pins them; install
# scripts are not run) and are copied into app/web/static/vendor: the page fetches nothing at run time.
$(STAMP): pyproject.toml $(WEB)/package-lock.json
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	npm ci --prefix $(WEB) --ignore-scripts --no-audit --no-fund --loglevel=error
	$(BIN)/python -m app.web.build
	touch $(STAMP)

install: $(STAMP)

## run: install, build the embedded demo (synthetic city, database, training job), then serve the API
run: $(STAMP)
	$(BIN)/procab demo --host $(HOST) --port $(PORT)
	$(BIN)/procab serve --host $(HOST) --port $(PORT)

## test: install and run the whole test suite
test: $(STAMP)
	$(BIN)/python -m pytest

## bench: speed figures, each with its in-run baseline ratio
bench: $(STAMP)
	$(BIN)/python -m benchmarks

## openapi: regenerate openapi/openapi.json from the app (a test fails when it drifts)
openapi: $(STAMP)
	$(BIN)/python -m app.api.openapi > openapi/openapi.json

lint: $(STAMP)
	$(BIN)/ruff check app models tests benchmarks
	$(BIN)/ruff format --check app models tests benchmarks
	$(BIN)/mypy

clean:
	rm -rf $(VENV) var .pytest_cache .ruff_cache .mypy_cache $(WEB)/node_modules $(WEB)/static/vendor test-artifacts
