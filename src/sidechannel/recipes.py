"""Training recipes compared under one wall-clock budget (beyond the paper).

The paper trained every network on a fixed data set with constant-rate Adam (Section
III-F). Our generators are far faster than training, and most problems have exact
symmetries, so a second recipe is possible:

    paper   a fixed training set, constant Adam, fp32 (the paper's recipe)
    fast    fresh examples every step (online), a random symmetry per example (augment,
            where the problem has a group), 2% linear warm-up then cosine decay, and the
            precision `auto` (bf16 autocast where the hardware has it)

`recipe_comparison` trains the same architectures under each recipe for the same wall
time, and writes recipes.md (final errors, full-test 95% intervals, the time each run
first reached the paper's best Table II cell for the problem) and recipes.png (learning
curves against time). The step count of the cosine schedule must be known in advance:
it is the budget divided by the step time measured on a few steps first.
"""

from __future__ import annotations

import json
import math
import tempfile
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from sidechannel.compare import compare  # noqa: E402
from sidechannel.runs import run_name  # noqa: E402
from sidechannel.errors import UserError  # noqa: E402
from sidechannel.problems import get_problem  # noqa: E402
from sidechannel.tasks import get_task  # noqa: E402
from sidechannel.train import Run, TrainConfig  # noqa: E402

RECIPES = ("paper", "fast")


