#!/usr/bin/env bash
# `reproduce --preset long` on Table II's seven problems (their calibrated paperbase
# variants where they exist; Col Arm has none), one problem at a time, two runs at once
# with one torch thread each, the large grids first (their cells decide the targets).
# Every run of a problem gets the same CPU seconds (1,800 on the large grids, 3,600 on
# Col Arm, 600 on 20x20). Each problem's folder (and its `-table1` folder: the best
# architecture on the Table I network at equal CPU time) is committed, without weights,
# when it finishes. Resumable: run it again and finished runs are kept, unfinished ones
# resume from their checkpoints. Then table2.md over all seven (`--table-only`: over the
# finished folders, training nothing); then seeds 1 and 2 of each problem's best cell and
# table2.md again.
set -euo pipefail
cd "$(dirname "$0")/../.."
SC=${SC:-sidechannel}
OUT=results/table2-long
# --add (a folder's further seeds) came with 0.3's folder rules (93e484c), --table-only (the table
# over the finished folders, training nothing) later: an older clone would refuse them, and the
# loops below would go on past the refusals.
$SC reproduce --help | grep -q -- --table-only || { echo "error: $SC reproduce has no --table-only; run this from a clone of 0.3.0 with reproduce --table-only" >&2; exit 2; }
ALL="3d-block-paperbase col2d-v-paperbase simulation-paperbase col2d-f-paperbase col-arm 2d-block-paperbase 2d-indep-paperbase"
for p in ${PROBLEMS:-$ALL}; do
  nice -n 10 $SC reproduce --problems "$p" --preset long --add --jobs 2 --threads 1 --no-progress --out "$OUT" > "$OUT/$p.log" 2>&1 || true
done
$SC reproduce --table-only --out "$OUT" > "$OUT/all.log" 2>&1
# Three seeds of each problem's best cell: the architecture with the lowest validation error
# of its seed-0 runs (as Table II's "ours, any architecture" chooses) gets seeds 1 and 2 in
# the problem's folder (`compare --add`); then table2.md again, with mean +- std over the seeds.
PY=${PY:-$(dirname "$(command -v "$SC")")/python}
for p in ${PROBLEMS:-$ALL}; do
  folder=$(ls -d "$OUT/$p"-v* | grep -v -- -table1 | head -1)
  best=$("$PY" -c '
import sys
from pathlib import Path
from sidechannel.runs import read_comparison, read_summary
folder = Path(sys.argv[1])
runs = [r for r in read_comparison(folder)["runs"] if r["seed"] == 0]
print(min(runs, key=lambda r: read_summary(folder / r["run"])["val_error"])["arch"])' "$folder")
  nice -n 10 $SC compare "$p" --preset long --arch "$best" --seeds 1,2 --add --jobs 2 --threads 1 --no-progress --out "$folder" > "$OUT/$p-seeds.log" 2>&1 || true
done
$SC reproduce --table-only --out "$OUT" > "$OUT/all-seeds.log" 2>&1
