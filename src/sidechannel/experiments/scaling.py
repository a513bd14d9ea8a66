"""Scaling with CPU time (beyond the paper, whose Table II is one budget per problem): how
a problem's test error falls as each architecture gets more CPU seconds, and where a power
law fitted to that fall would reach the paper's best Table II cell.

For each budget (CPU seconds per run, at least MIN_BUDGETS of them spanning at least
MIN_SPAN times) `scaling` runs the comparison of the given architectures under a preset
whose budget is in CPU seconds (`long`), with `time_limit` that budget on the `cpu` clock,
in one comparison folder per budget (`cpu225/`, `cpu900/`, ...), all runs sharing one pool
of jobs. Each architecture's step is probed once and its costs are kept in every budget
folder's compare.json, so that a re-run plans the same runs: finished runs are reused,
unfinished ones resume. A folder holds one scaling study: one whose budget folders hold
other budgets, architectures or seeds (or another budget's config) is refused before any
work, so that no report covers only part of what the folder holds.

`reuse` names a finished comparison of the same problem and preset (the `long` preset's
Table II folder, say) whose CPU seconds are one of the budgets: its runs of the study's
architectures and seeds are copied into that budget's folder instead of trained again,
its probed step costs plan every budget (so that the copied runs are the study's own
plan, which is checked field by field), and the report names where they were trained.

Then scaling.md, scaling.json and scaling.png in the folder: each run's test error with its
95% interval against the CPU seconds it really took, one curve per architecture, the paper's
best cell as a line, and per architecture the fit

    error = a * t^(-b)        (least squares on log error against log t)

with the CPU time at which the fit comes down to the paper's cell, or "does not cross" when
b <= 0 or that time lies beyond HORIZON times the largest budget (a plateau)."""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sidechannel.errors import UserError
from sidechannel.experiments.compare import plan, plan_on_clock, planned_differences, write_meta
from sidechannel.experiments.launch import INTERRUPTED, PlannedRun, check_run_options, execute, parse_seeds, short, threads_per_run
from sidechannel.experiments.presets import PRESETS
from sidechannel.experiments.report import run_records, write_report
from sidechannel.figures import label_log_axis, pyplot
from sidechannel.fsio import check_file_target, locks_folder, save_figure, write_text
from sidechannel.models import parse_arch
from sidechannel.outputs import SCALING_PREFIX, check_folder_kind, folder_of
from sidechannel.problems import Problem, get_problem
from sidechannel.processes import stops_on_signals
from sidechannel.runs import (
    check_comparison_files,
    copy_finished_run,
    has_comparison,
    read_comparison,
    read_config,
    read_predictions,
    read_summary,
)

SCALING_MD = "scaling.md"
SCALING_JSON = "scaling.json"
SCALING_PNG = "scaling.png"
MIN_BUDGETS = 3  # a power law has two parameters: a third point is the least that tests it
MIN_SPAN = 8.0  # largest budget / smallest: less, and the slope is noise
HORIZON = 100.0  # a crossing beyond this many times the largest budget is a plateau: "does not cross"
DOES_NOT_CROSS = "does not cross"


# ----------------------------------------------------------------------------- the fit


@dataclass(frozen=True)
class PowerLaw:
    """error = a * t^(-b), fitted on `points` runs (t in CPU seconds)."""

    a: float
    b: float
    points: int

    def error(self, seconds: float | np.ndarray) -> float | np.ndarray:
        return self.a * np.power(seconds, -self.b)


def fit_power_law(seconds: Sequence[float], errors: Sequence[float]) -> PowerLaw | None:
    """The least-squares line through (log t, log error), as a power law; None when fewer
    than two points have a positive time and error (log 0 is undefined: a run at zero error
    is left out) or their times are all equal."""
    t, e = np.asarray(seconds, np.float64), np.asarray(errors, np.float64)
    keep = (t > 0) & (e > 0) & np.isfinite(t) & np.isfinite(e)
    x, y = np.log(t[keep]), np.log(e[keep])
    if len(x) < 2 or np.ptp(x) == 0:
        return None
    slope, intercept = np.polyfit(x, y, 1)
    return PowerLaw(a=float(math.exp(intercept)), b=float(-slope), points=int(len(x)))


