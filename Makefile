# ArcScan: the one entry point. `make demo` and `make test` set up what is missing, then run.
SHELL := /bin/bash
.DEFAULT_GOAL := help

VENV   := .venv
PY     := $(VENV)/bin/python
BUILD  := build
FW_BUILD := $(BUILD)/firmware
JOBS   ?= $(shell nproc)

.PHONY: help setup apt python lock build firmware firmware-test firmware-size fuzz fuzz-smoke \
        test test-python demo clean hil flash

help:
	@echo "make demo    set up what is missing, scan the simulated rig, train the fast field, export and preview it"
	@echo "make test    set up what is missing, then run every test suite"
	@echo "make setup   install missing Debian packages and sync .venv with requirements.lock"
	@echo "make lock    re-pin Python dependencies (requirements.lock, hashed)"
	@echo "make firmware | firmware-size | fuzz   native build, ESP8266 size check, long fuzz run"
	@echo "make hil BROKER=HOST:PORT RIG=ID [USERNAME=.. PASSWORD_FILE=..]   conformance of a real rig"
	@echo "make flash [PIO_ENV=d1_mini|nodemcuv2] [UPLOAD_PORT=/dev/ttyUSB0]   flash firmware and filesystem (PlatformIO)"

setup: apt python

apt:
	@tools/setup-apt.sh

python:
	@tools/setup-python.sh

# uv is on PATH only where pip put its scripts there; its package knows where the binary is.
lock:
	$$(command -v uv || python3 -c "import uv; print(uv.find_uv_bin())") pip compile pyproject.toml \
	  --generate-hashes --python-version 3.11 --quiet -o requirements.lock

# --- firmware: native core, simulator, GoogleTest (CMake) ---------------------------------
build: firmware

firmware: apt
	@if [ -f firmware/CMakeLists.txt ]; then \
	  cmake -S firmware -B $(FW_BUILD) -DCMAKE_BUILD_TYPE=RelWithDebInfo >/dev/null && \
	  cmake --build $(FW_BUILD) -j $(JOBS); \
	else echo "firmware: no firmware/CMakeLists.txt yet"; fi

firmware-test: firmware
	@if [ -f firmware/CMakeLists.txt ]; then ctest --test-dir $(FW_BUILD) --output-on-failure -j $(JOBS); fi

firmware-size: apt
	@if [ -f firmware/size/size.sh ]; then firmware/size/size.sh $(BUILD)/xtensa; \
	else echo "firmware-size: not built yet"; fi

fuzz-smoke: apt
	@if [ -f firmware/fuzz/fuzz.sh ]; then firmware/fuzz/fuzz.sh $(BUILD)/fuzz 20; fi

fuzz: apt
	@firmware/fuzz/fuzz.sh $(BUILD)/fuzz 600

# --- tests ----------------------------------------------------------------------------------
test: setup
	@$(MAKE) --no-print-directory firmware-test firmware-size fuzz-smoke
	@$(MAKE) --no-print-directory test-python

test-python: python firmware
	$(PY) -m pytest

# --- hardware in the loop (hil/README.md) --------------------------------------------------
# USERNAME only from the command line: many login shells export one of their own.
hil:
	@if [ -z "$(BROKER)" ] || [ -z "$(RIG)" ]; then \
	  echo "make hil: give the rig's broker and id: make hil BROKER=HOST:PORT RIG=ID" \
	       "[USERNAME=.. PASSWORD_FILE=..] [HIL_ARGS='--skip-power-off']" >&2; exit 2; fi
	@[ -x $(PY) ] || { echo "make hil: $(PY) is missing; run make setup first" >&2; exit 2; }
	$(PY) hil/conformance.py --broker '$(BROKER)' --rig '$(RIG)' \
	  $(if $(filter command line,$(origin USERNAME)),--username '$(USERNAME)') \
	  $(if $(PASSWORD_FILE),--password-file '$(PASSWORD_FILE)') $(HIL_ARGS)

# One board env (pio run without -e would upload every env, the OTA one too).
PIO_ENV ?= d1_mini
flash:
	@command -v pio >/dev/null || { echo "make flash: PlatformIO's pio is not on PATH;" \
	  "install it (pipx install platformio) and run make flash again" >&2; exit 2; }
	cd firmware && pio run -e $(PIO_ENV) -t upload $(if $(UPLOAD_PORT),--upload-port $(UPLOAD_PORT)) && \
	  pio run -e $(PIO_ENV) -t uploadfs $(if $(UPLOAD_PORT),--upload-port $(UPLOAD_PORT))

# --- demo -----------------------------------------------------------------------------------
# Part one: hostd with everything embedded scans the simulated gear (96 views + 8 held out).
# Part two, each step a subprocess: train the fast field (3 min), export its ONNX previews, an
# orbit GIF with each renderer and the preview table (`python -m hostd.demo --help`).
demo: setup firmware
	$(PY) -m hostd.demo --out $(BUILD)/demo --views 96 --holdout 8 --time-scale 50

clean:
	rm -rf $(BUILD)
