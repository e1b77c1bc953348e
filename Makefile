# cstwm-torchrl: the two commands a user needs are `make demo` and `make test`.
# Experiment campaigns (one script per results table, settings at its top) live in recipes/experiments/.
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.cstwm-setup

.PHONY: setup demo test test-slow bench bench-student data data-shipped diagnostics detector vae reactive latents world-model latent-head clearance-data detector-reid \
	clearance-head free-space-head people-space-head detector-track clean

# Idempotent: virtual environment, CPU torch pin (no NVIDIA driver), `pip install -e .[dev,ray]`,
# and Mesa lavapipe from bookworm-backports when SAPIEN finds no Vulkan device.
setup:
	@VENV=$(VENV) bash scripts/setup.sh

# The main job: CST-WM (the shipped cpu checkpoint, CEM at the cpu budget) and the PID tracker on the first two
# held-out apartment test scenes, standard and long-occlusion protocols; prints the tables, writes results/demo (about 10 min; at most 30).
demo: setup
	$(PY) recipes/benchmark.py --preset demo --out results/demo

test: setup
	$(PY) -m pytest -q

test-slow: setup
	$(PY) -m pytest -q -m slow

bench: setup
	$(PY) benchmarks/bench_env.py --out benchmarks/results/bench_env.json
	$(PY) benchmarks/bench_planner.py --out benchmarks/results/bench_planner.json

# The shipped student against its teacher in one run (docs/benchmarks.md): step times at the cpu and robot budgets,
# their agreement on the val data of `make data`, and their paired-intervention rho on the banks of
# `make diagnostics` (both models diagnosed there: recipes/experiments/world_model_scale.sh names them).
bench-student: setup
	OMP_NUM_THREADS=1 $(PY) benchmarks/bench_planner.py --world-model cstwm_torchrl/checkpoints/cstwm_cpu \
	  --student cstwm_torchrl/checkpoints/cstwm_cpu_student --budgets cpu robot \
	  --agreement "--latents vae_cpu --train $(addsuffix /train,$(WM_SETS)) --val $(addsuffix /val,$(WM_SETS))" \
	  --diagnostics results/diagnostics/apartment results/diagnostics/hall --out benchmarks/results/bench_student.json

# The world model's logged data at scale (docs/data.md; hours on one core, resumable: run it again
# after an interruption). Per family: 200 train + 40 val standard episodes, 50 + 10 of each recovery protocol,
# and 40 + 8 standard episodes whose bursts and walks run past the expert's safety rules (near-contact views),
# all under slide semantics and with random-walk segments of the expert's command (drawn independently of the
# target: they break the confounding of action and next evidence); then their latents.
WM_PROTOCOLS := standard short_occlusion long_occlusion out_of_view distractor_crossing
WM_SETS := $(foreach f,apartment hall,$(foreach p,$(WM_PROTOCOLS) walls,data/wm/$(f)_$(p)))
WALK_PROB := 0.02
# DATA_WORKERS: collection processes, one simulator each (the same episodes whatever the count; 2 on two idle cores)
DATA_WORKERS ?= 1
data: setup
	for p in $(WM_PROTOCOLS); do for f in apartment hall; do \
	  if [ $$p = standard ]; then n=200; v=40; else n=50; v=10; fi; \
	  $(PY) recipes/collect.py --family $$f --protocol $$p --walk-prob $(WALK_PROB) --train-episodes $$n \
	    --val-episodes $$v --test-episodes 0 --workers $(DATA_WORKERS) --out data/wm/$${f}_$$p || exit 1; \
	done; done
	for f in apartment hall; do \
	  $(PY) recipes/collect.py --family $$f --raw-bursts --burst-prob 0.15 --walk-prob $(WALK_PROB) --seed-start 200 \
	    --train-episodes 40 --val-episodes 8 --test-episodes 0 --workers $(DATA_WORKERS) --out data/wm/$${f}_walls || exit 1; \
	done
	$(PY) recipes/encode_latents.py --codec cstwm_torchrl/checkpoints/vae_cpu --data $(foreach d,$(WM_SETS),$(d)/train $(d)/val)
	$(VENV)/bin/cstwm data-summary $(addsuffix /train,$(WM_SETS)) --out results/data/wm_train.md
	$(VENV)/bin/cstwm data-summary $(addsuffix /val,$(WM_SETS)) --out results/data/wm_val.md

# The logged data sets the shipped models were trained on (about 25 minutes on 2 cores): per family,
# 30 train + 6 val standard episodes and 20 train + 6 val long-occlusion episodes of the noisy expert, under the
# strict episode semantics they were collected with (a blocked move ends the episode).
data-shipped: setup
	for f in apartment hall; do \
	  $(PY) recipes/collect.py --family $$f --contact stop --train-episodes 30 --val-episodes 6 --test-episodes 0 \
	    --out data/$$f && \
	  $(PY) recipes/collect.py --family $$f --contact stop --protocol long_occlusion --train-episodes 20 \
	    --val-episodes 6 --test-episodes 0 --out data/$${f}_long_occlusion || exit 1; \
	done

