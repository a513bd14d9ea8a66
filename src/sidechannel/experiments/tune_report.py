"""The report of a tuning study (sidechannel.experiments.tune): report.md with the best trial, its
test error (evaluated once), the command that trains it, the leading trials and the
failed ones, and four figures drawn by optuna.visualization.matplotlib and matplotlib:
the optimization history, the parameter importances (PED-ANOVA, no scikit-learn), a
parallel-coordinate plot, and validation error against milliseconds per step with the
Pareto front."""

from __future__ import annotations

import json
import shlex
import warnings
from pathlib import Path

import numpy as np

from sidechannel.config import train_command
from sidechannel.data import resolve_problem
from sidechannel.figures import pyplot
from sidechannel.fsio import save_figure, write_text
from sidechannel.runs import load_config, read_predictions


def _save(ax, path: Path) -> Path | None:
    fig = ax.figure if hasattr(ax, "figure") else np.ravel(ax)[0].figure
    fig.set_size_inches(8, 4.8)
    fig.tight_layout()
    save_figure(fig, path, dpi=100)
    pyplot().close(fig)
    return path


def _figures(setup, study, out: Path) -> tuple[list[Path], list[str]]:
    """The figures that the study has enough trials for, and a note for each one it has not."""
    import optuna
    import optuna.visualization.matplotlib as vis

    figures, notes = [], []
    complete = [t for t in study.get_trials(deepcopy=False) if t.state.name == "COMPLETE"]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the matplotlib backend is marked experimental
        plots = [
            ("history", lambda: vis.plot_optimization_history(study, target_name="validation error")),
            (
                "importances",
                lambda: vis.plot_param_importances(
                    study, evaluator=optuna.importance.PedAnovaImportanceEvaluator(), target_name="validation error"
                ),
            ),
            ("parallel", lambda: vis.plot_parallel_coordinate(study, target_name="validation error")),
        ]
        for name, draw in plots:
            if len(complete) < 2:
                notes.append(f"{name}: needs two complete trials")
                continue
            try:
                figures.append(_save(draw(), out / f"tune_{name}.png"))
            except (ValueError, RuntimeError) as err:  # e.g. importances of a single-valued space
                notes.append(f"{name}: not drawn ({' '.join(str(err).split())[:120]})")
    if complete:
        figures.append(_pareto(complete, out / "tune_pareto.png"))
    return figures, notes


def _pareto(trials, path: Path) -> Path:
    plt = pyplot()
    with plt.style.context("default"):  # Optuna's plots set a style of their own
        return _draw_pareto(trials, path)


def _draw_pareto(trials, path: Path) -> Path:
    from matplotlib.ticker import ScalarFormatter

    ms = np.array([t.user_attrs.get("ms_per_step", np.nan) for t in trials])
    err = np.array([t.value for t in trials])
    order = np.argsort(ms)
    front, best = [], np.inf
    for i in order:
        if err[i] < best:
            front.append(i)
            best = err[i]
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(8, 4.8))
    ax.scatter(ms, err, s=18, color="0.6", label="trials")
    ax.plot(ms[front], err[front], "o-", color="C3", label="Pareto front")
    for i in front:
        ax.annotate(trials[i].params.get("arch", ""), (ms[i], err[i]), fontsize=7, xytext=(4, 4), textcoords="offset points")
    ax.set_xscale("log")
    ax.xaxis.set_major_formatter(ScalarFormatter())
    ax.xaxis.set_minor_formatter(ScalarFormatter())
    ax.set_xlabel("ms per training step (log scale)")
    ax.set_ylabel("validation error")
    ax.grid(alpha=0.3)
    ax.legend()
    ax.set_title("validation error against cost per step")
    fig.tight_layout()
    save_figure(fig, path, dpi=100)
    plt.close(fig)
    return path


COUNTED = ("COMPLETE", "PRUNED", "FAIL")  # trial states that count toward --trials (FAIL: unless interrupted)


def counted(trial) -> bool:
    """Whether a trial counts toward --trials (an interrupted one does not)."""
    return trial.state.name in COUNTED and not trial.user_attrs.get("interrupted")


def steps_spent(trial) -> int:
    """Training steps a finished trial ran: all of them if it completed, up to its last
    report if it was pruned or failed."""
    return int(trial.user_attrs.get("steps") or trial.last_step or 0)


def _start_sentence(start_from: str, started: list, waiting: int, task) -> str:
    """What the study queued before it sampled (`tune_space.start_archs`), in the report's
    words: `started` the queued trials that ran, `waiting` those --trials did not reach."""
    left = f"{waiting} more stay queued, for a larger --trials. " if waiting else ""
    if start_from == "paper":
        return (
            f"The study started from compare's paper set: its first {len(started)} trials were queued with "
            "the paper's architectures at the preset's widths, default options and the budget's training settings. " + left
        )
    if start_from == "known-good":
        archs = ", ".join(f"`{t.user_attrs.get('config', {}).get('arch')}`" for t in started)
        return (
            f"The study started from the known-good set (`--start-from known-good`, the default): its first {len(started)} "
            f"trials were queued ({archs}): the project's best architecture for {task.name} and compare's paper set "
            "(the paper's architectures at the preset's widths), at default options and the budget's training settings; "
            "`--start-from none` samples every trial. " + left
        )
    return "Every trial was sampled (`--start-from none`). "


