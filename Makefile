# The README's two commands: `make demo` and `make test`.
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV := .venv
BIN := $(VENV)/bin

$(BIN)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[test,docs,sweep]'
	touch $@

.PHONY: install demo test test-long docs bench mutation
install: $(BIN)/.installed

demo: $(BIN)/.installed
	$(BIN)/viscut run --force --out runs/default

test: $(BIN)/.installed
	$(BIN)/ruff check viscut tests
	$(BIN)/ruff format --check viscut tests
	$(BIN)/lint-imports
	@# numba's cache is written while mypy and the docs build run, on the other core
	$(BIN)/python tools/warm_numba.py > $(VENV)/warm.log 2>&1 & w=$$!; \
	$(BIN)/mypy viscut && NO_MKDOCS_2_WARNING=1 $(BIN)/mkdocs build --strict --quiet; s=$$?; \
	wait $$w || s=1; cat $(VENV)/warm.log; exit $$s
	$(BIN)/python -m pytest -q -n 2 --dist loadgroup -m "not realtime and not long" --durations=15
	$(BIN)/python -m pytest -q -m "realtime and not long"

# The costliest end-to-end tests, which `make test` leaves out (about 15 min on two cores).
test-long: $(BIN)/.installed
	$(BIN)/python tools/warm_numba.py
	$(BIN)/python -m pytest -q -n 2 --dist loadgroup -m long

# The documentation site (docs/, mkdocs.yml) into site/; `make test` builds it too, strictly.
docs: $(BIN)/.installed
	NO_MKDOCS_2_WARNING=1 $(BIN)/mkdocs build --strict

bench: $(BIN)/.installed
	$(BIN)/viscut bench deform

# Mutation testing of the core modules (pyproject.toml's [tool.mutmut]); not part of `make test`.
# About 7000 mutants, 30-60 min on two cores; the report goes to mutants/report.md.
mutation: $(BIN)/.installed
	$(BIN)/python -m pip install -q -e '.[test,mutation]'
	$(BIN)/mutmut run
	$(BIN)/python tools/mutation_report.py --survivors > mutants/report.md
	@head -20 mutants/report.md
