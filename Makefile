# cstwm-torchrl: the two commands a user needs are `make demo` and `make test`.
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.cstwm-setup

.PHONY: setup demo benchmark benchmark-projected test test-slow bench data detector vae latents world-model ablations transfer seeds reactive latent-head benchmark-latent-head benchmark-compute diagnostics clean

# Idempotent: virtual environment, CPU torch pin (no NVIDIA driver), `pip install -e .[dev]`,
# and Mesa lavapipe from bookworm-backports when SAPIEN finds no Vulkan device.
setup:
	@VENV=$(VENV) bash scripts/setup.sh

# The main job: CST-WM (the shipped cpu checkpoint, CEM at the cpu budget) and the PID tracker on a held-out
# apartment scene, standard and long-occlusion protocols; prints the tables, writes results/demo (about 10 min).
demo: setup
	$(PY) recipes/benchmark.py --preset demo --out results/demo

# The full closed-loop benchmark at the cpu preset (resumable; hours on 2 cores). WM_METHODS adds trained
# transitions planned the same way, e.g. WM_METHODS="nwm=runs/cpu_nwm/best no_mask=runs/cpu_no_mask/best".
# results/benchmark holds the planners as first measured, with the paper's A_valid penalty on samples that
# break the rate limit (PAPER_PLANNER); every target that adds to it keeps that setting.
WM_METHODS ?=
PAPER_PLANNER := --rate-limit penalise
benchmark: setup
	$(PY) recipes/benchmark.py --preset full --methods pid bc expert random cst-wm $(WM_METHODS) $(PAPER_PLANNER) \
	  --out results/benchmark

# The default planner (samples through the platform's rate limiter) in results/benchmark_projected: CEM on the
# simulator itself (sim-cem, the ceiling of this objective and budget; standard and long occlusion), the shipped
# CST-WM and PID (for reference; it does not plan) on every protocol; sim-cem with the paper's penalty on the
# standard episodes of results/benchmark; and training seeds 1 and 2 (last: they need `make seeds`). Hours.
benchmark-projected: setup
	$(PY) recipes/benchmark.py --preset full --methods sim-cem cst-wm pid --protocols standard --out results/benchmark_projected
	$(PY) recipes/benchmark.py --preset full --methods cst-wm pid \
	  --protocols short_occlusion long_occlusion out_of_view distractor_crossing --out results/benchmark_projected
	$(PY) recipes/benchmark.py --preset full --methods sim-cem --protocols long_occlusion --out results/benchmark_projected
	$(PY) recipes/benchmark.py --preset full --methods sim-cem --protocols standard $(PAPER_PLANNER) --out results/benchmark
	$(PY) recipes/benchmark.py --preset full --methods cst-wm.seed1=runs/cpu_full_seed1/best \
	  cst-wm.seed2=runs/cpu_full_seed2/best --protocols standard --out results/benchmark_projected

test: setup
	$(PY) -m pytest -q

test-slow: setup
	$(PY) -m pytest -q -m slow

bench: setup
	$(PY) benchmarks/bench_env.py --out benchmarks/results/bench_env.json
	$(PY) benchmarks/bench_planner.py --out benchmarks/results/bench_planner.json

# The logged data sets the shipped models are trained on (about 25 minutes on 2 cores): per family,
# 30 train + 6 val standard episodes and 20 train + 6 val long-occlusion episodes of the noisy expert.
data: setup
	for f in apartment hall; do \
	  $(PY) recipes/collect.py --family $$f --train-episodes 30 --val-episodes 6 --test-episodes 0 --out data/$$f && \
	  $(PY) recipes/collect.py --family $$f --protocol long_occlusion --train-episodes 20 --val-episodes 6 \
	    --test-episodes 0 --out data/$${f}_long_occlusion || exit 1; \
	done

TRAIN_SETS := data/apartment/train data/hall/train data/apartment_long_occlusion/train data/hall_long_occlusion/train
VAL_SETS := data/apartment/val data/hall/val data/apartment_long_occlusion/val data/hall_long_occlusion/val

# Retrain the shipped RGB evidence detector (about 3 minutes) and score it on the val scenes.
detector: data
	$(PY) recipes/train_detector.py --train $(TRAIN_SETS) --val $(VAL_SETS) --epochs 20 \
	  --out cstwm_torchrl/checkpoints/evidence_cnn
	$(PY) recipes/eval_detector.py --detector learned --data $(VAL_SETS) --out results/detector_eval_val.json

# Retrain the shipped cpu VAE (about 25 minutes) and precompute the latents of every data set.
vae: data
	$(PY) recipes/train_vae.py --train $(TRAIN_SETS) --val $(VAL_SETS) --out cstwm_torchrl/checkpoints/vae_cpu

# Retrain the shipped behaviour-cloned reactive baseline (about 2.5 minutes).
reactive: data
	OMP_NUM_THREADS=1 $(PY) recipes/train_bc.py --train $(TRAIN_SETS) --val $(VAL_SETS) --out cstwm_torchrl/checkpoints/bc_cpu

latents: setup
	$(PY) recipes/encode_latents.py --codec cstwm_torchrl/checkpoints/vae_cpu --data $(TRAIN_SETS) $(VAL_SETS)

