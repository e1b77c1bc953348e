#!/usr/bin/env bash
# Offline diagnostics of the trained cpu models on paired interventions (recipes/diagnose.py):
# results/diagnostics_apartment/diagnostics.md (and diagnostics.json, fidelity.png).
# Needs: `make setup` (run here); the runs of `make world-model VARIANT=no_mask STEPS=4000`, VARIANT=nwm,
#   VARIANT=trackvla and VARIANT=single_branch (each STEPS=4000); the shipped cst-wm (`make world-model`) and
#   latent head (`make latent-head`); the val data of `make data-shipped`; for |dE/da| on closed-loop episodes,
#   benchmark.sh run first.
# Takes: about 3 minutes per model on one thread at the default size (16 states), five models, plus the
#   intervention banks (made once); banks and finished models are cached, so a rerun only adds what is missing.
source "$(dirname "${BASH_SOURCE[0]}")/common.sh"  # strict mode, no globbing, repository root, PY

DIAGNOSTICS_MODELS=${DIAGNOSTICS_MODELS:-cst-wm=cstwm_torchrl/checkpoints/cstwm_cpu no_mask=runs/cpu_no_mask/best nwm=runs/cpu_nwm/best trackvla=runs/cpu_trackvla/best single_branch=runs/cpu_single_branch/best}  # label=checkpoint
DIAGNOSTICS_FAMILY=${DIAGNOSTICS_FAMILY:-apartment}  # the scene family of the intervention banks
DIAGNOSTICS_SPLIT=${DIAGNOSTICS_SPLIT:-val}          # its split
READOUT_DATA=${READOUT_DATA:-data/apartment/val data/hall/val}  # the data sets of the read-out table
LATENT_HEAD=${LATENT_HEAD:-cstwm_torchrl/checkpoints/latent_head_cpu}  # the separate latent evidence head
CLOSED_LOOP=${CLOSED_LOOP:-results/benchmark}        # benchmark records for |dE/da| on closed-loop episodes
DIAGNOSTICS_OUT=${DIAGNOSTICS_OUT:-results/diagnostics_$DIAGNOSTICS_FAMILY}  # where the banks, caches and report go

make setup
$PY recipes/diagnose.py --models $DIAGNOSTICS_MODELS \
  --family "$DIAGNOSTICS_FAMILY" --split "$DIAGNOSTICS_SPLIT" --readout-data $READOUT_DATA --latent-head "$LATENT_HEAD" --closed-loop "$CLOSED_LOOP" \
  --out "$DIAGNOSTICS_OUT"
