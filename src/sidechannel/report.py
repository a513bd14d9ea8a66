"""The comparison report: Table II for one problem, ours beside the paper's, with the
measured costs, as report.md, table.csv and table.json, plus the figures."""

from __future__ import annotations

import csv
import json
from pathlib import Path

from sidechannel.data import config_problem
from sidechannel.plots import plot_curves, plot_maps, plot_regression, run_dirs
from sidechannel.problems import get_problem

COLUMNS = [
    ("arch", "architecture"),
    ("smoothed_test_error", "test error (smoothed)"),
    ("test_error", "full test set"),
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


def fmt_error(value, task: str) -> str:
    if value is None:
        return "T!"  # the paper's mark for "did not converge in a day"
    return f"{100 * value:.1f}%" if task == "classification" else f"{value:.3g}"


def rows(folder: Path) -> list[dict]:
    out = []
    for run in run_dirs(folder):
        summary_path = run / "summary.json"
        if summary_path.exists():
            s = json.loads(summary_path.read_text())
            s["gap"] = s["test_error"] - s["train_error"]
            s["run"] = run.name
            out.append(s)
    return out


def _cell(key: str, r: dict, paper: dict) -> str:
    v = r.get(key)
    if key in ("smoothed_test_error", "test_error", "train_error", "gap"):
        return "-" if v is None else fmt_error(v, r["task"])
    if key == "paper_error":
        family = r["arch"].partition(":")[0]
        return fmt_error(paper[family], r["task"]) if family in paper else "-"
    if key == "params":
        return f"{v:,}"
    if key == "seconds_per_step":
        return f"{v * 1000:.1f} ms"
    if key in ("examples_per_second", "peak_memory_mb"):
        return f"{v:,.0f}"
    if key == "time_to_error":
        unit = "%" if r["task"] == "classification" else ""
        return ", ".join(
            f"{float(k) * (100 if unit else 1):g}{unit}: {'-' if t is None else f'{t:.0f}'}" for k, t in v.items()
        )
    return str(v)


def write_report(folder: Path) -> Path:
    folder = Path(folder)
    meta = json.loads((folder / "compare.json").read_text())
    problem = config_problem(meta["config"])
    table = rows(folder)
    order = {r: i for i, r in enumerate(meta.get("archs", []))}
    table.sort(key=lambda r: order.get(r["arch"], len(order)))
    (folder / "table.json").write_text(json.dumps({"meta": meta, "rows": table}, indent=2) + "\n")
    with open(folder / "table.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow([key for key, _ in COLUMNS])
        for r in table:
            w.writerow([json.dumps(r.get(k)) if isinstance(r.get(k), dict) else r.get(k) for k, _ in COLUMNS])

    figures = [plot_curves(folder, folder / "learning_curves.png", title=f"{problem.name}: learning curves")]
    for r in table:
        run = folder / r["run"]
        if has_activation_map(r["arch"]):
            figures.append(plot_maps(run, folder / f"maps__{r['run']}.png"))
    if problem.task == "regression" and table:
        best = min(table, key=lambda r: r["test_error"])
        figures.append(plot_regression(folder / best["run"], folder / f"regression__{best['run']}.png"))

    lo, hi = problem.target_range
    unit = "error rate" if problem.task == "classification" else f"RMSE (targets in [{lo:g}, {hi:g}])"
    c = meta["config"]
    lines = [
        f"# {problem.name} ({problem.id}): architecture comparison",
        "",
        f"Network `{c['spec'] or problem.spec}`; {unit}. Budget: preset `{meta['preset']['name']}`, "
        f"{c['steps']} steps of batch {c['batch_size']}, Adam lr {c['lr']:g}, "
        + _data_sentence(c) +
        f"(smoothed over {c['smooth']} evaluations of {c['eval_subset']} examples every {c['eval_every']} steps), seed {c['seed']}"
        + (f", at most {c['time_limit']:g} s per run" if c.get("time_limit") else "")
        + ".",
        f"Machine: {meta['machine']}; torch {meta['torch']}.",
        "",
        "| " + " | ".join(label for _, label in COLUMNS) + " |",
        "|" + "---|" * len(COLUMNS),
    ]
    lines += ["| " + " | ".join(_cell(k, r, problem.paper_errors) for k, _ in COLUMNS) + " |" for r in table]
    paper_note = (
        "The paper's column is its Table II cell for the architecture family (for the activation map, its best width). "
        if problem.paper_errors
        else f"No paper cell exists: {problem.id} is not one of the paper's problems, so its Table II has nothing to compare with. "
    )
    lines += [
        "",
        paper_note + "Time to error is wall time until the smoothed test error first reached each level; "
        "peak memory is " + (table[0]["memory_kind"] if table else "-") + ".",
        "",
    ]
    lines += [f"![{fig.stem}]({fig.name})" for fig in figures]
    path = folder / "report.md"
    path.write_text("\n".join(lines) + "\n")
    return path


def _data_sentence(c: dict) -> str:
    """Where the training examples and the test pool came from."""
    if c.get("data") is None:
        return f"{c['train_size']:,} training examples, test pool {c['test_size']:,} "
    pool = f"test pool {c['test_data']}" if c.get("test_data") else f"test pool the last {c['test_size']:,} rows of it"
    return f"training examples from {c['data']}, {pool} "


def has_activation_map(arch: str) -> bool:
    """Whether the architecture's models expose `activation_map(side)`."""
    from sidechannel.models.registry import model_class

    return hasattr(model_class(arch.partition(":")[0]), "activation_map")


def write_table2(folders: list[Path], path: Path) -> Path:
    """Table II over several comparison folders: ours (paper) per problem and family.

    For each family the best run counts, as the paper's "Act" column does for widths."""
    families = ("activation", "mixin", "stack", "kernel", "baseline")
    header = ["problem", "Act", "Mix-In", "Stack", "Kernel", "Base", "range", "budget"]
    lines = [
        "# Table II, reproduced",
        "",
        "Each cell: ours (paper). Classification: test error rate; regression: RMSE. "
        "Ours is the full-test-set error of the best run of the family.",
        "",
        "| " + " | ".join(header) + " |",
        "|" + "---|" * len(header),
    ]
    for folder in folders:
        meta = json.loads((Path(folder) / "compare.json").read_text())
        problem = get_problem(meta["problem"])
        table = rows(folder)
        cells = [problem.name]
        for fam in families:
            runs = [r for r in table if r["arch"].partition(":")[0] == fam]
            ours = fmt_error(min(r["test_error"] for r in runs), problem.task) if runs else "-"
            paper = fmt_error(problem.paper_errors[fam], problem.task) if fam in problem.paper_errors else "-"
            cells.append(f"{ours} ({paper})")
        lo, hi = problem.target_range
        cells.append("[0, 100%]" if problem.task == "classification" else f"[{lo:g}, {hi:g}]")
        c = meta["config"]
        cells.append(f"{meta['preset']['name']}: {c['steps']} x {c['batch_size']}")
        lines.append("| " + " | ".join(cells) + " |")
    path.write_text("\n".join(lines) + "\n")
    return path
