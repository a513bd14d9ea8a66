#!/usr/bin/env bash
# `reproduce --preset long` on Table II's seven problems (their calibrated paperbase
# variants where they exist; Col Arm has none), one problem at a time, two runs at once
# with one torch thread each, the large grids first (their cells decide the targets).
# Every run of a problem gets the same CPU seconds (1,800 on the large grids, 3,600 on
# Col Arm, 600 on 20x20). Each problem's folder (and its `-table1` folder: the best
# architecture on the Table I network at equal CPU time) is committed, without weights,
# when it finishes. Resumable: run it again and finished runs are kept, unfinished ones
# resume from their checkpoints. Then table2.md over all seven (`--table-only`: over the
# finished folders, training nothing); then Col Arm's scaling law; then seeds 1 and 2 of each
# problem's best cell and table2.md again.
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
# A problem's finished seed-0 architectures, lowest validation error first (as Table II's "ours, any
# architecture" chooses), one a line.
PY=${PY:-$(dirname "$(command -v "$SC")")/python}
ranked() {
  "$PY" -c '
import sys
from pathlib import Path
from sidechannel.runs import read_comparison, read_summary
folder = Path(sys.argv[1])
done = {r["arch"]: s["val_error"] for r in read_comparison(folder)["runs"] if r["seed"] == 0 and (s := read_summary(folder / r["run"]))}
print("\n".join(sorted(done, key=done.get)))' "$1"
}
folder_of() { ls -d "$OUT/$1"-v* | grep -v -- -table1 | head -1; }
# Col Arm's scaling law (the other large grids' are in results/scaling/): its two best
# architectures at 450 and 1,800 CPU s, the Table II runs standing for 3,600.
arm=$(folder_of col-arm)
mapfile -t top < <(ranked "$arm" | head -2)
nice -n 10 $SC scaling col-arm --arch "${top[0]}" --arch "${top[1]}" --budgets 450,1800,3600 --reuse "$arm" \
  --jobs 2 --threads 1 --no-progress --out results/scaling/col-arm > "$OUT/col-arm-scaling.log" 2>&1 || true
# Three seeds of each problem's best cell: its best architecture gets seeds 1 and 2 in the
# problem's folder (`compare --add`); then table2.md again, with mean +- std over the seeds.
for p in ${PROBLEMS:-$ALL}; do
  folder=$(folder_of "$p")
  best=$(ranked "$folder" | head -1)
  nice -n 10 $SC compare "$p" --preset long --arch "$best" --seeds 1,2 --add --jobs 2 --threads 1 --no-progress --out "$folder" > "$OUT/$p-seeds.log" 2>&1 || true
done
$SC reproduce --table-only --out "$OUT" > "$OUT/all-seeds.log" 2>&1
