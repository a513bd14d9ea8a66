#!/bin/bash
# The runs behind results/planner (2-core shared Xeon, one thread, nice). Run from the
# repository root; the run folders go to runs/ (git-ignored), then `sidechannel plan`.
# 3D Block and Simulation use smaller networks than Table I: the Table I ones take seconds
# per step on this CPU (Simulation 16 s/step), too slow for a few minutes' budget.
set -e
export OMP_NUM_THREADS=1
sc="nice python -m sidechannel"
$sc train --problem 2d-block-v1 --arch stack --steps 100000 --time-limit 240 --train-size 40000 --test-size 2000 --device cpu --no-progress --out runs/planner__2d-block-v1__stack
$sc train --problem simulation-v1 --arch mixin --spec C5/8-M2-C5/16-M3-F64 --steps 100000 --time-limit 300 --train-size 30000 --test-size 2000 --device cpu --no-progress --out runs/planner__simulation-v1__mixin-small
$sc train --problem 3d-block-v1 --arch mixin --spec C3/16-M2-C4/16-M2-F64 --steps 100000 --time-limit 240 --train-size 30000 --test-size 2000 --device cpu --no-progress --out runs/planner__3d-block-v1__mixin-small
$sc plan runs/planner__2d-block-v1__stack --scenes 200 --device cpu --picture results/planner/2d-block-v1.png --json results/planner/2d-block-v1.json
$sc plan runs/planner__3d-block-v1__mixin-small --scenes 40 --device cpu --picture results/planner/3d-block-v1.png --json results/planner/3d-block-v1.json
$sc plan runs/planner__simulation-v1__mixin-small --scenes 40 --device cpu --picture results/planner/simulation-v1.png --json results/planner/simulation-v1.json
