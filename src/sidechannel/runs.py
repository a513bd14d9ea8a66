"""Run folders: their names, and every file in them, written and read here (Section V's
measurements).

A run folder (trained by `sidechannel.train`, which writes it through this module) holds:

    config.json     the TrainConfig
    source.json     a run on dataset files only: what it keeps of them, so that it can be
                    used anywhere without them (`data_source`): the problem description
                    of imported data, and each file's absolute path, size and sha256
    metrics.jsonl   one line per evaluation (validation error, smoothed; wall and CPU time)
    checkpoint.pt   model, optimizer, step, config and source (tensors and plain data only)
    summary.json    final errors and measured costs, written when the run ends
    predictions.npz the full test set's targets and predictions

and a run that a comparison saw fail also holds failed.json with the error's message. A
comparison folder holds one run folder per (architecture, seed), named by `run_name`, and
compare.json (what it plans), table.json, table.csv and report.md (its report).

Those files belong to their folder: only train writes a run's, only compare and report a
comparison's, and the output policy (sidechannel.outputs) refuses any other command's
output that names one (`owner_of`). Every file here is written through sidechannel.fsio,
so a symbolic link standing in a run folder is refused, never written through.

This module is the one owner of that layout, below everything that trains or reads
runs: train, compare, report, plots, predict, tune, the output policy and the command
line ask it, and it imports none of them.
"""

from __future__ import annotations

import json
import os
import re
from dataclasses import asdict
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from sidechannel import __version__
from sidechannel.config import TrainConfig, config_from_dict
from sidechannel.data import config_problem, fingerprint
from sidechannel.errors import UserError
from sidechannel.fsio import LOCK_NAME, append_text, atomic_write, check_file_target, write_text
from sidechannel.problems import Problem, get_problem
from sidechannel.problems.imported import ImportedProblem

if TYPE_CHECKING:
    import torch

# torch, the checkpoints and the models are imported where a run is loaded or saved:
# the output policy asks this module about every output path, and `generate`, `import`
# or `show` should not wait for torch to be told their output is safe.

# The files of a run folder; no other module spells these names.
CONFIG = "config.json"
SOURCE = "source.json"
METRICS = "metrics.jsonl"
CHECKPOINT = "checkpoint.pt"
SUMMARY = "summary.json"
PREDICTIONS = "predictions.npz"
FAILED = "failed.json"
PREVIOUS_CHECKPOINT = "checkpoint.prev.pt"  # checkpoints.previous_path of CHECKPOINT
RUN_FILES = (CONFIG, SOURCE, METRICS, CHECKPOINT, PREVIOUS_CHECKPOINT, SUMMARY, PREDICTIONS, FAILED)

# The files of a comparison folder (compare.json its plan, the rest its report).
COMPARISON_META = "compare.json"
TABLE_JSON = "table.json"
TABLE_CSV = "table.csv"
REPORT = "report.md"
COMPARISON_FILES = (COMPARISON_META, TABLE_JSON, TABLE_CSV, REPORT)


def run_name(problem_id: str, arch: str, seed: int) -> str:
    """`2d-block-v1`, `activation:hidden=1000`, 0 -> `2d-block-v1__activation_hidden=1000__0`."""
    return f"{problem_id}__{re.sub(r'[^A-Za-z0-9=.-]+', '_', arch)}__{seed}"


def _json(path: Path) -> dict | None:
    return json.loads(path.read_text()) if path.exists() else None


def _write_json(path: Path, data: dict) -> None:
    write_text(path, json.dumps(data, indent=2) + "\n")


# --------------------------------------------------------------------------- what owns a file


