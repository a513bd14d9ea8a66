"""The comparison report: Table II for one problem, ours beside the paper's, with the
measured costs, as report.md, table.csv and table.json, plus the figures (Figs. 9-14).

Which number is which: the curve, its smoothed value, time-to-error and the choice of
the best architecture read the validation set; the test set is evaluated once per run,
on its final weights, and only reported. Each architecture is compared with the best one
on the same test examples by a paired test (exact McNemar for error rates, Wilcoxon
signed-rank on squared errors for RMSE), per seed; error rates carry Wilson intervals.

With several seeds every cell is the mean ± the standard deviation over the seeds
(sample standard deviation, n - 1), and the seeds' own values are kept beside it.
A run that failed is a row marked failed, with its message. Run folders written before
the validation split (version 0.1) have no validation error: their best architecture is
chosen on the test error, and the report says so.
"""

from __future__ import annotations

import csv
import io
import json
import math
from pathlib import Path

from sidechannel.data import config_problem
from sidechannel.experiments.plots import plot_curves, plot_maps, plot_regression
from sidechannel.experiments.probe import EVALUATIONS
from sidechannel.fsio import write_text
from sidechannel.models import PAPER_FAMILIES, arch_family
from sidechannel.models.registry import model_class
from sidechannel.runs import (
    REPORT,
    TABLE_CSV,
    TABLE_JSON,
    check_comparison_files,
    has_checkpoint,
    has_predictions,
    read_comparison,
    read_config,
    read_failure,
    read_predictions,
    read_summary,
    run_dirs,
)
from sidechannel.stats import error_interval, format_p
from sidechannel.tasks import Task, get_task

COLUMNS = [
    ("arch", "architecture"),
    ("smoothed_val_error", "validation (smoothed)"),
    ("val_error", "validation"),
    ("test_error", "test (once)"),
    ("train_error", "train error"),
    ("gap", "gap (test - train)"),
    ("paper_error", "paper (Table II)"),
    ("params", "parameters"),
    ("seconds_per_step", "s/step"),
    ("examples_per_second", "examples/s"),
    ("peak_memory_mb", "peak memory MB"),
    ("time_to_error", "time to error (s)"),
    ("steps", "steps"),
    ("status", "status"),
]
ERRORS = ("smoothed_val_error", "val_error", "test_error", "train_error", "gap")
NUMBERS = ERRORS + ("params", "seconds", "cpu_seconds", "seconds_per_step", "examples_per_second", "peak_memory_mb", "steps")


NOT_CONVERGED = "T!"  # the paper's mark for "did not converge in a day"


def fmt_mean_std(mean, std, task: Task) -> str:
    if mean is None:
        return "-"
    return task.format(mean) + ("" if std is None else f" ± {task.format_spread(std, mean)}")


def mean_std(values: list[float]) -> tuple[float | None, float | None]:
    """Mean and sample standard deviation (None with fewer than two values)."""
    if not values:
        return None, None
    mean = sum(values) / len(values)
    if len(values) < 2:
        return mean, None
    return mean, math.sqrt(sum((v - mean) ** 2 for v in values) / (len(values) - 1))


def run_records(folder: Path) -> list[dict]:
    """One record per planned run of a comparison: its summary (state done), its failure
    (state failed, with error), or state unfinished."""
    folder = Path(folder)
    meta = read_comparison(folder)
    planned = meta.get("runs")
    if planned is None:  # a comparison folder written before compare.json listed its runs
        planned = []
        for run in run_dirs(folder):
            cfg = read_config(run)
            planned.append({"run": run.name, "arch": cfg["arch"], "seed": cfg["seed"]})
    records = []
    for p in planned:
        run = folder / p["run"]
        summary = read_summary(run)
        if summary is not None:
            summary = dict(summary, gap=summary["test_error"] - summary["train_error"])
            if "smoothed_test_error" in summary:  # before the validation split: the curve was the test pool's
                summary.setdefault("smoothed_val_error", None)
                summary.setdefault("val_error", None)
            records.append({**p, "state": "done", "summary": summary})
        elif (failure := read_failure(run)) is not None:
            records.append({**p, "state": "failed", "error": failure["error"]})
        else:
            records.append({**p, "state": "unfinished"})
    return records


