# Two commands matter: `make demo` (the main job) and `make test`.
VENV    ?= .venv
PY      := $(VENV)/bin/python
STAMP   := $(VENV)/.installed
BUILD   ?= build
SESSION ?= 12345-1
PROFILE ?= esp32s3

FLASH   ?= $(BUILD)/flash
PORT    ?=
PACKAGE ?=
RUN_S   ?= 20
TRAIN   ?=
TEST    ?=
CAL     ?=
DONNING ?=

.PHONY: setup demo replay test bench lint typecheck clean flash run

setup: $(STAMP)

$(STAMP): requirements.txt pyproject.toml
	python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -r requirements.txt
	$(PY) -m pip install -q --no-deps -e .
	touch $(STAMP)

demo: $(STAMP)
	$(PY) -m hil.study --out $(BUILD)/study

# replay: TRAIN=recording TEST=recording [PACKAGE=dir] [CAL=recording | DONNING=1]; else SESSION halves
replay: $(STAMP)
	$(PY) -m hil.demo --profile $(PROFILE) --build $(BUILD)/demo \
		$(if $(TEST),--test $(TEST) $(if $(TRAIN),--train $(TRAIN)) \
		$(if $(CAL),--calibration $(CAL)) $(if $(DONNING),--donning),--session $(SESSION)) \
		$(if $(PACKAGE),--package $(PACKAGE))

test: $(STAMP)
	$(PY) -m pytest

bench: $(STAMP)
	$(PY) -m hil.bench --profile $(PROFILE) --build $(BUILD)/bench
	$(PY) -m hil.bench_link --build $(BUILD)/bench
	$(PY) -m codegen.bench --build $(BUILD)/bench
	$(PY) -m host.bench_train --profile $(PROFILE) --build $(BUILD)/bench

# firmware + model package into the emulated flash ($(FLASH)), or onto a board: PORT=/dev/ttyACM0.
# The package: PACKAGE=dir, else build/demo/package (make demo), else one trained the same way.
flash: $(STAMP)
	$(PY) -m host.flash --profile $(PROFILE) --session $(SESSION) --build $(BUILD) \
		--flash $(FLASH) $(if $(PACKAGE),--package $(PACKAGE)) $(if $(PORT),--port $(PORT))

# boot the emulated flash in the rig, replaying the session's test half for RUN_S seconds
run: $(STAMP)
	$(PY) -m host.flash run --profile $(PROFILE) --session $(SESSION) --flash $(FLASH) \
		--seconds $(RUN_S)

lint: $(STAMP)
	$(VENV)/bin/ruff check .

typecheck: $(STAMP)
	$(PY) -m codegen.typecheck

clean:
	rm -rf $(BUILD)
