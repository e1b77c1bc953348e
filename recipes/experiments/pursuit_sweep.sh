#!/usr/bin/env bash
# The val sweep of the planner's memories (docs/planning.md, "Two memories"): results/pursuit_val/report.md. The
# shipped student (cpu-distilled budget) plans with the `tracking` objective and with the pursuit, blocked-motion
# and range terms added as in each setting of SETTINGS, on the same val episodes (standard protocol by default,
# PROTOCOLS for the recovery ones; slide semantics, 100 steps), in float32 and eager (bf16 is fast only on CPUs
# with bf16 matmuls), beside PID and BC;
# the report pairs every setting with `tracking`, PID and BC. Val only: the test episodes are for results/benchmark_evt.
# Needs: `make setup` (run here) and the shipped checkpoints.
# Takes: about 80 s per episode on one core (160 s with two settings at once on 2 cores). Resumable: a rerun
#   skips the episodes already recorded; JOBS settings run at once, one thread each.
source "$(dirname "${BASH_SOURCE[0]}")/common.sh"  # strict mode, no globbing, repository root, PY

OUT=${OUT:-results/pursuit_val}                                   # the record store and report
MODEL=${MODEL:-student=cstwm_torchrl/checkpoints/cstwm_cpu_student@cpu-distilled}  # the planner, without objective
BASE=${BASE:-tracking}                                            # the objective every setting is paired with
SETTINGS=${SETTINGS:-tracking,pursuit_weight=1 tracking,pursuit_weight=1,blocked_weight=1 tracking,pursuit_weight=1,blocked_weight=1,range_weight=1}  # compared with BASE
EPISODES=${EPISODES:-8}                                           # per family and protocol
PROTOCOLS=${PROTOCOLS:-standard}                                  # e.g. "standard long_occlusion"
MAX_STEPS=${MAX_STEPS:-100}                                       # the objective sweep's episode length
JOBS=${JOBS:-2}                                                   # settings planned at once
BASELINES=${BASELINES:-pid bc}                                    # reactive methods run beside them
DETECTOR=${DETECTOR:-learned}                                     # learned-track: results/pursuit_val_track

make setup
label="${MODEL%%=*}@${MODEL##*@}:$BASE"
running=0
for objective in $BASE $SETTINGS; do
  OMP_NUM_THREADS=1 $PY recipes/benchmark.py --preset full --split val --protocols $PROTOCOLS \
    --methods "$MODEL:$objective" --episodes "$EPISODES" --max-steps "$MAX_STEPS" --videos 0 --detector "$DETECTOR" \
    --out "$OUT" &
  running=$((running + 1))
  if [ "$running" -ge "$JOBS" ]; then wait -n; running=$((running - 1)); fi
done
wait
OMP_NUM_THREADS=1 $PY recipes/benchmark.py --preset full --split val --protocols $PROTOCOLS --methods $BASELINES \
  --episodes "$EPISODES" --max-steps "$MAX_STEPS" --videos 0 --detector "$DETECTOR" --out "$OUT"
$PY recipes/benchmark.py --report-only --paired-with "$label" --out "$OUT"
