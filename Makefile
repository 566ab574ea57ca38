# exaug: every target a user needs, nothing installed by hand.
#   make demo   the whole pipeline on the embedded synthetic worlds
#   make closed-loop  the paper's closed-loop tables (manifests/runs/closed_loop.yaml)
#   make scale  the scale table (data stages per worker count, extrapolated; out/scale/scale.md)
#   make bench  every measured figure: bench.json and the generated docs/figures.md
#   make test   the test suite (what CI runs)
SHELL := /bin/bash
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
EXAUG := $(BIN)/exaug
STAMP := $(VENV)/.installed
RUN ?= manifests/runs/demo.yaml
CAMERA ?=
WORKERS ?= 2

.PHONY: paper paper-front setup test demo closed-loop bench scale gpu-check lint typing-tree shards depth-train clean

setup: $(STAMP)

# The venv is rebuilt when the project's dependencies change.  torch is pinned to
# 2.13.0 (the CPU wheel on this machine's disk); a loose pin would pull a CUDA build.
$(STAMP): pyproject.toml
	@if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then \
	  echo "installing libusb-1.0-0 (needed by open3d)"; \
	  SUDO=$$( [ "$$(id -u)" = 0 ] || echo sudo ); \
	  $$SUDO apt-get update -qq && $$SUDO apt-get install -y -qq libusb-1.0-0 >/dev/null; \
	fi
	@[ -x $(BIN)/python ] || $(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -e '.[dev,ray,lerobot]'  # ray: --executor ray (18 s, ~250 MB in the venv); lerobot: pyarrow
	@$(MAKE) --no-print-directory typing-tree
	@touch $(STAMP)

test: setup
	$(BIN)/python -m pytest

demo: setup
	$(EXAUG) run $(RUN) --workers $(WORKERS)

# The paper's closed-loop experiments (Table I[b], Table II, Fig. 5, new robots) at a scale that
# fits ~20-30 min on 2 cores; ends by printing out/closed-loop/closed_loop/tables/tables.md.
closed-loop: setup
	$(EXAUG) run manifests/runs/closed_loop.yaml --workers $(WORKERS)

# The evidence run: Table I[a], I[c], the conditioning probe and the closed-loop tables (Table I[b],
# Table II, Fig. 5, the new robots),
# 3 training seeds per method, 95 % intervals, at the scale that fits about 3 hours on 2 cores
# (manifests/runs/paper.yaml); then copies tables, plots and provenance to results/paper/.
# A killed run resumes; the stages' own times are summed into results/paper/provenance.json.
# $(call run_and_publish,RUN_MANIFEST,RESULTS_DIR): run it, then publish its tables with the commit,
# the make target and the invocation's wall time
define run_and_publish
@start=$$(date +%s); commit=$$(git rev-parse HEAD 2>/dev/null || echo unknown); \
  $(EXAUG) run $(1) --workers $(WORKERS) && \
  $(EXAUG) results $(1) $(2) --command "make $@" --commit $$commit --wall-s $$(( $$(date +%s) - start ))
endef

paper: setup
	$(call run_and_publish,manifests/runs/paper.yaml,results/paper)

# The both-lenses ablation of the evidence run (manifests/runs/paper_front.yaml: Table I[a] and the
# spherical closed-loop row with GS's front lens only, on make paper's synthesised frames, about
# 30 min); publishes results/paper-front/.
paper-front: setup
	@[ -d out/paper/raw/gs ] || { echo "make paper-front reads make paper's out/paper/raw: run make paper first"; exit 2; }
	$(call run_and_publish,manifests/runs/paper_front.yaml,results/paper-front)

# A new target camera: depth and clouds are reused (cache hits), only render runs.
# The experiments (training, evaluation) are not rerun for it.
shards: setup
	@[ -n "$(CAMERA)" ] || { echo "usage: make shards CAMERA=manifests/cameras/NEW.yaml [RUN=...]"; exit 2; }
	$(EXAUG) run $(RUN) --workers $(WORKERS) --camera $(CAMERA) \
	  --only synth --only ingest --only depth --only clouds --only render --only pictures

# The self-supervised depth model of the embedded default (small network, fixed seed):
# synthesises other worlds of the demo's generators (manifests/runs/depth_train.yaml), then
# trains (about 30 min on 2 cores; a killed run continues, `make clean` starts over); its
# float16 out/depth-train/model.pt replaces the shipped models/depth_demo.pt that make demo
# renders from.
depth-train: setup
	$(EXAUG) run manifests/runs/depth_train.yaml --workers $(WORKERS) --only synth --only ingest
	$(EXAUG) depth-train --preset demo --out out/depth-train \
	  $$( [ -f out/depth-train/checkpoint.pt ] && echo --resume )  # a killed run continues
	mkdir -p models && cp out/depth-train/model.pt models/depth_demo.pt

# Every measured figure: bench.json (each part's bench() next to its code), then docs/figures.md
# generated from it (exaug/figures.py: the CPU, the load, the figures), also when a part failed.
# About 3 min on a quiet 2-core machine; the shard, fidelity and depth-quality parts need a finished
# make demo (else they are listed as skipped).
bench: setup
	$(BIN)/python -m exaug.bench --out bench.json; rc=$$?; \
	  $(BIN)/python -m exaug.figures bench.json --out docs/figures.md && exit $$rc

# The scale table (README, Scaling out): the data stages of manifests/runs/scale.yaml (2240
# frames, 3 cameras) on local Ray with 1 and then 2 workers, per-stage cost and bytes per frame,
# extrapolated to RECON + GS + KITTI dataset by dataset; out/scale/scale.md.  About 5 min on 2
# quiet cores once the worlds exist (`make paper` makes them; else they are synthesised first).
# CLUSTER=1: each worker count N on N separate `ray start` nodes of 1 CPU joined by address.
scale: setup
	$(EXAUG) scale manifests/runs/scale.yaml --out out/scale$(if $(CLUSTER),-cluster) --workers 1 --workers 2 \
	  --executor ray $(if $(CLUSTER),--local-cluster)

# The CUDA paths against the CPU (splat bit for bit, depth inference to a tolerance) and their
# frames/s; on a machine without CUDA it says so and exits 0.
gpu-check: setup
	$(BIN)/python -m exaug.gpu_check --out gpu_check.json

# The type check reads the package by its installed names through a tree of links (the folders
# at the root are exaug.<name>: pyproject.toml [tool.setuptools.package-dir]), laid anew each time.
TYPING := $(VENV)/typing

typing-tree:
	@rm -rf $(TYPING) && mkdir -p $(TYPING)/exaug
	@for f in exaug/*.py; do ln -s ../../../$$f $(TYPING)/exaug/; done
	@for d in $$(sed -n 's/^"exaug\.[a-z_]*" = "\([a-z_]*\)"$$/\1/p' pyproject.toml); do ln -s ../../../$$d $(TYPING)/exaug/$$d; done

lint: setup typing-tree
	$(BIN)/ruff check exaug pipeline stages trainer synth depthnet sim navigation evaluation experiments manifests tests
	$(BIN)/mypy

clean:
	rm -rf out bench.json gpu_check.json
