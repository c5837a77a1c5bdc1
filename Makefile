# Two entry points (README): `make quickstart` runs the main job end to end, `make test` runs the test suite.
# Both create/reuse the virtualenv in $(VENV) with Python 3.12 (LeRobot 0.7 refuses older interpreters).
VENV ?= .venv
# pyproject allows lerobot>=0.7.1,<0.8 (we subclass pi05 internals); the tested release is installed exactly.
LEROBOT_VERSION ?= 0.7.1
PY := $(VENV)/bin/python
# Python 3.12: $PYTHON if given, else python3.12 on PATH, else pyenv's 3.12.x.
PYTHON ?= $(shell command -v python3.12 >/dev/null 2>&1 && PYENV_VERSION=$$(pyenv versions --bare 2>/dev/null | grep '^3\.12' | tail -1) python3.12 -c 'import sys; print(sys.executable)' 2>/dev/null || ls -d $$(pyenv root 2>/dev/null)/versions/3.12*/bin/python3.12 2>/dev/null | tail -1)

export HF_HUB_OFFLINE ?= 1
export HF_DATASETS_OFFLINE ?= 1
export WANDB_MODE ?= disabled
export MUJOCO_GL ?= egl
export PYOPENGL_PLATFORM ?= egl
export OPENBLAS_NUM_THREADS ?= 1
# LIBERO reads this once, at import, and would otherwise write ~/.libero/config.yaml.
export LIBERO_CONFIG_PATH ?= $(abspath $(VENV))/etc/libero

.PHONY: venv test quickstart libero-setup libero-quickstart aloha-quickstart bench clean

$(VENV)/.installed: pyproject.toml
	@test -n "$(PYTHON)" || (echo "Python 3.12 not found: set PYTHON=/path/to/python3.12" && exit 1)
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e ".[test,libero]" "lerobot==$(LEROBOT_VERSION)"
	touch $@

venv: $(VENV)/.installed

# Two pytest workers (pytest-xdist), one test file each at a time (--dist loadfile: a file's tests share fixtures
# and some assert on the processes they start); most tests wait on subprocesses, so two keep both CI cores busy.
TEST_WORKERS ?= 2
test: venv
	$(PY) -m pytest -q -n $(TEST_WORKERS) --dist loadfile --durations=15

quickstart: venv
	$(PY) examples/quickstart.py

# LIBERO end to end (slower than the SO-101 quickstart: LIBERO renders at 2-4 steps/s on CPU).
libero-setup: venv
	$(PY) -m lerobot_temporalflow.sim.libero setup

libero-quickstart: libero-setup
	$(PY) examples/libero_end_to_end.py --out outputs/libero_e2e

# ALOHA (two arms, gym-aloha) end to end: scripted transfer-cube demos -> labels -> lerobot-train -> lerobot-eval.
aloha-quickstart: venv
	$(PY) examples/aloha_quickstart.py --out outputs/aloha_quickstart

bench: venv
	$(PY) benchmarks/train_step.py
	$(PY) benchmarks/labels.py
	$(PY) benchmarks/inference_latency.py

clean:
	rm -rf $(VENV) outputs
