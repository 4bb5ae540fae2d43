# wnm3d: the curriculum as restartable file targets; `make help` lists them.
# Every target is a file its step writes last (a dataset's meta/info.json, a checkpoint's
# final/config.json, a result's metrics.json), so an interrupted chain reruns only what is missing.
SHELL := bash
.SHELLFLAGS := -eu -o pipefail -c
.DELETE_ON_ERROR:
.SECONDARY:
MAKEFLAGS += --no-builtin-rules

PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
WNM3D := $(BIN)/wnm3d
RECIPE ?= smoke
VARIANT ?= 3d
SEED ?= 1140
WORKERS ?= 2

RUN := runs/$(RECIPE)
DATA := $(RUN)/data
CKPT := $(RUN)/ckpt
RES := $(RUN)/results
R := --recipe $(RECIPE)

.PHONY: help setup test bench stage1 stage2 eval baselines curriculum clean-run

help: ## List the targets with one line each
	@grep -E '^[a-zA-Z0-9_-]+:.*## ' $(MAKEFILE_LIST) | sed -E 's/^([^:]+):.*## (.*)/\1\t\2/' | expand -t 14

$(WNM3D): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[test]'
	@touch $@

setup: $(WNM3D) ## Create .venv/ and install wnm3d with its test extras

test: $(WNM3D) ## Run the test suite (sets up first if needed)
	$(BIN)/pytest

bench: $(WNM3D) ## Print the benchmark figures (rendering, planning, model throughput)
	$(WNM3D) bench render --resolution 64x128 --batch 64 --json
	$(WNM3D) bench render --resolution 160x320 --batch 64 --json
	$(WNM3D) bench expert --json
	$(BIN)/python benchmarks/bench_model.py

# ---- data and frozen encoders (shared by both variants) ----------------------------------------

$(DATA)/astar/meta/info.json: | $(WNM3D)
	$(WNM3D) collect-astar $(R) --out $(DATA)/astar --workers $(WORKERS)

$(CKPT)/vae/final/config.json: $(DATA)/astar/meta/info.json
	$(WNM3D) pretrain-vae $(R) --data $(DATA)/astar --out $(CKPT)/vae

$(CKPT)/geometry/final/config.json: $(DATA)/astar/meta/info.json
	$(WNM3D) pretrain-geo $(R) --data $(DATA)/astar --out $(CKPT)/geometry

# ---- Stage I and II per variant -----------------------------------------------------------------

$(CKPT)/%/stage1/final/config.json: $(DATA)/astar/meta/info.json $(CKPT)/vae/final/config.json $(CKPT)/geometry/final/config.json
	$(WNM3D) sft $(R) --variant $* --data $(DATA)/astar --out $(CKPT)/$*/stage1 --vae $(CKPT)/vae --geometry $(CKPT)/geometry

$(DATA)/%/dagger1/meta/info.json: $(CKPT)/%/stage1/final/config.json
	$(WNM3D) dagger-collect $(R) --policy $(CKPT)/$*/stage1 --out $(DATA)/$*/dagger1 --workers $(WORKERS)

$(CKPT)/%/stage2/final/config.json: $(CKPT)/%/stage1/final/config.json $(DATA)/%/dagger1/meta/info.json
	$(WNM3D) sft $(R) --variant $* --init $(CKPT)/$*/stage1 --data $(DATA)/$*/dagger1 --out $(CKPT)/$*/stage2

# ---- closed-loop evaluation: results/<variant>/<stage>/<split>/metrics.json ----------------------

.SECONDEXPANSION:
$(RES)/%/metrics.json: $$(CKPT)/$$(word 1,$$(subst /, ,$$*))/$$(word 2,$$(subst /, ,$$*))/final/config.json
	$(WNM3D) evaluate $(R) --policy $(CKPT)/$(word 1,$(subst /, ,$*))/$(word 2,$(subst /, ,$*)) \
		--split $(word 3,$(subst /, ,$*)) --seed $(SEED) --out $(RES)/$*

$(RES)/baselines/%/metrics.json: | $(WNM3D)
	$(WNM3D) evaluate $(R) --agent $(word 1,$(subst /, ,$*)) --split $(word 2,$(subst /, ,$*)) --seed $(SEED) --out $(RES)/baselines/$*

SPLITS := seen unseen
stage1: $(foreach s,$(SPLITS),$(RES)/$(VARIANT)/stage1/$(s)/metrics.json) ## Stage I (A* SFT) for VARIANT and its seen/unseen metrics
stage2: $(foreach s,$(SPLITS),$(RES)/$(VARIANT)/stage2/$(s)/metrics.json) ## Stage II (DAgger SFT) for VARIANT and its seen/unseen metrics
baselines: $(foreach a,oracle forward random,$(foreach s,$(SPLITS),$(RES)/baselines/$(a)/$(s)/metrics.json)) ## The oracle, forward and random agents on both splits
eval: stage2 baselines ## Every metrics file built so far for VARIANT (Stage II and the baselines)
curriculum: ## The whole chain on RECIPE for both variants (bootstraps the virtualenv)
	$(MAKE) setup
	$(MAKE) baselines
	$(MAKE) stage2 VARIANT=3d
	$(MAKE) stage2 VARIANT=2d

clean-run: ## Delete runs/$(RECIPE)/ (asks nothing: the whole run folder goes)
	rm -rf $(RUN)
