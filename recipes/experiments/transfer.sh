#!/usr/bin/env bash
# Transfer (the paper's EVT-Bench -> Habitat column): the transfer table of results/benchmark/report.md. The full
# model trained on the apartment family alone, at the shipped model's budget (skipped when its provenance.json
# exists), then planned on the hall test episodes; the report sets it beside cst-wm.
# Needs: `make latents` (run here; it needs `make data-shipped`). Best after benchmark.sh, whose cst-wm rows it sits beside.
# Takes: about an hour to train (6000 steps, one thread), then the 25 hall episodes of one method.
source "$(dirname "${BASH_SOURCE[0]}")/common.sh"  # strict mode, no globbing, repository root, PY

STOP_SEMANTICS=${STOP_SEMANTICS:---contact stop}            # the episode semantics of these tables (a blocked move ends the episode)
TRAIN_FAMILY=${TRAIN_FAMILY:-apartment}                    # the one scene family it is trained on
TRANSFER_RUN=${TRANSFER_RUN:-runs/cpu_full_$TRAIN_FAMILY}  # its training run
TEST_FAMILIES=${TEST_FAMILIES:-hall}                       # the unseen families it is planned on
PAPER_PLANNER=${PAPER_PLANNER:---rate-limit penalise}      # the paper's A_valid penalty; everything in results/benchmark keeps it
BENCHMARK_OUT=${BENCHMARK_OUT:-results/benchmark}          # the record store and report

make latents
[ -f "$TRANSFER_RUN/provenance.json" ] || make world-model FAMILIES="$TRAIN_FAMILY" RUN="$TRANSFER_RUN"
$PY recipes/benchmark.py --preset full --methods "transfer_$TRAIN_FAMILY=$TRANSFER_RUN/best" --families $TEST_FAMILIES \
  $PAPER_PLANNER $STOP_SEMANTICS --out "$BENCHMARK_OUT"