def recipe_overrides(name: str, problem, steps: int) -> dict:
    """The TrainConfig fields of a recipe for `problem` and a step budget."""
    if name == "paper":
        return {"precision": "fp32", "online": False, "augment": False, "schedule": "constant", "warmup": 0}
    if name == "fast":
        return {"precision": "auto", "online": True, "augment": bool(problem.symmetries), "schedule": "cosine", "warmup": max(1, steps // 50)}
    raise UserError(f"unknown recipe {name!r}; known: {', '.join(RECIPES)}")


def measured_steps(problem_id: str, arch: str, batch_size: int, overrides: dict, seconds: float, threads: int | None) -> int:
    """Steps that fit in `seconds` for this architecture and recipe: the step time of 5
    steps after 2 of warm-up, with 15% left for evaluations."""
    if threads:
        torch.set_num_threads(threads)
    with tempfile.TemporaryDirectory() as tmp:
        cfg = TrainConfig(problem=problem_id, arch=arch, batch_size=batch_size, train_size=4 * batch_size, test_size=50, device="cpu", **{**overrides, "online": False, "augment": False})
        run = Run(cfg, Path(tmp) / "probe", resume=False)
        for s in range(2):
            run.train_step(s)
        t0 = time.perf_counter()
        for s in range(2, 7):
            run.train_step(s)
        per_step = (time.perf_counter() - t0) / 5
        run.train_source.close()
    return max(10, int(0.85 * seconds / per_step))


def recipe_comparison(problem_id: str, out: str | Path, *, archs: list[str], seconds: float, batch_size: int = 100,
                      spec: str | None = None, train_size: int = 100_000, test_size: int = 5_000, threads: int | None = 1,
                      progress: bool = False, isolate: bool = True) -> Path:
    """Train `archs` on `problem_id` under each recipe for `seconds` each; returns recipes.md."""
    if seconds <= 0 or not math.isfinite(seconds):
        raise UserError(f"the budget must be a positive number of seconds, got {seconds}")
    problem = get_problem(problem_id)
    out = Path(out)
    plan = out / "plan.json"  # the measured step budgets, fixed once so a re-run resumes
    steps = json.loads(plan.read_text()) if plan.exists() else {}
    for recipe in RECIPES:
        for arch in archs:
            key = f"{recipe} {arch}"
            if key not in steps:
                probe = {**recipe_overrides(recipe, problem, 1000), **({"spec": spec} if spec else {})}
                steps[key] = measured_steps(problem.id, arch, batch_size, probe, seconds, threads)
    out.mkdir(parents=True, exist_ok=True)
    plan.write_text(json.dumps(steps, indent=2) + "\n")
    for recipe in RECIPES:
        for arch in archs:
            n = steps[f"{recipe} {arch}"]
            overrides = {**recipe_overrides(recipe, problem, n), "steps": n, "time_limit": seconds, "batch_size": batch_size,
                         "eval_every": max(10, n // 60), "train_size": train_size, "test_size": test_size, **({"spec": spec} if spec else {})}
            compare(problem.id, out / recipe / arch.replace(":", "_"), preset="quick", archs=[arch], overrides=overrides, threads=threads, progress=progress, isolate=isolate)
    return write_recipe_report(out, problem, archs)


def _summary_and_metrics(folder: Path, problem_id: str, arch: str) -> tuple[dict, list[dict]]:
    run = folder / run_name(problem_id, arch, 0)
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines() if line]
    return json.loads((run / "summary.json").read_text()), rows


def write_recipe_report(out: Path, problem, archs: list[str]) -> Path:
    task = get_task(problem.task)
    cells = [v for v in problem.paper_errors.values() if v is not None]  # None: the paper's "T!" cells
    best_paper = min(cells) if cells else None
    scale = 100 if task.classification else 1
    fig, ax = plt.subplots(figsize=(8, 4.8))
    lines = [
        f"# Training recipes on {problem.name} ({problem.id})", "",
        "Same architectures, same wall-clock budget per run; `paper`: fixed training set, constant Adam, fp32; "
        "`fast`: fresh examples every step, random symmetry per example (where the problem has a group), "
        "warm-up + cosine, bf16 autocast where the hardware has it. Error on the full test set, with its 95% "
        f"interval for error rates. Paper's best Table II cell: {task.format(best_paper)}.", "",
        "| recipe | arch | steps | examples seen | wall s | full-test error | 95% interval | train error | first reached paper's best (s) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    colors = plt.get_cmap("tab10").colors
    for i, arch in enumerate(archs):
        for recipe, ls in zip(RECIPES, ("-", "--")):
            summary, rows = _summary_and_metrics(out / recipe / arch.replace(":", "_"), problem.id, arch)
            err = summary["test_error"]
            n = summary.get("test_size") or _test_size(out / recipe / arch.replace(":", "_"), problem.id, arch)
            if task.classification:
                half = 1.96 * math.sqrt(max(err * (1 - err), 1e-12) / n)
                interval = f"[{task.format(max(0.0, err - half))}, {task.format(min(1.0, err + half))}]"
            else:
                interval = "-"
            reached = next((r["time"] for r in rows if best_paper is not None and r["smoothed_error"] <= best_paper), None)
            lines.append(f"| {recipe} | {arch} | {summary['steps']} | {summary['examples_seen']:,} | {summary['seconds']:.0f} | "
                         f"{task.format(err)} | {interval} | {task.format(summary['train_error'])} | {'-' if reached is None else f'{reached:.0f}'} |")
            ax.plot([r["time"] for r in rows], np.array([r["smoothed_error"] for r in rows]) * scale, ls=ls, color=colors[i % 10], label=f"{arch} ({recipe})")
    if best_paper is not None:
        ax.axhline(best_paper * scale, color="k", lw=0.8, ls=":", label="paper's best cell")
    ax.set_xlabel("wall time (s)")
    ax.set_ylabel(f"smoothed test {task.error_name}" + (" (%)" if task.classification else ""))
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(f"{problem.name}: paper recipe (solid) vs fast recipe (dashed)")
    fig.tight_layout()
    fig.savefig(out / "recipes.png", dpi=110)
    plt.close(fig)
    lines += ["", "![learning curves against time](recipes.png)", ""]
    path = out / "recipes.md"
    path.write_text("\n".join(lines))
    return path


def _test_size(folder: Path, problem_id: str, arch: str) -> int:
    cfg = json.loads((folder / run_name(problem_id, arch, 0) / "config.json").read_text())
    return int(cfg["test_size"])
