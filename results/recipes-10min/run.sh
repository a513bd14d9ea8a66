#!/usr/bin/env bash
# Issue 18 item 4: the fast recipe against the paper recipe, like for like. Every run gets
# 600 CPU seconds of its own process (the clock other load changes least); both
# arms run the whole budget; the paper arm trains on 1,000,000 examples; three seeds; the
# paper's fully connected activation map (hidden 1000) and the transposed-convolution one.
# One problem after another, two runs at a time, one torch thread each. Resumable: run
# it again and finished runs are kept, unfinished ones resume from their checkpoints.
set -euo pipefail
cd "$(dirname "$0")/../.."
SC=${SC:-sidechannel}
for p in ${PROBLEMS:-2d-block 2d-block-paperbase 2d-indep 2d-indep-paperbase}; do
  nice -n 10 $SC recipes "$p" --arch activation:hidden=1000 --arch activation-deconv --seconds 600 --clock cpu \
    --seeds 0,1,2 --jobs 2 --threads 1 --out "results/recipes-10min/$p" > "results/recipes-10min/$p.log" 2>&1
done
