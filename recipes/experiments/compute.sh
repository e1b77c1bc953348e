#!/usr/bin/env bash
# The shipped CST-WM planned with the `robot` budget (80 denoising passes per step against the cpu budget's 24)
# on the recovery protocols: the "Re-acquisition against planning compute" table of results/benchmark/report.md
# (the data of the paper's fig:runtime_pareto), beside the cpu-budget cst-wm of benchmark.sh.
# Needs: `make setup` (run here); best after benchmark.sh.
# Takes: hours on 2 cores (40 recovery-protocol episodes at about 3x the cpu budget's planning cost). Resumable.
source "$(dirname "${BASH_SOURCE[0]}")/common.sh"  # strict mode, no globbing, repository root, PY

STOP_SEMANTICS=${STOP_SEMANTICS:---contact stop}            # the episode semantics of these tables (a blocked move ends the episode)
COMPUTE_METHOD=${COMPUTE_METHOD:-cst-wm@robot}         # the shipped cst-wm at the robot planner budget
PROTOCOLS=${PROTOCOLS:-short_occlusion long_occlusion out_of_view distractor_crossing}  # the recovery protocols
PAPER_PLANNER=${PAPER_PLANNER:---rate-limit penalise}  # the paper's A_valid penalty; everything in results/benchmark keeps it
BENCHMARK_OUT=${BENCHMARK_OUT:-results/benchmark}      # the record store and report

make setup
$PY recipes/benchmark.py --preset full --methods "$COMPUTE_METHOD" \
  --protocols $PROTOCOLS $PAPER_PLANNER $STOP_SEMANTICS --out "$BENCHMARK_OUT"
