"""Does bf16 cost accuracy? (issue 9, item 6). The 2D Block quick comparison under
precision auto (bf16 autocast on AMX/AVX512-BF16 CPUs) and fp32, per architecture, and
Col 2D V (mix-in and activation map, a short budget) the same way. Passes when every
2D Block architecture's full-test error is within 1.5 points and Col 2D V's RMSE within
5%. Both precisions train the same seeds on the same data, so the difference is the
precision's (plus the chaos of training: two fp32 runs that differ only in summation
order differ too, by about a point at this budget).

    python benchmarks/precision_accuracy.py [--out runs/precision_accuracy] [--threads 1]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from sidechannel.experiments.compare import compare

ROOT = Path(__file__).resolve().parent
CASES = [
    # (problem, architectures, overrides of the quick preset, tolerance kind, tolerance)
    ("2d-block", None, {"time_limit": None}, "points", 1.5),  # steps decide, not the load
    (
        "col2d-v",
        ["mixin", "activation:hidden=1000"],
        {"steps": 300, "batch_size": 20, "train_size": 20_000, "test_size": 2_000, "eval_every": 50, "time_limit": None},
        "relative",
        0.05,
    ),
]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, default=Path("runs/precision_accuracy"))
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--json", type=Path, default=ROOT / "results" / "precision_accuracy.json")
    args = parser.parse_args()
    rows, ok = [], True
    for problem, archs, overrides, kind, tol in CASES:
        by_precision = {}
        for precision in ("fp32", "auto"):
            summaries = compare(
                problem,
                args.out / f"{problem}__{precision}",
                preset="quick",
                archs=archs,
                overrides={**overrides, "precision": precision},
                threads=args.threads,
                progress=False,
            )
            by_precision[precision] = {s["arch"]: s for s in summaries}
        for arch, ref in by_precision["fp32"].items():
            low = by_precision["auto"][arch]
            diff = low["test_error"] - ref["test_error"]
            passed = abs(diff) * 100 <= tol if kind == "points" else abs(diff) <= tol * ref["test_error"]
            ok &= passed
            rows.append(
                {
                    "problem": ref["problem"],
                    "arch": arch,
                    "fp32": ref["test_error"],
                    "auto": low["test_error"],
                    "auto_precision": low.get("precision"),
                    "difference": diff,
                    "tolerance": f"{tol} {kind}",
                    "passed": passed,
                    "fp32_ms_per_step": 1e3 * ref["seconds_per_step"],
                    "auto_ms_per_step": 1e3 * low["seconds_per_step"],
                }
            )
    print("| problem | arch | fp32 | auto | difference | within | ms/step fp32 -> auto |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        fmt = (lambda v: f"{100 * v:.1f}%") if r["problem"].startswith("2d") else (lambda v: f"{v:.3f}")
        print(
            f"| {r['problem']} | {r['arch']} | {fmt(r['fp32'])} | {fmt(r['auto'])} ({r['auto_precision']}) | "
            f"{r['difference']:+.4f} | {'yes' if r['passed'] else 'NO'} ({r['tolerance']}) | {r['fp32_ms_per_step']:.1f} -> {r['auto_ms_per_step']:.1f} |"
        )
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps({"rows": rows, "all_passed": ok}, indent=2) + "\n")
    print(f"{'all within tolerance' if ok else 'SOME OUTSIDE TOLERANCE'}; wrote {args.json}")


if __name__ == "__main__":
    main()
