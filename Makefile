# Two entry points for a newcomer: `make lab` and `make test`. Each builds .venv itself.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
OUT ?= xhat-lab

.PHONY: lab test docs bench lint clean dynamax-venv

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip

$(VENV)/.installed: pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install --quiet -e .
	touch $@

$(VENV)/.installed-test: pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install --quiet -e '.[test]'
	touch $@

$(VENV)/.installed-bench: pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install --quiet -e '.[test,bench]'
	touch $@

lab: $(VENV)/.installed
	$(BIN)/xhat lab --out $(OUT)

test: $(VENV)/.installed-test
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q

# the API reference and the tutorials, as tests/test_docs.py builds them (warnings are errors)
docs: $(VENV)/.installed-test
	$(BIN)/python -m sphinx -W --keep-going -b html docs docs/_build/html
	@echo "docs: open docs/_build/html/index.html"

# dynamax pins its own jax and numpy, so the bench runs it from a venv of its own; pip's output
# stays in install.log, where the bench reads why its rows are missing when the install failed
DYNAMAX := .venv-dynamax

$(DYNAMAX)/.installed:
	$(PYTHON) -m venv $(DYNAMAX)
	$(DYNAMAX)/bin/python -m pip install --quiet dynamax > $(DYNAMAX)/install.log 2>&1 \
		|| { tail -n 3 $(DYNAMAX)/install.log >&2; exit 1; }
	touch $@

dynamax-venv $(DYNAMAX): $(DYNAMAX)/.installed

bench: $(VENV)/.installed-bench
	@$(MAKE) --no-print-directory $(DYNAMAX)/.installed \
		|| echo "bench: dynamax not installed; its rows say why" >&2
	$(BIN)/python benchmarks/run.py $(if $(QUICK),--quick,)

clean:
	rm -rf $(VENV) $(DYNAMAX) $(OUT) build docs/_build src/*.egg-info
