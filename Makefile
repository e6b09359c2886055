# iga-jax: `make test` and `make demo` create .venv themselves (idempotent) and install what they need.
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV   := .venv
BIN    := $(VENV)/bin
PIP    := $(BIN)/python -m pip
# constraints.txt pins the versions CI and the benchmarks were run with.
INSTALL := $(PIP) install -q --disable-pip-version-check -c constraints.txt

.PHONY: test demo lint bench venv clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(PIP) install -q --disable-pip-version-check -U pip "setuptools>=77.0.3,<81" wheel

# One stamp per set of extras: editing pyproject.toml or constraints.txt reinstalls.
# [encoders] brings torch (CPU), transformers, tensorflow + tensorflow-hub and MiniLM: the cache
# builder and its tests need them. setuptools is pinned again because torch would upgrade it.
$(VENV)/.stamp-train: pyproject.toml constraints.txt | $(BIN)/python
	$(INSTALL) -e ".[train,export,encoders,dev]" "setuptools>=77.0.3,<81"
	touch $@

venv: $(VENV)/.stamp-train

test: $(VENV)/.stamp-train
	$(BIN)/python -m pytest -q

lint: $(VENV)/.stamp-train
	$(BIN)/ruff check .

DEMO_DIR    ?= demo_out
DEMO_CONFIG ?= b32
DEMO_ARGS   ?= data.synth_train=384 data.synth_val=64 train.steps=150 train.eval_every=50 train.ckpt_every=50

# For now the demo runs the stages that exist: synthetic cache -> training -> evaluation summary.
demo: $(VENV)/.stamp-train
	@echo "iga demo: config $(DEMO_CONFIG), $(DEMO_ARGS); a few minutes on 2 cores. Output in $(DEMO_DIR)/"
	$(BIN)/iga cache synth --config $(DEMO_CONFIG) --out $(DEMO_DIR)/cache --overwrite $(DEMO_ARGS)
	$(BIN)/iga train --config $(DEMO_CONFIG) --cache $(DEMO_DIR)/cache --workdir $(DEMO_DIR)/run --overwrite $(DEMO_ARGS)
	$(BIN)/iga eval --run $(DEMO_DIR)/run --cache $(DEMO_DIR)/cache
	@echo "iga demo: metrics in $(DEMO_DIR)/run/eval.json, TensorBoard events in $(DEMO_DIR)/run/tb (pip install tensorboard to view)"

bench: $(VENV)/.stamp-train
	$(BIN)/python benchmarks/train_throughput.py

clean:
	rm -rf $(VENV) $(DEMO_DIR) .pytest_cache
