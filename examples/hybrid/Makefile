# The shipped HybridNet (`hdfd_cli/pretrained/hybrid.safetensors`) from zero, and its tables.
#
#   make -C examples/hybrid            # = data train   (about 2.5 h on a 2-core CPU)
#   make -C examples/hybrid MINUTES=40 # one 40-minute slice; run again to continue
#   make -C examples/hybrid eval       # fresh-seed test sets, SGBM, the paper nets -> tables/
#   make -C examples/hybrid ablation   # blur / optics ablations of the trained model
#   make -C examples/hybrid ship       # -> hdfd_cli/pretrained/hybrid.safetensors + models.json
#
# Training data (seeds 101-109, never used for evaluation): procedural scenes over a range of
# sizes (256x128 .. 512x256) and disparity-to-width ratios (0.09 .. 0.2), the four scene
# presets, random optics per sample (focus uniform in the scene's range, largest blur radius
# 3-11 px; recorded in meta.json and given to the network), Poisson noise (peak log-uniform
# 300-3000 photons). Training adds scale and crop augmentation (x0.5 .. x1), vertical flips and
# withholds the optics of 25 % of the samples (so one network serves triplets without optics).
# best.pt is chosen on 30 held-out training triplets, never on a test split.
#
# Two stages: stage 1 trains the network without the SGBM hint (STEPS1, lr 1e-3); stage 2
# starts the full layout from it (`train --init-from`: the layers that gain the hint's inputs
# start with zero weights for them, so step 0 computes what stage 1 did) and trains STEPS2
# more at lr 5e-4. The shipped model is stage 2's last.pt.
#
# Stage 3 ("world", `make stage3`, issue 20) continues the shipped weights (`--init-from`
# hdfd_cli/pretrained/hybrid.safetensors) with real-camera effects on 30 % of the patches
# (`--camera-effects 0.3`: optics stated wrong by up to ±30 % / ±3 px, exposure and gamma
# mismatch, sub-pixel misregistration, blur absent; `hdfd_cli/camera_effects.py`) and two
# Lytro-like small-disparity sets, for STEPS3 steps in slices of MINUTES3 (default 40). It
# accumulates across sessions: its resumable state (weights + Adam moments, ~1.3 MB) is kept
# in examples/hybrid/state/ (`make stage3-save` after a slice; `make stage3` restores it into
# an empty run folder first), and `state/progress.json` sums the steps and hours.
#
# Stage 4 ("photographs", `make stage4`, issue 20 item 4) continues stage 3's weights on the
# same sets plus `world` scenes (photographic textures, a ground plane, weak texture,
# synth --scene-preset world), three of them with small (Lytro-like, <= 16 px) disparities,
# camera effects on 40 % of the patches; its state lives in examples/hybrid/state4/.
# Stage 5 (`make stage5`) continues stage 4's finished weights: a second cosine cycle at half
# the rate, camera effects on 50 % of the patches; its state lives in examples/hybrid/state5/.
#
# Every target is a file written at the end of its step (a synth manifest, result.json, a
# table), so an interrupted make continues; training resumes from last.pt (--resume, exact).
SHELL := bash
.SHELLFLAGS := -eu -o pipefail -c
.DELETE_ON_ERROR:
.SUFFIXES:

ROOT := $(abspath ../..)
PY ?= $(ROOT)/.venv/bin/python
HDFD := $(PY) -m hdfd_cli
OUT ?= $(ROOT)/build/hybrid
DATA := $(OUT)/data
RUN1 := $(OUT)/runs/hybrid-stage1
RUN := $(OUT)/runs/hybrid
TAB := $(OUT)/tables
PRETRAINED ?= $(ROOT)/hdfd_cli/pretrained
SYNTH_WORKERS ?= 2
STEPS1 ?= 5000
STEPS2 ?= 3500
BATCH ?= 4
MINUTES ?=
THREADS ?=

# name:count:size:max-disparity:preset:seed
SETS := fly384-77:300:384x192:77:flying:101 stripes384-77:100:384x192:77:staircase-stripes:102 \
        rep384-77:100:384x192:77:repetitive:103 fly256-32:150:256x128:32:flying:104 \
        fly384-36:150:384x192:36:flying:105 thin384-60:60:384x192:60:thin:106 \
        fly512-100:120:512x256:100:flying:107 stripes512-100:60:512x256:100:staircase-stripes:108 \
        rep512-100:60:512x256:100:repetitive:109
WORLD_SETS := fly256-12:150:256x128:12:flying:110 fly384-16:100:384x192:16:flying:111
PHOTO_SETS := world384-48:300:384x192:48:world:112 world256-16:200:256x128:16:world:113 \
              world512-100:120:512x256:100:world:114
