# Reproduce the paper's Table 1 and Fig. 5b: synth -> train all six archs -> evaluate (+ SGBM).
#
#   make -C examples/paper                       # CPU scale: procedural scenes, tiny nets
#   make -C examples/paper -j2 THREADS=1         # two trainings at a time, one thread each
#   make -C examples/paper seeds SEEDS="1 2"     # the fusion ablations again with other seeds
#   make -C examples/paper table1 SHIPPED="dfd stereo fusion"  # those three: the shipped weights
#   make -C examples/paper camera                # fixed optics instead of random focus/aperture
#   make -C examples/paper camera-seeds SEEDS=1  # ... and its fusion ablations with other seeds
#   make -C examples/paper FT3D=path/to/FlyingThings3D PRESET=paper DEVICE=cuda \
#        SIZE= PATCH=512x256 STEPS= EPOCHS=10 MAX_MINUTES= TRAIN_N=750 TEST_N=160 BATCH=4
#
# Every target is a file written atomically at the end of its step (a synth manifest, a
# training result.json, a table), so an interrupted run continues where it stopped: synth
# skips finished samples and train resumes from last.pt.  To train longer, raise STEPS and
# delete runs/*/result.json (train --resume goes on from the saved step).
SHELL := bash
.SHELLFLAGS := -eu -o pipefail -c
.DELETE_ON_ERROR:
.SUFFIXES:
MAKEFLAGS += --no-builtin-rules

ROOT := $(abspath $(dir $(lastword $(MAKEFILE_LIST)))/../..)
PY ?= $(if $(wildcard $(ROOT)/.venv/bin/python),$(ROOT)/.venv/bin/python,python3)
HDFD ?= PYTHONPATH=$(ROOT) $(PY) -m hdfd_cli -q
OUT ?= $(ROOT)/build/paper
FT3D ?=
PRESET ?= tiny
DEVICE ?= cpu
SIZE ?= 256x128
# Procedural scenes get disparities up to 0.96 x this: 32 px at 256 px width keeps the
# paper's ratio (FlyingThings3D: < 100 px at 960 px).  FT3D frames at/above it are skipped.
MAX_DISPARITY ?= $(if $(strip $(FT3D)),100,32)
PATCH ?= 128x64
TRAIN_N ?= 600
TEST_N ?= 80
STAIRS_N ?= 24
SEED ?= 0
STEPS ?= 9000
EPOCHS ?=
MAX_MINUTES ?=
BATCH ?= 8
# Section 5.2 on harder inputs: the noisy test scenes again with a photon peak of HEAVY_PEAK.
HEAVY_PEAK ?= 100
THREADS ?=
SYNTH_WORKERS ?= 2
FIGURE_ROWS ?= 4
# The grids' layout: tall = one column per triplet, one row per image kind (4 triplets: about
# 1100 px wide, what docs/img shows at its own size); wide = one row per triplet (~2900 px).
FIGURE_LAYOUT ?= tall

ARCHS := dfd stereo fusion fusion-nointer fusion-less fusion-identity
RUNS := $(ARCHS) fusion-clean
DATA := $(OUT)/data
TAB := $(OUT)/tables
FIG := $(OUT)/figures

# The source: FlyingThings3D (paper recipe) or the built-in procedural scenes at SIZE.
ifeq ($(strip $(FT3D)),)
SOURCE := --procedural --size $(SIZE)
else
SOURCE := --root $(FT3D)
endif
SYNTH_PRESET := $(if $(filter paper,$(PRESET)),--preset paper,)
SYNTH := $(HDFD) synth $(SOURCE) $(SYNTH_PRESET) --seed $(SEED) --workers $(SYNTH_WORKERS) \
         --max-disparity $(MAX_DISPARITY)
LENGTH := $(if $(strip $(STEPS)),--steps $(STEPS),--epochs $(EPOCHS)) \
          $(if $(strip $(MAX_MINUTES)),--max-minutes $(MAX_MINUTES),)
