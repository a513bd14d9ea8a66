"""Run folders: their names, and every file in them, written and read here (Section V's
measurements).

A run folder (trained by `sidechannel.train`, which writes it through this module) holds:

    config.json     the TrainConfig
    metrics.jsonl   one line per evaluation (validation error, smoothed; wall and CPU time)
    checkpoint.pt   model, optimizer, step and config (tensors and plain data only)
    summary.json    final errors and measured costs, written when the run ends
    predictions.npz the full test set's targets and predictions

and a run that a comparison saw fail also holds failed.json with the error's message. A
comparison folder holds one run folder per (architecture, seed), named by `run_name`.

This module is the one owner of that layout, below everything that trains or reads
runs: train, compare, report, plots, predict, tune and the command line ask it, and it
imports none of them.
"""

from __future__ import annotations

import json
import re
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch

from sidechannel import __version__, checkpoints
from sidechannel.config import TrainConfig, config_from_dict
from sidechannel.datasets import config_problem
from sidechannel.errors import UserError
from sidechannel.models import build_model
from sidechannel.normalize import Normalizer

# The files of a run folder; no other module spells these names.
CONFIG = "config.json"
METRICS = "metrics.jsonl"
CHECKPOINT = "checkpoint.pt"
SUMMARY = "summary.json"
PREDICTIONS = "predictions.npz"
FAILED = "failed.json"


def run_name(problem_id: str, arch: str, seed: int) -> str:
    """`2d-block-v1`, `activation:hidden=1000`, 0 -> `2d-block-v1__activation_hidden=1000__0`."""
    return f"{problem_id}__{re.sub(r'[^A-Za-z0-9=.-]+', '_', arch)}__{seed}"


def _json(path: Path) -> dict | None:
    return json.loads(path.read_text()) if path.exists() else None


def _write_json(path: Path, data: dict) -> None:
    path.write_text(json.dumps(data, indent=2) + "\n")


# --------------------------------------------------------------------------- config.json


def write_config(run_dir: Path, cfg: TrainConfig) -> None:
    """Create the run folder and write its config.json (the run has started)."""
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    _write_json(run_dir / CONFIG, asdict(cfg))


def has_config(run_dir: Path) -> bool:
    return (Path(run_dir) / CONFIG).exists()


def started_since(run_dir: Path, since: float) -> bool:
    """Whether config.json was written at or after time `since` (a run that started)."""
    path = Path(run_dir) / CONFIG
    try:
        return path.stat().st_mtime >= since
    except OSError:
        return False


def read_config(run_dir: Path) -> dict:
    cfg = _json(Path(run_dir) / CONFIG)
    if cfg is None:
        raise UserError(f"{run_dir} is not a run folder (no {CONFIG})")
    return cfg


def load_config(run_dir: Path) -> TrainConfig:
    """The TrainConfig in config.json."""
    return config_from_dict(read_config(run_dir))


# --------------------------------------------------------------------------- metrics.jsonl


def append_metrics(run_dir: Path, row: dict) -> None:
    with open(Path(run_dir) / METRICS, "a") as f:
        f.write(json.dumps(row) + "\n")


def truncate_metrics(run_dir: Path, step: int) -> None:
    """Drop log lines past `step`: a resumed run rewrites them exactly."""
    path = Path(run_dir) / METRICS
    if not path.exists():
        return
    rows = [line for line in path.read_text().splitlines() if line and json.loads(line)["step"] <= step]
    path.write_text("".join(r + "\n" for r in rows))


def read_metrics(run_dir: Path) -> list[dict]:
    path = Path(run_dir) / METRICS
    if not path.exists():
        raise UserError(f"{run_dir} is not a run folder (no {METRICS})")
    return [json.loads(line) for line in path.read_text().splitlines() if line]


def last_row(run_dir: Path) -> dict | None:
    """The last evaluation logged, or None (a run that has not logged yet)."""
    path = Path(run_dir) / METRICS
    try:
        lines = [line for line in path.read_text().splitlines() if line]
        return json.loads(lines[-1]) if lines else None
    except (OSError, ValueError):  # not there yet, or a line being written
        return None


def last_step(run_dir: Path) -> int:
    """The step of the last evaluation logged (0 for a run that has not logged yet)."""
    row = last_row(run_dir)
    return row.get("step", 0) if row else 0


# --------------------------------------------------------------------------- checkpoint.pt


