"""Run folders: their names, and reading what a run wrote (Section V's measurements).

A run folder (written by `sidechannel.train`) holds config.json, metrics.jsonl,
checkpoint.pt, summary.json and predictions.npz; a run that a comparison saw fail
also holds failed.json with the error's message. A comparison folder holds one run
folder per (architecture, seed), named by `run_name`.

This module is the bottom of compare -> report -> plots -> runs: it reads, the others
plan, tabulate and draw.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import torch

from sidechannel.errors import UserError
from sidechannel.models import arch_family, build_model
from sidechannel.datasets import config_problem
from sidechannel.train import Normalizer, config_from_dict, load_checkpoint

# The paper's four architectures and its baseline (Table II's columns); the others are
# the extensions beyond the paper.
PAPER_ARCHS = ("baseline", "activation", "mixin", "stack", "kernel")

FAILED = "failed.json"


def run_name(problem_id: str, arch: str, seed: int) -> str:
    """`2d-block-v1`, `activation:hidden=1000`, 0 -> `2d-block-v1__activation_hidden=1000__0`."""
    return f"{problem_id}__{re.sub(r'[^A-Za-z0-9=.-]+', '_', arch)}__{seed}"


def is_paper_arch(arch: str) -> bool:
    return arch_family(arch) in PAPER_ARCHS


def _json(path: Path) -> dict | None:
    return json.loads(path.read_text()) if path.exists() else None


def read_config(run_dir: Path) -> dict:
    cfg = _json(Path(run_dir) / "config.json")
    if cfg is None:
        raise UserError(f"{run_dir} is not a run folder (no config.json)")
    return cfg


def read_metrics(run_dir: Path) -> list[dict]:
    path = Path(run_dir) / "metrics.jsonl"
    if not path.exists():
        raise UserError(f"{run_dir} is not a run folder (no metrics.jsonl)")
    return [json.loads(line) for line in path.read_text().splitlines() if line]


def last_step(run_dir: Path) -> int:
    """The step of the last evaluation logged (0 for a run that has not logged yet)."""
    path = Path(run_dir) / "metrics.jsonl"
    try:
        lines = [line for line in path.read_text().splitlines() if line]
        return json.loads(lines[-1])["step"] if lines else 0
    except (OSError, ValueError, KeyError):  # not there yet, or a line being written
        return 0


def read_summary(run_dir: Path) -> dict | None:
    """summary.json of a finished run, or None."""
    return _json(Path(run_dir) / "summary.json")


def read_failure(run_dir: Path) -> dict | None:
    """failed.json ({"error": message}) of a run a comparison saw fail, or None."""
    return _json(Path(run_dir) / FAILED)


def write_failure(run_dir: Path, message: str) -> None:
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / FAILED).write_text(json.dumps({"error": message}, indent=2) + "\n")


def clear_failure(run_dir: Path) -> None:
    (Path(run_dir) / FAILED).unlink(missing_ok=True)


def read_predictions(run_dir: Path) -> tuple[np.ndarray, np.ndarray]:
    """(prediction, target) over the full test set of a finished run."""
    file = Path(run_dir) / "predictions.npz"
    if not file.exists():
        raise UserError(f"{run_dir} has no predictions.npz; is the run finished?")
    data = np.load(file)
    return data["prediction"], data["target"]


def run_dirs(folder: Path) -> list[Path]:
    """The run folders of a comparison folder (those that logged), or the folder itself if it is a run."""
    folder = Path(folder)
    if (folder / "metrics.jsonl").exists():
        return [folder]
    runs = sorted(p.parent for p in folder.glob("*/metrics.jsonl"))
    if not runs:
        raise UserError(f"{folder} holds no runs (no */metrics.jsonl)")
    return runs


def load_run(run_dir: str | Path, device: str = "cpu"):
    """Rebuild a finished or checkpointed run: (model in eval mode, problem, config, normalizer)."""
    state = load_checkpoint(Path(run_dir) / "checkpoint.pt")
    cfg = config_from_dict(state["config"])
    problem = config_problem(cfg)
    model = build_model(cfg.arch, main_shape=problem.main_shape, side_dim=problem.side_dim, out_dim=problem.out_dim, spec=cfg.spec)
    model.load_state_dict(state["model"])
    dev = torch.device(device)
    return model.to(dev).eval(), problem, cfg, Normalizer(problem, dev)
