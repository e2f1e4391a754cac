# Two commands do all the set-up on a fresh machine: `make demo` and `make test`.
# Both create .venv when missing (torch 2.13.0 first, so pip keeps the local CPU build;
# robosuite last and without its dependencies: casf reads its robot model files only).

PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
SHARED ?= ../shared
PUSHT_ZARR ?= $(SHARED)/data/pusht/pusht_cchi_v7_replay.zarr
TORCH_VERSION ?= 2.13.0
ROBOSUITE_VERSION ?= 1.5.2
# headless MuJoCo rendering (arm figures); must be chosen before mujoco is first imported
MUJOCO_GL ?= egl
STAMP := $(VENV)/.casf-installed

.PHONY: demo test bench-speed clean

# robosuite provides the robot models (Panda, UR5e MJCF + meshes) only: --no-deps keeps its numpy<2 pin (via mink) out.
$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q torch==$(TORCH_VERSION)
	$(PY) -m pip install -q -e '.[bench,sdf,arm,pusht,ur,dev]'
	$(PY) -m pip install -q --no-deps robosuite==$(ROBOSUITE_VERSION)
	touch $(STAMP)

demo: $(STAMP)
	MPLBACKEND=Agg $(VENV)/bin/casf demo --out casf-demo

test: $(STAMP)
	CASF_PUSHT_ZARR=$(PUSHT_ZARR) MPLBACKEND=Agg MUJOCO_GL=$(MUJOCO_GL) $(PY) -m pytest -q -n 2 --durations=10

bench-speed: $(STAMP)
	$(VENV)/bin/casf bench speed --json casf-demo/speed.json

clean:
	rm -rf $(VENV) casf-demo .pytest_cache .hypothesis