TRAIN_SETS := data/apartment/train data/hall/train data/apartment_long_occlusion/train data/hall_long_occlusion/train
VAL_SETS := data/apartment/val data/hall/val data/apartment_long_occlusion/val data/hall_long_occlusion/val

# Retrain the shipped RGB evidence detector (about 3 minutes) and score it on the val scenes.
detector: data-shipped
	$(PY) recipes/train_detector.py --train $(TRAIN_SETS) --val $(VAL_SETS) --epochs 20 \
	  --out cstwm_torchrl/checkpoints/evidence_cnn
	$(PY) recipes/eval_detector.py --detector learned --data $(VAL_SETS) --out results/detector_eval_val.json

# Retrain the shipped cpu VAE (about 25 minutes); `make latents` then precomputes the latents of every data set.
vae: data-shipped
	$(PY) recipes/train_vae.py --train $(TRAIN_SETS) --val $(VAL_SETS) --out cstwm_torchrl/checkpoints/vae_cpu

# Retrain the shipped behaviour-cloned reactive baseline (about 2.5 minutes).
reactive: data-shipped
	OMP_NUM_THREADS=1 $(PY) recipes/train_bc.py --train $(TRAIN_SETS) --val $(VAL_SETS) --out cstwm_torchrl/checkpoints/bc_cpu

latents: setup
	$(PY) recipes/encode_latents.py --codec cstwm_torchrl/checkpoints/vae_cpu --data $(TRAIN_SETS) $(VAL_SETS)

# Train one transition variant at the cpu preset: make world-model VARIANT=no_mask STEPS=4000
# FAMILIES picks the scene families of the training (and val) data, SEED the training seed, RUN the directory;
# STEPS and SEED default to the recipe's own defaults (recipes/train_world_model.py --help), TRAIN_ARGS adds
# other options of the recipe. TRAIN_DATA=wm trains on the data of `make data` (run it first) instead of the shipped
# models' sets: make world-model TRAIN_DATA=wm STEPS=40000 TRAIN_ARGS="--schedule cosine" RUN=runs/wm_full
VARIANT ?= full
STEPS ?=
SEED ?=
TRAIN_ARGS ?=
FAMILIES ?= apartment hall
TRAIN_DATA ?= shipped
RUN ?= runs/cpu_$(VARIANT)
ifeq ($(TRAIN_DATA),wm)
WM_DIRS = $(filter $(foreach f,$(FAMILIES),data/wm/$(f)_%),$(WM_SETS))
WORLD_MODEL_DATA = --train $(addsuffix /train,$(WM_DIRS)) --val $(addsuffix /val,$(WM_DIRS))
WORLD_MODEL_NEEDS = setup
else ifeq ($(TRAIN_DATA),shipped)
WORLD_MODEL_DATA = --train $(filter $(foreach f,$(FAMILIES),data/$(f)/% data/$(f)_long_occlusion/%),$(TRAIN_SETS)) \
	--val $(filter $(foreach f,$(FAMILIES),data/$(f)/% data/$(f)_long_occlusion/%),$(VAL_SETS))
WORLD_MODEL_NEEDS = latents
else
$(error TRAIN_DATA must be shipped or wm, got $(TRAIN_DATA))
endif
world-model: $(WORLD_MODEL_NEEDS)
	$(PY) recipes/train_world_model.py --preset cpu --variant $(VARIANT) --latents vae_cpu $(if $(STEPS),--steps $(STEPS)) $(if $(SEED),--seed $(SEED)) \
	  $(TRAIN_ARGS) $(WORLD_MODEL_DATA) --out $(RUN)

# The mask verdict over training seeds (results/diagnostics/report.md) from the runs of
# recipes/experiments/world_model_scale.sh (STAGE=train first; days on 2 cores): their diagnostics on both families.
diagnostics: setup
	STAGE=diagnose bash recipes/experiments/world_model_scale.sh

# Retrain the shipped latent evidence head (about 6 minutes on one thread): the read-out table of the
# diagnostics, and the planner's read-out of recipes/experiments/latent_head.sh.
latent-head: latents
	OMP_NUM_THREADS=1 $(PY) recipes/train_latent_head.py --latents vae_cpu --train $(TRAIN_SETS) --val $(VAL_SETS) \
	  --out cstwm_torchrl/checkpoints/latent_head_cpu

