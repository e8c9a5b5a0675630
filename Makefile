# Two commands do everything on a fresh machine with Python 3.11:
#   make demo   set up .venv and run the main job on the bundled sample bag
#   make test   set up .venv and run the test suite
# Set-up is incremental: it reruns only when its inputs change.

PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.grape-yield-setup
SAMPLE ?= bags/note10_field.mcap
DEMO_OUT ?= out/demo
# fused (the default of `process`): YOLO berries snapped to depth, plus the depth berries
DETECTOR ?= fused
PYTEST_ARGS ?=

SETUP_INPUTS := setup.py setup.cfg package.xml constraints.txt requirements-ros.txt tools/build_interfaces.py \
                $(wildcard msg_defs/*/msg/*.msg msg_defs/*/CMakeLists.txt msg_defs/*/package.xml)

# The training extra (torch, ultralytics: several GB) lives in a venv of its own, so that the
# runtime's .venv never holds it: make train-setup, then .venv-train/bin/grape-yield train-yolo ...
TRAIN_VENV  := .venv-train
TRAIN_PY    := $(TRAIN_VENV)/bin/python
TRAIN_STAMP := $(TRAIN_VENV)/.grape-yield-train-setup

.PHONY: setup demo test bench clean train-setup test-train

setup: $(STAMP)

$(STAMP): $(SETUP_INPUTS)
	@echo "== set-up: virtual environment in $(VENV) (python: $(PYTHON))"
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --disable-pip-version-check -q -c constraints.txt -r requirements-ros.txt -e '.[test]'
	@echo "== set-up: building the ROS 2 interface packages into $(VENV)"
	$(PY) tools/build_interfaces.py
	@touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/grape-yield process $(SAMPLE) -o $(DEMO_OUT) --detector $(DETECTOR)

test: $(STAMP)
	$(PY) -m pytest -q $(PYTEST_ARGS) test

train-setup: $(TRAIN_STAMP)

$(TRAIN_STAMP): setup.py setup.cfg constraints.txt
	@echo "== set-up: training environment in $(TRAIN_VENV) (torch, ultralytics, onnx)"
	@test -x $(TRAIN_PY) || $(PYTHON) -m venv $(TRAIN_VENV)
	$(TRAIN_PY) -m pip install --disable-pip-version-check -q -e '.[train,test]'
	@touch $(TRAIN_STAMP)

# the tests that need the training extra (skipped by `make test`, whose venv has none)
test-train: $(TRAIN_STAMP)
	$(TRAIN_PY) -m pytest -q $(PYTEST_ARGS) test/test_train_yolo.py

bench: $(STAMP)
	$(VENV)/bin/grape-yield bench

clean:
	rm -rf $(VENV) $(TRAIN_VENV) build install log out .pytest_cache
