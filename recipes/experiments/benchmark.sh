#!/usr/bin/env bash
# The full closed-loop benchmark at the cpu preset: results/benchmark/report.md (headline, standard tracking =
# the paper's tab:main_quantitative, recovery = tab:reacquisition, all protocols pooled = tab:extra_ablation_breakdown).
# Needs: `make setup` (run here) and the shipped checkpoints; each WM_METHODS entry needs its training run,
#   e.g. `make world-model VARIANT=nwm STEPS=4000` or recipes/experiments/ablations.sh.
# Takes: hours on 2 cores. Resumable: an episode whose record exists is not rerun.
#   WM_METHODS="nwm=runs/cpu_nwm/best no_mask=runs/cpu_no_mask/best" bash recipes/experiments/benchmark.sh
source "$(dirname "${BASH_SOURCE[0]}")/common.sh"  # strict mode, no globbing, repository root, PY

STOP_SEMANTICS=${STOP_SEMANTICS:---contact stop}            # the episode semantics of these tables (a blocked move ends the episode)
BASE_METHODS=${BASE_METHODS:-pid bc expert random cst-wm}  # the methods every run of this table has
WM_METHODS=${WM_METHODS:-}                                 # trained transitions planned the same way (label=run/best ...)
PAPER_PLANNER=${PAPER_PLANNER:---rate-limit penalise}      # the paper's A_valid penalty; everything in results/benchmark keeps it
BENCHMARK_OUT=${BENCHMARK_OUT:-results/benchmark}          # the record store and report

make setup
$PY recipes/benchmark.py --preset full --methods $BASE_METHODS $WM_METHODS $PAPER_PLANNER $STOP_SEMANTICS \
  --out "$BENCHMARK_OUT"