THREAD_ENV := $(if $(strip $(THREADS)),OMP_NUM_THREADS=$(THREADS) MKL_NUM_THREADS=$(THREADS),)
TRAIN_BASE := $(THREAD_ENV) $(HDFD) train --preset $(PRESET) --device $(DEVICE) --patch $(PATCH) \
              --batch-size $(BATCH) --workers 0 --val-every 0 --val-limit 8 --save-every 50
TRAIN := $(TRAIN_BASE) $(LENGTH)
EVAL := $(HDFD) evaluate --device $(DEVICE) --format markdown --figure-rows $(FIGURE_ROWS) \
        --figure-layout $(FIGURE_LAYOUT)
# last.pt = the model after the last step (best.pt may be an earlier one chosen on the
# validation images, which are the test split: never used for the tables).
# SHIPPED="dfd stereo fusion": those archs' noisy-set runs are the shipped weights
# (hdfd_cli/pretrained, trained on this recipe at its defaults: models.json) instead of runs
# trained here; every model is labelled by its arch.
SHIPPED ?=
model_of = $(if $(filter $(1),$(SHIPPED)),$(1),$(OUT)/runs/$(1)/last.pt)
ckpt = $(foreach r,$(1),--model $(call model_of,$(r)))
labelled = $(foreach r,$(1),--model $(call model_of,$(r)) --label $(r))
# $(call run_results,ARCHS): the training results the noisy-set tables wait for
run_results = $(foreach r,$(filter-out $(SHIPPED),$(1)),$(OUT)/runs/$(r)/result.json)

.PHONY: all data train tables ship clean-tables
all: tables

data: $(DATA)/noisy/manifest.json $(DATA)/clean/manifest.json $(DATA)/stairs/manifest.json \
      $(DATA)/heavy/manifest.json

$(DATA)/noisy/manifest.json:
	$(SYNTH) --train $(TRAIN_N) --test $(TEST_N) --out $(DATA)/noisy
# The noise-free twin: same seed, same scenes and blur, no Poisson noise.
$(DATA)/clean/manifest.json:
	$(SYNTH) --train $(TRAIN_N) --test $(TEST_N) --no-noise --out $(DATA)/clean
# The noisy test split's scenes and blur (same seed) with a low photon peak for every sample.
$(DATA)/heavy/manifest.json:
	$(SYNTH) --train 0 --test $(TEST_N) --noise-peak $(HEAVY_PEAK) --out $(DATA)/heavy
# Fig. 5b: staircase of horizontal stripes (always procedural, test split only).
$(DATA)/stairs/manifest.json:
	$(HDFD) synth --procedural --size $(or $(SIZE),960x540) --scene-preset staircase-stripes \
	    --train 0 --test $(STAIRS_N) --seed 1 --workers $(SYNTH_WORKERS) \
	    --max-disparity $(MAX_DISPARITY) --out $(DATA)/stairs

train: $(foreach r,$(RUNS),$(OUT)/runs/$(r)/result.json)

$(OUT)/runs/%/result.json: $(DATA)/noisy/manifest.json
	mkdir -p $(@D)
	$(TRAIN) $(DATA)/noisy --arch $* --out $(@D) --resume --json > $@.tmp
	mv $@.tmp $@
# Fusion trained on the clean set (Section 5.2, noise robustness).
$(OUT)/runs/fusion-clean/result.json: $(DATA)/clean/manifest.json
	mkdir -p $(@D)
	$(TRAIN) $(DATA)/clean --arch fusion --out $(@D) --resume --json > $@.tmp
	mv $@.tmp $@

# Seed repeats of the fusion-ablation rows: the same recipe and data with `train --seed N`
# (initial weights, patch order, flips).  One seed change moves a tiny run by more than the
# gaps between the fusion variants, so their order is read from means over seeds.
SEEDS ?= 1
SEED_ARCHS ?= fusion fusion-nointer fusion-less fusion-identity
SEED_RUNS := $(foreach s,$(SEEDS),$(foreach a,$(SEED_ARCHS),$(a).s$(s)))
.PHONY: seeds
seeds: $(TAB)/seeds.md