def crossing(law: PowerLaw, target: float, largest: float, horizon: float = HORIZON) -> float | None:
    """The CPU seconds t at which a * t^(-b) = target; None when the fit does not fall (b <= 0),
    t lies beyond `horizon` times the `largest` budget ("does not cross"), or t is too small
    for a float (a nearly flat fit below the target: it was below it before any budget)."""
    if law.b <= 0 or target <= 0:
        return None
    log_t = (math.log(law.a) - math.log(target)) / law.b  # in logs: no overflow on a slope near 0
    if log_t > math.log(horizon * largest):
        return None
    t = math.exp(log_t)
    return t if t > 0 else None  # exp underflows to 0 below log t of about -745 (t of 5e-324 s)


def paper_best(problem: Problem) -> float | None:
    """The paper's best Table II cell of the problem (its "T!" cells left out), or None."""
    cells = [v for v in problem.paper_errors.values() if v is not None]
    return min(cells) if cells else None


# ----------------------------------------------------------------------------- checks


def parse_budgets(text: str | Sequence[float]) -> list[float]:
    """`"225,900,1800"` -> [225.0, 900.0, 1800.0], ascending: at least MIN_BUDGETS distinct
    positive numbers of CPU seconds, the largest at least MIN_SPAN times the smallest."""
    items = [str(t).strip() for t in text] if not isinstance(text, str) else [t.strip() for t in text.split(",")]
    given = ",".join(items)
    budgets = []
    for item in items:
        try:
            value = float(item)
        except ValueError:
            raise UserError(f"--budgets {given}: {item!r} is not a number of CPU seconds; give numbers > 0, e.g. 225,900,1800") from None
        if not (math.isfinite(value) and value > 0):
            raise UserError(f"--budgets {given}: {item} is not a budget; each is a number of CPU seconds > 0")
        budgets.append(value)
    if len(set(budgets)) != len(budgets):
        raise UserError(f"--budgets {given}: a budget is repeated; give each once")
    if len(budgets) < MIN_BUDGETS:
        raise UserError(f"--budgets {given}: {len(budgets)} budgets; a scaling law needs at least {MIN_BUDGETS}, e.g. 225,900,1800")
    span = max(budgets) / min(budgets)
    if span < MIN_SPAN:
        raise UserError(f"--budgets {given}: they span {span:.3g}x; give budgets whose largest is at least {MIN_SPAN:g} times the smallest")
    return sorted(budgets)


def budget_name(seconds: float) -> str:
    """The comparison folder of a budget: `cpu225`, `cpu0.5` (SCALING_PREFIX, which tells a scaling folder)."""
    return f"{SCALING_PREFIX}{int(seconds)}" if float(seconds).is_integer() else f"{SCALING_PREFIX}{seconds!r}"


def check_scaling(problem_id: str, *, archs: Sequence[str], budgets: str | Sequence[float], preset: str) -> tuple[Problem, list[float]]:
    """Every input of a scaling study that is not a run option (`check_run_options`), before
    any work: the problem, the architectures, the budgets, and a preset whose budget for the
    problem is in CPU seconds."""
    problem = get_problem(problem_id)
    if not archs:
        raise UserError("give at least one --arch, e.g. --arch mixin --arch activation-deconv")
    for arch in archs:
        parse_arch(arch)
    if len(set(archs)) != len(archs):
        raise UserError(f"an architecture is named twice in {', '.join(archs)}")
    budgets = parse_budgets(budgets)
    if preset not in PRESETS:
        raise UserError(f"unknown preset {preset!r}; known: {', '.join(PRESETS)}")
    if PRESETS[preset].budget(problem.id).cpu_seconds is None:
        timed = [name for name, p in PRESETS.items() if p.budget(problem.id).cpu_seconds is not None]
        raise UserError(
            f"--preset {preset}: its budget for {problem.id} is in steps; a scaling study needs one in CPU seconds: {', '.join(timed)}"
        )
    return problem, budgets