def aggregate(arch: str, records: list[dict], task: Task, paper: dict) -> dict:
    """One table row for an architecture over its seeds."""
    done = [r for r in records if r["state"] == "done"]
    row = {"arch": arch, "task": task.name, "seeds": [r["seed"] for r in records], "runs": [r["run"] for r in records]}
    row["values"] = {k: [r["summary"].get(k) if r["state"] == "done" else None for r in records] for k in NUMBERS}
    row["std"] = {}
    for k in NUMBERS:
        row[k], row["std"][k] = mean_std([v for v in row["values"][k] if v is not None])
    levels = {}
    for r in done:
        for level, t in r["summary"]["time_to_error"].items():
            levels.setdefault(level, []).append(t)
    row["time_to_error"] = {
        level: {"mean": mean_std([t for t in ts if t is not None])[0], "reached": sum(t is not None for t in ts), "of": len(ts)}
        for level, ts in levels.items()
    }
    family = arch_family(arch)
    row["paper_error"] = paper.get(family) if family in paper else None
    row["in_paper"] = family in paper
    failed = [r for r in records if r["state"] == "failed"]
    row["errors"] = {str(r["seed"]): r["error"] for r in failed}
    statuses = sorted({r["summary"]["status"] for r in done})
    parts = []
    if done:
        parts.append("/".join(statuses) + ("" if len(records) == 1 else f" ({len(done)} of {len(records)})"))
    if failed:
        parts.append(f"failed{'' if len(records) == 1 else f' ({len(failed)})'}: {failed[0]['error']}")
    if len(done) + len(failed) < len(records):
        parts.append(f"unfinished ({len(records) - len(done) - len(failed)})")
    row["status"] = "; ".join(parts)
    row["precision"] = sorted({r["summary"]["precision"] for r in done if "precision" in r["summary"]})
    return row


def choose_best(rows: list[dict]) -> tuple[dict | None, str]:
    """The row with the lowest mean validation error, and the set it was chosen on
    ("validation"; "test" only for runs made before the validation split)."""
    scored = [r for r in rows if r.get("test_error") is not None]
    if not scored:
        return None, "validation"
    if all(r.get("val_error") is not None for r in scored):
        return min(scored, key=lambda r: r["val_error"]), "validation"
    return min(scored, key=lambda r: r["test_error"]), "test"


def table_rows(folder: Path) -> tuple[dict, list[dict], list[dict]]:
    """(meta, rows per architecture in the comparison's order, records per run)."""
    folder = Path(folder)
    meta = read_comparison(folder)
    problem = config_problem(meta["config"])
    records = run_records(folder)
    archs = list(dict.fromkeys(meta.get("archs", []) + [r["arch"] for r in records]))
    rows = [aggregate(a, [r for r in records if r["arch"] == a], problem.task, problem.paper_errors) for a in archs]
    return meta, [r for r in rows if r["runs"]], records


def _cell(key: str, r: dict) -> str:
    v = r.get(key)
    task = get_task(r["task"])
    if key in ERRORS:
        return fmt_mean_std(v, r["std"][key], task)
    if key == "paper_error":
        return task.format(v, none=NOT_CONVERGED) if r["in_paper"] else "-"
    if v is None:
        return "-"
    if key == "params":
        return f"{v:,.0f}"
    if key == "seconds_per_step":
        return f"{v * 1000:.1f} ms"
    if key in ("examples_per_second", "peak_memory_mb", "steps"):
        return f"{v:,.0f}"
    if key == "time_to_error":
        cells = []
        for level, t in v.items():
            label = task.format_level(float(level))
            value = "-" if t["mean"] is None else f"{t['mean']:.0f}"
            cells.append(f"{label}: {value}" + ("" if t["reached"] in (0, t["of"]) else f" ({t['reached']}/{t['of']})"))
        return ", ".join(cells)
    return str(v).replace("|", "/")