def checkpoint_path(run_dir: Path) -> Path:
    return Path(run_dir) / CHECKPOINT


def has_checkpoint(run_dir: Path) -> bool:
    return checkpoint_path(run_dir).exists()


def save_checkpoint(path: Path, cfg: TrainConfig, step: int, model, opt, extra: dict) -> None:
    """Write the checkpoint with its checksum; the one it replaces is kept as
    checkpoint.prev.pt (sidechannel.checkpoints)."""
    state = {
        "format": 2,
        "config": asdict(cfg),
        "step": step,
        "model": model.state_dict(),
        "optim": opt.state_dict(),
        "extra": extra,
        "version": __version__,
    }
    checkpoints.save(path, state)


def load_checkpoint(path: Path) -> dict:
    """Load without executing code (weights_only) and verify the checksum; a bad file
    is a one-line UserError naming the last good alternative, if any."""
    return checkpoints.load(path)


def load_run(run_dir: str | Path, device: str = "cpu"):
    """Rebuild a finished or checkpointed run: (model in eval mode, problem, config, normalizer)."""
    state = load_checkpoint(checkpoint_path(run_dir))
    cfg = config_from_dict(state["config"])
    problem = config_problem(cfg)
    model = build_model(cfg.arch, main_shape=problem.main_shape, side_dim=problem.side_dim, out_dim=problem.out_dim, spec=cfg.spec)
    model.load_state_dict(state["model"])
    dev = torch.device(device)
    return model.to(dev).eval(), problem, cfg, Normalizer(problem, dev)


# --------------------------------------------------------------------------- summary.json, predictions.npz


def write_summary(run_dir: Path, summary: dict) -> None:
    _write_json(Path(run_dir) / SUMMARY, summary)


def read_summary(run_dir: Path) -> dict | None:
    """summary.json of a finished run, or None."""
    return _json(Path(run_dir) / SUMMARY)


def finished_summary(run_dir: Path) -> dict:
    """summary.json of a finished run; a folder without one is a UserError."""
    summary = read_summary(run_dir)
    if summary is None:
        raise UserError(f"{run_dir} has no {SUMMARY}; is the run finished?")
    return summary


def finished_run(run: str | Path) -> Path:
    """The run folder, if it holds a finished run (config, checkpoint and summary)."""
    run = Path(run)
    if not run.is_dir():
        raise UserError(f"{run}: no such run folder")
    missing = [name for name in (CONFIG, CHECKPOINT, SUMMARY) if not (run / name).is_file()]
    if missing:
        raise UserError(
            f"{run} is not a finished run (no {', '.join(missing)}); train it to the end "
            f"(`sidechannel train --resume --out {run}`) or give a run folder written by `sidechannel train`"
        )
    return run


def write_predictions(run_dir: Path, prediction: np.ndarray, target: np.ndarray) -> None:
    np.savez_compressed(Path(run_dir) / PREDICTIONS, prediction=prediction, target=target)


def has_predictions(run_dir: Path) -> bool:
    return (Path(run_dir) / PREDICTIONS).exists()


def read_predictions(run_dir: Path) -> tuple[np.ndarray, np.ndarray]:
    """(prediction, target) over the full test set of a finished run."""
    file = Path(run_dir) / PREDICTIONS
    if not file.exists():
        raise UserError(f"{run_dir} has no {PREDICTIONS}; is the run finished?")
    data = np.load(file)
    return data["prediction"], data["target"]


# --------------------------------------------------------------------------- failed.json


def read_failure(run_dir: Path) -> dict | None:
    """failed.json ({"error": message}) of a run a comparison saw fail, or None."""
    return _json(Path(run_dir) / FAILED)


def write_failure(run_dir: Path, message: str) -> None:
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    _write_json(run_dir / FAILED, {"error": message})


def clear_failure(run_dir: Path) -> None:
    (Path(run_dir) / FAILED).unlink(missing_ok=True)


# --------------------------------------------------------------------------- comparison folders


def run_dirs(folder: Path) -> list[Path]:
    """The run folders of a comparison folder (those that logged), or the folder itself if it is a run."""
    folder = Path(folder)
    if (folder / METRICS).exists():
        return [folder]
    runs = sorted(p.parent for p in folder.glob(f"*/{METRICS}"))
    if not runs:
        raise UserError(f"{folder} holds no runs (no */{METRICS})")
    return runs
