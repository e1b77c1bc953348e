#!/usr/bin/env bash
# The distilled one-pass student of the shipped cpu CST-WM (issue 24): its training, the shipped checkpoint
# cstwm_torchrl/checkpoints/cstwm_cpu_student, and results/student_val/report.md: the student (the cpu-distilled
# budget, S = 1) beside its teacher (the cpu budget, S = 3) in closed loop on the same val episodes, both planning
# with compiled passes in bf16 (--compile --precision bfloat16), the student paired with the teacher.
# STAGE=precision runs the teacher on the same episodes in float32, eager (results/student_val_fp32), and pairs it
# with its bf16 runs: results/student_val/precision.md (what bf16 and compilation cost in tracking), and the
# student with it: results/student_val/student_vs_fp32_teacher.md (issue 24's test: the fast student against
# today's teacher). Grow both with EPISODES=30 (60 episodes; the val stage runs the student first).
# STAGE=rollout goes on from the trained student with --rollout-steps 4 (its own 4-step rollouts, from its weights)
# into ROLLOUT_RUN, plans it on the same val episodes as the student (as student_rollout4 in VAL_OUT) and pairs
# the two: VAL_OUT/rollout_vs_student.md.
# Needs: `make data` (the student learns from the teacher on its rows) and the shipped checkpoints.
# Takes: about 80 minutes of training on one core (1.2 s per step beside one other job), then about 1.5 min per
#   student episode and 3 per teacher episode (100 steps, one core). Resumable at every stage.
source "$(dirname "${BASH_SOURCE[0]}")/common.sh"  # strict mode, no globbing, repository root, PY

TEACHER=${TEACHER:-cstwm_torchrl/checkpoints/cstwm_cpu}      # the model the student learns to imitate
RUN=${RUN:-runs/student_cstwm_cpu}                           # the training run
SHIPPED=${SHIPPED:-cstwm_torchrl/checkpoints/cstwm_cpu_student}
STEPS=${STEPS:-4000}                                         # distillation steps (batch 64)
VAL_OUT=${VAL_OUT:-results/student_val}                      # the closed-loop comparison
EPISODES=${EPISODES:-8}                                      # val episodes per family (standard protocol)
MAX_STEPS=${MAX_STEPS:-100}                                  # the objective sweep's episode length
FP32_OUT=${FP32_OUT:-results/student_val_fp32}               # the teacher on the same episodes in float32, eager
ROLLOUT_RUN=${ROLLOUT_RUN:-runs/student_rollout4}             # the rollout-trained student (STAGE=rollout)
ROLLOUT_STEPS=${ROLLOUT_STEPS:-1000}                         # its training steps (batch 64, K = 4 imagined steps each)
STAGE=${STAGE:-all}                                          # train, ship, val, precision, rollout or all

if [ "$STAGE" = train ] || [ "$STAGE" = all ]; then
  OMP_NUM_THREADS=1 make world-model TRAIN_DATA=wm STEPS="$STEPS" RUN="$RUN" \
    TRAIN_ARGS="--distill-from $TEACHER --teacher-steps 3"
fi
if [ "$STAGE" = ship ] || [ "$STAGE" = all ]; then
  # the checkpoint with the lowest 8-step evidence MAE on val, with the run's provenance (command, settings, history)
  # (written beside it and moved into place whole; its digests.json seals the weights and the config)
  rm -rf "$SHIPPED.tmp" && mkdir -p "$SHIPPED.tmp" && cp -r "$RUN/best/." "$SHIPPED.tmp/" && cp "$RUN/provenance.json" "$SHIPPED.tmp/"
  rm -rf "$SHIPPED" && mv "$SHIPPED.tmp" "$SHIPPED"
fi
if [ "$STAGE" = val ] || [ "$STAGE" = all ]; then
  OMP_NUM_THREADS=1 $PY recipes/benchmark.py --preset full --split val --protocols standard \
    --methods "student=$SHIPPED@cpu-distilled:tracking" cst-wm:tracking --episodes "$EPISODES" \
    --max-steps "$MAX_STEPS" --videos 0 --compile --precision bfloat16 --paired-with cst-wm:tracking --out "$VAL_OUT"
fi
if [ "$STAGE" = precision ] || [ "$STAGE" = all ]; then
  OMP_NUM_THREADS=1 $PY recipes/benchmark.py --preset full --split val --protocols standard --methods cst-wm:tracking \
    --episodes "$EPISODES" --max-steps "$MAX_STEPS" --videos 0 --out "$FP32_OUT"
  $PY -m cstwm_torchrl.cli paired "$VAL_OUT" "$FP32_OUT" --out "$VAL_OUT/precision.md"
  $PY -m cstwm_torchrl.cli paired "$VAL_OUT" "$FP32_OUT" --pair "student@cpu-distilled:tracking=cst-wm:tracking" \
    --out "$VAL_OUT/student_vs_fp32_teacher.md"
fi
if [ "$STAGE" = rollout ]; then  # not part of all: it starts from the trained student
  OMP_NUM_THREADS=1 make world-model TRAIN_DATA=wm STEPS="$ROLLOUT_STEPS" RUN="$ROLLOUT_RUN" \
    TRAIN_ARGS="--distill-from $TEACHER --teacher-steps 3 --rollout-steps 4 --val-every 250 --init-from $RUN/best"
  for episodes in 8 "$EPISODES"; do  # both families early
    OMP_NUM_THREADS=1 $PY recipes/benchmark.py --preset full --split val --protocols standard \
      --methods "student_rollout4=$ROLLOUT_RUN/best@cpu-distilled:tracking" --episodes "$episodes" \
      --max-steps "$MAX_STEPS" --videos 0 --compile --precision bfloat16 --out "$VAL_OUT"
  done
  $PY -m cstwm_torchrl.cli paired "$VAL_OUT" "$VAL_OUT" \
    --pair "student_rollout4@cpu-distilled:tracking=student@cpu-distilled:tracking" --out "$VAL_OUT/rollout_vs_student.md"
fi