def check_reuse(reuse: str | Path, problem: Problem, budgets: Sequence[float], preset: str) -> dict:
    """The comparison folder whose runs a study reuses (`reuse`), before any work: one of
    `problem` under `preset`, on the CPU clock at one of `budgets`, with its probed step
    costs; returns its compare.json."""
    reuse = Path(reuse)
    if not has_comparison(reuse):
        raise UserError(f"--reuse {reuse}: not a comparison folder (no compare.json); give the folder of a `compare` or `reproduce` run")
    meta = read_comparison(reuse)
    config = meta.get("config", {})
    if meta.get("problem") != problem.id:
        raise UserError(f"--reuse {reuse}: its runs are of {meta.get('problem')}, not {problem.id}")
    had = (meta.get("preset") or {}).get("name")
    if had != preset:
        raise UserError(f"--reuse {reuse}: its runs are under the {had} preset, not {preset}; give --preset {had}")
    seconds = config.get("time_limit")
    if config.get("clock") != "cpu" or seconds not in budgets:
        had = "no CPU-second budget" if config.get("clock") != "cpu" or seconds is None else f"{seconds:g} CPU s a run"
        raise UserError(f"--reuse {reuse}: its runs had {had}, not one of --budgets {','.join(f'{b:g}' for b in budgets)}")
    if not meta.get("costs"):
        raise UserError(f"--reuse {reuse}: its compare.json keeps no probed step costs, so the study could not plan its runs alike")
    return meta


def _reused(reuse: Path, runs: Sequence[PlannedRun]) -> list[tuple[Path, Path]]:
    """(source, destination) for each of `runs` not finished yet whose run `reuse` holds
    finished; a source of another plan (_PLANNED_FIELDS) is refused: it would not be the
    budget's run."""
    pairs = []
    for run in runs:
        src = reuse / run.path.name
        if read_summary(run.path) is not None or read_summary(src) is None:
            continue
        diff = planned_differences(read_config(src), run.config)
        if diff:
            raise UserError(
                f"--reuse {reuse}: its run {src.name} differs from the study's plan in {', '.join(diff)}; it cannot stand for it"
            )
        pairs.append((src, run.path))
    return pairs


# ----------------------------------------------------------------------------- planning and running


def _saved_costs(folder: Path) -> dict:
    return read_comparison(folder).get("costs", {}) if has_comparison(folder) else {}


def plan_scaling(
    problem_id: str,
    out: str | Path,
    *,
    archs: Sequence[str],
    budgets: Sequence[float],
    preset: str = "long",
    seeds: Sequence[int] = (0,),
    threads: int | None = None,
    device: str = "cpu",
    costs: Mapping[str, dict] | None = None,
) -> list[tuple[float, dict, list[PlannedRun]]]:
    """Per budget (ascending): its comparison's meta data (compare.json) and runs, in
    out/cpu{budget}. An architecture's step is probed once, in the smallest budget's plan
    (where the probe's share of the budget is least), and its costs plan the other budgets;
    `costs` (a reused comparison's) are known from the start; a folder that kept costs plans
    from its own, so that a re-run plans the same runs. Creates nothing."""
    out = Path(out)
    shared: dict = dict(costs or {})
    plans = []
    for seconds in budgets:
        folder = out / budget_name(seconds)
        kwargs = dict(preset=preset, archs=list(archs), seeds=list(seeds), overrides={"time_limit": float(seconds)}, device=device)
        known = {**shared, **_saved_costs(folder)}
        if all(a in known for a in archs):
            meta, runs = plan(problem_id, folder, **kwargs, costs=known)
        else:
            meta, runs = plan_on_clock(problem_id, folder, threads=threads, **kwargs)
        shared = {**meta.get("costs", {}), **shared}
        if has_comparison(folder) and "reused" in (kept := read_comparison(folder)):
            meta["reused"] = kept["reused"]  # a re-run without --reuse still says where those runs came from
        plans.append((float(seconds), meta, runs))
    return plans


def _check_same_study(out: Path, budgets: Sequence[float], archs: Sequence[str], seeds: Sequence[int]) -> None:
    """A folder holds one scaling study: one whose budget folders (their compare.json) hold
    other budgets, architectures or seeds is refused (its report would cover only some of
    them); each budget folder's own budget and config are `plan`'s to check."""
    metas = [read_comparison(f) for f in sorted(out.glob("cpu*")) if has_comparison(f)]
    if not metas:
        return
    had = (
        sorted({float(m["config"]["time_limit"]) for m in metas}),
        list(dict.fromkeys(a for m in metas for a in m["archs"])),
        sorted({s for m in metas for s in m["seeds"]}),
    )
    if (set(had[0]), set(had[1]), set(had[2])) != (set(budgets), set(archs), set(seeds)):

        def text(b, a, s):
            return short(f"{', '.join(a)} at {', '.join(f'{x:g}' for x in b)} CPU s (seeds {', '.join(map(str, s))})", 160)

        raise UserError(f"{out} holds a scaling study of {text(*had)}, not {text(budgets, archs, seeds)}; give another --out")


