# Two entry points (see README): `make demo` runs the main job on shipped defaults,
# `make test` sets everything up and runs lint + the test suite.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-$(shell cat pyproject.toml | cksum | cut -d' ' -f1)
export MUJOCO_GL ?= egl
export PYOPENGL_PLATFORM ?= egl

.PHONY: setup demo test lint bench results results-from-scratch results-scripted clean

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	# torch first and exactly pinned: the CPU build; never a CUDA build.
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -e '.[dev]'
	rm -f $(VENV)/.installed-*
	touch $(STAMP)

setup: $(STAMP)

demo: setup
	$(VENV)/bin/commnav scenes build
	$(VENV)/bin/commnav eval --policy explorer --episodes 400 --workers 2 --out runs/eval/explorer
	# The best communicating policies beside their masked-message twins (docs/results/comm_pays.md): the
	# scripted asker, and its learned student (DAgger then PPO; the twin is evaluated blind, as trained).
	$(VENV)/bin/commnav eval --policy asker --episodes 400 --workers 2 --out runs/eval/asker
	$(VENV)/bin/commnav eval --policy asker-masked --episodes 400 --workers 2 --out runs/eval/asker-masked
	$(VENV)/bin/commnav eval --policy policies/checkpoints/ddppo-int.pt --episodes 400 --workers 2 --out runs/eval/ddppo-int
	$(VENV)/bin/commnav eval --policy policies/checkpoints/ddppo-int-masked.pt --episodes 400 --workers 2 --out runs/eval/ddppo-int-masked
	$(VENV)/bin/commnav report runs/eval/explorer runs/eval/asker runs/eval/asker-masked runs/eval/ddppo-int runs/eval/ddppo-int-masked --out runs/report
	$(VENV)/bin/commnav compare runs/eval/asker runs/eval/asker-masked --out runs/report/message_effect_asker
	$(VENV)/bin/commnav compare runs/eval/ddppo-int runs/eval/ddppo-int-masked --out runs/report/message_effect_ddppo-int

lint: setup
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

test: setup
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(PY) -m pytest -n 2 tests

bench: setup
	$(VENV)/bin/commnav bench geodesic
	$(VENV)/bin/commnav bench env

# The tables of docs/results/RESULTS.md regenerated from the committed per-episode files (seconds), by
# the manifest docs/results/results.toml (docs/RESULTS_TOOL.md).
results: setup
	$(VENV)/bin/commnav results

# Every run of the manifest from scratch (its commands, in order: hours), then the tables.
results-from-scratch: setup
	mkdir -p runs
	$(VENV)/bin/commnav results --print-commands > runs/results_commands.sh
	PATH="$(abspath $(VENV))/bin:$$PATH" bash -e runs/results_commands.sh
	$(VENV)/bin/commnav results

# The first numbers (docs/results/scripted.md): 4 scripted policies x (2 humans; 3 humans at full and
# half speed) on the 400 test episodes, then the paper-style report.
SCRIPTED_POLICIES := oracle explorer explorer-comm random
results-scripted: setup
	$(VENV)/bin/commnav scenes build
	for p in $(SCRIPTED_POLICIES); do \
	  $(VENV)/bin/commnav eval --policy $$p --episodes 400 --workers 2 --out runs/scripted/$$p-h2 || exit 1; \
	  $(VENV)/bin/commnav eval --policy $$p --episodes 400 --workers 2 --num-humans 3 --out runs/scripted/$$p-h3 || exit 1; \
	  $(VENV)/bin/commnav eval --policy $$p --episodes 400 --workers 2 --num-humans 3 --human-speed 0.5 --out runs/scripted/$$p-h3-half || exit 1; \
	done
	for m in x_h x_t x_l x_d x_p x_p20 x_p50; do \
	  $(VENV)/bin/commnav eval --policy explorer-comm --episodes 400 --workers 2 --mask $$m --out runs/masks/explorer-comm-no-$$m || exit 1; \
	done
	$(VENV)/bin/commnav report runs/scripted/* --out docs/results/scripted
	$(VENV)/bin/commnav report runs/scripted/explorer-comm-h2 runs/masks/* --out runs/report_masks

clean:
	rm -rf $(VENV) data
