#!/usr/bin/env bash
# The default planner (samples through the platform's rate limiter): results/benchmark_projected/report.md
# (CEM on the simulator itself, sim-cem: the ceiling of this objective and budget, on standard and long occlusion;
# the shipped CST-WM and PID, for reference, on every protocol; training seeds 1 and 2, its spread over seeds),
# and sim-cem with the paper's penalty on the standard episodes of results/benchmark/report.md.
# Needs: `make setup` (run here); the last command needs runs/cpu_full_seed{1,2}: recipes/experiments/seeds.sh.
# Takes: hours on 2 cores. Resumable.
source "$(dirname "${BASH_SOURCE[0]}")/common.sh"  # strict mode, no globbing, repository root, PY

STOP_SEMANTICS=${STOP_SEMANTICS:---contact stop}            # the episode semantics of these tables (a blocked move ends the episode)
PROJECTED_OUT=${PROJECTED_OUT:-results/benchmark_projected}  # this table's record store and report
BENCHMARK_OUT=${BENCHMARK_OUT:-results/benchmark}            # the paper-planner store that sim-cem is added to
PAPER_PLANNER=${PAPER_PLANNER:---rate-limit penalise}        # the paper's A_valid penalty, for the run into BENCHMARK_OUT only
RECOVERY_PROTOCOLS=${RECOVERY_PROTOCOLS:-short_occlusion long_occlusion out_of_view distractor_crossing}  # cst-wm and pid beyond standard
SEED_METHODS=${SEED_METHODS:-cst-wm.seed1=runs/cpu_full_seed1/best cst-wm.seed2=runs/cpu_full_seed2/best}  # from seeds.sh

make setup
$PY recipes/benchmark.py --preset full --methods sim-cem cst-wm pid --protocols standard $STOP_SEMANTICS --out "$PROJECTED_OUT"
$PY recipes/benchmark.py --preset full --methods cst-wm pid \
  --protocols $RECOVERY_PROTOCOLS $STOP_SEMANTICS --out "$PROJECTED_OUT"
$PY recipes/benchmark.py --preset full --methods sim-cem --protocols long_occlusion $STOP_SEMANTICS --out "$PROJECTED_OUT"
$PY recipes/benchmark.py --preset full --methods sim-cem --protocols standard $PAPER_PLANNER $STOP_SEMANTICS --out "$BENCHMARK_OUT"
$PY recipes/benchmark.py --preset full --methods $SEED_METHODS \
  --protocols standard $STOP_SEMANTICS --out "$PROJECTED_OUT"