@stops_on_signals(INTERRUPTED)
@locks_folder("out", "scaling folder", check=folder_of("scaling"))
def scaling(
    problem_id: str,
    out: str | Path,
    *,
    archs: Sequence[str],
    budgets: str | Sequence[float],
    preset: str = "long",
    seeds: Sequence[int] = (0,),
    jobs: int = 1,
    threads: int | None = None,
    progress: bool = True,
    isolate: bool = True,
    device: str = "cpu",
    reuse: str | Path | None = None,
) -> Path:
    """Train `archs` on `problem_id` under `preset` at each of `budgets` CPU seconds per run
    (one comparison folder per budget in `out`, all runs `jobs` at once), then write
    scaling.md, scaling.json and scaling.png; returns scaling.md.

    isolate: train each run in a fresh process (False: one after another in this one).
    reuse: a finished comparison whose runs stand for the budget of its CPU seconds (the
    module's docstring)."""
    problem, budgets = check_scaling(problem_id, archs=archs, budgets=budgets, preset=preset)
    seeds = parse_seeds(list(seeds))
    check_run_options(preset=preset, jobs=jobs, threads=threads, executor="local", device=device)
    out = Path(out)
    check_folder_kind(out, "scaling")
    _check_same_study(out, budgets, archs, seeds)
    source = None if reuse is None else check_reuse(reuse, problem, budgets, preset)
    plans = plan_scaling(
        problem.id,
        out,
        archs=archs,
        budgets=budgets,
        preset=preset,
        seeds=seeds,
        threads=threads_per_run(threads, jobs),
        device=device,
        costs=None if source is None else source["costs"],
    )
    copies = []
    if source is not None:
        seconds, meta, runs = next(p for p in plans if p[0] == source["config"]["time_limit"])
        copies = _reused(Path(reuse), runs)
        if copies:
            had = meta.get("reused", {}).get("runs", [])
            names = list(dict.fromkeys([*had, *(dst.name for _, dst in copies)]))
            meta["reused"] = {"from": str(reuse), "machine": source.get("machine"), "torch": source.get("torch"), "runs": names}
    for name in (SCALING_MD, SCALING_JSON, SCALING_PNG):
        check_file_target(out / name)
    for seconds, _, _ in plans:
        check_comparison_files(out / budget_name(seconds))
    for seconds, meta, _ in plans:
        write_meta(out / budget_name(seconds), meta)
    for src, dst in copies:
        copy_finished_run(src, dst)
    execute([run for _, _, runs in plans for run in runs], jobs=jobs, threads=threads, progress=progress, isolate=isolate)
    for seconds, _, _ in plans:
        write_report(out / budget_name(seconds))
    return write_scaling_report(out, problem, budgets, archs=archs, preset=preset, seeds=seeds)


def scaling_folders(out: str | Path, budgets: Sequence[float]) -> list[Path]:
    """The comparison folders of a scaling study in `out`, one per budget."""
    return [Path(out) / budget_name(s) for s in budgets]


# ----------------------------------------------------------------------------- the report


def _points(out: Path, problem: Problem, budgets: Sequence[float]) -> list[dict]:
    """One record per planned run of every budget: its test error with its 95% interval
    and the CPU seconds it took, or its state (failed, unfinished)."""
    points = []
    for seconds in budgets:
        folder = out / budget_name(seconds)
        for rec in run_records(folder):
            point = {
                "arch": rec["arch"],
                "seed": rec["seed"],
                "budget": seconds,
                "run": f"{folder.name}/{rec['run']}",
                "state": rec["state"],
            }
            if rec["state"] == "done":
                s = rec["summary"]
                err, low, high = problem.task.interval(*read_predictions(folder / rec["run"]))
                point.update(cpu_seconds=s["cpu_seconds"], steps=s["steps"], test_error=err, low=low, high=high)
            elif rec["state"] == "failed":
                point["error"] = rec["error"]
            points.append(point)
    order = {arch: i for i, arch in enumerate(dict.fromkeys(p["arch"] for p in points))}
    return sorted(points, key=lambda p: (order[p["arch"]], p["seed"], p["budget"]))  # a curve's runs together


