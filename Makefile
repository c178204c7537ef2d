# Two commands on a fresh machine (Python 3.11 + Node 20):  make serve   |   make test
SHELL := /bin/bash
UV := $(shell command -v uv 2>/dev/null || echo .tools/bin/uv)
PORT ?= 8000
HOST ?= 127.0.0.1
export OMP_WAIT_POLICY ?= PASSIVE

.PHONY: serve test setup web test-py test-web lint system-deps bench-charts

serve: setup web
	$(UV) run --frozen photofield serve --host $(HOST) --port $(PORT)

test: setup web system-deps
	$(UV) run --frozen ruff check .
	cd web && npm test --silent
	$(UV) run --frozen pytest -q -ra

setup: $(UV)
	$(UV) sync --frozen

.tools/bin/uv:
	python3 -m venv .tools && .tools/bin/pip install -q uv

web: web/dist/index.html

web/dist/index.html: $(shell find web/src web/index.html web/package.json api-spec/openapi.yaml 2>/dev/null)
	cd web && npm ci --no-audit --no-fund && npm run build

system-deps:
	bash scripts/system-deps.sh

lint: setup
	$(UV) run --frozen ruff check .

# redraw the committed suites' CSV, JSON, tables and charts from their runs (trains nothing), then README's table
bench-charts: setup
	$(UV) run --frozen photofield bench speed-accuracy --out docs/benchmarks/suites --charts
	$(UV) run --frozen photofield bench size --out docs/benchmarks/suites --charts
	$(UV) run --frozen photofield bench stability --out docs/benchmarks/stability --charts
	$(UV) run --frozen python scripts/measured_table.py --write README.md
