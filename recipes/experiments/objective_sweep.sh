#!/usr/bin/env bash
# The val sweep that chose the `tracking` objective: results/objective_sweep/report.md. CST-WM (the shipped cpu
# checkpoint, its clearance head reading the imagined latents) with the paper's objective, with the clearance
# term (lambda_clr 2), the centring term (beta_ctr 0.5, the `tracking` preset) and both; then, around
# `tracking`, a heavier scale term (beta_dist 3), alpha at the expert's 1-1.5 m (0.29) and a longer horizon
# (T = 6), and 8 of the 32 candidates drawn around the BC baseline's action (a planner prior, as TD-MPC2's);
# beside PID and BC, on val episodes under EVT-Bench's slide semantics (the task default). Val only: the test
# episodes are for results/benchmark_evt.
# Needs: `make setup` (run here) and the shipped checkpoints (`make clearance-head` rebuilds the head).
# Takes: about 20 minutes per CST-WM setting on one core (4 episodes of 100 steps). Resumable.
source "$(dirname "${BASH_SOURCE[0]}")/common.sh"  # strict mode, no globbing, repository root, PY

SWEEP_OUT=${SWEEP_OUT:-results/objective_sweep}     # the record store and report
SETTINGS=${SETTINGS:-cst-wm cst-wm:paper,clearance_weight=2 cst-wm:tracking cst-wm:tracking,clearance_weight=2
  cst-wm:tracking,scale_weight=3 cst-wm:tracking,target_scale=0.29 cst-wm@cpu,horizon=6:tracking
  cst-wm@cpu,prior_candidates=8:tracking pid bc}
EPISODES=${EPISODES:-2}                             # per family
MAX_STEPS=${MAX_STEPS:-100}                         # shorter than the benchmark's 200: four settings fit an evening

make setup
$PY recipes/benchmark.py --preset full --split val --methods $SETTINGS --protocols standard \
  --episodes "$EPISODES" --max-steps "$MAX_STEPS" --videos 0 --out "$SWEEP_OUT"
