#!/usr/bin/env bash
# The closed-loop benchmark under EVT-Bench's episode semantics (the task default, contact="slide": the robot
# slides along obstacles, an episode ends within 0.5 m of the target, when the target is lost, or at the step
# limit): results/benchmark_evt/report.md, on the 50 test episodes (5 protocols x 2 families x 5).
# The non-planning methods first (minutes), then CST-WM with the tracking objective (its clearance head reading
# the imagined latents) and with the paper's, and the shipped student with the planner's memories and the range
# term, without and with the target belief's velocity, at a nearer following distance, with the seen-obstacle
# memory too, and with the seen free space too (the val sweeps' best, docs/planning.md), on the standard
# and long-occlusion cells, then CEM on the
# simulator with the tracking objective (privileged clearance: the ceiling), then everything on the rest.
# Needs: `make setup` (run here); the adapted NWM and w/o masking need their runs (WM_METHODS).
# Takes: minutes for the first command; about 9 minutes per CST-WM episode and 18 per sim-cem episode on one
# core after that. Resumable; start several at once on other methods or cells, they share the directory.
source "$(dirname "${BASH_SOURCE[0]}")/common.sh"  # strict mode, no globbing, repository root, PY

EVT_OUT=${EVT_OUT:-results/benchmark_evt}                    # the record store and report
BASE_METHODS=${BASE_METHODS:-expert pid bc random}           # the methods that do not plan
MEMORY=student=cstwm_torchrl/checkpoints/cstwm_cpu_student@cpu-distilled:tracking,pursuit_weight=1,blocked_weight=1,range_weight=1
VELOCITY=$MEMORY,belief_velocity_window=2
NEAR=$MEMORY,target_scale=0.3                                # the range term at alpha 0.3 (r* = 1.30 m)
SEEN=$NEAR,seen_weight=1                                     # and the obstacles the camera saw (free-space head)
UNSEEN=$SEEN,unseen_weight=0.5                               # and the space it saw free (the same head)
PLANNERS=${PLANNERS:-cst-wm:tracking cst-wm $MEMORY $VELOCITY $NEAR $SEEN $UNSEEN}  # CST-WM: tracking, paper's, memories + range (+ velocity, nearer, seen obstacles, seen free space)
CEILING=${CEILING:-sim-cem:tracking,clearance_weight=2}      # CEM on the simulator, privileged clearance and centring
WM_METHODS=${WM_METHODS:-}                                   # e.g. "nwm=runs/cpu_nwm/best:tracking no_mask=runs/cpu_no_mask/best:tracking"
FIRST_PROTOCOLS=${FIRST_PROTOCOLS:-standard long_occlusion}  # the planners' cells run first

make setup
$PY recipes/benchmark.py --preset full --methods $BASE_METHODS --out "$EVT_OUT"
$PY recipes/benchmark.py --preset full --methods $PLANNERS $WM_METHODS --protocols $FIRST_PROTOCOLS --out "$EVT_OUT"
$PY recipes/benchmark.py --preset full --methods $CEILING --protocols standard --out "$EVT_OUT"
$PY recipes/benchmark.py --preset full --methods $PLANNERS $WM_METHODS $CEILING --out "$EVT_OUT"
