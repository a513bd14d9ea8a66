"""Sizes of every architecture on each distinct network of the registered problems
(Table I: one problem per grid shape and layer spec), plus the wall time of one Adam
training step at a small batch.

    python benchmarks/model_sizes.py [--batch 8] [--json benchmarks/results/model_sizes.json]

Prints a table and writes JSON. Sizes are per example (see sidechannel.models.summary).
"""

from __future__ import annotations

import argparse
import json
import platform
import resource
import time
from pathlib import Path

import torch

from sidechannel.models import build_model, list_models
from sidechannel.models.summary import model_size
from sidechannel.problems import get_problem, list_problems


def configs() -> list[tuple[str, tuple[int, ...], int, str, int]]:
    """(name, main shape, side dim, spec, out dim) of the first registered problem of each
    distinct (main shape, spec); named variants share their parent's network."""
    seen, out = set(), []
    for pid in list_problems():
        p = get_problem(pid)
        if (p.main_shape, p.spec) not in seen:
            seen.add((p.main_shape, p.spec))
            out.append((p.name, p.main_shape, p.side_dim, p.spec, p.out_dim))
    return out


def train_step_seconds(model: torch.nn.Module, batch: int, out_dim: int) -> float:
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    main = (torch.rand(batch, *model.main_shape) < 0.3).float()
    side = torch.rand(batch, model.side_dim) * 2 - 1
    target = torch.randint(0, 2, (batch,)) if out_dim > 1 else torch.rand(batch, 1)
    loss_fn = torch.nn.CrossEntropyLoss() if out_dim > 1 else torch.nn.MSELoss()
    times = []
    for _ in range(3):
        t0 = time.perf_counter()
        opt.zero_grad(set_to_none=True)
        loss = loss_fn(model(main, side), target)
        loss.backward()
        opt.step()
        times.append(time.perf_counter() - t0)
        assert torch.isfinite(loss)
    return min(times[1:])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--json", type=Path, default=Path(__file__).parent / "results" / "model_sizes.json")
    args = ap.parse_args()
    torch.manual_seed(0)
    rows = []
    print(f"{'problem':9} {'arch':17} {'params':>12} {'GFLOP/ex':>9} {'act MB/ex':>9} {'step s':>8}  (batch {args.batch})")
    for problem, shape, d, spec, out_dim in configs():
        for arch in list_models():
            model = build_model(arch, main_shape=shape, side_dim=d, out_dim=out_dim, spec=spec)
            size = model_size(model)
            step = train_step_seconds(model, args.batch, out_dim)
            row = {"problem": problem, "arch": arch, **size.as_dict(), "train_step_s": step}
            rows.append(row)
            print(
                f"{problem:9} {arch:17} {size.params:12,} {size.flops_per_example / 1e9:9.3f} "
                f"{size.activation_bytes_per_example / 1e6:9.2f} {step:8.3f}",
                flush=True,
            )
    meta = {
        "machine": f"{platform.processor() or platform.machine()}, {torch.get_num_threads()} threads",
        "torch": torch.__version__,
        "batch": args.batch,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps({"meta": meta, "rows": rows}, indent=2) + "\n")
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
