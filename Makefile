# Glovity monorepo. The two set-up commands are `make demo` and `make test`;
# both create .venv and install the Python and npm packages they need.
SHELL := /bin/bash
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
WASM_DIR := tests/firmware/wasm
NPM_STAMP := $(WASM_DIR)/node_modules/.installed
# Device port for flash/deploy; empty means auto-detect by USB VID:PID.
PORT ?=
FIRMWARE ?=
PYTEST_ARGS ?=
DEMO_ARGS ?=

.PHONY: help setup lint demo test firmware-test firmware-build firmware-check deploy flash repl \
        bench gen stl wiring clean

help:
	@echo "make demo           the whole rig on its twins: glove -> RH56 + haptics, FT300 -> forearm (no hardware)"
	@echo "make test           run every test (CPython, MicroPython unix port, WebAssembly port)"
	@echo "make lint           ruff check and ruff format --check over the whole tree"
	@echo "make firmware-test  firmware tests only, on the three interpreters"
	@echo "make firmware-build precompile firmware with mpy-cross -march=xtensawin into build/device"
	@echo "make deploy [PORT=/dev/ttyACM0]  copy firmware to the glove with mpremote, then reset"
	@echo "make flash PORT=... FIRMWARE=ESP32_GENERIC_S3-SPIRAM_OCT-....bin  erase and flash MicroPython"
	@echo "make bench          benchmarks (prints figures; not part of make test)"
	@echo "make gen            regenerate protocol codecs from protocol/glove_protocol.json"
	@echo "make stl            regenerate hardware/stl from the parametric CAD (installs the cad extra)"
	@echo "make wiring         regenerate hardware/wiring.md from the firmware pin map"

$(STAMP): host/pyproject.toml
	@$(PYTHON) -c 'import sys; assert sys.version_info >= (3, 11), "Python 3.11+ is required, found " + sys.version.split()[0]' \
	  || { echo "error: $(PYTHON) is older than 3.11; run e.g. make test PYTHON=python3.11"; exit 1; }
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e 'host[dev,sim,vive,ur]'
	@touch $@

$(NPM_STAMP): $(WASM_DIR)/package.json $(WASM_DIR)/package-lock.json
	@command -v node >/dev/null || { echo "error: node (20+) is required for the WebAssembly MicroPython tests"; exit 1; }
	cd $(WASM_DIR) && npm ci --no-audit --no-fund --loglevel=error
	@touch $@

setup: $(STAMP) $(NPM_STAMP)

demo: $(STAMP)
	$(PY) -m glovity.demo $(DEMO_ARGS)

# Lint and format check over the whole tree (settings in ./pyproject.toml).
lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

# pytest exits 5 when it collected nothing: a selection that matches no test
# (PYTEST_ARGS=-k typo) is a failure, not a green run.
test: lint $(NPM_STAMP)
	@$(PY) -m pytest -c tests/pytest.ini tests $(PYTEST_ARGS); rc=$$?; \
	  if [ $$rc -eq 5 ]; then echo "error: pytest collected no tests (check PYTEST_ARGS)" >&2; fi; exit $$rc

firmware-test: $(STAMP) $(NPM_STAMP)
	@$(PY) -m pytest -c tests/pytest.ini tests/firmware $(PYTEST_ARGS); rc=$$?; \
	  if [ $$rc -eq 5 ]; then echo "error: pytest collected no tests (check PYTEST_ARGS)" >&2; fi; exit $$rc

firmware-build: $(STAMP)
	$(PY) firmware/tools/build.py --out build/device

firmware-check: $(STAMP)
	@test -n "$(FIRMWARE)" || { echo "error: set FIRMWARE=path/to/ESP32_GENERIC_S3-SPIRAM_OCT-<version>.bin (see README, 'Flashing')"; exit 2; }
	$(BIN)/esptool --chip esp32s3 image-info "$(FIRMWARE)"

ESPTOOL_PORT_ARGS = $(if $(PORT),--port $(PORT),--port-filter vid=0x303A)
ESPTOOL_AFTER ?= hard-reset
flash: $(STAMP)
	@test -n "$(FIRMWARE)" || { echo "error: FIRMWARE is not set. Download the MicroPython image for the XIAO ESP32-S3 (ESP32_GENERIC_S3, variant SPIRAM_OCT, or SEEED_XIAO_ESP32S3 from v1.29) from micropython.org/download and run: make flash FIRMWARE=path/to/file.bin [PORT=/dev/ttyACM0]"; exit 2; }
	@test -f "$(FIRMWARE)" || { echo "error: FIRMWARE=$(FIRMWARE) does not exist"; exit 2; }
	$(BIN)/esptool --chip esp32s3 $(ESPTOOL_PORT_ARGS) erase-flash
	$(BIN)/esptool --chip esp32s3 $(ESPTOOL_PORT_ARGS) --baud 460800 --after $(ESPTOOL_AFTER) write-flash 0 "$(FIRMWARE)"
	@echo "flashed; wait 2 s for the port to re-enumerate, then run: make deploy"

# The glove's port: PORT= if given, else the one USB device with VID:PID 303a:4001
# (firmware/tools/find_glove.py; none or several found: an error naming the fix).
# MPREMOTE_OPTS goes after `connect PORT` (the deploy test passes `resume`).
GLOVE_PORT = $(if $(PORT),'$(PORT)',"$$($(PY) firmware/tools/find_glove.py)")
MPREMOTE_OPTS ?=
deploy: firmware-build
	@port=$(GLOVE_PORT) && set -x && \
	  $(BIN)/mpremote connect "$$port" $(MPREMOTE_OPTS) cp -r build/device/lib :. + cp build/device/main.py :main.py + reset

repl: $(STAMP)
	@port=$(GLOVE_PORT) && $(BIN)/mpremote connect "$$port" $(MPREMOTE_OPTS) repl --escape-non-printable

bench: $(STAMP) $(NPM_STAMP)
	$(PY) -m pip install --quiet -e 'host[bench]'
	@set -e; for b in tests/bench/bench_*.py; do echo "== $$b"; $(PY) $$b; done

gen: $(STAMP)
	$(PY) protocol/generate.py

stl: $(STAMP)
	$(PY) -m pip install --quiet -e 'host[cad]'
	$(PY) hardware/cad/build.py --out hardware/stl

wiring: $(STAMP)
	$(PY) hardware/tools/gen_wiring.py

clean:
	rm -rf build .pytest_cache
