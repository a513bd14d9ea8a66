"""Speed of the input-modulated kernel (issue 6, item 1; paper Section V-C(d)): one
forward+backward step at batch 100 for each implementation of the kernel, the
per-example loop (the paper's way) and mix-in, on the 2D Block and Col 2D V networks.

    python benchmarks/kernel_speed.py [--reps 32] [--batch 100] [--hidden 0,8,16,64]
        [--clock wall|cpu] [--json PATH]

A step is zero_grad, forward, the task's loss (cross-entropy or MSE) and backward; the
optimizer is left out. The variants run round-robin, one step each per round, so load
from other processes falls on all of them alike; the table gives the fastest step (and
the median), the ratios the issue sets targets for, the FLOPs of a step (counted by
sidechannel.models.summary.model_size) and the GFLOP/s achieved. Runs on the CPU, and
on CUDA as well when it is available (timed with synchronize).

`--clock cpu` times the CPU time of the main thread with torch on one thread, where all
the arithmetic runs: unlike wall time it does not count the time other processes hold
the cores, so it still ranks the variants on a shared, busy machine.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import statistics
import time
from pathlib import Path

import torch

from sidechannel.models import build_model, resolve_spec
from sidechannel.models.kernel import ModulatedConv
from sidechannel.models.spec import Conv
from sidechannel.models.summary import model_size

NETWORKS = {
    # name: main shape, side dim, spec, outputs (2 classes, or 1 regression output)
    "2D Block": ((1, 20, 20), 4, "C3/50-M2-C4/30-M2-F100-F100", 2),
    "Col 2D V": ((1, 100, 100), 4, "C7/50-M2-C6/50-M2-C4/50-M2-F1000-F100", 1),
}
VARIANTS = ["kernel", "kernel:impl=bmm", "kernel:impl=grouped", "kernel:impl=loop", "mixin"]
# The per-layer table, which sets kernel.AUTO_LOOP_FLOPS: every conv layer of these.
LAYER_NETWORKS = {**NETWORKS, "3D Block": ((1, 20, 20, 20), 6, "C3/50-M2-C4/30-M2-F100-F100", 2)}
LAYER_IMPLS = ("bmm", "grouped", "loop")


CLOCK = time.perf_counter  # --clock cpu: time.thread_time, torch on one thread


def make_step(model: torch.nn.Module, batch: int, out_dim: int, device: torch.device):
    gen = torch.Generator().manual_seed(0)
    main = (torch.rand(batch, *model.main_shape, generator=gen) < 0.3).float().to(device)
    side = (torch.rand(batch, model.side_dim, generator=gen) * 2 - 1).to(device)
    if out_dim > 1:
        target = torch.randint(0, out_dim, (batch,), generator=gen).to(device)
        loss_fn = torch.nn.functional.cross_entropy
    else:
        target = torch.rand(batch, 1, generator=gen).to(device)
        loss_fn = torch.nn.functional.mse_loss

    def step() -> float:
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        t0 = CLOCK()
        model.zero_grad(set_to_none=True)
        loss_fn(model(main, side), target).backward()
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        return CLOCK() - t0

    return step


def bench_network(name: str, variants: list[str], batch: int, reps: int, device: torch.device) -> list[dict]:
    shape, side_dim, spec, out_dim = NETWORKS[name]
    rows = []
    for arch in variants:
        torch.manual_seed(0)
        model = build_model(arch, main_shape=shape, side_dim=side_dim, out_dim=out_dim, spec=spec)
        flops = model_size(model).flops_per_example * batch  # counted on the CPU
        model.check_inputs = False  # the trainer checks once per batch; not what is measured
        model.to(device)
        layer_impls = [
            block.resolve_impl(torch.empty(1, *model.resolved.shapes[i], device=device))
            for i, block in enumerate(model.conv.blocks)
            if isinstance(block, ModulatedConv)
        ]
        rows.append(
            {
                "network": name,
                "arch": arch,
                "device": device.type,
                "flops_per_step": flops,
                "layer_impls": layer_impls,
                "step": make_step(model, batch, out_dim, device),
                "times": [],
            }
        )
    for row in rows:  # warm-up: allocator, oneDNN primitive caches
        row["step"]()
    for _ in range(reps):
        for row in rows:
            row["times"].append(row["step"]())
    for row in rows:
        del row["step"]
        row["step_s"] = min(row["times"])
        row["median_s"] = statistics.median(row["times"])
        row["gflops_per_s"] = row["flops_per_step"] / row["step_s"] / 1e9
    by = {r["arch"]: r for r in rows}
    mixin, loop = by.get("mixin"), by.get("kernel:impl=loop")
    for row in rows:
        row["loop_over_this"] = loop["step_s"] / row["step_s"] if loop else None
        row["this_over_mixin"] = row["step_s"] / mixin["step_s"] if mixin else None
    return rows


def bench_layers(batch: int, reps: int, device: torch.device) -> list[dict]:
    """Forward+backward of each conv layer alone, per implementation, on the input
    shape the layer sees in its network (input gradients on, except at the first layer)."""
    rows = []
    for name, (shape, side_dim, spec, _) in LAYER_NETWORKS.items():
        resolved = resolve_spec(spec, shape)
        for i, layer in enumerate(resolved.conv):
            if not isinstance(layer, Conv):
                continue
            in_shape = resolved.shapes[i]
            torch.manual_seed(0)
            conv = ModulatedConv(in_shape[0], layer.channels, layer.kernel, side_dim=side_dim).to(device)
            x = torch.rand(batch, *in_shape, device=device).requires_grad_(i > 0)
            side = torch.rand(batch, side_dim, device=device) * 2 - 1
            out = resolved.shapes[i + 1]
            flops = 2 * math.prod(out) * in_shape[0] * math.prod(layer.kernel)  # forward, one example
            times: dict[str, list[float]] = {impl: [] for impl in LAYER_IMPLS}
            for rep in range(reps + 1):
                for impl in LAYER_IMPLS:
                    conv.impl = impl
                    if device.type == "cuda":
                        torch.cuda.synchronize(device)
                    t0 = CLOCK()
                    conv(x, side).sum().backward()
                    if device.type == "cuda":
                        torch.cuda.synchronize(device)
                    if rep:  # the first round warms up
                        times[impl].append(CLOCK() - t0)
            conv.impl = "auto"
            rows.append(
                {
                    "network": name,
                    "layer": layer.token,
                    "input": list(in_shape),
                    "device": device.type,
                    "fwd_mflop_per_example": flops / 1e6,
                    "auto": conv.resolve_impl(x),
                    **{f"{impl}_s": min(t) for impl, t in times.items()},
                }
            )
    return rows


def print_layers(rows: list[dict]) -> None:
    head = (
        f"{'network':9} {'layer':11} {'input':>14} {'MFLOP/ex':>9} " + " ".join(f"{i + ' ms':>9}" for i in LAYER_IMPLS) + "  fastest  auto"
    )
    print(head)
    print("-" * len(head))
    for r in rows:
        ms = {i: r[f"{i}_s"] * 1e3 for i in LAYER_IMPLS}
        print(
            f"{r['network']:9} {r['layer']:11} {'x'.join(map(str, r['input'])):>14} {r['fwd_mflop_per_example']:9.2f} "
            + " ".join(f"{ms[i]:9.1f}" for i in LAYER_IMPLS)
            + f"  {min(ms, key=ms.get):7}  {r['auto']}"
        )


def _times(ratio: float | None) -> str:
    return f"{ratio:.2f}x" if ratio is not None else "-"


def print_table(rows: list[dict]) -> None:
    head = f"{'network':9} {'dev':4} {'variant':22} {'step ms':>9} {'median':>9} {'loop/this':>9} {'this/mixin':>10} {'GFLOP/step':>10} {'GFLOP/s':>8}"
    print(head)
    print("-" * len(head))
    for r in rows:
        print(
            f"{r['network']:9} {r['device']:4} {r['arch']:22} {r['step_s'] * 1e3:9.1f} {r['median_s'] * 1e3:9.1f} "
            f"{_times(r['loop_over_this']):>9} {_times(r['this_over_mixin']):>10} {r['flops_per_step'] / 1e9:10.3f} {r['gflops_per_s']:8.1f}"
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=32, help="timed steps per variant on 2D Block (Col 2D V: a quarter)")
    ap.add_argument("--batch", type=int, default=100)
    ap.add_argument("--hidden", default="0,8,16,64", help="extra kernel rows at these hidden widths (default width: 32)")
    ap.add_argument("--networks", default=",".join(NETWORKS))
    ap.add_argument("--layer-reps", type=int, default=5, help="timed rounds of the per-layer table (0: skip it)")
    ap.add_argument("--json", type=Path, help="default: results/kernel_speed.json (wall) or results/kernel_speed_cpu1.json (cpu)")
    ap.add_argument("--clock", choices=("wall", "cpu"), default="wall", help="cpu: main-thread CPU time, torch on one thread, CPU only")
    args = ap.parse_args()
    global CLOCK
    if args.json is None:
        args.json = Path(__file__).parent / "results" / ("kernel_speed.json" if args.clock == "wall" else "kernel_speed_cpu1.json")
    if args.clock == "cpu":
        torch.set_num_threads(1)
        CLOCK = time.thread_time
    variants = VARIANTS + [f"kernel:hidden={h}" for h in filter(None, args.hidden.split(","))]
    devices = [torch.device("cpu")] + ([torch.device("cuda")] if torch.cuda.is_available() and args.clock == "wall" else [])
    load_before = os.getloadavg()
    rows = []
    for device in devices:
        for name in args.networks.split(","):
            reps = args.reps if name == "2D Block" else max(3, args.reps // 4)
            rows += bench_network(name, variants, args.batch, reps, device)
            print_table([r for r in rows if r["network"] == name and r["device"] == device.type])
            print(flush=True)
    layers = []
    if args.layer_reps > 0:
        for device in devices:
            layers += bench_layers(args.batch, args.layer_reps, device)
        print_layers(layers)
    meta = {
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, {torch.get_num_threads()} torch threads",
        "cuda": torch.cuda.get_device_name() if torch.cuda.is_available() else None,
        "torch": torch.__version__,
        "batch": args.batch,
        "load_average_before_after": [load_before[0], os.getloadavg()[0]],
        "step": "zero_grad + forward + loss + backward; fastest of the round-robin reps",
        "clock": "wall time" if args.clock == "wall" else "CPU time of the main thread, torch on 1 thread",
    }
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps({"meta": meta, "rows": rows, "layers": layers}, indent=2) + "\n")
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
