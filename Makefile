# bearing-swarm: the two commands are `make run` and `make test`.
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
SCENARIO ?= v-straight
JOBS ?= 2

.PHONY: run test venv bench lint clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test,dev,cluster]'
	touch $(STAMP)

venv: $(STAMP)

run: $(STAMP)
	$(BIN)/swarm run $(SCENARIO)

test: $(STAMP)
	$(BIN)/python -m pytest -q -rfE -n $(JOBS) -m "not solo" tests
	$(BIN)/python -m pytest -q -rfE -m solo tests

bench: $(STAMP)
	$(BIN)/python bench/bench_engine.py

lint: $(STAMP)
	$(BIN)/ruff check swarm world faults tests bench

clean:
	rm -rf $(VENV) runs build *.egg-info
