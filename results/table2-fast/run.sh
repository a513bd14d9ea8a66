#!/usr/bin/env bash
# Issue 20 item 4: `reproduce --preset fast` on the seven problems (their calibrated
# paperbase variants where they exist; Col Arm has none), as two chains of one run at a
# time (one torch thread each), the large grids first. Each problem's folder (and its
# `-table1` folder, the best architecture on the Table I network at equal CPU time) is
# self-contained and committed when it finishes. Resumable: run it again and finished
# runs are kept, unfinished ones resume from their checkpoints. The last command rewrites
# table2.md over all seven.
set -euo pipefail
cd "$(dirname "$0")/../.."
SC=${SC:-sidechannel}
OUT=results/table2-fast
chain() {
  for p in "$@"; do
    nice -n 10 $SC reproduce --problems "$p" --preset fast --jobs 1 --threads 1 --no-progress --out "$OUT" > "$OUT/$p.log" 2>&1 || true
  done
}
chain ${CHAIN_A:-col2d-v-paperbase simulation-paperbase col-arm 2d-block-paperbase} &
chain ${CHAIN_B:-3d-block-paperbase col2d-f-paperbase 2d-indep-paperbase} &
wait
nice -n 10 $SC reproduce --problems 2d-block-paperbase,2d-indep-paperbase,3d-block-paperbase,simulation-paperbase,col2d-f-paperbase,col2d-v-paperbase,col-arm \
  --preset fast --jobs 2 --threads 1 --no-progress --out "$OUT" > "$OUT/all.log" 2>&1
