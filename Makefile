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
COST    ?= 62
SOAK_H  ?= 4
SEEDS   ?= 3

.PHONY: setup demo replay test bench faults soak lint typecheck clean flash run conformance fuzz attacks \
	coverage mutation

# setup: the venv, then the device's MicroPython (v1.28.0, 32-bit unix port, firmware frozen
# in) from ../shared/vendor, cached under build/micropython by a hash of what it is built
# from (codegen/unixport.py): a no-op unless a frozen file or a build flag changed.
setup: $(STAMP)
	@$(PY) -m codegen.unixport || echo "setup: no 32-bit build; the emulator falls back to the 64-bit wrapper"

$(STAMP): requirements.txt pyproject.toml
	@dpkg -s gcc-multilib >/dev/null 2>&1 || (apt-get update -q && apt-get install -y -q gcc-multilib) \
		|| echo "setup: gcc-multilib not installed (the 32-bit build will fail)"
	@# Debian's Chromium and its driver: the clinic page's browser test (never a browser download)
	@(dpkg -s chromium >/dev/null 2>&1 && dpkg -s chromium-driver >/dev/null 2>&1) \
		|| (apt-get update -q && DEBIAN_FRONTEND=noninteractive apt-get install -y -q chromium chromium-driver) \
		|| echo "setup: chromium not installed (the clinic's browser test will be skipped)"
	python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -r requirements.txt
	$(PY) -m pip install -q --no-deps -e .
	touch $(STAMP)

demo: setup
	$(PY) -m hil.study --out $(BUILD)/study --seeds $(SEEDS)

# replay: TRAIN=recording TEST=recording [PACKAGE=dir] [CAL=recording | DONNING=1]; else SESSION halves
replay: setup
	$(PY) -m hil.demo --profile $(PROFILE) --build $(BUILD)/demo \
		$(if $(TEST),--test $(TEST) $(if $(TRAIN),--train $(TRAIN)) \
		$(if $(CAL),--calibration $(CAL)) $(if $(DONNING),--donning),--session $(SESSION)) \
		$(if $(PACKAGE),--package $(PACKAGE))

test: setup
	$(PY) -m pytest

# MicroPython's own tests/multi_bluetooth against the emulated bluetooth module (two
# instances on the emulated radio), the table of README "Conformance"; make test runs the
# same (tests/test_conformance.py), and a third-party Myo client (pymyo) beside it
conformance: setup
	$(PY) -m hil.conformance --out $(BUILD)/conformance

# every single fault of docs/safety.md in the emulator, the long ones too, with the cost
# model on (COST=0: deterministic, as make test runs it); exit 1 if any ends unsafe
faults: setup
	$(PY) -m hil.faults --out $(BUILD)/faults --cost $(COST)

# every decoder and parser, FUZZ_N mutated inputs each (1e6), FUZZ_SEED to replay one
FUZZ_N ?= 1000000
fuzz: setup
	$(PY) -m tests.fuzz --n $(FUZZ_N) $(if $(FUZZ_SEED),--seed $(FUZZ_SEED))

# branch coverage (coverage.py) of firmware/core, firmware/drivers and the host's parsers and
# link client under CPython, from the fast unit tests (the emulator's tests run the firmware
# under MicroPython, which coverage.py cannot see); html in build/coverage/html, the table
# printed, and the gate: every branch of the safety modules taken or named in docs/safety.md
COV_TESTS ?= tests/test_core_cases.py::test_cpython tests/test_devlink.py tests/test_flash.py \
	tests/test_fuzz.py tests/test_session.py tests/test_datasets.py
coverage: setup
	rm -rf $(BUILD)/coverage
	$(PY) -m coverage run --data-file=$(BUILD)/coverage/.coverage -m pytest -q \
		-p no:cacheprovider $(COV_TESTS)
	$(PY) -m coverage html -q --data-file=$(BUILD)/coverage/.coverage -d $(BUILD)/coverage/html
	$(PY) -m coverage json -q --data-file=$(BUILD)/coverage/.coverage \
		-o $(BUILD)/coverage/coverage.json
	$(PY) -m coverage report --data-file=$(BUILD)/coverage/.coverage > $(BUILD)/coverage/report.txt
	@$(PY) -m tests.coverage_gate --json $(BUILD)/coverage/coverage.json \
		> $(BUILD)/coverage/summary.txt; rc=$$?; cat $(BUILD)/coverage/summary.txt; exit $$rc

# mutation testing (cosmic-ray) of the safety and security modules against the fast unit
# tests (tests/quick.py), one mutant at a time under nice; the score per module printed,
# survivors in build/mutation/report.md, the equivalent ones explained in docs/mutation.md.
# MODULES="pid frames" picks modules (default: all, smallest first); FRESH=1 starts again;
# RECHECK=1 runs only the survivors again, against the tests as they are now
MODULES ?=
mutation: setup
	$(PY) -m tests.mutation $(MODULES) $(if $(FRESH),--fresh) $(if $(RECHECK),--recheck)

# every security hole of issue 11 tried again, the table in build/attacks.md
attacks: setup
	$(PY) -m tests.attacks

# hours of emulated wear (SOAK_H, default 4; SOAK_H=24 for a day) with the cost model on
soak: setup
	$(PY) -m hil.soak --hours $(SOAK_H) --cost $(COST) --out $(BUILD)/soak \
		$(if $(SOAK_PACKAGE),--package $(SOAK_PACKAGE))

bench: setup
	$(PY) -m hil.bench --profile $(PROFILE) --build $(BUILD)/bench
	$(PY) -m hil.bench_link --build $(BUILD)/bench
	$(PY) -m codegen.bench --build $(BUILD)/bench
	$(PY) -m host.bench_train --profile $(PROFILE) --build $(BUILD)/bench

# firmware + model package into the emulated flash ($(FLASH)), or onto a board: PORT=/dev/ttyACM0.
# The package: PACKAGE=dir, else build/demo/package (make demo), else one trained the same way.
flash: setup
	$(PY) -m host.flash --profile $(PROFILE) --session $(SESSION) --build $(BUILD) \
		--flash $(FLASH) $(if $(PACKAGE),--package $(PACKAGE)) $(if $(PORT),--port $(PORT)) \
		$(if $(KEY),--key-file $(KEY))

# boot the emulated flash in the rig, replaying the session's test half for RUN_S seconds
run: setup
	$(PY) -m hil.run --profile $(PROFILE) --session $(SESSION) --flash $(FLASH) \
		--seconds $(RUN_S)

lint: $(STAMP)
	$(VENV)/bin/ruff check .

typecheck: setup
	$(PY) -m codegen.typecheck

clean:
	rm -rf $(BUILD)
