# iga-jax: `make test` and `make demo` create .venv themselves (idempotent) and install what they need.
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV   := .venv
BIN    := $(VENV)/bin
PIP    := $(BIN)/python -m pip
# constraints.txt pins the versions CI and the benchmarks were run with.
INSTALL := $(PIP) install -q --disable-pip-version-check -c constraints.txt

.PHONY: test reliability demo demo-data lint bench venv clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(PIP) install -q --disable-pip-version-check -U pip "setuptools>=77.0.3,<81" wheel

# One stamp per set of extras: editing pyproject.toml or constraints.txt reinstalls.
# EXTRAS are what the test suite and the demo need: [encoders] brings torch (CPU), transformers,
# tensorflow + tensorflow-hub and MiniLM; [sim] brings pybullet; [augment] diffusers and openai. setuptools is pinned again
# because torch would upgrade it past the version tensorflow-hub can import with.
EXTRAS := train,export,encoders,sim,augment,dev
$(VENV)/.stamp-deps: pyproject.toml constraints.txt | $(BIN)/python
	$(INSTALL) -e ".[$(EXTRAS)]" "setuptools>=77.0.3,<81"
	touch $@

venv: $(VENV)/.stamp-deps

test: $(VENV)/.stamp-deps
	$(BIN)/python -m pytest -q

# The fault-injection suite at full size (SIGKILLs, corruption, full disks, ...); `make test` runs
# the same tests with a few trials each. Writes docs/RELIABILITY.md (tests/reliability/report.py).
reliability: $(VENV)/.stamp-deps
	IGA_RELIABILITY=full $(BIN)/python -m pytest -q tests/reliability

lint: $(VENV)/.stamp-deps
	$(BIN)/ruff check .

DEMO_DIR    ?= demo_out
DEMO_CONFIG ?= b32
DEMO_ARGS   ?= data.synth_train=384 data.synth_val=64 train.steps=150 train.eval_every=50 train.ckpt_every=50

DEMO_SCENES ?= 300

# The default training set (PyBullet scenes, format v1), the six evaluation scenes and contact
# sheets. Rerunning resumes: finished scenes are skipped.
demo-data: $(VENV)/.stamp-deps
	$(BIN)/iga data synth --out $(DEMO_DIR)/data --scenes $(DEMO_SCENES) --seed 0
	$(BIN)/iga data synth --eval-scenes --out $(DEMO_DIR)/eval_scenes
	$(BIN)/iga data show $(DEMO_DIR)/data --out $(DEMO_DIR)/data_sheets --max-scenes 8

# For now the demo runs the stages that exist: scenes; synthetic cache -> training -> evaluation summary.
demo: demo-data $(VENV)/.stamp-deps
	@echo "iga demo: config $(DEMO_CONFIG), $(DEMO_ARGS); a few minutes on 2 cores. Output in $(DEMO_DIR)/"
	$(BIN)/iga cache synth --config $(DEMO_CONFIG) --out $(DEMO_DIR)/cache --overwrite $(DEMO_ARGS)
	$(BIN)/iga train --config $(DEMO_CONFIG) --cache $(DEMO_DIR)/cache --workdir $(DEMO_DIR)/run --overwrite $(DEMO_ARGS)
	$(BIN)/iga eval --run $(DEMO_DIR)/run --cache $(DEMO_DIR)/cache
	@echo "iga demo: metrics in $(DEMO_DIR)/run/eval.json, TensorBoard events in $(DEMO_DIR)/run/tb (pip install tensorboard to view)"

bench: $(VENV)/.stamp-deps
	$(BIN)/python benchmarks/train_throughput.py

clean:
	rm -rf $(VENV) $(DEMO_DIR) .pytest_cache
