#!/usr/bin/env bash
# `reproduce --preset long` on Table II's seven problems (their calibrated paperbase
# variants where they exist; Col Arm has none), one problem at a time, two runs at once
# with one torch thread each, the large grids first (their cells decide the targets).
# Every run of a problem gets the same CPU seconds (1,800 on the large grids, 3,600 on
# Col Arm, 600 on 20x20). Each problem's folder (and its `-table1` folder: the best
# architecture on the Table I network at equal CPU time) is committed, without weights,
# when it finishes. Resumable: run it again and finished runs are kept, unfinished ones
# resume from their checkpoints. The last command rewrites table2.md over all seven.
set -euo pipefail
cd "$(dirname "$0")/../.."
SC=${SC:-sidechannel}
OUT=results/table2-long
ALL="3d-block-paperbase col2d-v-paperbase simulation-paperbase col2d-f-paperbase col-arm 2d-block-paperbase 2d-indep-paperbase"
for p in ${PROBLEMS:-$ALL}; do
  nice -n 10 $SC reproduce --problems "$p" --preset long --jobs 2 --threads 1 --no-progress --out "$OUT" > "$OUT/$p.log" 2>&1 || true
done
nice -n 10 $SC reproduce --problems "$(echo $ALL | tr ' ' ,)" --preset long --jobs 2 --threads 1 --no-progress --out "$OUT" > "$OUT/all.log" 2>&1
