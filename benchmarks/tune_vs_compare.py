"""Does `tune` find a configuration at least as good as `compare`'s best, for the same
training budget, and how much does its pruner save? (issue 19's targets)

For each problem (2D Block; the README's own-data example, "fuller"):
    compare   the paper's set of architectures at default options, one run each
    tune      as many trials as compare has runs, each with compare's step budget and
              batch size (the default space with batch_size fixed, so steps mean the same
              examples), median pruner
    tune      the same study with no pruner (same seed), for the steps the pruner saves
    tune      --start-from paper --total-steps (compare's steps): compare's set queued
              first, then TPE for whatever the pruner saved (at most 4x the trials)
    tune      --start-from paper, twice compare's trials, with the median pruner, with
              successive halving and without a pruner: the steps each saves at the same start
Each arm's best is chosen on validation and its test error read once; the two bests are
compared on the same test examples (exact McNemar). Prints a table and writes
benchmarks/results/tune_vs_compare.json; the study and comparison folders go to
results/tune/ (reports, figures; the weights are not committed).

    python benchmarks/tune_vs_compare.py [--out results/tune] [--only 2d-block|fuller]
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
from pathlib import Path

import numpy as np
import optuna

from sidechannel.data import import_arrays
from sidechannel.experiments.compare import compare, machine_description
from sidechannel.experiments.tune import counted, tune
from sidechannel.experiments.tune_report import steps_spent
from sidechannel.experiments.tune_space import default_space_dict
from sidechannel.problems import get_problem
from sidechannel.runs import read_predictions
from sidechannel.stats import error_interval, mcnemar_exact

ROOT = Path(__file__).resolve().parents[1]


def cpu_flags() -> str:
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True).stdout
    except OSError:
        return platform.processor()
    model = next((line.split(":", 1)[1].strip() for line in out.splitlines() if line.startswith("Model name")), "?")
    flags = next((line.split(":", 1)[1].split() for line in out.splitlines() if line.startswith("Flags")), [])
    return f"{model}; " + ", ".join(f for f in ("avx512f", "avx512_bf16", "amx_bf16") if f in flags)


def fuller_file(folder: Path) -> Path:
    """The README's own-data example (16x16 grids, is the grid fuller than the threshold?)."""
    path = folder / "fuller.h5"
    if path.exists():
        return path
    rng = np.random.default_rng(0)
    n = 20_000
    density = rng.uniform(0.2, 0.8, (n, 1, 1))
    grids = rng.random((n, 16, 16)) < density
    side = np.stack([rng.uniform(0.2, 0.8, n), rng.uniform(0.0, 16.0, n)], axis=1)
    labels = (grids.mean(axis=(1, 2)) > side[:, 0]).astype(np.int64)
    folder.mkdir(parents=True, exist_ok=True)
    import_arrays(path, grids, side, labels, name="fuller", task="classification")
    return path


def space_with_batch(problem, data, batch: int) -> dict:
    """The default space with the batch size fixed, so that a trial's steps are compare's."""
    raw = default_space_dict(problem, data)
    raw["train"]["batch_size"] = [batch]
    return raw


def compare_arm(problem_id, data, out: Path, steps: int | None) -> dict:
    overrides = {"time_limit": None, **({"steps": steps} if steps else {})}
    summaries = compare(problem_id, out, data=data, overrides=overrides, progress=False, threads=1)
    table = json.loads((out / "table.json").read_text())
    best = table["choice"]["best"]
    run = next(r["run"] for r in table["runs"] if r["arch"] == best)
    return {
        "best": best,
        "run": str(out / run),
        "steps": sum(s["steps"] for s in summaries),
        "runs": len(summaries),
        "seconds": sum(s["seconds"] for s in summaries),  # each run's own, so a reused run keeps its time
        "val_error": next(r["val_error"] for r in table["rows"] if r["arch"] == best),
    }


def _finished(out: Path, trials: int) -> bool:
    """Whether the study in `out` holds its `trials` and its report."""
    if not (out / "report.md").exists():
        return False
    name = json.loads((out / "tune.json").read_text())["study"]
    study = optuna.load_study(study_name=name, storage=f"sqlite:///{out / 'study.db'}")
    return sum(counted(t) for t in study.trials) >= trials


