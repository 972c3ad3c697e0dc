# Two commands matter: `make demo` (the main job) and `make test`.
VENV    ?= .venv
PY      := $(VENV)/bin/python
STAMP   := $(VENV)/.installed
BUILD   ?= build
SESSION ?= 12345-1
PROFILE ?= esp32s3

.PHONY: setup demo test bench lint typecheck clean

setup: $(STAMP)

$(STAMP): requirements.txt pyproject.toml
	python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -r requirements.txt
	$(PY) -m pip install -q --no-deps -e .
	touch $(STAMP)

demo: $(STAMP)
	$(PY) -m hil.demo --session $(SESSION) --profile $(PROFILE) --build $(BUILD)/demo

test: $(STAMP)
	$(PY) -m pytest

bench: $(STAMP)
	$(PY) -m hil.bench --profile $(PROFILE) --build $(BUILD)/bench
	$(PY) -m hil.bench_link --build $(BUILD)/bench

lint: $(STAMP)
	$(VENV)/bin/ruff check .

typecheck: $(STAMP)
	$(PY) -m codegen.typecheck

clean:
	rm -rf $(BUILD)