def owner_of(path: str | Path) -> str | None:
    """The folder that owns the file `path`, in words ("the run folder runs/x"), when
    `path` names one of a run folder's files (RUN_FILES) or a comparison folder's
    (COMPARISON_FILES), or the writer's lock of either, else None. A folder is a run folder when it holds config.json,
    metrics.jsonl, checkpoint.pt or summary.json; a comparison folder when it holds
    compare.json or table.json. Names compare case-insensitively (as some file systems do)."""
    path = Path(path)
    folder, name = Path(os.path.realpath(path.parent)), path.name.casefold()
    for what, files, markers in (
        ("run folder", RUN_FILES, (CONFIG, METRICS, CHECKPOINT, SUMMARY)),
        ("comparison folder", COMPARISON_FILES, (COMPARISON_META, TABLE_JSON)),
    ):
        if name in {f.casefold() for f in (*files, LOCK_NAME)} and any(os.path.lexists(folder / m) for m in markers):
            return f"the {what} {path.parent}"
    return None


def check_run_files(run_dir: str | Path) -> None:
    """Refuse, before training, a link, folder or device standing where the run will
    write one of its files (`fsio.check_file_target`)."""
    for name in RUN_FILES:
        check_file_target(Path(run_dir) / name)


def check_comparison_files(folder: str | Path) -> None:
    """`check_run_files` for the files of a comparison folder, before its runs start."""
    for name in COMPARISON_FILES:
        check_file_target(Path(folder) / name)


def run_inputs(run_dir: str | Path) -> list[Path]:
    """What a command that uses the run reads, for the output policy's `inputs`: the run
    folder and the dataset files its config names (only the folder when there is no
    readable config)."""
    try:
        cfg = read_config(run_dir)
    except (UserError, OSError, ValueError):
        return [Path(run_dir)]
    return [Path(run_dir)] + [Path(cfg[k]) for k in ("data", "test_data") if isinstance(cfg.get(k), str)]


# --------------------------------------------------------------------------- config.json


def write_config(run_dir: Path, cfg: TrainConfig, source: dict | None = None) -> None:
    """Create the run folder and write its config.json, and source.json for a run on
    dataset files (the run has started)."""
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    _write_json(run_dir / CONFIG, asdict(cfg))
    if source is not None:
        _write_json(run_dir / SOURCE, source)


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


# --------------------------------------------------------------------------- source.json


def data_fingerprints(cfg: TrainConfig, recorded: dict | None = None, run_dir: Path | None = None) -> dict | None:
    """The fingerprints (`datasets.fingerprint`) of the config's data and test_data files,
    or None for a run on generated data. With `recorded` (the source of the run in
    `run_dir`, which reads its files again: a resume, the deferred test evaluation),
    a file whose sha256 is not the recorded one is refused: it was replaced or edited."""
    if cfg.data is None:
        return None
    prints = {"data": fingerprint(cfg.data), "test_data": fingerprint(cfg.test_data) if cfg.test_data is not None else None}
    for key, now in prints.items():
        was = (recorded or {}).get(key)
        if now is not None and was is not None and now["sha256"] != was["sha256"]:
            raise UserError(
                f"{getattr(cfg, key)} is not the file the run in {run_dir} was trained on: its sha256 {now['sha256'][:16]}... "
                f"differs from the recorded {was['sha256'][:16]}... of {was['path']} ({was['bytes']:,} bytes); give that file"
            )
    return prints


def data_source(prints: dict | None, problem: Problem) -> dict | None:
    """What a run on dataset files keeps of them (source.json, and in every checkpoint):
    the files' fingerprints and, for imported data, the problem description, so that
    predict, evaluate, export and plan need none of the files. None without files."""
    if prints is None:
        return None
    return {"problem": problem.describe() if isinstance(problem, ImportedProblem) else None, **prints}


def read_source(run_dir: Path) -> dict | None:
    """source.json of a run on dataset files; None for generated data (or a run trained
    before runs kept it)."""
    return _json(Path(run_dir) / SOURCE)


