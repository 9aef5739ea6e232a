# Two fresh-machine entry points: `make demo` and `make test`. Both create .venv on first use
# with the simulator, plots and test extras (the vehicle itself needs only `pip install .`).
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin

$(BIN)/companion: pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[sim,plots,test]'
	touch $@

.PHONY: install demo test bench
install: $(BIN)/companion

demo: install
	$(BIN)/companion sitl --trajectory race --mode 1 --delay 0.4

test: install
	$(BIN)/ruff check .
	$(BIN)/python -m pytest

bench: install
	$(BIN)/companion bench
