"""The efficient network against the paper's Table I network at equal CPU time (beyond
the paper; `reproduce --preset fast`).

A comparison run on a problem's compute-efficient network (a preset budget whose `spec`
is not the Table I network) picks its best architecture on the validation error. That
architecture is then trained again, per seed, on the Table I network for the CPU time the
efficient runs took, so that the two networks are compared like for like:

- the efficient runs' mean CPU seconds stop it on the `cpu` clock, and its cosine follows
  that clock (`cosine-time`), so it gets the same CPU time and ends annealed whatever the
  probe's error;
- the two networks' step costs, measured side by side in one probe (`sidechannel.experiments.probe`),
  give the steps that time should hold (the efficient runs' steps times the cost ratio):
  they set the warm-up (the efficient run's, scaled by the ratio) and the evaluation
  interval, and STEP_CAP times them caps the run.

A folder planned under the earlier `steps` rule (`"rule"` absent from compare.json's
`equal_time`, as in results/table2-fast) keeps it, so that it resumes and is reused as
planned: the probed steps, a cosine over them, and a cap of CAP times the efficient CPU
seconds; a probe that overestimates the Table I step then gives its runs less CPU time
than the efficient runs had. The table states the CPU seconds each run really took.

The runs go to `<problem>-table1` beside the comparison, an ordinary comparison folder
(compare.json with the probe under `equal_time`, report.md), so that an interrupted
reproduction resumes them. `equal_time_section` writes the side-by-side table with 95%
intervals and a paired test on the same test examples.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sidechannel.data import config_problem
from sidechannel.experiments.compare import plan
from sidechannel.experiments.launch import PlannedRun
from sidechannel.experiments.probe import EVALUATIONS, STEP_CAP, probe_costs
from sidechannel.experiments.report import choose_best, table_rows
from sidechannel.models import build_model
from sidechannel.models.summary import model_size
from sidechannel.runs import has_comparison, has_predictions, read_comparison, read_config, read_predictions, read_summary, run_name
from sidechannel.stats import error_interval, format_p, paired_test

CAP = 1.25  # the `steps` rule's CPU-time cap, as a multiple of the efficient runs' mean


def table1_folder(folder: Path) -> Path:
    return Path(folder).with_name(Path(folder).name + "-table1")


def plan_table1(
    folder: Path, *, threads: int | None, device: str = "auto", seeds: list[int] | None = None
) -> tuple[dict, list[PlannedRun]] | None:
    """The equal-time Table I runs of a finished comparison folder, or None where the
    comparison already ran on the Table I network or has no finished best architecture.
    seeds: those to train on the Table I network (`reproduce --seeds`), of the ones the best
    architecture finished; None: all of the folder's. A best cell given more seeds later
    (`compare --add`) does not make its Table I runs grow with it: each costs the CPU time
    of the efficient run."""
    folder = Path(folder)
    meta, rows, records = table_rows(folder)
    problem = config_problem(meta["config"])
    c = meta["config"]
    if not c.get("spec") or c["spec"] == problem.spec:
        return None
    best, basis = choose_best(rows)
    if best is None:
        return None
    wanted = meta["seeds"] if seeds is None else [seed for seed in meta["seeds"] if seed in seeds]
    finished = {seed: read_summary(folder / run_name(problem.id, best["arch"], seed)) for seed in wanted}
    finished = {seed: s for seed, s in finished.items() if s is not None and s.get("test_error") is not None}
    if not finished:
        return None
    wanted, done = list(finished), list(finished.values())
    out = table1_folder(folder)
    saved = read_comparison(out).get("equal_time") if has_comparison(out) else None
    if saved is None or saved["arch"] != best["arch"]:
        # The probe sizes its own data sets; a schedule over the clock needs the clock's budget
        # beside it (a config of `cosine-time` without a `time_limit` is refused).
        kept = ("batch_size", "eval_subset", "online", "augment", "schedule", "warmup", "precision", "problem_params", "spec", "steps")
        kept += ("time_limit", "clock")
        fields = {k: c[k] for k in kept if k in c}
        costs = {
            "efficient": probe_costs(problem.id, best["arch"], fields, threads, "cpu"),
            "table1": probe_costs(problem.id, best["arch"], {**fields, "spec": problem.spec}, threads, "cpu"),
        }
        saved = {
            "arch": best["arch"],
            "chosen_on": basis,
            "efficient_spec": c["spec"],
            "efficient_steps": round(float(np.mean([s["steps"] for s in done]))),
            "efficient_cpu_seconds": float(np.mean([s["cpu_seconds"] for s in done])),
            "costs": costs,
            "rule": "cpu-time",
        }
    ratio = saved["costs"]["efficient"]["step"] / saved["costs"]["table1"]["step"]
    steps = max(10, round(saved["efficient_steps"] * ratio))  # what the efficient runs' CPU time should hold
    if saved.get("rule", "steps") == "cpu-time":
        # The best run's own warm-up: under a CPU-second budget each architecture's comes from its probe.
        warmup = read_config(folder / run_name(problem.id, best["arch"], wanted[0])).get("warmup", c.get("warmup", 0))
        timing = {
            "steps": STEP_CAP * steps,
            "time_limit": saved["efficient_cpu_seconds"],
            "schedule": "constant" if c.get("schedule", "constant") == "constant" else "cosine-time",
            "warmup": max(1, round(warmup * ratio)) if warmup else 0,
        }
    else:
        timing = {"steps": steps, "time_limit": CAP * saved["efficient_cpu_seconds"]}
    same = ("batch_size", "lr", "train_size", "val_size", "test_size", "eval_subset", "smooth", "problem_params", "weight_decay")
    overrides = {
        **{k: c[k] for k in same if k in c},
        "spec": problem.spec,
        **timing,
        "clock": "cpu",
        "eval_every": max(1, steps // EVALUATIONS),
        "checkpoint_every": max(1, steps // 10),
    }
    # "replan": the folder's plan is the current best's (a rerun whose best changed plans that one).
    t_meta, runs = plan(
        problem.id,
        out,
        preset=meta["preset"]["name"],
        archs=[best["arch"]],
        seeds=wanted,
        overrides=overrides,
        device=device,
        existing="replan",
    )
    t_meta["equal_time"] = {**saved, "steps": steps, "ratio": ratio}
    return t_meta, runs


def _flops(problem, arch: str, spec: str) -> float:
    model = build_model(arch, main_shape=problem.main_shape, side_dim=problem.side_dim, out_dim=problem.out_dim, spec=spec)
    return model_size(model).flops_per_example


def equal_time_section(pairs: list[tuple[Path, Path]]) -> list[str]:
    """Markdown lines: per problem, the best architecture on the efficient network beside
    it on the Table I network at equal CPU time, per seed (test error, 95% interval, CPU
    seconds, steps, training FLOPs per example, paired test on the same test examples)."""
    lines = [
        "## The efficient network against Table I's, at equal CPU time",
        "",
        "The best architecture of each problem (chosen on validation) trained again on the paper's Table I network "
        "for the efficient runs' CPU time: stopped by the CPU clock there, its cosine over that time "
        f"(plans made before version 0.2.0's cosine-time: its steps scaled by the two networks' measured step-cost ratio, capped at {CAP:g}x "
        "the CPU time). Test error on the same test examples; 95% intervals; p: paired test.",
        "",
        "| problem | arch | seed | efficient: test error | 95% interval | CPU s | steps | Table I: test error | 95% interval | CPU s | steps | FLOPs/ex efficient : Table I | p |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for folder, t_folder in pairs:
        meta = read_comparison(t_folder)
        info = meta["equal_time"]
        problem = config_problem(meta["config"])
        fmt, classification = problem.task.format, problem.task.classification
        arch = info["arch"]
        flops = f"{_flops(problem, arch, info['efficient_spec']) / 1e6:,.0f}M : {_flops(problem, arch, problem.spec) / 1e6:,.0f}M"
        for seed in meta["seeds"]:
            a, b = folder / run_name(problem.id, arch, seed), t_folder / run_name(problem.id, arch, seed)
            sa, sb = read_summary(a), read_summary(b)
            if sa is None or sb is None:
                continue
            cells = [problem.name, f"`{arch}`", str(seed)]
            preds = []
            for run, s in ((a, sa), (b, sb)):
                if has_predictions(run):
                    pred, target = read_predictions(run)
                    preds.append((pred, target))
                    _, lo, hi = error_interval(classification, pred, target)
                    interval = f"[{fmt(lo)}, {fmt(hi)}]"
                else:
                    interval = "-"
                cells += [fmt(s["test_error"]), interval, f"{s['cpu_seconds']:,.0f}", f"{s['steps']:,}"]
            cells.append(flops)
            if len(preds) == 2 and np.array_equal(preds[0][1], preds[1][1]):
                cells.append(format_p(paired_test(classification, preds[0][0], preds[1][0], preds[0][1]).p))
            else:
                cells.append("-")
            lines.append("| " + " | ".join(cells) + " |")
    return lines
