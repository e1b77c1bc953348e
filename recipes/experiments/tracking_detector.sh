#!/usr/bin/env bash
# The tracking detector ("learned-track": the target's labels, the previous view's box as a prior, so the reading
# keeps to the person followed; beyond the paper, whose evidence keeps no target identity) in closed loop:
# results/benchmark_evt_track, the methods that read a detector on the test episodes of results/benchmark_evt, then
# every method paired with its own records there (`cstwm paired`: paired.md, paired.json).
# Needs: `make setup` (run here); `make detector-track` rebuilds the shipped checkpoint (about 10 minutes).
# Takes: minutes for PID on all 50 episodes, about 45 minutes per 10 CST-WM episodes on one core.
source "$(dirname "${BASH_SOURCE[0]}")/common.sh"  # strict mode, no globbing, repository root, PY

TRACK_OUT=${TRACK_OUT:-results/benchmark_evt_track}       # the record store, report and pairing
REFERENCE=${REFERENCE:-results/benchmark_evt}             # the same episodes read by the plain learned detector
PLANNERS=${PLANNERS:-cst-wm:tracking}                     # the planners, on the standard cells first
PLANNER_PROTOCOLS=${PLANNER_PROTOCOLS:-standard}

make setup
$PY recipes/benchmark.py --preset full --methods pid --detector learned-track --videos 0 --out "$TRACK_OUT"
$PY recipes/benchmark.py --preset full --methods $PLANNERS --protocols $PLANNER_PROTOCOLS --detector learned-track \
  --videos 0 --out "$TRACK_OUT"
$PY -m cstwm_torchrl.cli paired "$TRACK_OUT" "$REFERENCE" --out "$TRACK_OUT/paired.md"
