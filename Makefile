# Both entry points create .venv when it is missing (idempotent: re-running installs nothing new).
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: venv test lint demo bench interop clean

DEMO_STAMP := $(VENV)/.installed-demo
ALL_EXTRAS := dev,data,sim,egocot,train,eval,serve

# pip byte-compiles every file of every package it installs (torch alone: 40 of its 57 s on a 2-core machine), while
# Python compiles what a program imports by itself: the installs skip it, and the targets run with RUN, which lets
# Python keep what it compiled (this workplace sets PYTHONDONTWRITEBYTECODE, under which every process would
# compile its imports again: 23 s instead of 10 s to import the CLI)
PIP := $(BIN)/python -m pip install -q --no-compile
UV := $(BIN)/uv pip install -q --python $(BIN)/python
RUN := env -u PYTHONDONTWRITEBYTECODE

# $(call install,EXTRAS) (comma-separated, from a variable): the venv when missing; torch first, by pip, from the
# local CPU build (pip finds it through this machine's find-links; otherwise a multi-GB CUDA build), with uv; then
# the package with EXTRAS by uv, which keeps that torch (the range admits it) and installs the rest in a few seconds
# where pip took most of a minute (the demo's: 6 s against 54 s, measured on a 2-core machine); then the stamp
define install
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(PIP) torch==2.13.0 uv==0.13.15
	$(UV) -e ".[$(1)]"
	touch $@
endef

$(STAMP): pyproject.toml
	$(call install,$(ALL_EXTRAS))

# the demo needs the simulators alone (with pip: 70 s of installing instead of 120 s; with uv both take ~28 s here)
$(DEMO_STAMP): pyproject.toml
	$(call install,sim)

venv: $(STAMP)

lint: $(STAMP)
	$(BIN)/ruff check src tests benchmarks interop
	$(BIN)/ruff format --check src tests benchmarks interop
	$(RUN) $(BIN)/mypy

test: lint
	$(RUN) $(BIN)/pytest

demo: $(DEMO_STAMP)
	$(RUN) $(BIN)/embodiedgpt demo

bench: $(STAMP)
	$(RUN) $(BIN)/python benchmarks/bench_generate.py
	$(RUN) $(BIN)/python benchmarks/bench_sim.py
	$(RUN) $(BIN)/python benchmarks/bench_train.py
	$(RUN) $(BIN)/python benchmarks/bench_control.py
	$(RUN) $(BIN)/python benchmarks/bench_serve.py

# The round trip through the real lerobot 0.4.4, in an environment of its own (it pins an older torch than ours):
# record here, load / normalise / delete / append there, check what lerobot wrote here again. Not part of CI.
INTEROP := .venv-lerobot
interop: $(STAMP)
	# torchcodec (lerobot's video decoder) needs FFmpeg's shared libraries: Debian 12's, when they are missing
	ldconfig -p | grep -q libavutil || apt-get install -y --no-install-recommends libavutil57 libavcodec59 \
		libavformat59 libavdevice59 libavfilter8 libswscale6 libswresample4
	test -x $(INTEROP)/bin/python || $(PYTHON) -m venv $(INTEROP)
	$(INTEROP)/bin/python -m pip install -q -r interop/requirements-lerobot.txt
	$(INTEROP)/bin/python -m pip install -q --no-deps lerobot==0.4.4
	rm -rf runs/interop
	$(BIN)/embodiedgpt record --suite metaworld --task drawer-open-v3 --episodes 3 --cameras left,right --size 64 \
		--out runs/interop/recorded
	$(INTEROP)/bin/python interop/lerobot_roundtrip.py runs/interop/recorded runs/interop/lerobot
	$(BIN)/embodiedgpt check-dataset runs/interop/lerobot/deleted
	$(BIN)/embodiedgpt check-dataset runs/interop/lerobot/recorded

clean:
	rm -rf $(VENV) $(INTEROP) runs
