#!/usr/bin/env bash
# CST-WM planned with the shipped latent head reading the imagined latents instead of its own evidence head:
# the cst-wm-latent-head rows of results/benchmark/report.md (the same episodes as benchmark.sh).
# Needs: `make setup` (run here) and the shipped checkpoints (`make latent-head` rebuilds the head).
# Takes: hours on 2 cores (one method on every protocol of the full preset). Resumable.
source "$(dirname "${BASH_SOURCE[0]}")/common.sh"  # strict mode, no globbing, repository root, PY

STOP_SEMANTICS=${STOP_SEMANTICS:---contact stop}            # the episode semantics of these tables (a blocked move ends the episode)
WORLD_MODEL=${WORLD_MODEL:-cstwm_torchrl/checkpoints/cstwm_cpu}  # the transition that imagines
LATENT_HEAD=${LATENT_HEAD:-cstwm_torchrl/checkpoints/latent_head_cpu}  # the head that reads its latents
PAPER_PLANNER=${PAPER_PLANNER:---rate-limit penalise}  # the paper's A_valid penalty; everything in results/benchmark keeps it
BENCHMARK_OUT=${BENCHMARK_OUT:-results/benchmark}      # the record store and report

make setup
$PY recipes/benchmark.py --preset full \
  --methods "cst-wm-latent-head=$WORLD_MODEL+$LATENT_HEAD" \
  $PAPER_PLANNER $STOP_SEMANTICS --out "$BENCHMARK_OUT"
