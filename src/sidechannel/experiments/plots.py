"""The paper's figures, drawn from run folders.

learning curves                    Fig. 9   plot_curves
learned activation maps            Figs. 11-14  plot_maps (any model with activation_map)
prediction vs truth and error CDF  Fig. 10  plot_regression
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from sidechannel.data import open_dataset
from sidechannel.errors import UserError
from sidechannel.figures import pyplot
from sidechannel.fsio import save_figure
from sidechannel.models import is_paper_arch
from sidechannel.runs import (
    METRICS,
    data_fingerprints,
    has_comparison,
    load_run,
    read_comparison,
    read_config,
    read_metrics,
    read_predictions,
    read_source,
    run_dirs,
    run_problem,
)
from sidechannel.streams import STREAM_FIGURES, seeded


def _arch(run_dir: Path) -> str:
    return read_config(run_dir)["arch"]


def _error_label(run_dir: Path) -> tuple[str, bool]:
    problem = run_problem(run_dir)
    if problem.task.classification:
        return "validation error rate (smoothed)", True
    return f"validation RMSE (smoothed; range {problem.target_range[0]:g} to {problem.target_range[1]:g})", False


def plot_curves(folder: Path, path: Path, title: str | None = None) -> Path:
    """Fig. 9: the smoothed validation error of every run (the paper's curve was on its test
    pool; ours reads the validation set), against steps and against time.
    The seeds of one architecture share its colour and its legend entry. A comparison none
    of whose runs logged an evaluation (each stopped before its first, e.g. by a time limit
    spent before its first step) gets a figure that says so, so its report is still written."""
    runs = run_dirs(folder) if not has_comparison(folder) or any(Path(folder).glob(f"*/{METRICS}")) else []
    order = read_comparison(folder).get("archs", []) if has_comparison(folder) else []
    runs.sort(key=lambda r: order.index(_arch(r)) if _arch(r) in order else len(order))
    ylabel, percent = _error_label(runs[0]) if runs else ("validation error (smoothed)", False)
    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5), sharey=True)
    colors = plt.get_cmap("tab20").colors
    archs = list(dict.fromkeys(_arch(r) for r in runs))
    for run in runs:
        arch = _arch(run)
        i = archs.index(arch)
        rows = read_metrics(run)
        err = np.array([r["smoothed_error"] for r in rows]) * (100 if percent else 1)
        # Solid: the paper's architectures; dashed: the ones beyond it.
        # Markers: a run with one evaluation is a point, which a line alone would not show.
        style = dict(color=colors[(2 * i) % 20 + (2 * i) // 20], ls="-" if is_paper_arch(arch) else "--", marker="o", ms=2.5)
        first = run == next(r for r in runs if _arch(r) == arch)
        axes[0].plot([r["step"] for r in rows], err, label=arch if first else None, **style)
        axes[1].plot([r["time"] for r in rows], err, **style)
    axes[0].set_xlabel("training step")
    axes[1].set_xlabel("wall time (s)")
    axes[0].set_ylabel(ylabel.replace("rate", "rate (%)") if percent else ylabel)
    for ax in axes:
        ax.grid(alpha=0.3)
    if runs:
        axes[0].legend(fontsize=8)
    else:
        note = "no run of this comparison logged an evaluation: each stopped before its first"
        axes[0].text(0.5, 0.5, note, transform=axes[0].transAxes, ha="center", va="center", wrap=True)
    fig.suptitle(title or f"learning curves: {Path(folder).name}")
    fig.tight_layout()
    save_figure(fig, path, dpi=110)
    plt.close(fig)
    return path


def _examples(run_dir: Path, problem, cfg, n: int, seed: int):
    """Examples to draw: a run on a dataset file shows its first held-out rows (the test
    file's, or the first of the data file's last test_size rows; the files it was trained
    on, by their sha256); otherwise new ones."""
    if cfg.data is None:
        return problem.generate(n, seeded(seed, STREAM_FIGURES))
    data_fingerprints(cfg, read_source(run_dir), run_dir)
    with open_dataset(cfg.test_data or cfg.data) as ds:
        start = 0 if cfg.test_data else max(0, len(ds) - cfg.test_size)
        return ds.read(start, start + n)


def plot_maps(run_dir: Path, path: Path, n: int = 4, seed: int = 0) -> Path:
    """Figs. 11-14: the learned activation map for a few side inputs, beside the example.

    2D: the map as an image. 3D: its maximum along the last axis, and its 500 largest
    values as points (Fig. 11, right)."""
    model, problem, cfg, norm = load_run(run_dir)
    if not hasattr(model, "activation_map"):
        raise UserError(f"{cfg.arch} has no activation map to draw")
    batch = _examples(run_dir, problem, cfg, n, seed)
    n = len(batch)
    _, side = norm.inputs(batch)
    with torch.no_grad():
        maps = model.activation_map(side)[:, 0].cpu().numpy()  # (n, *grid), channel 0
    three_d = len(problem.grid_shape) == 3
    cols = 3 if three_d else 2
    plt = pyplot()
    fig = plt.figure(figsize=(4 * cols, 3.8 * n))
    for i in range(n):
        ax = fig.add_subplot(n, cols, cols * i + 1, **problem.axes_kwargs())
        try:
            problem.draw(ax, batch, i)
        except NotImplementedError:
            ax.imshow(batch.main[i].max(-1) if three_d else batch.main[i].T, origin="lower", cmap="Greys")
        m = maps[i]
        ax = fig.add_subplot(n, cols, cols * i + 2)
        flat = m.max(-1) if three_d else m
        # Cell (i, j) covers [i, i+1) x [j, j+1), as in the problems' pictures.
        im = ax.imshow(flat.T, origin="lower", cmap="inferno", extent=(0, flat.shape[0], 0, flat.shape[1]))
        ax.set_title("activation map" + (" (max over last axis)" if three_d else ""))
        fig.colorbar(im, ax=ax, fraction=0.046).set_label("map value (multiplies the input cell)")
        if three_d:
            ax = fig.add_subplot(n, cols, cols * i + 3, projection="3d")
            top = np.argsort(m.ravel())[-500:]
            xyz = np.array(np.unravel_index(top, m.shape)) + 0.5
            ax.scatter(*xyz, c=m.ravel()[top], cmap="inferno", s=6)
            ax.set_xlim(0, m.shape[0]), ax.set_ylim(0, m.shape[1]), ax.set_zlim(0, m.shape[2])
            ax.set_title("500 largest values")
    fig.suptitle(f"{problem.name}: {cfg.arch}")
    fig.tight_layout()
    save_figure(fig, path, dpi=90)
    plt.close(fig)
    return path


def plot_regression(run_dir: Path, path: Path) -> Path:
    """Fig. 10: prediction against ground truth, and the CDF of the absolute error."""
    run_dir = Path(run_dir)
    pred, truth = (a.astype(float) for a in read_predictions(run_dir))
    cfg = read_config(run_dir)
    if run_problem(run_dir).task.classification:
        raise UserError(f"{run_dir} is a run on {cfg['problem']}, which is not a regression problem")
    err = np.sort(np.abs(pred - truth))
    q95 = float(np.quantile(err, 0.95))
    plt = pyplot()
    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4.5))
    a.scatter(truth, pred, s=3, alpha=0.4)
    lim = [min(truth.min(), pred.min()), max(truth.max(), pred.max())]
    a.plot(lim, lim, "k--", lw=1)
    a.set_xlabel("ground truth")
    a.set_ylabel("prediction")
    a.set_title(f"RMSE {np.sqrt(np.mean((pred - truth) ** 2)):.3g}")
    b.plot(err, np.arange(1, len(err) + 1) / len(err))
    b.axvline(q95, color="r", ls=":", label=f"95% of errors < {q95:.3g}")
    b.set_xlabel("absolute error")
    b.set_ylabel("fraction of test examples")
    b.legend()
    b.grid(alpha=0.3)
    fig.suptitle(f"{cfg['arch']} on {cfg['problem']}")
    fig.tight_layout()
    save_figure(fig, path, dpi=110)
    plt.close(fig)
    return path