field = $(word $(2),$(subst :, ,$(1)))
# Real trees join the same recipe (random optics recorded in meta.json, noise, the same
# augmentation): make FT3D=path/to/FlyingThings3D MIDDLEBURY=path/to/middlebury-2014
FT3D ?=
MIDDLEBURY ?=
TREE_N ?= 750
TREES := $(if $(FT3D),ft3d:$(FT3D):110) $(if $(MIDDLEBURY),middlebury:$(MIDDLEBURY):111)
SET_NAMES := $(foreach s,$(SETS),$(call field,$(s),1)) $(foreach t,$(TREES),$(call field,$(t),1))
MANIFESTS := $(foreach n,$(SET_NAMES),$(DATA)/$(n)/manifest.json)
WORLD_NAMES := $(SET_NAMES) $(foreach s,$(WORLD_SETS),$(call field,$(s),1))
WORLD_MANIFESTS := $(foreach n,$(WORLD_NAMES),$(DATA)/$(n)/manifest.json)
PHOTO_NAMES := $(WORLD_NAMES) $(foreach s,$(PHOTO_SETS),$(call field,$(s),1))
PHOTO_MANIFESTS := $(foreach n,$(PHOTO_NAMES),$(DATA)/$(n)/manifest.json)

.PHONY: all data train eval ablation ship
all: data train
data: $(MANIFESTS)
train: $(RUN)/result.json

define SET_RULE
$(DATA)/$(call field,$(1),1)/manifest.json:
	$(HDFD) --quiet synth --procedural --train $(call field,$(1),2) --test 0 \
	    --size $(call field,$(1),3) --max-disparity $(call field,$(1),4) \
	    --scene-preset $(call field,$(1),5) --seed $(call field,$(1),6) \
	    --workers $(SYNTH_WORKERS) --out $(DATA)/$(call field,$(1),1) > /dev/null
endef
$(foreach s,$(SETS) $(WORLD_SETS) $(PHOTO_SETS),$(eval $(call SET_RULE,$(s))))

define TREE_RULE
$(DATA)/$(call field,$(1),1)/manifest.json:
	$(HDFD) --quiet synth --root $(call field,$(1),2) --train $(TREE_N) --test 0 \
	    --seed $(call field,$(1),3) --workers $(SYNTH_WORKERS) \
	    --out $(DATA)/$(call field,$(1),1) > /dev/null
endef
$(foreach t,$(TREES),$(eval $(call TREE_RULE,$(t))))

COMMON_ARGS := --arch hybrid --preset base --patch 256x128 --stride 64 --batch-size $(BATCH) \
    --weight-decay 0 --lr-schedule cosine --workers 0 --holdout 30 --val-limit 30 \
    --scale-aug 0.5:1 --save-every 100 $(if $(MINUTES),--max-minutes $(MINUTES))
STAGE1_ARGS := $(COMMON_ARGS) --steps $(STEPS1) --lr 1e-3 --warmup-steps 150 --seed 0 \
    --model-option stereo_hint=false
STAGE2_ARGS := $(COMMON_ARGS) --steps $(STEPS2) --lr 5e-4 --warmup-steps 100 --seed 1 \
    --init-from $(RUN1)/last.pt

# result.json is written only when a run has reached its steps; a slice stops early and the
# next make resumes it.
define TRAIN_RULE
$(1)/result.json: $(3)
	mkdir -p $(dir $(1))
	$(if $(THREADS),OMP_NUM_THREADS=$(THREADS)) $(HDFD) --quiet train \
	    $(foreach n,$(SET_NAMES),$(DATA)/$(n)/train) --out $(1) $(2) \
	    $$(if $$(wildcard $(1)/last.pt),--resume) --json > $(1).partial.json
	$(PY) -c "import json,sys; r=json.load(open('$(1).partial.json')); \
	    sys.exit(0 if r['steps'] >= $(4) else 'run stopped at step %d of $(4); make again to continue' % r['steps'])"
	mv $(1).partial.json $$@
endef
$(eval $(call TRAIN_RULE,$(RUN1),$(STAGE1_ARGS),$(MANIFESTS),$(STEPS1)))
$(eval $(call TRAIN_RULE,$(RUN),$(STAGE2_ARGS),$(MANIFESTS) $(RUN1)/result.json,$(STEPS2)))

# --- stages 3-5: the weights continued on world-like data, in resumable slices -----------
# $(call CONTINUE_RULE,N,RUN,STATE,DATA NAMES,MANIFESTS,ARGS): `make stageN` runs one slice
# (restoring the committed STATE into an empty RUN first), `make stageN-save` copies the run's
# resumable state back to STATE (commit it).
define CONTINUE_RULE
.PHONY: stage$(1) stage$(1)-save
stage$(1): $(5)
	mkdir -p $(2)
	test -f $(2)/last.pt || ! test -f $(3)/last.pt || cp $(3)/last.pt $(3)/config.json $(2)/
	$(if $(THREADS),OMP_NUM_THREADS=$(THREADS)) $(HDFD) --quiet train \
	    $(foreach n,$(4),$(DATA)/$(n)/train) --out $(2) $(6) \
	    $$$$(test -f $(2)/last.pt && echo --resume) --json > $(2).slice.json
stage$(1)-save:
	$(PY) $(ROOT)/examples/hybrid/save_state.py --run $(2) --state $(3)
