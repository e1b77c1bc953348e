#!/usr/bin/env bash
# Trains every ablation of the benchmark tables (the ablation rows of results/benchmark/report.md, the paper's
# tab:extra_ablation_breakdown), one after another at the no_mask budget; a finished one (with its
# provenance.json) is skipped, a killed one resumes from its last checkpoint. Benchmark them afterwards with
#   WM_METHODS="single_branch=runs/cpu_single_branch/best deterministic=runs/cpu_deterministic/best ..." \
#     bash recipes/experiments/benchmark.sh
# Needs: `make latents` (run here; it needs the data sets of `make data-shipped`).
# Takes: about 25 to 60 minutes per ablation on one thread (4000 steps each), several hours in all.
source "$(dirname "${BASH_SOURCE[0]}")/common.sh"  # strict mode, no globbing, repository root, PY

ABLATIONS=${ABLATIONS:-no_mask single_branch deterministic no_distance_loss mask_partial shuffled}  # transition variants
ABLATION_STEPS=${ABLATION_STEPS:-4000}  # training steps of each (the no_mask budget)

make latents
for v in $ABLATIONS; do
  [ -f "runs/cpu_$v/provenance.json" ] || make world-model VARIANT="$v" STEPS="$ABLATION_STEPS"
done
