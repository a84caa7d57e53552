# The two commands a newcomer runs: `make test` and (once it works) `make demo`.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: test lint venv clean demo demo-quick bench

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip

$(STAMP): $(BIN)/python pyproject.toml
	$(BIN)/python -m pip install -q -e '.[dev]'
	touch $(STAMP)

venv: $(STAMP)

lint: $(STAMP)
	$(BIN)/ruff check .

test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q

# The whole system on loopback: virtual vehicle (Case 3, wing fault), daemon + learner,
# Rerun viewer (window with a display, results/demo/demo.rrd without); flies the helix.
demo: $(STAMP)
	$(BIN)/dfav-gcs demo

demo-quick: $(STAMP)
	$(BIN)/dfav-gcs demo --quick

bench: $(STAMP)
	$(BIN)/dfav-fc bench mpc
	$(BIN)/dfav-fc bench learner
	$(BIN)/dfav-fc bench link

clean:
	rm -rf $(VENV) build *.egg-info