# Train one transition variant at the cpu preset: make world-model VARIANT=no_mask STEPS=4000
# FAMILIES picks the scene families of the training (and val) data, SEED the training seed, RUN the directory.
VARIANT ?= full
STEPS ?= 6000
SEED ?= 0
FAMILIES ?= apartment hall
RUN ?= runs/cpu_$(VARIANT)
world-model: latents
	$(PY) recipes/train_world_model.py --preset cpu --variant $(VARIANT) --latents vae_cpu --steps $(STEPS) --seed $(SEED) \
	  --train $(filter $(foreach f,$(FAMILIES),data/$(f)/% data/$(f)_long_occlusion/%),$(TRAIN_SETS)) \
	  --val $(filter $(foreach f,$(FAMILIES),data/$(f)/% data/$(f)_long_occlusion/%),$(VAL_SETS)) --out $(RUN)

# Every ablation of the benchmark tables, one after another at the no_mask budget (4000 steps each; a finished
# one, with its provenance.json, is skipped, a killed one resumes from its last checkpoint), then:
#   make benchmark WM_METHODS="single_branch=runs/cpu_single_branch/best deterministic=runs/cpu_deterministic/best ..."
ABLATIONS := no_mask single_branch deterministic no_distance_loss mask_partial shuffled
ablations: latents
	for v in $(ABLATIONS); do [ -f runs/cpu_$$v/provenance.json ] || $(MAKE) world-model VARIANT=$$v STEPS=4000 || exit 1; done

# Transfer (the paper's EVT-Bench -> Habitat column): the full model trained on the apartment family alone, at the
# shipped model's budget, then planned on the hall test episodes; the report's transfer table sets it beside cst-wm.
transfer: latents
	[ -f runs/cpu_full_apartment/provenance.json ] || $(MAKE) world-model FAMILIES=apartment RUN=runs/cpu_full_apartment
	$(PY) recipes/benchmark.py --preset full --methods transfer_apartment=runs/cpu_full_apartment/best --families hall \
	  $(PAPER_PLANNER) --out results/benchmark

# Training seeds 1 and 2 of the full model (the report's spread over seeds, with the shipped seed 0), benchmarked.
# 4000 steps: the learning rate is constant after a 500-step warm-up, so these are the first 4000 steps of the
# shipped model's 6000-step recipe, and the shipped seed 0 kept its step-3500 checkpoint.
seeds: latents
	for s in 1 2; do [ -f runs/cpu_full_seed$$s/provenance.json ] || $(MAKE) world-model SEED=$$s STEPS=4000 RUN=runs/cpu_full_seed$$s || exit 1; done
	$(PY) recipes/benchmark.py --preset full --methods cst-wm.seed1=runs/cpu_full_seed1/best cst-wm.seed2=runs/cpu_full_seed2/best \
	  $(PAPER_PLANNER) --out results/benchmark

# Retrain the shipped latent evidence head (about 6 minutes on one thread): the read-out table of the
# diagnostics, and the planner's read-out of `make benchmark-latent-head`.
latent-head: latents
	OMP_NUM_THREADS=1 $(PY) recipes/train_latent_head.py --latents vae_cpu --train $(TRAIN_SETS) --val $(VAL_SETS) \
	  --out cstwm_torchrl/checkpoints/latent_head_cpu

# CST-WM planned with the shipped latent head reading the imagined latents instead of its own evidence head
# (the same episodes as `make benchmark`, into the same results/benchmark).
benchmark-latent-head: setup
	$(PY) recipes/benchmark.py --preset full \
	  --methods cst-wm-latent-head=cstwm_torchrl/checkpoints/cstwm_cpu+cstwm_torchrl/checkpoints/latent_head_cpu \
	  $(PAPER_PLANNER) --out results/benchmark

# The shipped CST-WM planned with the `robot` budget (80 denoising passes per step against the cpu
# budget's 24) on the recovery protocols: the report's re-acquisition against planning compute.
benchmark-compute: setup
	$(PY) recipes/benchmark.py --preset full --methods cst-wm@robot \
	  --protocols short_occlusion long_occlusion out_of_view distractor_crossing $(PAPER_PLANNER) --out results/benchmark

# Offline diagnostics of the trained cpu models on paired interventions (recipes/diagnose.py), after
# `make world-model` (the shipped cst-wm), `make world-model VARIANT=no_mask STEPS=4000`, VARIANT=nwm and
# VARIANT=trackvla, VARIANT=single_branch and `make latent-head`; with `make benchmark` run first, also |dE/da| on its closed-loop episodes.
diagnostics: setup
	$(PY) recipes/diagnose.py --models cst-wm=cstwm_torchrl/checkpoints/cstwm_cpu no_mask=runs/cpu_no_mask/best \
	  nwm=runs/cpu_nwm/best trackvla=runs/cpu_trackvla/best single_branch=runs/cpu_single_branch/best \
	  --family apartment --split val --readout-data data/apartment/val data/hall/val --latent-head cstwm_torchrl/checkpoints/latent_head_cpu --closed-loop results/benchmark \
	  --out results/diagnostics_apartment

clean:
	rm -rf $(VENV) results .pytest_cache
