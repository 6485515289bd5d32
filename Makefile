# The two commands of the README: `make run` (main job) and `make test` (CI set).
# Both create .venv when missing; the install step re-runs only when pyproject.toml changes.
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: run smoke report test test-slow lint bench

# `make run EXP=smoke`: the same chain at CI scale (a few minutes).
EXP ?=
comma := ,
XARG := $(if $(EXP),+experiment=$(EXP),)
PLUS := $(if $(EXP),$(comma)$(EXP),)
REPEATS := $(if $(EXP),repeat=0,)
TRIALS := $(if $(EXP),2,20)
SWEEP_TERRAINS := $(if $(EXP),stairs_down,block stairs_up stairs_down)

$(STAMP): pyproject.toml
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --disable-pip-version-check torch==2.13.0
	$(PY) -m pip install -q --disable-pip-version-check -e '.[dev]' --config-settings editable_mode=compat
	@touch $(STAMP)

# The main job: datagen → train → ablation → train_ppo → generalize → imu, the comparison multirun
# (3 terrains × 4 controllers × 3 repeats), an Optuna λ search per terrain, then the report in reports/.
run: $(STAMP)
	$(PY) -m pipeline stage=all $(XARG)
	$(PY) -m pipeline +experiment=[compare$(PLUS)] hydra/launcher=local_parallel $(REPEATS)
	for t in $(SWEEP_TERRAINS); do \
	  $(PY) -m pipeline +experiment=[sweep_optuna$(PLUS)] terrain=$$t hydra.sweeper.n_trials=$(TRIALS) || exit 1; done
	$(PY) -m pipeline stage=report $(XARG)

smoke:
	$(MAKE) run EXP=smoke

# Regenerates the committed reports/ (= make run).
report: run

test: $(STAMP)
	$(PY) -m ruff check pipeline tests hydra_plugins
	$(PY) -m pytest -m "not slow" -q

test-slow: $(STAMP)
	$(PY) -m pytest -m slow -q

bench: $(STAMP)
	$(PY) -m pipeline stage=bench bench=startup
