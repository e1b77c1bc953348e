#!/usr/bin/env bash
# The world model at ten times the data, and the mask verdict over training seeds (issue 23):
# runs/wm_VARIANT_cCONTEXT_sSEED (full, w/o masking and the adapted NWM, three seeds each, the same budget and
# recipe: --imagined-context CONTEXT, half of each batch learning from 1..CONTEXT - 1 steps it imagined), the
# diagnostics of every run on a 64-state paired-intervention bank per family (results/diagnostics/FAMILY),
# and the verdict table results/diagnostics/report.md (recipes/mask_verdict.py).
# Needs: `make data` (the data and its latents). The shipped cst-wm and its student are diagnosed beside the runs.
# Takes: about 5 hours per run on one thread at CONTEXT=1 (the lost runs/wm_full_s0: 13,000 steps in 4.05 hours,
#   1.1 s per step beside one other job) and about 1.7 times that at CONTEXT=4 (the imagined steps of half the
#   batch), so days for the nine runs, or half that with two instances on two cores, one per VARIANTS; the banks
#   and the diagnostics (about 3 minutes per model at 16 states on one thread) grow with the 64 states per family.
#   Resumable at every stage: a killed training resumes from its last validation, banks and finished models are
#   cached. Seeds run in order, every variant of a seed before the next seed, so one seed of each comes first.
source "$(dirname "${BASH_SOURCE[0]}")/common.sh"  # strict mode, no globbing, repository root, PY

VARIANTS=${VARIANTS:-full no_mask nwm}           # the transition variants (the verdict compares full with the others)
SEEDS=${SEEDS:-0 1 2}                            # training seeds
STEPS=${STEPS:-16000}                            # the budget of every run (steps of batch 64)
SCHEDULE=${SCHEDULE:-cosine}                     # the learning-rate schedule of recipes/train_world_model.py
CONTEXT=${CONTEXT:-4}                            # --imagined-context (1: logged inputs only, the paper's training)
BANK=${BANK:---episodes 16 --states-per-episode 4}  # 64 val states per family
DIAGNOSTICS_OUT=${DIAGNOSTICS_OUT:-results/diagnostics}
STAGE=${STAGE:-all}                              # train, diagnose or all

if [ "$STAGE" != diagnose ]; then
  for seed in $SEEDS; do
    for variant in $VARIANTS; do
      OMP_NUM_THREADS=1 make world-model TRAIN_DATA=wm VARIANT="$variant" SEED="$seed" STEPS="$STEPS" \
        TRAIN_ARGS="--schedule $SCHEDULE --imagined-context $CONTEXT" RUN="runs/wm_${variant}_c${CONTEXT}_s${seed}"
    done
  done
fi
[ "$STAGE" = train ] && exit 0

models="cst-wm=cstwm_torchrl/checkpoints/cstwm_cpu student=cstwm_torchrl/checkpoints/cstwm_cpu_student"
for seed in $SEEDS; do
  for variant in $VARIANTS; do
    models="$models ${variant}_c${CONTEXT}_s${seed}=runs/wm_${variant}_c${CONTEXT}_s${seed}/best"
  done
done
for family in apartment hall; do
  OMP_NUM_THREADS=1 $PY recipes/diagnose.py --models $models --family "$family" --split val $BANK \
    --out "$DIAGNOSTICS_OUT/$family"
done
against=""
for variant in $VARIANTS; do [ "$variant" = full ] || against="$against ${variant}_c${CONTEXT}"; done
$PY recipes/mask_verdict.py --diagnostics "$DIAGNOSTICS_OUT/apartment" "$DIAGNOSTICS_OUT/hall" --full "full_c${CONTEXT}" \
  --against $against --out "$DIAGNOSTICS_OUT"
