"""Training recipes compared under one time budget (beyond the paper).

The paper trained every network on a fixed data set with constant-rate Adam (Section
III-F). Our generators are far faster than training, and most problems have exact
symmetries, so a second recipe is possible:

    paper   a fixed training set (the paper preset's 1,000,000 examples), constant Adam, fp32
    fast    fresh examples every step (online), a random symmetry per example (augment,
            where the problem has a group), 2% linear warm-up then cosine decay, and the
            precision `auto` (bf16 autocast where the hardware has it)

`recipe_comparison` trains the same architectures under each recipe, for each seed, for
the same time budget, and writes recipes.md (validation and test errors, Wilson intervals,
a paired McNemar test of the two recipes on the same test examples, whether the paper's
best Table II cell is beaten or only reached, and the time each run's smoothed validation
error first reached it) and recipes.png (validation curves against time).

Like for like: both arms run the whole budget. The budget is counted on a clock (`cpu`:
CPU seconds of the run's process, all its threads, so that other load on the machine
changes what a run gets far less than on `wall`, though not to nothing: processes sharing
the caches make a step cost more CPU), and it stops both arms. The paper arm's
constant rate needs no step count. The fast arm's cosine follows the same clock
(`cosine-time`: its progress is the larger of the steps done and the budget used), so it
ends at 0 exactly when the budget is spent, whether the step came out slower or faster
than planned. Its step count, STEP_CAP times the budget divided by the cost of a step
measured in a probe of the fast arm's own kind (online generation and augmentation
included, with its prefetch thread) plus its share of an evaluation, only caps it and sets
the warm-up and the evaluation interval; the probe is the median of several rounds, so a
burst of other load in one of them is not the plan. The probes are measured once and kept
in plan.json, with the machine they were measured on, so a re-run resumes; a re-run on another
machine (another CPU model, core count or bf16 support) is refused, since its runs would not
compare like for like with those already done. plan.json also holds the architectures, the
seeds and the settings every run takes: a re-run with other run settings is refused, and one
with other architectures or seeds too, unless `add` adds them (the report then covers all).
A probe is capped by the budget: it stops measuring steps once it has used PROBE_SHARE
of one run's budget on the clock, so the probes of both recipes take at most about a
fifth of one run's time per architecture (beyond their floor of two steps and one
evaluation each). Outside every budget: starting each run's process, generating its
fixed sets (the paper arm's `train_size` examples, the validation and test sets) and
the final evaluation; `--train-size`, `--val-size` and `--test-size` make them small.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from sidechannel.config import CLOCKS
from sidechannel.errors import UserError
from sidechannel.experiments.compare import plan, runs_text, write_meta
from sidechannel.experiments.launch import INTERRUPTED, check_run_options, execute, parse_seeds, threads_per_run
from sidechannel.experiments.presets import RECIPES, recipe_overrides
from sidechannel.experiments.probe import EVALUATIONS, STEP_CAP, probe_costs, step_budget
from sidechannel.experiments.report import fmt_mean_std, mean_std
from sidechannel.figures import pyplot
from sidechannel.fsio import check_folder_target, folder_locks, locks_folder, save_figure, write_text
from sidechannel.machine import machine_description
from sidechannel.models import parse_arch
from sidechannel.outputs import RECIPE_PLAN, check_folder_kind, folder_of
from sidechannel.precision import cpu_native_bf16
from sidechannel.problems import get_problem
from sidechannel.processes import stops_on_signals
from sidechannel.runs import has_comparison, read_comparison, read_metrics, read_predictions, read_summary, run_name
from sidechannel.stats import format_p

PROBE_SHARE = 0.1  # of one run's budget, the most a probe spends measuring beyond its floor
PAPER_TRAIN_SIZE = 1_000_000  # the paper preset's training set
PLAN = RECIPE_PLAN  # plan.json, a recipe comparison's plan: budget, machine, architectures, seeds, settings and probed costs


def _folder(out: Path, recipe: str, arch: str) -> Path:
    return out / recipe / arch.replace(":", "_")


def recipe_folders(out: str | Path, archs: list[str] | None = None) -> list[Path]:
    """The comparison folders of a recipe comparison in `out`: one per recipe and
    architecture (default: every architecture its plan.json holds; none without one)."""
    if archs is None:
        plan_file = Path(out) / PLAN
        archs = _planned(Path(out), json.loads(plan_file.read_text()))[0] if plan_file.is_file() else []
    return [_folder(Path(out), recipe, arch) for recipe in RECIPES for arch in archs]


def _planned(out: Path, saved: dict) -> tuple[list[str], list[int] | None]:
    """The architectures and seeds of the recipe comparison whose plan.json is `saved`
    (plans before 0.3.0 name neither: the architectures are those probed, the seeds those
    of a first comparison folder, or None where none was written yet)."""
    archs = saved.get("archs") or list(dict.fromkeys(key.split(" ", 1)[1] for key in saved.get("costs", {})))
    seeds = saved.get("seeds")
    if seeds is None and archs and has_comparison(_folder(out, RECIPES[0], archs[0])):
        seeds = read_comparison(_folder(out, RECIPES[0], archs[0]))["seeds"]
    return archs, seeds


def _continued(out: Path, saved: dict, archs: list[str], seeds: list[int], runs: dict, *, add: bool) -> tuple[list[str], list[int]]:
    """The architectures and seeds a recipe comparison of `archs` and `seeds` runs in `out`,
    whose plan.json is `saved`: the same ones (it resumes), or with `add` its own followed
    by the new ones; a comparison of other runs or of other run settings (`runs`: the
    fields every run takes) is refused."""
    runs = json.loads(json.dumps(runs))  # as plan.json holds them (tuples as lists)
    if "runs" in saved and saved["runs"] != runs:
        diff = [k for k in sorted(set(saved["runs"]) | set(runs)) if saved["runs"].get(k) != runs.get(k)]
        raise UserError(f"{out} holds a recipe comparison with other settings (differs in {', '.join(diff)}); give another --out")
    had_archs, had_seeds = _planned(out, saved)
    if had_seeds is None:  # planned, but stopped before its first comparison folder: nothing ran
        had_seeds = seeds
    if (set(had_archs), set(had_seeds)) == (set(archs), set(seeds)):
        return archs, seeds
    if add:
        return had_archs + [a for a in archs if a not in had_archs], had_seeds + [s for s in seeds if s not in had_seeds]

    def text(a, s):
        return runs_text([(arch, seed) for arch in a for seed in s])

    raise UserError(
        f"{out} holds a recipe comparison of {text(had_archs, had_seeds)}, not {text(archs, seeds)}; give another --out, "
        "or --add to add these runs to it (its report then covers all of them)"
    )


@stops_on_signals(INTERRUPTED)
@locks_folder("out", "recipe comparison folder", check=folder_of("recipes"))
def recipe_comparison(
    problem_id: str,
    out: str | Path,
    *,
    archs: list[str],
    seconds: float,
    seeds: list[int] = (0,),
    clock: str = "cpu",
    batch_size: int = 100,
    spec: str | None = None,
    train_size: int = PAPER_TRAIN_SIZE,
    val_size: int = 5_000,
    test_size: int = 5_000,
    threads: int | None = None,
    jobs: int = 1,
    overrides: dict | None = None,
    progress: bool = False,
    isolate: bool = True,
    add: bool = False,
) -> Path:
    """Train `archs` on `problem_id` under each recipe and seed for `seconds` each; returns recipes.md.

    overrides: TrainConfig fields every run of both recipes takes (e.g. {"lr": 3e-4});
    not the ones the recipes or the time budget set.
    add: add these architectures and seeds to the recipe comparison already in `out` (of
    the same budget and settings); without it, one of other runs is refused."""
    if not (isinstance(seconds, (int, float)) and math.isfinite(seconds) and seconds > 0):
        raise UserError(f"the budget must be a positive number of seconds, got {seconds}")
    if clock not in CLOCKS:
        raise UserError(f"--clock {clock!r}: known clocks are {', '.join(CLOCKS)}")
    if not archs:
        raise UserError("give at least one --arch")
    for arch in archs:
        parse_arch(arch)
    seeds = parse_seeds(list(seeds))
    check_run_options(preset="quick", jobs=jobs, threads=threads, executor="local", device="cpu")
    threads = threads_per_run(threads, jobs)  # the probes measure a step on the threads the runs take
    problem = get_problem(problem_id)
    out = check_folder_target(out)
    check_folder_kind(out, "recipes")
    common = {
        "batch_size": batch_size,
        "val_size": val_size,
        "test_size": test_size,
        "eval_subset": min(500, val_size),
        "smooth": 10,
        "time_limit": float(seconds),
        "clock": clock,
        "device": "cpu",
        **({"spec": spec} if spec else {}),
        **(overrides or {}),
    }
    plan_file = out / PLAN  # the measured costs, fixed once so that a re-run resumes
    saved = json.loads(plan_file.read_text()) if plan_file.exists() else {}
    if saved and (saved.get("seconds"), saved.get("clock")) != (seconds, clock):
        raise UserError(f"{out} was planned for {saved.get('seconds')} s on the {saved.get('clock')} clock; use another --out")
    if saved and saved.get("overrides", {}) != json.loads(json.dumps(overrides or {})):
        raise UserError(f"{out} was planned with other options ({saved.get('overrides', {})}); use another --out")
    machine = plan_machine()
    if saved and saved.get("machine", machine) != machine:  # plans before 0.2.0 name no machine
        raise UserError(
            f"{out} was planned on {saved['machine']}, this is {machine}: its runs would not compare like for like; use another --out"
        )
    settings = {**common, "train_size": train_size}
    if saved:
        archs, seeds = _continued(out, saved, list(archs), seeds, settings, add=add)
    costs = saved.get("costs", {})
    for recipe in RECIPES:
        for arch in archs:
            key = f"{recipe} {arch}"
            if key not in costs:
                probe = {**common, **recipe_overrides(recipe, problem, 1000), "time_limit": None}
                costs[key] = probe_costs(problem.id, arch, probe, threads, clock, limit=PROBE_SHARE * seconds)
    # Each arm's folder is a comparison folder too: held, so that no `compare` into one writes meanwhile.
    with folder_locks([_folder(out, recipe, arch) for recipe in RECIPES for arch in archs], "comparison folder"):
        planned = []
        for recipe in RECIPES:
            for arch in archs:
                n = step_budget(seconds, costs[f"{recipe} {arch}"])
                fields = {**common, **recipe_overrides(recipe, problem, n), "eval_every": max(10, n // EVALUATIONS)}
                if recipe == "paper":
                    # Constant rate: no schedule to fit, so the clock alone ends the run.
                    fields.update(steps=10 * n, train_size=train_size, checkpoint_every=max(10, n // 10))
                else:
                    fields.update(schedule="cosine-time", steps=STEP_CAP * n, checkpoint_every=max(10, n // 10))
                folder = _folder(out, recipe, arch)
                existing = "add" if add else "refuse"
                planned.append(
                    plan(problem.id, folder, preset="quick", archs=[arch], seeds=seeds, overrides=fields, device="cpu", existing=existing)
                )
        out.mkdir(parents=True, exist_ok=True)
        write_text(
            plan_file,
            json.dumps(
                {
                    "seconds": seconds,
                    "clock": clock,
                    "machine": machine,
                    "overrides": overrides or {},
                    "archs": archs,
                    "seeds": seeds,
                    "runs": settings,
                    "costs": costs,
                },
                indent=2,
            )
            + "\n",
        )
        for (meta, _runs), (recipe, arch) in zip(planned, [(r, a) for r in RECIPES for a in archs]):
            write_meta(_folder(out, recipe, arch), meta)
        execute([run for _, runs in planned for run in runs], jobs=jobs, threads=threads, progress=progress, isolate=isolate)
        return write_recipe_report(out, problem, archs, seeds)


def plan_machine() -> str:
    """The machine a plan's costs hold for: CPU model, cores (and GPU), and whether bf16 is native."""
    return f"{machine_description()}, bf16 {'native' if cpu_native_bf16() else 'emulated'}"