endef
CONTINUE_ARGS := --arch hybrid --preset base --patch 256x128 --stride 64 --batch-size $(BATCH) \
    --weight-decay 0 --lr-schedule cosine --workers 0 --holdout 30 --val-limit 30 \
    --scale-aug 0.5:1 --save-every 100 --warmup-steps 100 --precision fp32

# Stage 3: the shipped stage-2 weights with real-camera effects on 30 % of the patches.
RUN3 := $(OUT)/runs/hybrid-world
STATE := $(ROOT)/examples/hybrid/state
STEPS3 ?= 20000
MINUTES3 ?= 40
STAGE3_ARGS := $(CONTINUE_ARGS) --steps $(STEPS3) --lr 3e-4 --seed 2 --camera-effects 0.3 \
    --init-from $(PRETRAINED)/hybrid.safetensors --max-minutes $(MINUTES3)
$(eval $(call CONTINUE_RULE,3,$(RUN3),$(STATE),$(WORLD_NAMES),$(WORLD_MANIFESTS),$(STAGE3_ARGS)))

# Stage 4: stage 3's weights on photographic textures too.
RUN4 := $(OUT)/runs/hybrid-photo
STATE4 := $(ROOT)/examples/hybrid/state4
INIT4 ?= $(STATE)/last.pt
STEPS4 ?= 20000
MINUTES4 ?= 40
STAGE4_ARGS := $(CONTINUE_ARGS) --steps $(STEPS4) --lr 2e-4 --seed 4 --camera-effects 0.4 \
    --init-from $(INIT4) --max-minutes $(MINUTES4)
$(eval $(call CONTINUE_RULE,4,$(RUN4),$(STATE4),$(PHOTO_NAMES),$(PHOTO_MANIFESTS),$(STAGE4_ARGS)))

# Stage 5: stage 4's finished weights (step 20000), a second cosine cycle at half its rate on
# the same data, camera effects on half the patches.
RUN5 := $(OUT)/runs/hybrid-photo5
STATE5 := $(ROOT)/examples/hybrid/state5
INIT5 ?= $(STATE4)/last.pt
STEPS5 ?= 20000
MINUTES5 ?= 40
STAGE5_ARGS := $(CONTINUE_ARGS) --steps $(STEPS5) --lr 1e-4 --seed 5 --camera-effects 0.5 \
    --init-from $(INIT5) --max-minutes $(MINUTES5)
$(eval $(call CONTINUE_RULE,5,$(RUN5),$(STATE5),$(PHOTO_NAMES),$(PHOTO_MANIFESTS),$(STAGE5_ARGS)))

# --- evaluation on fresh seeds (never used in training or for choosing best.pt) -----------
# big: the issue's 960x540 set (max disparity 120, seed 3); table1: the CPU-scale Table 1
# test split (examples/paper, seed 0); stripes / repetitive: stereo-ambiguous presets, 480x270.
EVAL_SETS := big:20:960x540:120:flying:3 table1:80:256x128:32:flying:0 \
             stripes:20:480x270:100:staircase-stripes:5 repetitive:20:480x270:100:repetitive:6 \
             thin:20:480x270:100:thin:7
EVAL_NAMES := $(foreach s,$(EVAL_SETS),$(call field,$(s),1))

define EVAL_RULE
$(OUT)/eval/$(call field,$(1),1)/manifest.json:
	$(HDFD) --quiet synth --procedural --train 0 --test $(call field,$(1),2) \
	    --size $(call field,$(1),3) --max-disparity $(call field,$(1),4) \
	    --scene-preset $(call field,$(1),5) --seed $(call field,$(1),6) \
	    --workers $(SYNTH_WORKERS) --out $(OUT)/eval/$(call field,$(1),1) > /dev/null
endef
$(foreach s,$(EVAL_SETS),$(eval $(call EVAL_RULE,$(s))))

MODEL ?= $(RUN)/last.pt
eval: $(foreach n,$(EVAL_NAMES),$(TAB)/$(n).json)
$(TAB)/%.json: $(OUT)/eval/%/manifest.json
	mkdir -p $(TAB)
	$(HDFD) --quiet evaluate $(OUT)/eval/$* --model $(MODEL) --label hybrid --model fusion \
	    --label fusion --model stereo --label stereo --baseline sgbm --format json > $@.tmp
	mv $@.tmp $@

ablation: $(TAB)/ablation.md
$(TAB)/ablation.md: $(foreach n,$(EVAL_NAMES),$(OUT)/eval/$(n)/manifest.json)
	mkdir -p $(TAB)
	$(PY) $(ROOT)/examples/hybrid/ablation.py --model $(MODEL) \
	    $(foreach n,$(EVAL_NAMES),$(OUT)/eval/$(n)) --out $@.tmp
	mv $@.tmp $@

ship: $(RUN)/result.json $(TAB)/big.json $(TAB)/table1.json
	$(PY) $(ROOT)/examples/hybrid/ship_hybrid.py --run $(RUN) --tables $(TAB) \
	    --out $(PRETRAINED)
