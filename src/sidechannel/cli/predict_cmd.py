"""`sidechannel predict`, `evaluate`, `export` and `plan`: using a finished run."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Annotated, Optional

import numpy as np
import typer
from rich.table import Table

from sidechannel.cli import app, console
from sidechannel.cli.paths import output_path
from sidechannel.errors import UserError

_RUN = typer.Argument(help="A finished run folder of `sidechannel train`.")
_DEVICE = typer.Option(help="auto (CUDA, then MPS, then CPU), cpu, cuda:0, ...")
_PRECISION = typer.Option(help="fp32 or bf16 (autocast).")
_BATCH = typer.Option(help="Examples per forward pass.")
_ALL_ROWS = typer.Option(
    "--all-rows", help="On the file the run trained on, every row, not only the rows it held out (validation and test)."
)


def _predictions(predictor, ds, rows: range, batch_size: int):
    """Yield (start, stop, Prediction, Batch) over `rows` of a dataset file, in row order;
    start and stop count from the first of `rows`."""
    for start in range(0, len(rows), batch_size):
        stop = min(start + batch_size, len(rows))
        batch = ds.read(rows.start + start, rows.start + stop)
        yield start, stop, predictor(batch.main, batch.side), batch


def _rows(run: Path, predictor, data: Path, ds, all_rows: bool):
    """The rows to use (`rows_to_use`), its note printed as one line on stderr."""
    from sidechannel.deploy.predict import rows_to_use

    choice = rows_to_use(run, predictor.cfg, data, len(ds), all_rows=all_rows)
    if choice.note:
        typer.echo(f"note: {choice.note}", err=True)
    return choice


@app.command()
def predict(
    run: Annotated[Path, _RUN],
    data: Annotated[Path, typer.Option(help="Dataset file of the run's problem (`sidechannel generate`).")],
    out: Annotated[Path, typer.Option(help="HDF5 file of predictions to write (atomically).", parser=output_path)],
    device: Annotated[str, _DEVICE] = "auto",
    precision: Annotated[str, _PRECISION] = "fp32",
    batch_size: Annotated[int, _BATCH] = 1024,
    all_rows: Annotated[bool, _ALL_ROWS] = False,
) -> None:
    """Predict the rows of a dataset file; write `prediction` (n,) and, for
    classification, `probabilities` (n, C) to an HDF5 file.

    On the file the run trained on (the SHA-256 its source.json records), only the rows
    it held out, unless --all-rows; the file's attribute `first_row` says which row the
    first prediction is of (0 otherwise). Grids (n, h, w) or (n, l, w, h), no channel axis."""
    from sidechannel.data import open_dataset
    from sidechannel.deploy.predict import Predictor
    from sidechannel.fsio import atomic_h5
    from sidechannel.outputs import check_output
    from sidechannel.runs import run_inputs

    check_output(out, inputs=[data, *run_inputs(run)])
    predictor = Predictor.from_run(run, device=device, precision=precision, batch_size=batch_size)
    problem = predictor.problem
    with open_dataset(data, problem.id) as ds:
        rows = _rows(run, predictor, data, ds, all_rows).rows
        n = len(rows)
        t0 = time.perf_counter()

        def fill(f, check) -> None:
            classification = problem.task.classification
            pred = f.create_dataset("prediction", shape=(n,), dtype=problem.task.target_dtype)
            prob = f.create_dataset("probabilities", shape=(n, problem.out_dim), dtype=np.float32) if classification else None
            for start, stop, p, _ in _predictions(predictor, ds, rows, 16 * batch_size):
                pred[start:stop] = p.value
                if prob is not None:
                    prob[start:stop] = p.probabilities
                check()  # stop at the first failed write (a full disk)
            f.attrs.update(
                format="sidechannel-predictions",
                problem_id=problem.id,
                arch=predictor.arch,
                run=str(run),
                data=str(data),
                precision=precision,
                n=n,
                first_row=rows.start,
            )

        atomic_h5(out, fill)
    seconds = time.perf_counter() - t0
    typer.echo(
        f"wrote {n:,} predictions of {predictor.arch} on {problem.id} to {out} in {seconds:.1f} s ({n / max(seconds, 1e-9):,.0f} examples/s)"
    )


@app.command()
def evaluate(
    run: Annotated[Path, _RUN],
    data: Annotated[Path, typer.Option(help="Dataset file of the run's problem (`sidechannel generate`).")],
    device: Annotated[str, _DEVICE] = "auto",
    precision: Annotated[str, _PRECISION] = "fp32",
    batch_size: Annotated[int, _BATCH] = 1024,
    all_rows: Annotated[bool, _ALL_ROWS] = False,
) -> None:
    """The run's error on a dataset file, with a 95% interval (error rate with Wilson's
    interval, or RMSE in problem units).

    On the file the run trained on (the SHA-256 its source.json records), the rows it
    held out (validation and test, each also alone), unless --all-rows."""
    from sidechannel.data import open_dataset
    from sidechannel.deploy.predict import Predictor

    predictor = Predictor.from_run(run, device=device, precision=precision, batch_size=batch_size)
    problem = predictor.problem
    with open_dataset(data, problem.id) as ds:
        choice = _rows(run, predictor, data, ds, all_rows)
        preds, targets = [], []
        for _, _, p, batch in _predictions(predictor, ds, choice.rows, 16 * batch_size):
            preds.append(p.value)
            targets.append(batch.target)
        n = len(ds)
    pred, target = np.concatenate(preds), np.concatenate(targets)
    which = "" if len(choice.rows) == n else f" of {n:,}: held out"
    table = Table(title=f"{predictor.arch} on {data.name} ({problem.id}, {len(target):,} examples{which}, {precision})")
    for col in ("subset", "examples", "metric", "value", "95% interval"):
        table.add_column(col, justify="left" if col in ("subset", "metric") else "right")
    task = problem.task
    classification = task.classification
    metric = task.error_name

    def row(name: str, mask: np.ndarray) -> None:
        if not mask.any():
            return
        err, lo, hi = task.interval(pred[mask], target[mask])
        fmt = (lambda v: f"{100 * v:.2f}%") if classification else (lambda v: f"{v:.4g}")
        table.add_row(name, f"{int(mask.sum()):,}", metric, fmt(err), f"{fmt(lo)} .. {fmt(hi)}")

    row("all" if len(choice.rows) == n else "held out", np.ones(len(target), dtype=bool))
    index = np.arange(choice.rows.start, choice.rows.stop)
    for name, part in choice.parts.items():  # the training file: its rows by their use
        row(f"{name} rows", (index >= part.start) & (index < part.stop))
    if classification:
        for c in range(problem.out_dim):
            row(f"true class {c}", target == c)
    console().print(table)


@app.command()
def export(
    run: Annotated[Path, _RUN],
    fmt: Annotated[str, typer.Option("--format", help="onnx or torchscript.")],
    out: Annotated[Path, typer.Option(help="File to write (replaced atomically when checked).", parser=output_path)],
) -> None:
    """Write the run's model as one ONNX or TorchScript file: inputs main (B, *grid), no
    channel axis, and side (B, d) float32 in problem units, normalization inside; output
    probabilities (B, C) or value (B,). The file is checked against the Predictor before
    it is kept."""
    from sidechannel.deploy.export import export_run

    export_run(run, fmt, out)
    typer.echo(f"wrote {out} ({out.stat().st_size / 1e6:.2f} MB, {fmt}; checked against the Predictor to 1e-5)")


@app.command()
def plan(
    run: Annotated[Path, _RUN],
    scenes: Annotated[int, typer.Option("--scenes", help="Planning queries, drawn by the run's problem generator.")] = 200,
    seed: Annotated[int, typer.Option(help="Seed of the scenes and the roadmaps.")] = 0,
    nodes: Annotated[int, typer.Option(help="Roadmap nodes in the first round (doubled each further round).")] = 50,
    neighbors: Annotated[int, typer.Option(help="Candidate edges per node (its nearest nodes).")] = 10,
    rounds: Annotated[int, typer.Option(help="Roadmap rounds before a query counts as failed.")] = 3,
    device: Annotated[str, _DEVICE] = "cpu",
    precision: Annotated[str, _PRECISION] = "fp32",
    picture: Annotated[Optional[Path], typer.Option(help="PNG of one plan (default RUN/plan.png).", parser=output_path)] = None,
    json_out: Annotated[Optional[Path], typer.Option("--json", help="Results as JSON (default RUN/plan.json).", parser=output_path)] = None,
) -> None:
    """Lazy PRM with the run's model as edge checker, against the same planner with exact
    checks only (and lazy PRM without a model); every returned path is checked exactly."""
    from sidechannel.deploy import planner as pl
    from sidechannel.deploy.predict import Predictor
    from sidechannel.fsio import write_text
    from sidechannel.outputs import check_output
    from sidechannel.runs import finished_run, finished_summary, run_inputs

    finished_run(run)  # before the outputs, which default to files in it
    picture = check_output(picture or run / "plan.png", inputs=run_inputs(run))
    json_out = check_output(json_out or run / "plan.json", inputs=run_inputs(run))
    if picture.resolve() == json_out.resolve():
        raise UserError(f"--picture and --json name the same file, {picture}; give two files")
    predictor = Predictor.from_run(run, device=device, precision=precision)
    check = pl.learned_edge_check(predictor)
    queries = pl.scenes(predictor.problem, scenes, seed)
    check(queries[0].grid, queries[0].start[None], queries[0].goal[None])  # warm up (first call allocates)
    results: dict[str, list] = {c: [] for c in pl.CHECKERS}
    for i, scene in enumerate(queries):
        for checker in pl.CHECKERS:
            res = pl.plan(scene, checker, predict=check, seed=seed * 1_000_003 + i, nodes=nodes, neighbors=neighbors, rounds=rounds)
            if res.success and not pl.path_is_valid(scene, res.points()):
                raise AssertionError(f"scene {i}: the {checker} planner returned an invalid path")  # a bug, never a user error
            results[checker].append(res)
    rows = _plan_table(results)
    direct = float(np.mean([s.exact(s.start[None], s.goal[None])[0] for s in queries]))
    table = Table(
        title=f"Lazy PRM on {scenes} {predictor.problem.name} scenes ({predictor.arch}, {nodes} nodes x up to "
        f"{rounds} rounds, {neighbors} neighbours; direct edge free in {100 * direct:.0f}%)"
    )
    heads = (
        "checker",
        "success",
        "ms/query (mean)",
        "ms/query (median)",
        "exact checks",
        "learned checks",
        "ms exact",
        "ms learned",
        "wrong free",
        "wrong blocked",
    )
    for h in heads:
        table.add_column(h, justify="left" if h == "checker" else "right")
    for r in rows:
        table.add_row(
            r["checker"],
            f"{100 * r['success']:.1f}%",
            f"{r['ms_mean']:.2f}",
            f"{r['ms_median']:.2f}",
            f"{r['exact_checks']:.1f}",
            f"{r['learned_checks']:.1f}",
            f"{r['ms_exact']:.2f}",
            f"{r['ms_learned']:.2f}",
            f"{r['wrong_free']:.2f}",
            f"{r['wrong_blocked']:.2f}",
        )
    console().print(table)
    typer.echo(
        "per query means; every returned path was re-checked exactly and is valid. wrong free: path edges the model "
        "called free that collide (repaired); wrong blocked: edges it called blocked that were free (found by the fallback)"
    )
    shown = _draw_plan(picture, queries, results, predictor)
    summary = finished_summary(run)
    payload = {
        "run": str(run),
        "problem": predictor.problem.id,
        "arch": predictor.arch,
        "spec": predictor.cfg.spec,
        "model_test_error": summary.get("test_error"),
        "scenes": scenes,
        "seed": seed,
        "nodes": nodes,
        "neighbors": neighbors,
        "rounds": rounds,
        "precision": precision,
        "device": str(predictor.device),
        "direct_edge_free": direct,
        "drawn_scene": shown,
        "checkers": rows,
    }
    write_text(json_out, json.dumps(payload, indent=2) + "\n")
    typer.echo(f"wrote {picture} (scene {shown}) and {json_out}")


def _plan_table(results: dict[str, list]) -> list[dict]:
    rows = []
    for checker, res in results.items():
        ms = np.array([r.seconds for r in res]) * 1e3
        rows.append(
            {
                "checker": checker,
                "success": float(np.mean([r.success for r in res])),
                "ms_mean": float(ms.mean()),
                "ms_median": float(np.median(ms)),
                "exact_checks": float(np.mean([r.exact_checks for r in res])),
                "learned_checks": float(np.mean([r.learned_checks for r in res])),
                "ms_exact": float(np.mean([r.exact_seconds for r in res]) * 1e3),
                "ms_learned": float(np.mean([r.learned_seconds for r in res]) * 1e3),
                "wrong_free": float(np.mean([r.wrong_free for r in res])),
                "wrong_blocked": float(np.mean([r.wrong_blocked for r in res])),
            }
        )
    return rows


def _draw_plan(path: Path, queries, results, predictor) -> int:
    """Draw the first query whose direct edge is blocked and that both planners solved."""
    from matplotlib.figure import Figure

    from sidechannel.deploy import planner as pl
    from sidechannel.fsio import save_figure

    pick = 0
    for i, s in enumerate(queries):
        if results["learned"][i].success and not s.exact(s.start[None], s.goal[None])[0]:
            pick = i
            break
    scene = queries[pick]
    fig = Figure(figsize=(9, 4.8), layout="constrained")
    for k, checker in enumerate(("learned", "exact")):
        ax = fig.add_subplot(1, 2, k + 1, **predictor.problem.axes_kwargs())
        r = results[checker][pick]
        pl.draw(ax, scene, r, f"{checker}: {r.exact_checks} exact, {r.learned_checks} learned checks, {r.seconds * 1e3:.1f} ms")
    fig.suptitle(
        f"{predictor.problem.name}, scene {pick}: roadmap (grey checked free, red checked blocked, blue predicted free), path green",
        fontsize=9,
    )
    save_figure(fig, path, dpi=110)
    return pick
