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
# headless OpenGL for the MuJoCo camera (installed with apt-get when root, else named)
GL_STAMP := $(VENV)/.gl-ok
# LeRobot export check: its own venv (lerobot pins torch < 2.11; this machine keeps 2.14.1 on disk)
LEROBOT_VENV := .venv-lerobot
LEROBOT_STAMP := $(LEROBOT_VENV)/.installed
LEROBOT_TORCH ?= torch==2.14.1 torchvision==0.29.1
# the 3D view check: its own venv (rerun-sdk and pyarrow are ~800 MB installed; not part of make test)
VIZ_VENV := .venv-viz
VIZ_STAMP := $(VIZ_VENV)/.installed
# Device port for flash/deploy; empty means auto-detect by USB VID:PID.
PORT ?=
FIRMWARE ?=
PYTEST_ARGS ?=
DEMO_ARGS ?=

.PHONY: help setup lint demo test firmware-test firmware-build firmware-check deploy flash repl \
        bench gen stl wiring clean test-lerobot test-viz

help:
	@echo "make demo           30 s of glovity teleop on its twins (configs/sim.toml: the scripted page flip), then the summary"
	@echo "make test           run every test (CPython, MicroPython unix port, WebAssembly port)"
	@echo "make lint           ruff check and ruff format --check over the whole tree"
	@echo "make firmware-test  firmware tests only, on the three interpreters"
	@echo "make firmware-build precompile firmware with mpy-cross -march=xtensawin into build/device"
	@echo "make deploy [PORT=/dev/ttyACM0]  copy firmware to the glove with mpremote, then reset"
	@echo "make flash PORT=... FIRMWARE=ESP32_GENERIC_S3-SPIRAM_OCT-....bin  erase and flash MicroPython"
	@echo "make firmware-check FIRMWARE=....bin  show what a downloaded MicroPython image is (esptool image-info)"
	@echo "make bench          benchmarks (prints figures; not part of make test)"
	@echo "make test-lerobot   export a recorded dataset with LeRobot 0.4.4 and load it back (own venv, torch)"
	@echo "make test-viz       the 3D view (Rerun): write a recording and read it back (own venv, rerun-sdk)"
	@echo "make gen            regenerate protocol codecs from protocol/glove_protocol.json"
	@echo "make stl            regenerate hardware/stl from the parametric CAD (installs the cad extra)"
	@echo "make wiring         regenerate hardware/wiring.md from the firmware pin map"

$(STAMP): host/pyproject.toml
	@$(PYTHON) -c 'import sys; assert sys.version_info >= (3, 11), "Python 3.11+ is required, found " + sys.version.split()[0]' \
	  || { echo "error: $(PYTHON) is older than 3.11; run e.g. make test PYTHON=python3.11"; exit 1; }
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e 'host[dev,sim,vive,ur,record]'
	@touch $@

$(NPM_STAMP): $(WASM_DIR)/package.json $(WASM_DIR)/package-lock.json
	@command -v node >/dev/null || { echo "error: node (20+) is required for the WebAssembly MicroPython tests"; exit 1; }
	cd $(WASM_DIR) && npm ci --no-audit --no-fund --loglevel=error
	@touch $@

$(GL_STAMP): $(STAMP)
	$(PY) -m glovity.record.gl --install
	@touch $@

setup: $(STAMP) $(NPM_STAMP)

# The whole rig on its twins for 30 s, headless, with the scripted page flip; ends with the summary.
demo: $(STAMP) $(GL_STAMP)
	$(PY) -m glovity teleop --config configs/sim.toml --duration-s 30 --no-tui $(DEMO_ARGS)

# Lint and format check over the whole tree (settings in ./pyproject.toml).
lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

# pytest exits 5 when it collected nothing: a selection that matches no test
# (PYTEST_ARGS=-k typo) is a failure, not a green run.
test: lint $(NPM_STAMP) $(GL_STAMP)
	@$(PY) -m pytest -c tests/pytest.ini tests $(PYTEST_ARGS); rc=$$?; \
	  if [ $$rc -eq 5 ]; then echo "error: pytest collected no tests (check PYTEST_ARGS)" >&2; fi; exit $$rc

firmware-test: $(STAMP) $(NPM_STAMP)
	@$(PY) -m pytest -c tests/pytest.ini tests/firmware $(PYTEST_ARGS); rc=$$?; \
	  if [ $$rc -eq 5 ]; then echo "error: pytest collected no tests (check PYTEST_ARGS)" >&2; fi; exit $$rc

firmware-build: $(STAMP)
	$(PY) firmware/tools/build.py --out build/device

firmware-check: $(STAMP)
	@test -n "$(FIRMWARE)" || { echo "error: set FIRMWARE=path/to/ESP32_GENERIC_S3-SPIRAM_OCT-<version>.bin (see firmware/README.md, section '1. Get MicroPython')"; exit 2; }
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

# lerobot 0.4.4 is installed without its pins (torch < 2.11 would be a multi-GB download here),
# beside the torch and torchvision given by LEROBOT_TORCH and the packages its dataset code imports.
$(LEROBOT_STAMP): host/pyproject.toml
	$(PYTHON) -m venv $(LEROBOT_VENV)
	$(LEROBOT_VENV)/bin/pip install --quiet --upgrade pip
	$(LEROBOT_VENV)/bin/pip install --quiet $(LEROBOT_TORCH)
	$(LEROBOT_VENV)/bin/pip install --quiet -e 'host[dev,sim,record]'
	$(LEROBOT_VENV)/bin/pip install --quiet --no-deps lerobot==0.4.4
	$(LEROBOT_VENV)/bin/pip install --quiet 'datasets>=4.0.0,<5.0.0' 'huggingface-hub>=0.34.2,<0.36.0' \
	  'av>=15.0.0,<16.0.0' 'accelerate>=1.10.0,<2.0.0' 'draccus==0.10.0' 'jsonlines>=4.0.0,<5.0.0' \
	  'packaging>=24.2,<26.0' 'termcolor>=2.4.0,<4.0.0' 'deepdiff>=7.0.1,<9.0.0' 'einops>=0.8.0,<0.9.0' \
	  'imageio[ffmpeg]>=2.34.0,<3.0.0' pandas pyarrow Pillow 'numpy<2.3'
# numpy < 2.3: lerobot 0.4.4 hands shape-(1,) features to `datasets` as 1-element arrays, which newer numpy refuses
	@touch $@

test-lerobot: $(LEROBOT_STAMP) $(GL_STAMP)
	HF_HUB_OFFLINE=1 $(LEROBOT_VENV)/bin/python -m pytest -c tests/pytest.ini tests/lerobot_export/lerobot_export_check.py $(PYTEST_ARGS)

$(VIZ_STAMP): host/pyproject.toml
	$(PYTHON) -m venv $(VIZ_VENV)
	$(VIZ_VENV)/bin/pip install --quiet --upgrade pip
	$(VIZ_VENV)/bin/pip install --quiet -e 'host[dev,viz]'
	@touch $@

test-viz: $(VIZ_STAMP)
	$(VIZ_VENV)/bin/python -m pytest -c tests/pytest.ini tests/viz/viz_rerun_check.py $(PYTEST_ARGS)

gen: $(STAMP)
	$(PY) protocol/generate.py

stl: $(STAMP)
	$(PY) -m pip install --quiet -e 'host[cad]'
	$(PY) hardware/cad/build.py --out hardware/stl

wiring: $(STAMP)
	$(PY) hardware/tools/gen_wiring.py

clean:
	rm -rf build .pytest_cache
