#!/usr/bin/env bash
# The re-identifying detector ("learned-reid": the target's labels, the target described by its clothes' colours
# in the episode's first view, so the reading is of the named person and not of the most salient one; beyond
# the paper, whose evidence keeps no target identity) in closed loop: results/benchmark_evt_reid, the methods
# that read a detector on the test episodes of results/benchmark_evt, then every method paired with its own
# records there (`cstwm paired`: paired.md, paired.json). Chosen on val first:
# `DETECTOR=learned-reid OUT=results/pursuit_val_reid BASE="$OBJECTIVE" SETTINGS=" " BASELINES=pid bash
# recipes/experiments/pursuit_sweep.sh`, paired with results/pursuit_val (docs/detectors.md).
# Needs: `make setup` (run here); `make detector-reid` rebuilds the shipped checkpoint (about 20 minutes).
# Takes: minutes for PID on all 50 episodes, about 3-7 minutes per CST-WM episode and 15-42 per sim-cem episode on
#   one core beside one other job. Resumable; start several at once on other methods or cells, they share the
#   directory.
source "$(dirname "${BASH_SOURCE[0]}")/common.sh"  # strict mode, no globbing, repository root, PY

REID_OUT=${REID_OUT:-results/benchmark_evt_reid}           # the record store, report and pairing
REFERENCE=${REFERENCE:-results/benchmark_evt}              # the same episodes read by the plain learned detector
MODEL=student=cstwm_torchrl/checkpoints/cstwm_cpu_student@cpu-distilled
OBJECTIVE=tracking,pursuit_weight=1,blocked_weight=1,range_weight=1,target_scale=0.3,seen_weight=1,unseen_weight=0.5
PEOPLE=$MODEL:$OBJECTIVE,people_memory=1                   # and the people its camera saw (docs/planning.md, val)
PLANNERS=${PLANNERS:-$MODEL:$OBJECTIVE $PEOPLE}            # UNSEEN of benchmark_evt.sh, then PEOPLE
PLANNER_PROTOCOLS=${PLANNER_PROTOCOLS:-standard distractor_crossing long_occlusion short_occlusion out_of_view}
CEILING=${CEILING:-sim-cem:$OBJECTIVE,clearance_weight=2}  # CEM on the simulator, the same objective + privileged clearance
CEILING_PROTOCOLS=${CEILING_PROTOCOLS:-standard}

make setup
OMP_NUM_THREADS=1 $PY recipes/benchmark.py --preset full --methods pid --detector learned-reid --videos 0 --out "$REID_OUT"
OMP_NUM_THREADS=1 $PY recipes/benchmark.py --preset full --methods $PLANNERS --protocols $PLANNER_PROTOCOLS \
  --detector learned-reid --videos 0 --out "$REID_OUT"
OMP_NUM_THREADS=1 $PY recipes/benchmark.py --preset full --methods $CEILING --protocols $CEILING_PROTOCOLS \
  --detector learned-reid --videos 0 --out "$REID_OUT"
$PY -m cstwm_torchrl.cli paired "$REID_OUT" "$REFERENCE" --out "$REID_OUT/paired.md"