def _runs(out: Path, problem_id: str, recipe: str, arch: str, seeds: list[int]) -> list[tuple[int, Path]]:
    return [(seed, _folder(out, recipe, arch) / run_name(problem_id, arch, seed)) for seed in seeds]


def verdict(intervals: list[tuple[float, float]], target: float) -> str:
    """ "beats" when every seed's interval lies below the paper's cell, "reaches" when every
    seed's interval reaches down to it (or below), else "misses"."""
    if all(high < target for _, high in intervals):
        return "beats"
    if all(low <= target for low, _ in intervals):
        return "reaches"
    return "misses"


def write_recipe_report(out: Path, problem, archs: list[str], seeds: list[int] = (0,)) -> Path:
    task = problem.task
    cells = [v for v in problem.paper_errors.values() if v is not None]  # None: the paper's "T!" cells
    best_paper = min(cells) if cells else None
    scale = 100 if task.classification else 1
    budget = json.loads((out / PLAN).read_text())
    clock = budget["clock"]
    meta = read_comparison(_folder(out, RECIPES[0], archs[0]))
    fast_meta = read_comparison(_folder(out, "fast", archs[0]))
    decay = (
        "cosine over the time budget (it reaches 0 when the budget is spent)"
        if fast_meta["config"]["schedule"] == "cosine-time"
        else "cosine over the probed step count (made before version 0.2.0's cosine-time: it ends early or is cut when the probe errs)"
    )
    lines = [
        f"# Training recipes on {problem.name} ({problem.id})",
        "",
        f"Same architectures, same budget per run: {budget['seconds']:g} s on the {clock} clock "
        + ("(CPU seconds of the run's process, all threads)" if clock == "cpu" else "(wall seconds)")
        + f"; seeds {', '.join(map(str, seeds))}. `paper`: a fixed training set of {meta['config']['train_size']:,}, constant Adam, fp32. "
        "`fast`: fresh examples every step, a random symmetry per example (where the problem has a group), "
        f"warm-up + {decay}, bf16 autocast where the hardware has it. Validation: the curve and the full validation set "
        "at the end; test: the full test set, once per run, with its 95% Wilson interval"
        + ("" if task.classification else " (RMSE: the MSE's normal interval through the square root)")
        + f". Paper's best Table II cell: {task.format(best_paper)}.",
        f"Machine: {meta['machine']}; torch {meta['torch']}.",
        "",
        f"| recipe | arch | seed | steps | examples seen | {clock} s | wall s | validation | test | 95% interval | train | first reached paper's best ({clock} s, smoothed validation) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(8, 4.8))
    colors = plt.get_cmap("tab10").colors
    summary_rows, paired_lines, data = [], [], {}
    for i, arch in enumerate(archs):
        for recipe, ls in zip(RECIPES, ("-", "--")):
            tests, vals, intervals = [], [], []
            for seed, run in _runs(out, problem.id, recipe, arch, seeds):
                summary = read_summary(run)
                if summary is None:
                    lines.append(f"| {recipe} | {arch} | {seed} | unfinished | | | | | | | | |")
                    continue
                rows = read_metrics(run)
                pred, target = read_predictions(run)
                data[(recipe, arch, seed)] = (pred, target)
                err, lo, hi = task.interval(pred, target)
                tests.append(err)
                vals.append(summary["val_error"])
                intervals.append((lo, hi))
                reached = next((r for r in rows if best_paper is not None and r["smoothed_error"] <= best_paper), None)
                used = summary["cpu_seconds"] if clock == "cpu" else summary["seconds"]
                first = "-" if reached is None else f"{reached['cpu_time' if clock == 'cpu' else 'time']:.0f}"
                lines.append(
                    f"| {recipe} | {arch} | {seed} | {summary['steps']:,} | {summary['examples_seen']:,} | {used:.0f} | "
                    f"{summary['seconds']:.0f} | {task.format(summary['val_error'])} | {task.format(err)} | "
                    f"[{task.format(lo)}, {task.format(hi)}] | {task.format(summary['train_error'])} | {first} |"
                )
                t_key = "cpu_time" if clock == "cpu" else "time"
                ax.plot(
                    [r[t_key] for r in rows],
                    np.array([r["smoothed_error"] for r in rows]) * scale,
                    ls=ls,
                    lw=1,
                    color=colors[i % 10],
                    label=f"{arch} ({recipe})" if seed == seeds[0] else None,
                )
            if tests:
                summary_rows.append((recipe, arch, tests, vals, intervals))
        for seed in seeds:
            a, b = data.get(("fast", arch, seed)), data.get(("paper", arch, seed))
            if a is not None and b is not None and len(a[1]) == len(b[1]) and (a[1] == b[1]).all():
                t = task.paired(a[0], b[0], a[1])
                paired_lines.append(f"| {arch} | {seed} | {t.only_a_worse:,} | {t.only_b_worse:,} | {format_p(t.p)} |")
    lines += [
        "",
        "Over the seeds (mean ± sample standard deviation; the verdict against the paper's best cell reads every seed's "
        "interval: beats = all below it, reaches = all reach it):",
        "",
        "| recipe | arch | seeds | validation | test | against the paper's best cell |",
        "|---|---|---|---|---|---|",
    ]
    for recipe, arch, tests, vals, intervals in summary_rows:
        v = verdict(intervals, best_paper) if best_paper is not None else "-"
        lines.append(
            f"| {recipe} | {arch} | {len(tests)} | {fmt_mean_std(*mean_std(vals), task)} | {fmt_mean_std(*mean_std(tests), task)} | {v} |"
        )
    if paired_lines:
        worse, name = task.worse, task.paired_name
        lines += [
            "",
            f"Fast against paper, same seed, same test examples ({name}, two-sided):",
            "",
            f"| arch | seed | only fast {worse} | only paper {worse} | p |",
            "|---|---|---|---|---|",
        ] + paired_lines
    if best_paper is not None:
        ax.axhline(best_paper * scale, color="k", lw=0.8, ls=":", label="paper's best cell")
    ax.set_xlabel(f"{clock} time (s)")
    ax.set_ylabel(f"smoothed validation {task.error_name}" + (" (%)" if task.classification else ""))
    ax.grid(alpha=0.3)
    if ax.get_legend_handles_labels()[0]:  # none when every run failed
        ax.legend(fontsize=8)
    ax.set_title(f"{problem.name}: paper recipe (solid) vs fast recipe (dashed)")
    fig.tight_layout()
    save_figure(fig, out / "recipes.png", dpi=110)
    plt.close(fig)
    lines += ["", "![validation curves against time](recipes.png)", ""]
    path = out / "recipes.md"
    write_text(path, "\n".join(lines))
    write_text(
        out / "recipes.json",
        json.dumps(
            {
                "budget": budget,
                "seeds": list(seeds),
                "paper_best": best_paper,
                "rows": [
                    {
                        "recipe": r,
                        "arch": a,
                        "test": t,
                        "val": v,
                        "intervals": iv,
                        "verdict": verdict(iv, best_paper) if best_paper is not None else None,
                    }
                    for r, a, t, v, iv in summary_rows
                ],
            },
            indent=2,
        )
        + "\n",
    )
    return path
