#!/usr/bin/env bash
# Training seeds 1 and 2 of the full model, benchmarked: the "Spread over training seeds" table of
# results/benchmark/report.md (with the shipped seed 0). 4000 steps: the learning rate is constant after a
# 500-step warm-up, so these are the first 4000 steps of the shipped model's 6000-step recipe, and the shipped
# seed 0 kept its step-3500 checkpoint. A finished run (with its provenance.json) is not retrained.
# Needs: `make latents` (run here; it needs `make data-shipped`). benchmark_projected.sh needs these runs.
# Takes: about 85 minutes per seed to train (one thread), then the benchmark episodes of two methods (hours).
source "$(dirname "${BASH_SOURCE[0]}")/common.sh"  # strict mode, no globbing, repository root, PY

STOP_SEMANTICS=${STOP_SEMANTICS:---contact stop}            # the episode semantics of these tables (a blocked move ends the episode)
SEEDS=${SEEDS:-1 2}                                    # training seeds; run k goes to runs/cpu_full_seedk
SEED_STEPS=${SEED_STEPS:-4000}                         # training steps of each
PAPER_PLANNER=${PAPER_PLANNER:---rate-limit penalise}  # the paper's A_valid penalty; everything in results/benchmark keeps it
BENCHMARK_OUT=${BENCHMARK_OUT:-results/benchmark}      # the record store and report

make latents
methods=()
for s in $SEEDS; do
  [ -f "runs/cpu_full_seed$s/provenance.json" ] || make world-model SEED="$s" STEPS="$SEED_STEPS" RUN="runs/cpu_full_seed$s"
  methods+=("cst-wm.seed$s=runs/cpu_full_seed$s/best")
done
$PY recipes/benchmark.py --preset full --methods "${methods[@]}" \
  $PAPER_PLANNER $STOP_SEMANTICS --out "$BENCHMARK_OUT"
