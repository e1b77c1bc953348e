#!/usr/bin/env bash
# How much of the standard-protocol gap is the detector taking a distractor for the target: the 10 standard test
# episodes of results/benchmark_evt (the same scenes, robot starts and target paths; episode generation draws the
# distractors last) without their two distractors, in results/benchmark_evt_no_distractors, then every method
# there paired with its own records in results/benchmark_evt (`cstwm paired`: paired.md, paired.json).
# The learned detector reads "any humanoid" (as the paper's "humanoid" prompt does), so with distractors in view
# its box may be a distractor's; the paper states that CST-WM keeps no target identity.
# Needs: `make setup` (run here) and the records of results/benchmark_evt (benchmark_evt.sh) for the pairing.
# Takes: minutes for the baselines, about 45 minutes for cst-wm:tracking on one core.
source "$(dirname "${BASH_SOURCE[0]}")/common.sh"  # strict mode, no globbing, repository root, PY

ABLATION_OUT=${ABLATION_OUT:-results/benchmark_evt_no_distractors}  # the record store, report and pairing
REFERENCE=${REFERENCE:-results/benchmark_evt}                # the same episodes with their distractors
METHODS=${METHODS:-expert pid bc cst-wm:tracking}            # the baselines first (minutes), then the planner

make setup
$PY recipes/benchmark.py --preset full --methods $METHODS --protocols standard --num-distractors 0 --videos 0 \
  --out "$ABLATION_OUT"
$PY -m cstwm_torchrl.cli paired "$ABLATION_OUT" "$REFERENCE" --out "$ABLATION_OUT/paired.md"
