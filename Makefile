# The one entry point: `make help`.
PYTHON ?= python3
CARGO ?= cargo

.PHONY: help build test test-rust test-python test-slow test-gpu lint fmt bench ci

help:  ## list the targets
	@grep -E '^[a-z-]+:.*## ' $(MAKEFILE_LIST) | awk -F':.*## ' '{printf "  %-12s %s\n", $$1, $$2}'

build:  ## editable install with the test extras (rebuilds the Rust extension)
	$(PYTHON) -m pip install -e ".[test]"

test: test-rust test-python  ## the fast test suite: Rust core, then Python (what the README shows)

test-rust:  ## cargo tests of the pure-Rust core (no libpython)
	$(CARGO) test --release --no-default-features -p ggsd_geom

test-python:  ## pytest (slow/gpu/benchmark markers deselected; see pyproject.toml)
	$(PYTHON) -m pytest

# pytest exits 5 when it collects no test (no slow test left, no CUDA test selected): not a failure.
test-slow:  ## the long tests (demo, multi-process training, big datasets)
	$(PYTHON) -m pytest -m slow || [ $$? -eq 5 ]

test-gpu:  ## the CUDA-only tests (they skip themselves without a CUDA device)
	$(PYTHON) -m pytest -m gpu || [ $$? -eq 5 ]

lint:  ## formatters and linters, as CI-strict checks
	$(CARGO) fmt --all --check
	$(CARGO) clippy --release --all-targets --features python -- -D warnings
	$(PYTHON) -m ruff check python tests benchmarks
	$(PYTHON) -m ruff format --check python tests benchmarks
	$(PYTHON) -m mypy
	$(PYTHON) -m mypy.stubtest ggsd._geom --allowlist stubtest-allowlist.txt

fmt:  ## apply cargo fmt and ruff format
	$(CARGO) fmt --all
	$(PYTHON) -m ruff format python tests benchmarks
	$(PYTHON) -m ruff check --fix python tests benchmarks

bench:  ## print the benchmark tables
	for b in benchmarks/bench_*.py; do $(PYTHON) $$b || exit 1; done

ci: lint test test-slow  ## everything CI-like, locally