def steps_got(config: dict, rows: list[dict]) -> str:
    """The step budget, or, where the time cap stopped runs before it, the steps they
    reached: "1,500", or "245-335 of 1,500". Read per run (each row's per-seed values),
    since a mean over seeds would hide one seed stopped early."""
    got = [round(v) for r in rows for v in r["values"]["steps"] if v is not None]
    if not got or min(got) >= config["steps"]:
        return f"{config['steps']:,}"
    lo, hi = min(got), max(got)
    return f"{lo:,} of {config['steps']:,}" if lo == hi else f"{lo:,}-{hi:,} of {config['steps']:,}"


def cpu_seconds_got(rows: list[dict]) -> str:
    """The CPU seconds the runs took: "1,802" or "1,799-1,815" (empty where none says)."""
    got = [round(v) for r in rows for v in r["values"].get("cpu_seconds", []) if v is not None]
    if not got:
        return ""
    return f"{min(got):,}" if min(got) == max(got) else f"{min(got):,}-{max(got):,}"


def steps_reached(rows: list[dict]) -> str:
    """The steps the runs reached, as a range ("4,210-15,880"): under a budget in CPU
    seconds each architecture's step costs differ, and the cap is not the budget."""
    got = [round(v) for r in rows for v in r["values"]["steps"] if v is not None]
    if not got:
        return "-"
    return f"{min(got):,}" if min(got) == max(got) else f"{min(got):,}-{max(got):,}"


def machine_line(meta: dict, records: list[dict]) -> str:
    """The machines the runs trained on, as their summaries name them (with the CPU's
    speed-deciding flags); the comparison's planning machine for runs made before summaries
    named theirs; and the torch threads each run trained on ("; 1 torch thread per run")."""
    named = [r["summary"]["machine"] for r in records if r["state"] == "done" and r["summary"].get("machine")]
    threads = sorted({r["summary"]["threads"] for r in records if r["state"] == "done" and r["summary"].get("threads")})
    per_run = ""
    if threads:
        count = str(threads[0]) if len(threads) == 1 else f"{threads[0]}-{threads[-1]}"
        per_run = f"; {count} torch thread{'s' if threads[-1] > 1 else ''} per run"
    return (", and ".join(dict.fromkeys(named)) if named else meta["machine"]) + per_run


def on_cpu_clock(meta: dict) -> bool:
    """Whether the comparison's budget is in CPU seconds (a preset such as `long`)."""
    return meta["preset"].get("budget", {}).get("cpu_seconds") is not None


def budget_text(meta: dict, rows: list[dict]) -> str:
    """The budget a comparison's runs got, in words (for the report and Table II)."""
    c = meta["config"]
    precision = sorted({p for r in rows for p in r.get("precision", [])})
    if on_cpu_clock(meta):
        got = cpu_seconds_got(rows)
        return (
            f"preset `{meta['preset']['name']}`: {c['time_limit']:g} CPU seconds per run"
            + (f" (the runs took {got})" if got else "")
            + f", batch {c['batch_size']}, {steps_reached(rows)} steps as each architecture's step allowed, "
            + _data_sentence(c)
            + (f", precision {'/'.join(precision)}" if precision else "")
        )
    return (
        f"preset `{meta['preset']['name']}`: {steps_got(c, rows)} steps of batch {c['batch_size']}, "
        + _data_sentence(c)
        + (f", at most {c['time_limit']:g} s per run" if c.get("time_limit") else "")
        + (f", precision {'/'.join(precision)}" if precision else "")
    )


def _data_sentence(c: dict) -> str:
    """Where the training examples and the test pool came from, and the recipe's extras."""
    if c.get("online"):
        recipe = "fresh examples every step" + (", a random symmetry each" if c.get("augment") else "")
        decay = {"cosine": "cosine", "cosine-time": "cosine over the time budget"}.get(c.get("schedule"))
        warm = "2% warm-up" if c.get("clock") == "cpu" and c.get("schedule") == "cosine-time" else f"{c.get('warmup', 0)} warm-up steps"
        schedule = f", {warm} then {decay}" if decay else ""
        return f"{recipe}{schedule}, test pool {c['test_size']:,}"
    if c.get("data") is None:
        return f"{c['train_size']:,} training examples, test pool {c['test_size']:,}"
    pool = f"test pool {c['test_data']}" if c.get("test_data") else f"test pool the last {c['test_size']:,} rows of it"
    return f"training examples from {c['data']}, {pool}"