# Run folder seeds/ARCH.sN: ARCH = $(basename $*), N = $(suffix $*) less ".s".
seed_of = $(patsubst .s%,%,$(suffix $*))
$(OUT)/seeds/%/result.json: $(DATA)/noisy/manifest.json
	mkdir -p $(@D)
	$(TRAIN) $(DATA)/noisy --arch $(basename $*) --seed $(seed_of) --out $(@D) --resume --json > $@.tmp
	mv $@.tmp $@
# $(call seed_results,ROOT): result.json of seed 0 (ROOT/runs) and the repeats (ROOT/seeds)
seed_results = $(foreach r,$(SEED_ARCHS),$(1)/runs/$(r)/result.json) \
               $(foreach r,$(SEED_RUNS),$(1)/seeds/$(r)/result.json)
# $(call seed_report,DATA,ROOT): evaluate those runs' last.pt on DATA's test split, as JSON
seed_report = $(HDFD) evaluate --device $(DEVICE) --format json $(1) \
              $(patsubst %/result.json,--model %/last.pt,$(call seed_results,$(2)))
$(TAB)/seeds.json: $(DATA)/noisy/manifest.json $(call seed_results,$(OUT))
	mkdir -p $(@D)
	$(call seed_report,$(DATA)/noisy,$(OUT)) > $@.tmp
	mv $@.tmp $@
$(TAB)/seeds.md $(TAB)/camera-seeds.md: $(TAB)/%.md: $(TAB)/%.json
	PYTHONPATH=$(ROOT) $(PY) seed_table.py $< > $@.tmp
	mv $@.tmp $@

# Fixed optics ("one camera"): the same scenes with every sample focused at CAMERA_FOCUS px
# and a blur radius of CAMERA_K x |d - focus| px, instead of the paper's focus and aperture
# drawn anew for each sample (which leave blur size alone ambiguous).  `make camera`.
CAMERA_FOCUS ?= 0
CAMERA_K ?= 0.25
CAMERA_ARCHS ?= $(ARCHS)
CAMERA_STEPS ?= 3000
CAMERA_TRAIN := $(TRAIN_BASE) --steps $(CAMERA_STEPS)
CAM := $(OUT)/camera
.PHONY: camera
camera: $(TAB)/camera.md $(TAB)/camera-cues.md

$(CAM)/data/manifest.json:
	$(SYNTH) --train $(TRAIN_N) --test $(TEST_N) --focus-disparity $(CAMERA_FOCUS) \
	    --aperture-k $(CAMERA_K) --out $(@D)
$(CAM)/runs/%/result.json: $(CAM)/data/manifest.json
	mkdir -p $(@D)
	$(CAMERA_TRAIN) $(CAM)/data --arch $* --out $(@D) --resume --json > $@.tmp
	mv $@.tmp $@
$(TAB)/camera.md: $(CAM)/data/manifest.json $(foreach r,$(CAMERA_ARCHS),$(CAM)/runs/$(r)/result.json)
	mkdir -p $(@D) $(FIG)
	$(EVAL) $(CAM)/data $(foreach r,$(CAMERA_ARCHS),--model $(CAM)/runs/$(r)/last.pt) \
	    --baseline sgbm --figure $(FIG)/camera-grid.png > $@.tmp
	mv $@.tmp $@
$(TAB)/camera-cues.md: $(CAM)/data/manifest.json $(foreach r,$(CAMERA_ARCHS),$(CAM)/runs/$(r)/result.json)
	mkdir -p $(@D)
	PYTHONPATH=$(ROOT) $(PY) cue_ablation.py $(CAM)/data \
	    $(foreach r,$(CAMERA_ARCHS),--model $(CAM)/runs/$(r)/last.pt) > $@.tmp
	mv $@.tmp $@

