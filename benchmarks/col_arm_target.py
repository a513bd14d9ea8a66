"""Col Arm's heavy-tailed target: does the target's scaling or the loss hold training back?

Col Arm's target (steps the arm can still go before it collides, 0 to 4,725) is heavy-tailed:
about a sixth of the examples are 0 and the median is a few hundred, so on the trainer's
[0, 1] scale most targets sit within a few hundredths of 0. This trains one architecture on
Col Arm under the `long` preset's recipe (online, efficient network, fp32, cosine over the
CPU clock), once per (target_transform, loss) variant, each for the same CPU seconds and the
same seed (so the same test examples), and reports for each: the test RMSE with its 95%
interval, the paired test against the first variant, the RMSE within bands of the target,
and the median absolute error.

    python benchmarks/col_arm_target.py --seconds 900 --jobs 2    # ~30 min of 2 cores

Each run is a `sidechannel train` process in --out (default benchmarks/results/col_arm_target/):
a finished run is kept, an interrupted one resumes from its checkpoint, so running the
same command again finishes the study. Prints a table; writes col_arm_target.json there.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from sidechannel.experiments.presets import PRESETS
from sidechannel.machine import cpu_model
from sidechannel.options import LOSSES, TARGET_TRANSFORMS
from sidechannel.problems import get_problem
from sidechannel.tasks import REGRESSION

PROBLEM = "col-arm"
VARIANTS = ("linear:mse", "sqrt:mse", "log:mse", "linear:huber")
BANDS = ((0, 0), (1, 100), (101, 500), (501, 1500), (1501, 4725))  # target values, both ends included


def refuse(message: str) -> None:
    """A bad argument: one line on stderr, exit status 2, before any run starts."""
    print(f"error: {message}", file=sys.stderr)
    sys.exit(2)


def parse_variants(text: str) -> list[tuple[str, str]]:
    out = []
    for item in text.split(","):
        transform, _, loss = item.partition(":")
        if transform not in TARGET_TRANSFORMS or loss not in LOSSES:
            refuse(f"variant {item!r}: give transform:loss, transform one of {TARGET_TRANSFORMS}, loss one of {LOSSES}")
        out.append((transform, loss))
    return out


def run_config(arch: str, seconds: float, transform: str, loss: str, seed: int) -> dict:
    problem = get_problem(PROBLEM)
    fields = PRESETS["long"].run_fields(problem, {"time_limit": seconds})
    fields.update(
        problem=problem.id, arch=arch, seed=seed, warmup=20, eval_every=25, checkpoint_every=100, target_transform=transform, loss=loss
    )
    return fields


def train_one(folder: Path, cfg: dict) -> Path:
    """One run in its own process; resumed from its checkpoint if one is there."""
    if (folder / "summary.json").is_file():
        return folder
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "request.json").write_text(json.dumps(cfg, indent=1))
    cmd = [sys.executable, "-m", "sidechannel", "train", "--threads", "1", "--no-progress", "--out", str(folder)]
    cmd += ["--resume"] if (folder / "config.json").is_file() else ["--config", str(folder / "request.json")]
    with open(folder / "train.log", "a") as log:
        subprocess.run(cmd, check=True, stdout=log, stderr=subprocess.STDOUT)
    return folder


def band_rmse(pred: np.ndarray, target: np.ndarray) -> dict[str, float | None]:
    out = {}
    for low, high in BANDS:
        rows = (target >= low) & (target <= high)
        out[f"{low}-{high}"] = float(np.sqrt(np.mean((pred[rows] - target[rows]) ** 2))) if rows.any() else None
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--arch", default="mixin")
    ap.add_argument("--seconds", type=float, default=900.0, help="CPU seconds of training a run")
    ap.add_argument("--variants", default=",".join(VARIANTS), help="comma-separated transform:loss pairs; the first is the reference")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "col_arm_target")
    args = ap.parse_args()
    variants = parse_variants(args.variants)
    if not (0 < args.seconds <= 86_400) or not (1 <= args.jobs <= 16):
        refuse("--seconds must be in (0, 86400] and --jobs in 1..16")

    study = args.out / f"{args.arch.replace(':', '_').replace('=', '-')}__{args.seconds:g}s__{args.seed}"
    names = [f"{t}-{loss}" for t, loss in variants]
    start = time.time()
    with ThreadPoolExecutor(args.jobs) as pool:
        folders = list(
            pool.map(lambda nv: train_one(study / nv[0], run_config(args.arch, args.seconds, *nv[1], args.seed)), zip(names, variants))
        )

    rows, reference, machine = [], None, None
    for name, folder in zip(names, folders):
        summary = json.loads((folder / "summary.json").read_text())
        machine = machine or summary.get("machine", cpu_model())
        saved = np.load(folder / "predictions.npz")
        pred, target = saved["prediction"].astype(np.float64), saved["target"].astype(np.float64)
        err, low, high = REGRESSION.interval(pred, target)
        row = {
            "variant": name,
            "test_rmse": err,
            "interval": [low, high],
            "val_rmse": summary.get("val_error"),
            "median_abs_error": float(np.median(np.abs(pred - target))),
            "band_rmse": band_rmse(pred, target),
            "steps": summary.get("steps"),
            "cpu_seconds": summary.get("cpu_seconds"),
        }
        if reference is None:
            reference = pred
        else:
            row["paired_p_vs_first"] = REGRESSION.paired(pred, reference, target).p
        rows.append(row)
    target = np.load(folders[0] / "predictions.npz")["target"]
    result = {
        "problem": PROBLEM,
        "arch": args.arch,
        "seconds": args.seconds,
        "seed": args.seed,
        "machine": machine,
        "target": {"zero_share": float(np.mean(target == 0)), "median": float(np.median(target)), "p90": float(np.quantile(target, 0.9))},
        "rows": rows,
        "wall_seconds": time.time() - start,
    }
    (study / "col_arm_target.json").write_text(json.dumps(result, indent=1))
    bands = [f"{lo}-{hi}" for lo, hi in BANDS]
    print(f"Col Arm, {args.arch}, {args.seconds:g} CPU s a run, seed {args.seed}, {result['machine']}")
    print(
        f"test targets: {result['target']['zero_share']:.0%} zero, median {result['target']['median']:.0f}, 90th pct {result['target']['p90']:.0f}"
    )
    print(
        "| variant | test RMSE | 95% interval | p vs first | val RMSE | median abs err | "
        + " | ".join(f"RMSE {b}" for b in bands)
        + " | steps | CPU s |"
    )
    print("|---" * (8 + len(bands)) + "|")
    for r in rows:
        band = " | ".join("-" if r["band_rmse"][b] is None else f"{r['band_rmse'][b]:.0f}" for b in bands)
        p = r.get("paired_p_vs_first")
        print(
            f"| {r['variant']} | {r['test_rmse']:.0f} | [{r['interval'][0]:.0f}, {r['interval'][1]:.0f}] | {'-' if p is None else f'{p:.2g}'} | "
            f"{r['val_rmse']:.0f} | {r['median_abs_error']:.0f} | {band} | {r['steps']} | {r['cpu_seconds']:.0f} |"
        )
    print(f"wrote {study / 'col_arm_target.json'}")


if __name__ == "__main__":
    main()