def _seconds(value: float) -> str:
    """CPU seconds for a table: 1,834 or 0.46."""
    return f"{value:,.0f}" if value >= 100 else f"{value:.3g}"


def _reach_text(law: PowerLaw | None, reach: float | None, target: float | None, budgets: Sequence[float]) -> str:
    if target is None or law is None:
        return "-"
    if reach is not None:
        return _seconds(reach) + (" (before the smallest budget)" if reach < min(budgets) else "")
    if law.b <= 0 and law.error(max(budgets)) <= target:
        return "below it already; the fit does not fall"
    if law.b > 0 and law.error(min(budgets)) <= target:
        return "below it already, from before the smallest budget"
    return DOES_NOT_CROSS


def write_scaling_report(
    out: str | Path, problem: Problem, budgets: Sequence[float], *, archs: Sequence[str], preset: str, seeds: Sequence[int]
) -> Path:
    """scaling.md, scaling.json and scaling.png of a scaling folder whose budget folders hold
    their runs (finished or not); returns scaling.md."""
    out = Path(out)
    task = problem.task
    scale = 100 if task.classification else 1
    target = paper_best(problem)
    largest = max(budgets)
    points = _points(out, problem, budgets)
    fits = {}
    for arch in archs:
        done = [p for p in points if p["arch"] == arch and p["state"] == "done"]
        law = fit_power_law([p["cpu_seconds"] for p in done], [p["test_error"] for p in done])
        reach = crossing(law, target, largest) if law is not None and target is not None else None
        fits[arch] = {
            "law": law,
            "zero": sum(p["test_error"] <= 0 for p in done),
            "reach": reach,
            "text": _reach_text(law, reach, target, budgets),
        }
    meta = read_comparison(out / budget_name(budgets[0]))
    reused = {s: m["reused"] for s in budgets if "reused" in (m := read_comparison(out / budget_name(s)))}

    names = ", ".join(f"`{budget_name(s)}/`" for s in budgets)
    lines = [
        f"# Scaling with CPU time on {problem.name} ({problem.id})",
        "",
        f"Each architecture trained under the `{preset}` preset's budget with its CPU seconds per run set to "
        f"{', '.join(f'{s:g}' for s in budgets)} (the `cpu` clock: CPU seconds of the run's process, all its threads"
        + ("; its cosine follows that clock" if meta["config"].get("schedule") == "cosine-time" else "")
        + f"); seeds {', '.join(map(str, seeds))}; one comparison folder per budget ({names}), "
        f"each with its own report.md. Test error: the full test set, once per run, with its 95% interval ({task.interval_name}). "
        f"Fit per architecture: {task.error_name} = a · t^(-b), least squares on log error against log t over its runs, "
        "t the CPU seconds each run really took. "
        + (
            f"Crossing: the CPU seconds at which the fit comes down to the paper's best Table II cell ({task.format(target)}); "
            f'"{DOES_NOT_CROSS}" when b ≤ 0 or it lies beyond {HORIZON:g} times the largest budget (a plateau).'
            if target is not None
            else "The paper has no cell for this problem: no crossing."
        ),
        f"Machine: {meta['machine']}; torch {meta['torch']}.",
        *[
            f"Runs in `{budget_name(seconds)}/` trained in {r['from']} and copied here, not trained again "
            f"({len(r['runs'])} of them; machine: {r['machine']}; torch {r['torch']})."
            for seconds, r in reused.items()
        ],
        "",
        "| architecture | budget (CPU s) | seed | CPU s taken | steps | test | 95% interval |",
        "|---|---|---|---|---|---|---|",
    ]
    for p in points:
        if p["state"] == "done":
            lines.append(
                f"| {p['arch']} | {p['budget']:g} | {p['seed']} | {_seconds(p['cpu_seconds'])} | {p['steps']:,} | "
                f"{task.format(p['test_error'])} | [{task.format(p['low'])}, {task.format(p['high'])}] |"
            )
        else:
            lines.append(f"| {p['arch']} | {p['budget']:g} | {p['seed']} | {p['state']} | | | |")
    lines += [
        "",
        "| architecture | runs in the fit | a | b | fit at the largest budget | reaches the paper's cell at (CPU s) |",
        "|---|---|---|---|---|---|",
    ]
    notes = []
    for arch, f in fits.items():
        law = f["law"]
        if law is None:
            lines.append(f"| {arch} | 0 | - | - | - | - |")
        else:
            lines.append(f"| {arch} | {law.points} | {law.a:.4g} | {law.b:.3f} | {task.format(float(law.error(largest)))} | {f['text']} |")
        if law is not None and law.points == 3:
            notes.append(f"- {arch}: two parameters fitted on 3 points; read b as a trend, not a law (more seeds or budgets test it).")
        if law is not None and law.points == 2:
            notes.append(f"- {arch}: a line through 2 points, not a fit: nothing tests it.")
        if f["zero"]:
            notes.append(f"- {arch}: {f['zero']} run(s) at zero test error, left out of the fit (log 0 is undefined).")
        if law is None:
            notes.append(f"- {arch}: fewer than 2 finished runs with a positive error: no fit.")
    if notes:
        lines += [""] + notes
    lines += ["", f"![{task.error_name} against CPU seconds]({SCALING_PNG})", ""]

    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7, 4.8))
    colors = plt.get_cmap("tab10").colors
    for i, (arch, f) in enumerate(fits.items()):
        shown = [p for p in points if p["arch"] == arch and p["state"] == "done" and p["test_error"] > 0]
        if not shown:
            continue
        color = colors[i % 10]
        t = np.array([p["cpu_seconds"] for p in shown])
        e = np.array([p["test_error"] for p in shown]) * scale
        below = e - np.array([p["low"] for p in shown]) * scale
        above = np.array([p["high"] for p in shown]) * scale - e
        ax.errorbar(t, e, yerr=[below, above], fmt="o", ms=4, capsize=3, color=color, label=arch)
        law = f["law"]
        if law is not None:
            grid = np.geomspace(t.min(), t.max(), 50)
            ax.plot(grid, law.error(grid) * scale, color=color, lw=1)
            if f["reach"] is not None and f["reach"] > t.max():
                ahead = np.geomspace(t.max(), f["reach"], 50)
                ax.plot(ahead, law.error(ahead) * scale, color=color, lw=1, ls="--")
    if target is not None:
        ax.axhline(target * scale, color="k", lw=0.8, ls=":", label="paper's best cell")
    ax.set_xscale("log")
    ax.set_yscale("log")
    label_log_axis(ax.xaxis, *ax.get_xlim())
    label_log_axis(ax.yaxis, *ax.get_ylim())
    ax.set_xlabel("CPU seconds of the run")
    ax.set_ylabel(f"test {task.error_name}" + (" (%)" if task.classification else ""))
    ax.grid(alpha=0.3, which="both")
    if ax.get_legend_handles_labels()[0]:  # none when every run failed
        ax.legend(fontsize=8)
    ax.set_title(f"{problem.name}: test error against CPU time (fit dashed beyond the runs)", fontsize=10)
    fig.tight_layout()
    save_figure(fig, out / SCALING_PNG, dpi=110)
    plt.close(fig)

    path = out / SCALING_MD
    write_text(path, "\n".join(lines))
    record = {
        "problem": problem.id,
        "preset": preset,
        "budgets": list(budgets),
        "seeds": list(seeds),
        "archs": list(archs),
        "paper_best": target,
        "horizon": HORIZON,
        "runs": points,
        "fits": {
            arch: {
                "a": None if f["law"] is None else f["law"].a,
                "b": None if f["law"] is None else f["law"].b,
                "points": 0 if f["law"] is None else f["law"].points,
                "crossing_seconds": f["reach"],
                "crossing": f["text"],
            }
            for arch, f in fits.items()
        },
        "machine": meta["machine"],
        "torch": meta["torch"],
        "reused": {budget_name(s): r for s, r in reused.items()},
    }
    write_text(out / SCALING_JSON, json.dumps(record, indent=2) + "\n")
    return path