# The fusion ablations on the fixed-optics set again with other seeds: `make camera-seeds`.
.PHONY: camera-seeds
camera-seeds: $(TAB)/camera-seeds.md
$(CAM)/seeds/%/result.json: $(CAM)/data/manifest.json
	mkdir -p $(@D)
	$(CAMERA_TRAIN) $(CAM)/data --arch $(basename $*) --seed $(seed_of) --out $(@D) --resume --json > $@.tmp
	mv $@.tmp $@
$(TAB)/camera-seeds.json: $(CAM)/data/manifest.json $(call seed_results,$(CAM))
	mkdir -p $(@D)
	$(call seed_report,$(CAM)/data,$(CAM)) > $@.tmp
	mv $@.tmp $@

.PHONY: table1 fig5b noise cues
table1: $(TAB)/table1.md
fig5b: $(TAB)/fig5b-stairs.md
noise: $(TAB)/noise-noisy.md $(TAB)/noise-clean.md $(TAB)/noise-heavy.md
cues: $(TAB)/cues.md
tables: $(TAB)/table1.md $(TAB)/fig5b-stairs.md noise cues

# Table 1: all six archs and SGBM on the noisy test split, with a Fig. 4-style grid.
$(TAB)/table1.md: $(DATA)/noisy/manifest.json $(call run_results,$(ARCHS))
	mkdir -p $(@D) $(FIG)
	$(EVAL) $(DATA)/noisy $(call labelled,$(ARCHS)) --baseline sgbm \
	    --figure $(FIG)/table1-grid.png > $@.tmp
	mv $@.tmp $@
# Fig. 5b: staircase stripes, DfD and Fusion against Stereo and SGBM.
$(TAB)/fig5b-stairs.md: $(DATA)/stairs/manifest.json $(call run_results,dfd stereo fusion)
	mkdir -p $(@D) $(FIG)
	$(EVAL) $(DATA)/stairs $(call labelled,dfd stereo fusion) --baseline sgbm \
	    --figure $(FIG)/fig5b-grid.png > $@.tmp
	mv $@.tmp $@
# Which cues the Table 1 networks use: their MAE with the blur or the parallax removed.
$(TAB)/cues.md: $(DATA)/noisy/manifest.json $(call run_results,$(ARCHS))
	mkdir -p $(@D)
	PYTHONPATH=$(ROOT) $(PY) cue_ablation.py $(DATA)/noisy $(call ckpt,$(ARCHS)) > $@.tmp
	mv $@.tmp $@
# Section 5.2: Fusion trained with and without noise, scored on noisy, clean and heavy-noise inputs.
$(TAB)/noise-%.md: $(DATA)/%/manifest.json $(call run_results,fusion fusion-clean)
	mkdir -p $(@D)
	$(EVAL) $(DATA)/$* $(call labelled,fusion fusion-clean) > $@.tmp
	mv $@.tmp $@

# Shipped models: dfd, stereo and fusion re-saved as safetensors into the package, with the
# metrics each reached on the noisy test split (models.json).
PRETRAINED ?= $(ROOT)/hdfd_cli/pretrained
$(TAB)/shipped.json: $(DATA)/noisy/manifest.json $(foreach r,dfd stereo fusion,$(OUT)/runs/$(r)/result.json)
	mkdir -p $(@D)
	$(HDFD) evaluate --device $(DEVICE) --format json $(DATA)/noisy \
	    $(foreach r,dfd stereo fusion,--model $(OUT)/runs/$(r)/last.pt) > $@.tmp
	mv $@.tmp $@
ship: $(TAB)/shipped.json
	PYTHONPATH=$(ROOT) $(PY) ship_models.py --runs $(OUT)/runs --report $< --out $(PRETRAINED)

clean-tables:
	rm -rf $(TAB) $(FIG)