def write_report(folder: Path) -> Path:
    folder = Path(folder)
    check_comparison_files(folder)  # a link in place of report.md is refused before any work
    meta, table, records = table_rows(folder)
    problem = config_problem(meta["config"])
    best, basis = choose_best(table)
    paired = paired_rows(folder, table, records, problem.task, best) if best is not None else []
    choice = {"best": None if best is None else best["arch"], "chosen_on": basis}
    write_text(
        folder / TABLE_JSON, json.dumps({"meta": meta, "rows": table, "runs": records, "choice": choice, "paired": paired}, indent=2) + "\n"
    )
    csv_text = io.StringIO(newline="")
    w = csv.writer(csv_text)
    w.writerow([key for key, _ in COLUMNS] + [f"{k}_std" for k in ERRORS] + ["seeds"])
    for r in table:
        w.writerow(
            [json.dumps(r.get(k)) if isinstance(r.get(k), dict) else r.get(k) for k, _ in COLUMNS]
            + [r["std"][k] for k in ERRORS]
            + [" ".join(map(str, r["seeds"]))]
        )
    write_text(folder / TABLE_CSV, csv_text.getvalue())

    done = [r for r in records if r["state"] == "done"]
    figures = []
    if done:
        figures.append(plot_curves(folder, folder / "learning_curves.png", title=f"{problem.name}: learning curves"))
    for r in table:
        first = next((rec for rec in done if rec["arch"] == r["arch"]), None)  # the maps of its first seed
        if first is not None and has_activation_map(r["arch"]):
            figure = folder / f"maps__{first['run']}.png"
            if has_checkpoint(folder / first["run"]):
                figures.append(plot_maps(folder / first["run"], figure))
            elif figure.exists():  # committed results keep the figure, not the weights
                figures.append(figure)
    if not problem.task.classification and best is not None:
        run = next(rec for rec in done if rec["arch"] == best["arch"])  # its first seed
        figures.append(plot_regression(folder / run["run"], folder / f"regression__{run['run']}.png"))

    unit = problem.task.unit(problem.target_range)
    basis_label = dict(COLUMNS)["val_error" if basis == "validation" else "test_error"]  # the column choose_best read
    c = meta["config"]
    seeds = meta.get("seeds", [c["seed"]])
    lines = [
        f"# {problem.name} ({problem.id}): architecture comparison",
        "",
        f"Network `{c['spec'] or problem.spec}`; {unit}. Budget: {budget_text(meta, table)}; Adam lr {c['lr']:g}; "
        f"smoothed over {c['smooth']} evaluations of {c['eval_subset']} examples "
        + (f"about {EVALUATIONS} times a run; " if on_cpu_clock(meta) else f"every {c['eval_every']} steps; ")
        + (f"seed {seeds[0]}." if len(seeds) == 1 else f"seeds {', '.join(map(str, seeds))} (mean ± standard deviation)."),
        f"Machine: {machine_line(meta, records)}; torch {meta['torch']}.",
        "",
        "| " + " | ".join(label for _, label in COLUMNS) + " |",
        "|" + "---|" * len(COLUMNS),
    ]
    lines += ["| " + " | ".join(_cell(k, r) for k, _ in COLUMNS) + " |" for r in table]
    lines += [
        "",
        (
            "The paper's column is its Table II cell for the architecture family (for the activation map, its best width). "
            if problem.paper_errors
            else f"No paper cell exists: {problem.id} is not one of the paper's problems, so its Table II has nothing to compare with. "
        )
        + "Validation (smoothed): the curve's last value, smoothed over its subset evaluations; validation: the full "
        f'validation set on the final weights. The best architecture is the one with the lowest "{basis_label}" '
        '("validation (smoothed)" chooses nothing; it shows where the curve ended). '
        "Test: the full test set, evaluated once per run on its final weights. "
        "Time to error is wall time until the smoothed validation error first reached each level; "
        "peak memory is " + (done[0]["summary"]["memory_kind"] if done else "-") + ".",
        "",
    ]
    lines += paired_section(paired, problem.task, best, basis)
    if len(seeds) > 1:
        lines += [
            "Full-test-set error of each seed:",
            "",
            "| architecture | " + " | ".join(f"seed {s}" for s in seeds) + " |",
            "|" + "---|" * (len(seeds) + 1),
        ]
        for r in table:
            by_seed = dict(zip(r["seeds"], r["values"]["test_error"]))
            cells = [
                "failed" if str(s) in r["errors"] else "-" if by_seed.get(s) is None else problem.task.format(by_seed[s]) for s in seeds
            ]
            lines.append(f"| {r['arch']} | " + " | ".join(cells) + " |")
        lines.append("")
    failures = [rec for rec in records if rec["state"] == "failed"]
    if failures:
        lines += ["Failed runs:", ""] + [f"- `{rec['run']}`: {rec['error']}" for rec in failures] + [""]
    lines += [f"![{fig.stem}]({fig.name})" for fig in figures]
    path = folder / REPORT
    write_text(path, "\n".join(lines) + "\n")
    return path


