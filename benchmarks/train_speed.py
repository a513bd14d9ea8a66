"""Training speed of the trainer against a plain PyTorch loop (issue 9): for each
problem's Table I network and the paper's five architectures, ms per step of

    trainer fp32   sidechannel's training step (batch assembly from the training set,
                   normalization, forward, loss, backward, Adam) at precision fp32
    trainer auto   the same at precision auto (bf16 autocast on CPUs with AMX/AVX512-BF16)
                   and the memory format auto picks
    plain fp32     a plain loop on the same model: one preloaded batch of tensors,
                   zero_grad, forward, loss, backward, Adam step (the anchor)

at the batch of the `cpu` preset, torch on one thread. The three run round-robin, one
step each per round, so load from other processes falls on all alike; the table gives
the fastest step of the wall clock and of this thread's CPU time (on one thread all the
arithmetic runs on the main thread, so CPU time does not count time other processes
hold the core). Also: the trainer's batch-assembly time (data) per step, the FLOPs of a
step (models.summary), the GFLOP/s achieved and that as a fraction of the measured
2048x2048 matmul rate in the step's dtype.

    python benchmarks/train_speed.py [--problems 2d-block,...] [--reps 1.0] [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import platform
import re
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from sidechannel.config import TrainConfig
from sidechannel.experiments.compare import default_archs
from sidechannel.experiments.presets import PRESETS
from sidechannel.models import build_model
from sidechannel.models.summary import model_size
from sidechannel.normalize import Normalizer
from sidechannel.problems import get_problem
from sidechannel.streams import STREAM_TRAIN_SET
from sidechannel.train import Run

PROBLEMS = ("2d-block", "3d-block", "simulation", "col2d-v", "col-arm")
REPS = {"2d-block": 12, "3d-block": 5, "simulation": 4, "col2d-v": 4, "col-arm": 3}
ROOT = Path(__file__).resolve().parent


def matmul_peak(dtype: torch.dtype, n: int = 2048, reps: int = 5) -> float:
    """GFLOP/s of an n x n matrix product on this thread, in `dtype` (best of reps)."""
    a, b = torch.randn(n, n, dtype=dtype), torch.randn(n, n, dtype=dtype)
    a @ b
    best = min(_timed(lambda: a @ b)[1] for _ in range(reps))
    return 2 * n**3 / best / 1e9


def _timed(fn):
    t0, c0 = time.perf_counter(), time.thread_time()
    out = fn()
    return time.perf_counter() - t0, time.thread_time() - c0, out


def trainer(problem_id: str, arch: str, batch: int, precision: str, tmp: Path, spec: str | None = None) -> Run:
    """A run of the trainer for timing steps: a small training set, the given network (None:
    Table I's), a step cap no timing reaches."""
    cfg = TrainConfig(
        problem=problem_id,
        arch=arch,
        spec=spec,
        batch_size=batch,
        train_size=max(4 * batch, 200),
        test_size=50,
        device="cpu",
        precision=precision,
        steps=10**6,
    )
    return Run(cfg, tmp / f"{problem_id}-{arch}-{spec or 'table1'}-{precision}", resume=False)


def trainer_step(run: Run):
    """The trainer's own step, on consecutive steps' mini-batches."""

    def step():
        run.train_step(run.state.step)
        run.state.step += 1

    return step


def plain_loop(run: Run):
    """The anchor: the same network, fresh weights, one preloaded batch, fp32, contiguous."""
    problem, cfg = run.problem, run.cfg
    torch.manual_seed(0)
    model = build_model(cfg.arch, main_shape=problem.main_shape, side_dim=problem.side_dim, out_dim=problem.out_dim, spec=cfg.spec)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    batch = problem.generate(cfg.batch_size, np.random.default_rng(STREAM_TRAIN_SET))
    norm = Normalizer(problem, torch.device("cpu"))
    main, side = norm.inputs(batch)
    target = norm.target(batch)
    loss_fn = run.task.loss()

    def step():
        opt.zero_grad(set_to_none=True)
        loss = loss_fn(model(main, side), target)
        loss.backward()
        opt.step()

    return step


def measure(problem_id: str, arch: str, reps: int, tmp: Path, peaks: dict) -> dict:
    problem = get_problem(problem_id)
    batch = PRESETS["cpu"].budget(problem.id).batch_size
    runs = {"trainer fp32": trainer(problem_id, arch, batch, "fp32", tmp), "trainer auto": trainer(problem_id, arch, batch, "auto", tmp)}
    steps = {name: trainer_step(r) for name, r in runs.items()}
    steps["plain fp32"] = plain_loop(runs["trainer fp32"])
    data_run = runs["trainer auto"]
    wall: dict[str, list[float]] = {k: [] for k in steps}
    cpu: dict[str, list[float]] = {k: [] for k in steps}
    data_cpu = []
    for rnd in range(reps + 2):  # two warm-up rounds: oneDNN builds its kernels on first use
        for name, fn in steps.items():
            w, c, _ = _timed(fn)
            if rnd >= 2:
                wall[name].append(w)
                cpu[name].append(c)
        _, c, _ = _timed(lambda: data_run.norm.inputs(data_run.train_source.batch(rnd)))
        if rnd >= 2:
            data_cpu.append(c)
    flops = model_size(runs["trainer fp32"].model, batch=2).flops_per_example * batch
    precision = runs["trainer auto"].precision
    row = {
        "problem": problem.id,
        "arch": arch,
        "batch": batch,
        "auto_precision": precision,
        "auto_memory_format": str(runs["trainer auto"].layout).replace("torch.", ""),
        "gflop_per_step": flops / 1e9,
        "data_ms": 1e3 * min(data_cpu),
    }
    for name in steps:
        row[f"{name} ms"] = 1e3 * min(wall[name])
        row[f"{name} cpu ms"] = 1e3 * min(cpu[name])
    for name, dtype in (("trainer fp32", "fp32"), ("trainer auto", "bf16" if precision == "bf16" else "fp32"), ("plain fp32", "fp32")):
        rate = flops / (row[f"{name} cpu ms"] / 1e3) / 1e9
        row[f"{name} GFLOP/s"] = rate
        row[f"{name} of peak"] = rate / peaks[dtype]
    row["auto vs plain"] = row["plain fp32 cpu ms"] / row["trainer auto cpu ms"]
    row["fp32 trainer vs plain"] = row["plain fp32 cpu ms"] / row["trainer fp32 cpu ms"]
    for r in runs.values():
        r.train_source.close()
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--problems", default=",".join(PROBLEMS))
    parser.add_argument("--archs", default=None, help="comma-separated; default the paper's five (activation at 1000)")
    parser.add_argument("--reps", type=float, default=1.0, help="multiplier of the per-problem repetitions")
    parser.add_argument("--json", type=Path, default=ROOT / "results" / "train_speed.json")
    args = parser.parse_args()
    torch.set_num_threads(1)
    peaks = {"fp32": matmul_peak(torch.float32), "bf16": matmul_peak(torch.bfloat16)}
    print(f"matmul 2048^2, one thread: fp32 {peaks['fp32']:.0f} GFLOP/s, bf16 {peaks['bf16']:.0f} GFLOP/s", flush=True)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for pid in args.problems.split(","):
            problem = get_problem(pid)
            archs = (
                args.archs.split(",")
                if args.archs
                else [a for a in default_archs(problem, PRESETS["cpu"]) if a not in ("activation:hidden=10", "activation:hidden=2000")]
            )
            for arch in archs:
                row = measure(pid, arch, max(1, round(REPS[re.sub(r"-v\d+$", "", pid)] * args.reps)), Path(tmp), peaks)
                rows.append(row)
                print(
                    f"{row['problem']:14s} {arch:24s} b{row['batch']:<4d} fp32 {row['trainer fp32 cpu ms']:8.1f}  "
                    f"auto({row['auto_precision']},{row['auto_memory_format']}) {row['trainer auto cpu ms']:8.1f}  "
                    f"plain {row['plain fp32 cpu ms']:8.1f} ms  x{row['auto vs plain']:.2f}  data {row['data_ms']:.2f} ms  "
                    f"{row['trainer auto GFLOP/s']:.0f} GFLOP/s ({100 * row['trainer auto of peak']:.0f}% of peak)",
                    flush=True,
                )
    _table(rows, peaks)
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(
        json.dumps(
            {
                "machine": platform.processor() or platform.machine(),
                "torch": torch.__version__,
                "threads": 1,
                "clock": "thread CPU time (and wall)",
                "matmul_peak_gflops": peaks,
                "rows": rows,
            },
            indent=2,
        )
        + "\n"
    )
    print(f"wrote {args.json}")


def _table(rows: list[dict], peaks: dict) -> None:
    print()
    print(
        "| problem | arch | batch | trainer fp32 ms | trainer auto ms | plain fp32 ms | auto / plain | data ms | auto GFLOP/s | of peak |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['problem']} | {r['arch']} | {r['batch']} | {r['trainer fp32 cpu ms']:.1f} | {r['trainer auto cpu ms']:.1f} "
            f"({r['auto_precision']}) | {r['plain fp32 cpu ms']:.1f} | {r['auto vs plain']:.2f}x | {r['data_ms']:.2f} | "
            f"{r['trainer auto GFLOP/s']:.0f} | {100 * r['trainer auto of peak']:.0f}% |"
        )


if __name__ == "__main__":
    main()
