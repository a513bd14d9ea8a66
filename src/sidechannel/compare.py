"""The paper's comparison (Section V, Table II): every architecture trained on one
problem under one budget, then a report with the table and the figures.

A comparison folder holds one run folder per architecture (`{problem}__{arch}__{seed}`),
plus report.md, table.csv, table.json and the figures. Each run trains in a fresh
process, so its peak memory is its own. Interrupting is safe: a finished run is kept,
an unfinished one resumes from its checkpoint when `compare` is run again.
"""

from __future__ import annotations

import concurrent.futures as cf
import json
import multiprocessing
import platform
import re
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import torch

from sidechannel.errors import UserError
from sidechannel.fsio import locks_folder
from sidechannel.models import list_models, parse_arch
from sidechannel.problems import Problem, get_problem
from sidechannel.train import TrainConfig, train


@dataclass(frozen=True)
class Preset:
    """A budget shared by every architecture of a comparison."""

    name: str
    steps: int
    batch_size: int
    train_size: int
    test_size: int
    eval_every: int
    eval_subset: int
    smooth: int
    activation_widths: tuple[int, ...]
    time_limit: float | None  # seconds per run, a safety net on slow machines
    description: str


PRESETS = {
    "quick": Preset(
        "quick", steps=1500, batch_size=100, train_size=100_000, test_size=5_000, eval_every=50,
        eval_subset=500, smooth=10, activation_widths=(10, 1000), time_limit=150.0,
        description="minutes on a laptop CPU; enough to rank the architectures on the 20x20 problems",
    ),
    "paper": Preset(
        "paper", steps=100_000, batch_size=100, train_size=1_000_000, test_size=20_000, eval_every=500,
        eval_subset=1000, smooth=20, activation_widths=(10, 1000, 2000), time_limit=None,
        description="long budgets for a GPU, as in the paper's Table II",
    ),
}

# The paper's four architectures and its baseline; the activation map is run at each
# width of the preset and Table II reports the best.
PAPER_ARCHS = ("baseline", "activation", "mixin", "stack", "kernel")


def default_archs(problem: Problem, preset: Preset, *, everything: bool = False) -> list[str]:
    """The paper's set for `problem` (activation at the preset's widths, stacking where the
    paper stacked); with `everything`, followed by every other registered architecture."""
    archs = []
    for name in PAPER_ARCHS:
        if name == "activation":
            archs += [f"activation:hidden={w}" for w in preset.activation_widths]
        elif name == "stack" and getattr(problem, "paper_stack_at", 0):
            archs.append(f"stack:at={problem.paper_stack_at}")  # the paper's "*" rows
        else:
            archs.append(name)
    if everything:
        archs += [name for name in list_models() if name not in PAPER_ARCHS]
    return archs


def run_name(problem_id: str, arch: str, seed: int) -> str:
    return f"{problem_id}__{re.sub(r'[^A-Za-z0-9=.-]+', '_', arch)}__{seed}"


def _run_one(cfg_dict: dict, out: str, progress: bool, threads: int | None) -> dict:
    from sidechannel.train import config_from_dict

    if threads:
        torch.set_num_threads(threads)
    out_path = Path(out)
    cfg = config_from_dict(cfg_dict)
    resume = (out_path / "checkpoint.pt").exists()
    return train(cfg, out_path, resume=resume, progress=progress)


@locks_folder("out", "comparison folder")
def compare(
    problem_id: str,
    out: str | Path,
    *,
    preset: str = "quick",
    archs: list[str] | None = None,
    seed: int = 0,
    data: str | None = None,
    overrides: dict | None = None,
    device: str = "auto",
    progress: bool = True,
    threads: int | None = None,
    isolate: bool = True,
) -> list[dict]:
    """Train each architecture on `problem_id` under `preset`, write the report in `out`.

    overrides: TrainConfig fields that replace the preset's (e.g. {"steps": 300}).
    isolate: train each run in a fresh process (measures its own peak memory)."""
    if preset not in PRESETS:
        raise UserError(f"unknown preset {preset!r}; known: {', '.join(PRESETS)}")
    p = PRESETS[preset]
    problem = get_problem(problem_id)
    if not archs or archs == ["paper"]:
        archs = default_archs(problem, p)
    elif archs == ["all"]:
        archs = default_archs(problem, p, everything=True)
    for arch in archs:
        parse_arch(arch)  # every name and option is checked before the first run starts
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    base = TrainConfig(
        problem=problem.id, data=data, train_size=p.train_size, test_size=p.test_size, batch_size=p.batch_size,
        steps=p.steps, eval_every=p.eval_every, eval_subset=p.eval_subset, smooth=p.smooth, seed=seed,
        device=device, time_limit=p.time_limit, checkpoint_every=max(p.eval_every, p.steps // 10),
    )
    if overrides:
        unknown = sorted(set(overrides) - set(asdict(base)))
        if unknown:
            raise UserError(f"unknown training options {', '.join(unknown)}")
        base = replace(base, **overrides)
    summaries = []
    ctx = multiprocessing.get_context("spawn")
    for arch in archs:
        run_dir = out / run_name(problem.id, arch, seed)
        done = run_dir / "summary.json"
        if done.exists():
            summaries.append(json.loads(done.read_text()))
            continue
        cfg = replace(base, arch=arch)
        if isolate:
            with cf.ProcessPoolExecutor(max_workers=1, mp_context=ctx) as pool:
                summaries.append(pool.submit(_run_one, asdict(cfg), str(run_dir), progress, threads).result())
        else:
            summaries.append(_run_one(asdict(cfg), str(run_dir), progress, threads))
    meta = {
        "problem": problem.id,
        "problem_name": problem.name,
        "preset": asdict(p),
        "archs": archs,
        "config": asdict(base),
        "machine": machine_description(),
        "torch": torch.__version__,
    }
    (out / "compare.json").write_text(json.dumps(meta, indent=2) + "\n")
    from sidechannel.report import write_report

    write_report(out)
    return summaries


def machine_description() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            names = [line.split(":", 1)[1].strip() for line in f if line.startswith("model name")]
        if names:
            cpu = names[0]
    except OSError:
        pass
    gpu = f", GPU {torch.cuda.get_device_name(0)}" if torch.cuda.is_available() else ""
    return f"{cpu}, {multiprocessing.cpu_count()} cores{gpu}"