def stored_problem(cfg: TrainConfig, source: dict | None) -> Problem:
    """The problem of a trained run without reading its dataset files: the stored
    description (imported data) or the registered problem with the config's parameters.
    A run on generated data has no files; one without a source (trained before runs
    kept it) still reads its files, as it did."""
    if source is None:
        return config_problem(cfg)
    if source.get("problem") is not None:
        return ImportedProblem.from_description(source["problem"])
    return get_problem(cfg.problem, **cfg.problem_params)


def run_problem(run_dir: Path) -> Problem:
    """The problem of the run in `run_dir` (config.json and source.json)."""
    return stored_problem(load_config(run_dir), read_source(run_dir))


# --------------------------------------------------------------------------- metrics.jsonl


def append_metrics(run_dir: Path, row: dict) -> None:
    append_text(Path(run_dir) / METRICS, json.dumps(row) + "\n")


def truncate_metrics(run_dir: Path, step: int) -> None:
    """Drop log lines past `step`: a resumed run rewrites them exactly."""
    path = Path(run_dir) / METRICS
    if not path.exists():
        return
    rows = [line for line in path.read_text().splitlines() if line and json.loads(line)["step"] <= step]
    write_text(path, "".join(r + "\n" for r in rows))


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


def save_checkpoint(path: Path, cfg: TrainConfig, step: int, model, opt, extra: dict, source: dict | None = None) -> None:
    """Write the checkpoint with its checksum; the one it replaces is kept as
    checkpoint.prev.pt (sidechannel.checkpoints). `source`: `data_source`'s."""
    from sidechannel import checkpoints

    state = {
        "format": 2,
        "config": asdict(cfg),
        "source": source,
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
    from sidechannel import checkpoints

    return checkpoints.load(path)


def checkpoint_config(state: dict, path: Path) -> TrainConfig:
    """The TrainConfig stored in a loaded checkpoint; a malformed one is one line."""
    try:
        if not isinstance(state.get("config"), dict):
            raise UserError("no config in it")
        return config_from_dict(state["config"])
    except (UserError, TypeError) as err:
        raise UserError(f"{path}: its config is not a sidechannel TrainConfig ({err})") from None


def load_weights(model: torch.nn.Module, weights: dict, path: Path, cfg: TrainConfig) -> None:
    """`model.load_state_dict(weights)` where a config that does not build the stored
    weights (another architecture, spec or problem) is one line naming the first
    mismatch, not torch's page of size mismatches."""
    import torch

    if not isinstance(weights, dict):
        raise UserError(f"{path}: its model entry is {type(weights).__name__}, not a dict of weights")
    own = model.state_dict()
    built = f"the {cfg.arch} network {cfg.spec} on {cfg.problem} that its config builds"
    missing = [k for k in own if k not in weights]
    extra = [k for k in weights if k not in own]
    if missing or extra:
        more = len(missing) + len(extra) - 1
        what = (
            f"{built} has a parameter {missing[0]} that the checkpoint lacks"
            if missing
            else f"the checkpoint holds {extra[0]}, which {built} has not"
        )
        raise UserError(f"{path}: its weights do not fit its config: {what}" + (f" (and {more} more names differ)" if more else ""))
    for key, want in own.items():
        got = weights[key]
        if not isinstance(got, torch.Tensor) or got.shape != want.shape:
            shape = tuple(got.shape) if isinstance(got, torch.Tensor) else type(got).__name__
            raise UserError(
                f"{path}: its weights do not fit its config: {key} is {tuple(want.shape)} in {built}, {shape} in the checkpoint"
            )
    model.load_state_dict(weights)


def load_run(run_dir: str | Path, device: str = "cpu"):
    """Rebuild a finished or checkpointed run: (model in eval mode, problem, config,
    normalizer). Needs only the checkpoint: a run on dataset files keeps what it
    needs of them (`data_source`)."""
    import torch

    from sidechannel.models import build_model
    from sidechannel.normalize import Normalizer

    path = checkpoint_path(run_dir)
    state = load_checkpoint(path)
    cfg = checkpoint_config(state, path)
    problem = stored_problem(cfg, state.get("source"))
    model = build_model(cfg.arch, main_shape=problem.main_shape, side_dim=problem.side_dim, out_dim=problem.out_dim, spec=cfg.spec)
    load_weights(model, state["model"], path, cfg)
    dev = torch.device(device)
    return model.to(dev).eval(), problem, cfg, Normalizer(problem, dev, transform=cfg.target_transform)


# --------------------------------------------------------------------------- summary.json, predictions.npz


def write_summary(run_dir: Path, summary: dict) -> None:
    _write_json(Path(run_dir) / SUMMARY, summary)


def read_summary(run_dir: Path) -> dict | None:
    """summary.json of a finished run, or None."""
    return _json(Path(run_dir) / SUMMARY)


def copy_finished_run(src: str | Path, dst: str | Path) -> None:
    """Copy a finished run's files (its weights too, where it kept them; not the checkpoint
    before them) from `src` into the run folder `dst`, each atomically and summary.json
    last: a copy cut off leaves `dst` an unfinished run, never a finished one with files
    missing."""
    src, dst = Path(src), Path(dst)
    if read_summary(src) is None:
        raise ValueError(f"{src} is not a finished run")
    dst.mkdir(parents=True, exist_ok=True)
    for name in (CONFIG, SOURCE, METRICS, PREDICTIONS, CHECKPOINT, SUMMARY):
        if (src / name).is_file():
            data = (src / name).read_bytes()
            atomic_write(dst / name, lambda f, data=data: f.write(data), need=len(data))


def finished_summary(run_dir: Path) -> dict:
    """summary.json of a finished run; a folder without one is a UserError."""
    summary = read_summary(run_dir)
    if summary is None:
        raise UserError(f"{run_dir} has no {SUMMARY}; is the run finished?")
    return summary


def finished_run(run: str | Path) -> Path:
    """The run folder, if it holds a finished run (config, checkpoint and summary). The
    UserError says what the folder is instead: a comparison's (listing its finished runs
    to pick from), one that was never a run, or an unfinished run (resume it)."""
    run = Path(run)
    if not run.is_dir():
        raise UserError(f"{run}: no such run folder")
    if has_comparison(run):
        runs = sorted(p.parent for p in run.glob(f"*/{SUMMARY}"))
        shown = ", ".join(str(p) for p in runs[:6]) + (f" and {len(runs) - 6} more" if len(runs) > 6 else "")
        raise UserError(
            f"{run} is a comparison folder, not a finished run: give one of its runs"
            + (f", e.g. {shown}" if runs else " (none has finished yet)")
        )
    if not any((run / name).is_file() for name in (CONFIG, METRICS, CHECKPOINT, SUMMARY)):
        raise UserError(f"{run} is not a finished run: it was never a run (no {CONFIG}); give a run folder written by `sidechannel train`")
    missing = [name for name in (CONFIG, CHECKPOINT, SUMMARY) if not (run / name).is_file()]
    if missing:
        raise UserError(
            f"{run} is not a finished run (no {', '.join(missing)}); train it to the end "
            f"(`sidechannel train --resume --out {run}`) or give a run folder written by `sidechannel train`"
        )
    return run


def write_predictions(run_dir: Path, prediction: np.ndarray, target: np.ndarray) -> None:
    atomic_write(Path(run_dir) / PREDICTIONS, lambda f: np.savez_compressed(f, prediction=prediction, target=target))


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


def has_comparison(folder: str | Path) -> bool:
    """Whether `folder` holds a comparison's plan (compare.json)."""
    return (Path(folder) / COMPARISON_META).is_file()


def read_comparison(folder: str | Path) -> dict:
    """compare.json of a comparison folder: what it plans (problem, preset and budget, archs,
    seeds, runs, config, machine; `costs` and `equal_time` where probed). A folder without
    one raises FileNotFoundError (`has_comparison` asks first where none is fine)."""
    return json.loads((Path(folder) / COMPARISON_META).read_text())
