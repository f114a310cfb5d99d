# Every target creates .venv with `python3 -m venv` when it is missing and installs the project into it.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test serve lint bench clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)

$(STAMP): $(BIN)/python pyproject.toml
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test]'
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/mboa demo --task cartpole --episodes 15 --workers 2 --seed 0

test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 $(BIN)/python -m pytest -q

serve: $(STAMP)
	$(BIN)/mboa serve

bench: $(STAMP)
	$(BIN)/python -m mboa.bench.ask_latency

clean:
	rm -rf $(VENV) build *.egg-info
