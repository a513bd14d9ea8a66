"""Milliseconds per training step of each paper problem's network under a preset (its
Table I network, or the preset's `spec`, e.g. the `fast` preset's `efficient` networks), per
architecture of the paper's set, at the preset's batch: the numbers the `cpu` and `fast`
presets' per-problem budgets are sized from (sidechannel.experiments.presets.PRESETS).

    OMP_NUM_THREADS=1 nice python benchmarks/preset_steps.py [--preset fast] [--steps 3] [--json F]

Random inputs of the problem's shapes; one warm-up step, then the median of `--steps` timed
Adam steps, fp32 (what `--precision auto` picks on a CPU without bf16 units), one thread.
Also the generator's milliseconds for one batch (what an online run adds, in its prefetch
thread), and, from both, the hours the whole `reproduce --preset P --jobs 2` takes at the
preset's steps (two runs at a time; evaluations not counted). Prints a table and writes JSON.
`--batch-scale` multiplies the preset's batches. The committed results were measured before
the preset halved the batch of the 100x100 problems (32 -> 16) and of Col Arm (16 -> 8);
each row records its batch.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import numpy as np
import torch

from sidechannel.experiments.compare import default_archs, machine_description
from sidechannel.experiments.presets import PRESETS
from sidechannel.models import build_model, parse_arch
from sidechannel.problems import get_problem, list_problems, problem_spec


def step_ms(problem, arch: str, batch: int, steps: int, spec: str | None = None) -> float:
    name, options = parse_arch(arch)
    torch.manual_seed(0)
    model = build_model(
        name, main_shape=problem.main_shape, side_dim=problem.side_dim, out_dim=problem.out_dim, spec=spec or problem.spec, **options
    )
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    main = (torch.rand(batch, *problem.main_shape) < 0.3).float()
    side = torch.rand(batch, problem.side_dim) * 2 - 1
    classify = problem.task.classification
    target = torch.randint(0, problem.out_dim, (batch,)) if classify else torch.rand(batch, 1)
    loss_fn = torch.nn.CrossEntropyLoss() if classify else torch.nn.MSELoss()
    times = []
    for _ in range(steps + 1):
        t0 = time.perf_counter()
        opt.zero_grad(set_to_none=True)
        loss_fn(model(main, side), target).backward()
        opt.step()
        times.append(time.perf_counter() - t0)
    return 1000 * statistics.median(times[1:])


def generate_ms(problem, batch: int, steps: int) -> float:
    times = []
    for i in range(steps + 1):
        t0 = time.perf_counter()
        problem.generate(batch, np.random.default_rng(i))
        times.append(time.perf_counter() - t0)
    return 1000 * statistics.median(times[1:])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=3)
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--batch-scale", type=float, default=1.0, help="multiply the preset's batch sizes")
    ap.add_argument("--problems", default=None, help="comma-separated ids; default the paper's seven")
    ap.add_argument("--json", type=Path, default=Path("benchmarks/results/preset_steps.json"))
    args = ap.parse_args()
    torch.set_num_threads(1)
    preset = PRESETS[args.preset]
    ids = args.problems.split(",") if args.problems else [p for p in list_problems() if get_problem(p).paper_errors]
    rows = []
    for pid in ids:
        problem = get_problem(pid)
        budget = preset.budget(problem.id)
        batch = max(1, round(budget.batch_size * args.batch_scale))
        spec = problem_spec(problem, budget.spec)
        gen = generate_ms(problem, batch, args.steps) if preset.recipe == "fast" else 0.0
        for arch in default_archs(problem, preset):
            ms = step_ms(problem, arch, batch, args.steps, spec)
            hours = budget.steps * (ms + gen) / 3.6e6
            rows.append(
                {
                    "problem": problem.id,
                    "arch": arch,
                    "spec": spec,
                    "batch": batch,
                    "ms_per_step": ms,
                    "generate_ms": gen,
                    "steps": budget.steps,
                    "hours": hours,
                }
            )
            print(
                f"{problem.id:22s} {arch:26s} batch {batch:4d} {ms:9.1f} ms/step + {gen:7.1f} ms generation, {budget.steps:6d} steps: {hours:5.2f} h",
                flush=True,
            )
    total = sum(r["hours"] for r in rows)
    print(f"all runs: {total:.2f} h of one thread; reproduce --preset {args.preset} --jobs 2: about {total / 2:.2f} h")
    meta = {
        "machine": machine_description(),
        "threads": 1,
        "torch": torch.__version__,
        "steps_timed": args.steps,
        "preset": args.preset,
        "precision": "fp32",
        "hours_one_thread": total,
        "hours_jobs_2": total / 2,
    }
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps({"meta": meta, "rows": rows}, indent=2) + "\n")


if __name__ == "__main__":
    main()
