#!/usr/bin/env bash
# The world models trained at scale in closed loop on val (issue 23, item 4): each run of
# recipes/experiments/world_model_scale.sh named in RUNS plans with the tracking objective on the val standard
# episodes of results/student_val_fp32 (the same seeds, length and float32 eager planning), into
# results/world_model_val, and is paired with the shipped CST-WM's records there: results/world_model_val/paired.md.
# The shipped checkpoint is replaced only by a run whose paired TR interval lies above 0.
# Needs: the runs (world_model_scale.sh, STAGE=train) and results/student_val_fp32 (student.sh, STAGE=precision).
# Takes: about 4 minutes per 100-step episode on one core (a teacher at the cpu budget, float32); resumable.
source "$(dirname "${BASH_SOURCE[0]}")/common.sh"  # strict mode, no globbing, repository root, PY

RUNS=${RUNS:-full_c4_s0}                    # runs/wm_NAME of world_model_scale.sh
EPISODES=${EPISODES:-30}                    # val episodes per family (standard protocol)
FIRST=${FIRST:-8}                           # episodes per family of a first round (both families early)
MAX_STEPS=${MAX_STEPS:-100}                 # the episode length of results/student_val_fp32
OUT=${OUT:-results/world_model_val}
REFERENCE=${REFERENCE:-results/student_val_fp32}  # the shipped CST-WM (cst-wm:tracking) on the same episodes

pairs=""
for name in $RUNS; do
  for episodes in $FIRST $EPISODES; do
    OMP_NUM_THREADS=1 $PY recipes/benchmark.py --preset full --split val --protocols standard \
      --methods "$name=runs/wm_$name/best:tracking" --episodes "$episodes" --max-steps "$MAX_STEPS" --videos 0 \
      --out "$OUT"
  done
  pairs="$pairs $name:tracking=cst-wm:tracking"
done
$PY -m cstwm_torchrl.cli paired "$OUT" "$REFERENCE" --pair $pairs --out "$OUT/paired.md"