def _shown(path: Path) -> str:
    """A path as a command in the report gives it: relative to the working folder when it
    lies inside it (a report in a repository names a repository path), absolute otherwise."""
    path = Path(path).resolve()
    cwd = Path.cwd().resolve()
    return str(path.relative_to(cwd)) if path.is_relative_to(cwd) else str(path)


def write_tune_report(setup, study, best, best_run: Path | None = None) -> Path:
    """report.md of the study in its folder (`setup.home`); `best_run` is the best trial's run folder."""
    out = setup.home
    problem = resolve_problem(setup.problem, None, setup.data)
    task = problem.task
    trials = study.get_trials(deepcopy=False)
    states = [t.state.name for t in trials if counted(t)]
    interrupted = sum(bool(t.user_attrs.get("interrupted")) for t in trials)
    steps_run = sum(steps_spent(t) for t in trials if counted(t))
    started = [t for t in trials if t.user_attrs.get("start") and counted(t)]
    b = setup.base
    lines = [
        f"# Tuning study `{setup.study}` on {problem.name} ({problem.id})",
        "",
        f"{len(states)} trials counted: {states.count('COMPLETE')} complete, {states.count('PRUNED')} pruned "
        f"(pruner `{setup.pruner}`), {states.count('FAIL')} failed"
        + (f"; {interrupted} interrupted and run again" if interrupted else "")
        + f". Each trial: at most {b['steps']:,} steps, "
        + (f"the training rows of {setup.data}" if setup.data else f"{b['train_size']:,} training examples (or online ones)")
        + f", validation set {b['val_size']:,}, test set {b['test_size']:,}; "
        f"{steps_run:,} steps run in all"
        + (f" (the study's budget: {setup.total_steps:,} steps; no trial starts that would go past it)" if setup.total_steps else "")
        + ". "
        + _start_sentence(setup.start_from, started, sum(t.state.name == "WAITING" and "start" in t.user_attrs for t in trials), task)
        + f"TPE sampling, seed {setup.seed}. Objective: the full validation error of the final "
        "weights; the pruner reads the smoothed validation curve; the test set is read once, for the best trial.",
        "",
    ]
    figures, notes = _figures(setup, study, out)
    if best is not None:
        run = best_run
        cfg = load_config(run)
        pred, target = read_predictions(run)
        err, lo, hi = task.interval(pred, target)
        lines += [
            f"Best trial: **{best.number}**, `{cfg.arch}`, validation error {task.format(best.value)}, "
            f"test error {task.format(err)} [{task.format(lo)}, {task.format(hi)}] (95%, "
            + task.interval_name
            + f"; {len(target):,} examples).",
            "",
            f"Its run folder `{_shown(run)}` is a finished run (weights, normalization, test predictions): use it as it is, "
            "from the command line or as `Predictor.from_run(RUN)` in Python; nothing needs training again.",
            "",
            "```sh",
            f"sidechannel export {shlex.quote(_shown(run))} --format onnx --out model.onnx",
            f"sidechannel predict {shlex.quote(_shown(run))} --data FILE --out predictions.h5",
            "```",
            "",
            "To train it again (another seed, a longer budget), give `best.json` to `sidechannel train --config best.json`, or:",
            "",
            "```sh",
            train_command(cfg),
            "```",
            "",
        ]
    else:
        lines += ["No trial completed: no best trial, and the test set was not read.", ""]
    ranked = sorted((t for t in trials if t.state.name == "COMPLETE"), key=lambda t: t.value)[:10]
    if ranked:
        lines += [
            "Leading trials (validation error):",
            "",
            "| trial | architecture | lr | batch | schedule | online | augment | validation | ms/step | parameters |",
            "|---|---|---|---|---|---|---|---|---|---|",
        ]
        for t in ranked:
            c = t.user_attrs.get("config", {})
            start = f" ({t.user_attrs['start']})" if t.user_attrs.get("start") else ""  # queued by --start-from
            lines.append(
                f"| {t.number}{start} | `{c.get('arch')}` | {c.get('lr', 0):.2g} | {c.get('batch_size')} | {c.get('schedule')} | "
                f"{c.get('online')} | {c.get('augment')} | {task.format(t.value)} | {t.user_attrs.get('ms_per_step', float('nan')):.1f} | "
                f"{t.user_attrs.get('params', 0):,} |"
            )
        lines.append("")
    failed = [t for t in trials if t.state.name == "FAIL" and not t.user_attrs.get("interrupted")]
    if failed:
        lines += ["Failed trials:", ""] + [f"- trial {t.number}: {t.user_attrs.get('error', 'no message')}" for t in failed] + [""]
    lines += [f"![{f.stem}]({f.name})" for f in figures] + ([""] + [f"- {n}" for n in notes] if notes else [])
    path = out / "report.md"
    write_text(path, "\n".join(lines) + "\n")
    write_text(
        out / "tune_trials.json",
        json.dumps(
            [{"number": t.number, "state": t.state.name, "value": t.value, "params": t.params, "user_attrs": t.user_attrs} for t in trials],
            indent=2,
            default=str,
        )
        + "\n",
    )
    return path