# The clearance head's data (slide semantics, with the clearance label; about 10 minutes, one worker): per
# family, 20 train + 5 val standard episodes of the noisy expert, and 15 train + 5 val whose bursts run past the
# expert's braking, into walls, furniture and people (raw bursts); then their latents.
CLEARANCE_SETS := $(foreach f,apartment hall,data/evt/$(f) data/evt/$(f)_walls)
clearance-data: setup
	for f in apartment hall; do \
	  $(PY) recipes/collect.py --family $$f --train-episodes 20 --val-episodes 5 --test-episodes 0 --workers 1 \
	    --out data/evt/$$f && \
	  $(PY) recipes/collect.py --family $$f --raw-bursts --burst-prob 0.15 --train-episodes 15 --val-episodes 5 \
	    --test-episodes 0 --workers 1 --out data/evt/$${f}_walls || exit 1; \
	done
	$(PY) recipes/encode_latents.py --codec cstwm_torchrl/checkpoints/vae_cpu \
	  --data $(foreach d,$(CLEARANCE_SETS),$(d)/train $(d)/val)
	$(VENV)/bin/cstwm data-summary $(addsuffix /train,$(CLEARANCE_SETS)) --out results/data/evt_train.md

# Retrain the shipped clearance head (clearance and target offset from a latent, for the tracking objective).
clearance-head: clearance-data
	OMP_NUM_THREADS=1 $(PY) recipes/train_clearance_head.py --latents vae_cpu \
	  --train $(foreach d,$(CLEARANCE_SETS),$(d)/train) --val $(foreach d,$(CLEARANCE_SETS),$(d)/val) \
	  --out cstwm_torchrl/checkpoints/clearance_head_cpu

# Retrain the shipped free-space head (per image column, the distance to the first obstacle; for the seen-obstacle
# term) on the standard and walls sets of `make data`, after their free-space labels from the scene geometry.
FREE_SPACE_SETS := $(foreach f,apartment hall,data/wm/$(f)_standard data/wm/$(f)_walls)
free-space-head: setup
	OMP_NUM_THREADS=1 $(VENV)/bin/cstwm free-space-labels $(foreach d,$(FREE_SPACE_SETS),$(d)/train $(d)/val)
	OMP_NUM_THREADS=1 $(PY) recipes/train_free_space_head.py --latents vae_cpu \
	  --train $(foreach d,$(FREE_SPACE_SETS),$(d)/train) --val $(foreach d,$(FREE_SPACE_SETS),$(d)/val) \
	  --out cstwm_torchrl/checkpoints/free_space_head_cpu

# Retrain the shipped people-space head (per image column, the distance to the first person; for the seen-obstacle
# memory's person points, an objective with people_memory > 0) on the standard, walls and distractor-crossing sets of
# `make data`, after their people-space labels from a replay of each episode.
PEOPLE_SPACE_SETS := $(FREE_SPACE_SETS) $(foreach f,apartment hall,data/wm/$(f)_distractor_crossing)
people-space-head: setup
	OMP_NUM_THREADS=1 $(VENV)/bin/cstwm people-space-labels $(foreach d,$(PEOPLE_SPACE_SETS),$(d)/train $(d)/val)
	OMP_NUM_THREADS=1 $(PY) recipes/train_free_space_head.py --label people_space --latents vae_cpu \
	  --train $(foreach d,$(PEOPLE_SPACE_SETS),$(d)/train) --val $(foreach d,$(PEOPLE_SPACE_SETS),$(d)/val) \
	  --out cstwm_torchrl/checkpoints/people_space_head_cpu

# Retrain the shipped tracking detector ("learned-track": the target's labels, the previous box as a prior).
detector-track: clearance-data
	OMP_NUM_THREADS=1 $(PY) recipes/train_detector.py --prior-box --epochs 20 \
	  --train $(foreach d,$(CLEARANCE_SETS),$(d)/train) --val $(foreach d,$(CLEARANCE_SETS),$(d)/val) \
	  --out cstwm_torchrl/checkpoints/evidence_cnn_track

# Retrain the shipped re-identifying detector ("learned-reid": the target's labels, its description from the first
# view) on the recovery sets of `make data`, where the target leaves the view and people cross it.
REID_SETS := $(foreach f,apartment hall,$(foreach p,long_occlusion short_occlusion out_of_view distractor_crossing,data/wm/$(f)_$(p)))
detector-reid: setup
	OMP_NUM_THREADS=1 $(PY) recipes/train_detector.py --description --epochs 6 \
	  --train $(foreach d,$(REID_SETS),$(d)/train) --val $(foreach f,apartment hall,data/wm/$(f)_standard/val) \
	  --out cstwm_torchrl/checkpoints/evidence_cnn_reid

clean:
	rm -rf $(VENV) results .pytest_cache