def paired_rows(folder: Path, table: list[dict], records: list[dict], task: Task, best: dict) -> list[dict]:
    """Per architecture and seed: its test error with the 95% interval, and the paired test
    against the best architecture's run of the same seed (same test examples)."""
    done = {(rec["arch"], rec["seed"]): rec for rec in records if rec["state"] == "done"}
    out = []
    for r in table:
        for seed in r["seeds"]:
            rec = done.get((r["arch"], seed))
            if rec is None or not has_predictions(folder / rec["run"]):
                continue
            pred, target = read_predictions(folder / rec["run"])
            err, lo, hi = task.interval(pred, target)
            row = {"arch": r["arch"], "seed": seed, "test_error": err, "low": lo, "high": hi, "n": len(target), "test": None}
            ref = done.get((best["arch"], seed))
            if r["arch"] != best["arch"] and ref is not None and has_predictions(folder / ref["run"]):
                ref_pred, ref_target = read_predictions(folder / ref["run"])
                if len(ref_target) == len(target) and (ref_target == target).all():
                    t = task.paired(pred, ref_pred, target)
                    row["test"] = {"only_this_worse": t.only_a_worse, "only_best_worse": t.only_b_worse, "p": t.p, "name": t.test}
            out.append(row)
    return out


def paired_section(rows: list[dict], task: Task, best: dict | None, basis: str) -> list[str]:
    """report.md's section of intervals and paired tests (`paired_rows`)."""
    if best is None or not rows:
        return []
    fmt, worse, name = task.format, task.worse, task.paired_name
    lines = [
        f"Best architecture, chosen on the {basis} error: **{best['arch']}**"
        + (" (these runs predate the validation split, so the choice read the test set)." if basis == "test" else "."),
        f"Each architecture against it on the same test examples ({name}, two-sided); 95% intervals ({task.interval_name}):",
        "",
        f"| architecture | seed | test error | 95% interval | examples only it gets {worse} | only the best gets {worse} | p |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        t = r["test"]
        paired = (
            ["-", "-", "(best)" if r["arch"] == best["arch"] else "-"]
            if t is None
            else [f"{t['only_this_worse']:,}", f"{t['only_best_worse']:,}", format_p(t["p"])]
        )
        lines.append(
            f"| {r['arch']} | {r['seed']} | {fmt(r['test_error'])} | [{fmt(r['low'])}, {fmt(r['high'])}] | " + " | ".join(paired) + " |"
        )
    return lines + [""]


def has_activation_map(arch: str) -> bool:
    """Whether the architecture's models expose `activation_map(side)`."""
    return hasattr(model_class(arch_family(arch)), "activation_map")


def best_of_all_cell(folder: Path, table: list[dict], records: list[dict], task: Task) -> str:
    """Table II's "ours, any architecture" cell: the row of all with the lowest validation
    error, its test error (mean ± std over seeds) and each seed's 95% interval."""
    best, basis = choose_best(table)
    if best is None:
        return "-"
    intervals = []
    for rec in records:
        if rec["arch"] == best["arch"] and rec["state"] == "done" and has_predictions(folder / rec["run"]):
            pred, target = read_predictions(folder / rec["run"])
            _, low, high = error_interval(task.classification, pred, target)
            intervals.append(f"[{task.format(low)}, {task.format(high)}]")
    mean = fmt_mean_std(best["test_error"], best["std"]["test_error"], task)
    return f"{mean} {' '.join(intervals)} `{best['arch']}`" + ("" if basis == "validation" else " †")


def write_table2(folders: list[Path], path: Path, sections: list[list[str]] = ()) -> Path:
    """Table II over several comparison folders: ours (paper) per problem and family;
    then each of `sections` (Markdown lines), e.g. the equal-time one of `reproduce`.

    For each family the architecture with the lowest mean validation error counts, as the
    paper's "Act" column does for widths; its cell is its test error."""
    header = ["problem"] + list(PAPER_FAMILIES.values()) + ["ours, any architecture", "range", "budget"]
    metas = [read_comparison(f) for f in folders]
    seeds = sorted({tuple(m.get("seeds", [m["config"]["seed"]])) for m in metas})
    lines = [
        "# Table II, reproduced",
        "",
        "Each cell: ours (paper). Classification: test error rate; regression: RMSE. "
        "Ours is the full-test-set error (evaluated once per run) of the family's architecture with the lowest "
        "validation error"
        + (
            ", mean ± standard deviation where a cell has several seeds (seeds " + " or ".join(", ".join(map(str, s)) for s in seeds) + ")"
            if any(len(s) > 1 for s in seeds)
            else ""
        )
        + ". Budget: steps x batch, training examples, time cap per run, precision. "
        '"Ours, any architecture": the architecture of all those run (the paper\'s families and ours) with the lowest '
        "validation error, its test error with the 95% interval of each seed's test set (Wilson; RMSE through the squared errors).",
        "",
        f"Machine: {'; '.join(dict.fromkeys(machine_line(m, run_records(f)) for m, f in zip(metas, folders))) or '-'}; "
        f"torch {metas[0]['torch'] if metas else '-'}.",
        "",
        "| " + " | ".join(header) + " |",
        "|" + "---|" * len(header),
    ]
    notes = []
    on_test = False
    for folder in folders:
        meta, table, records = table_rows(folder)
        problem = config_problem(meta["config"])
        cells = [problem.name]
        for fam in PAPER_FAMILIES:
            rows = [r for r in table if arch_family(r["arch"]) == fam]
            paper = problem.task.format(problem.paper_errors[fam], none=NOT_CONVERGED) if fam in problem.paper_errors else "-"
            best, basis = choose_best(rows)
            if best is not None:
                ours = fmt_mean_std(best["test_error"], best["std"]["test_error"], problem.task) + ("" if basis == "validation" else " †")
                on_test |= basis == "test"
            else:
                ours = "failed" if any(r["errors"] for r in rows) else "-"
            cells.append(f"{ours} ({paper})")
        cells.append(best_of_all_cell(folder, table, records, problem.task))
        cells.append(problem.task.error_range(problem.target_range))
        c = meta["config"]
        precision = sorted({p for r in table for p in r.get("precision", [])})
        steps = (
            f"{c['time_limit']:g} CPU s ({cpu_seconds_got(table) or '-'} taken), {steps_reached(table)} steps"
            if on_cpu_clock(meta)
            else f"{steps_got(c, table)}"
        )
        cells.append(
            f"{meta['preset']['name']}: {steps} x {c['batch_size']}, "
            + ("online" + (" + sym" if c.get("augment") else "") if c.get("online") else f"{c['train_size']:,} ex")
            + (f", net `{c['spec']}`" if c.get("spec") and c["spec"] != problem.spec else "")
            + (f", ≤{c['time_limit']:g} s" if c.get("time_limit") and not on_cpu_clock(meta) else "")
            + (f", {'/'.join(precision)}" if precision else "")
        )
        lines.append("| " + " | ".join(cells) + " |")
        notes += [f"- {problem.name}, `{rec['run']}`: {rec['error']}" for rec in records if rec["state"] == "failed"]
    if on_test:
        lines += ["", "† chosen on the test error: these runs were made before the validation split (version 0.1)."]
    if notes:
        lines += ["", "Failed runs:", ""] + notes
    for section in sections:
        if section:
            lines += [""] + section
    write_text(path, "\n".join(lines) + "\n")
    return path