def tune_arm(problem_id, data, out: Path, trials: int, steps: int, space: dict, pruner: str, **options) -> dict:
    if not _finished(out, trials):  # a finished arm is read (its folder may come from another checkout)
        tune(problem_id, out, trials=trials, data=data, steps=steps, space=space, pruner=pruner, threads=1, progress=False, **options)
    study = optuna.load_study(study_name=json.loads((out / "tune.json").read_text())["study"], storage=f"sqlite:///{out / 'study.db'}")
    ts = [t for t in study.trials if counted(t)]
    best = min((t for t in ts if t.state.name == "COMPLETE"), key=lambda t: t.value)
    run = out / "trials" / f"{best.number:04d}" / "run"
    steps_run = sum(steps_spent(t) for t in ts)
    return {
        "best": json.loads((run / "config.json").read_text())["arch"],
        "run": str(run),
        "steps": steps_run,
        "pruned": sum(t.state.name == "PRUNED" for t in ts),
        # Each trial's start to end in the study (a study read again keeps its time).
        "seconds": sum((t.datetime_complete - t.datetime_start).total_seconds() for t in ts),
        "val_error": best.value,
    }


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default=str(ROOT / "results" / "tune"))
    ap.add_argument("--only", choices=["2d-block", "fuller"])
    args = ap.parse_args()
    out = Path(args.out)
    cases = []
    if args.only in (None, "fuller"):
        cases.append(("fuller", None, str(fuller_file(out / "fuller")), 500))
    if args.only in (None, "2d-block"):
        cases.append(("2d-block", "2d-block", None, None))
    rows = []
    for name, problem_id, data, steps in cases:
        folder = out / name
        c = compare_arm(problem_id, data, folder / "compare", steps)
        problem = get_problem(problem_id) if data is None else None
        if problem is None:
            from sidechannel.data import resolve_problem

            problem = resolve_problem(None, None, data)
        per_trial = steps or 1500
        space = space_with_batch(problem, data, 100)
        arms = {"compare": c}
        for pruner in ("median", "none"):  # as many trials as compare has runs, sampled from the start
            arms[f"tune ({pruner})"] = tune_arm(
                problem_id, data, folder / f"tune_{pruner}", c["runs"], per_trial, space, pruner, start_from="none"
            )
        # Compare's total steps as the study's budget, its paper set queued first; the pruner's
        # savings buy more trials (at most 4x compare's runs).
        arms["tune, paper start, step budget (median)"] = tune_arm(
            problem_id, data, folder / "tune_paper_budget", 4 * c["runs"], per_trial, space, "median",
            start_from="paper", total_steps=c["steps"],
        )  # fmt: skip
        for pruner in ("median", "halving", "none"):  # the pruners' saving: twice compare's runs, paper set first
            arms[f"tune, paper start, {2 * c['runs']} trials ({pruner})"] = tune_arm(
                problem_id, data, folder / f"tune_paper_{pruner}", 2 * c["runs"], per_trial, space, pruner, start_from="paper"
            )
        ref_pred, target = read_predictions(Path(c["run"]))
        for arm, r in arms.items():
            pred, t = read_predictions(Path(r["run"]))
            err, lo, hi = error_interval(True, pred, t)
            test = mcnemar_exact(pred, ref_pred, target) if arm != "compare" and (t == target).all() else None
            rows.append(
                {
                    "problem": name,
                    "arm": arm,
                    **r,
                    "test_error": err,
                    "low": lo,
                    "high": hi,
                    "vs_compare": None
                    if test is None
                    else {"only_this_wrong": test.only_a_worse, "only_compare_wrong": test.only_b_worse, "p": test.p},
                }
            )
    print(f"machine: {machine_description()} ({cpu_flags()})")
    print(f"{'problem':10} {'arm':44} {'best':34} {'val':>7} {'test [95%]':>22} {'steps':>8} {'pruned':>6} {'s':>6}  vs compare (McNemar)")
    for r in rows:
        vs = (
            ""
            if r["vs_compare"] is None
            else f"{r['vs_compare']['only_this_wrong']}/{r['vs_compare']['only_compare_wrong']} p={r['vs_compare']['p']:.3g}"
        )
        print(
            f"{r['problem']:10} {r['arm']:44} {r['best'][:34]:34} {100 * r['val_error']:6.2f}% "
            f"{100 * r['test_error']:6.2f}% [{100 * r['low']:.2f}, {100 * r['high']:.2f}] {r['steps']:8,} {r.get('pruned', '-')!s:>6} {r['seconds']:6.0f}  {vs}"
        )
    for name in dict.fromkeys(r["problem"] for r in rows):
        pairs = sorted({r["arm"].rsplit(" (", 1)[0] for r in rows if r["problem"] == name and r["arm"].endswith("(none)")})
        for pair in pairs:
            arm = {r["arm"]: r for r in rows if r["problem"] == name}
            none = arm[f"{pair} (none)"]
            for pruner in ("median", "halving"):
                if (r := arm.get(f"{pair} ({pruner})")) is None:
                    continue
                print(
                    f"{name}, {pair}: the {pruner} pruner ran {r['steps']:,} steps against {none['steps']:,} without one "
                    f"({100 * (1 - r['steps'] / none['steps']):.0f}% saved); best validation {100 * r['val_error']:.2f}% vs {100 * none['val_error']:.2f}%"
                )
    path = ROOT / "benchmarks" / "results" / "tune_vs_compare.json"
    path.write_text(json.dumps({"machine": machine_description(), "cpu": cpu_flags(), "rows": rows}, indent=2) + "\n")
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
