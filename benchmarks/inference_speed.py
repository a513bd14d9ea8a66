"""Inference speed of a learned checker against the exact computation it approximates
(the paper's motivation, Section I: a learned check is worth it inside a planner only if
it is faster than the exact one).

Per problem, on the same scenes: the generator's exact label computation (examples/s;
the segment traversal of 2D Block, 2D Indep and 3D Block, the event-driven simulation of
Simulation), and the learned model (the problem's Table I network, `--arch`, random
weights: speed does not depend on them) through the Predictor's InferenceNet: batch-1
latency and batch-1024 throughput, fp32 and bf16 (autocast) in PyTorch, fp32 in
onnxruntime (its CPU provider has no bf16 kernels), each with one thread and with all
threads. The exact kernels are serial numba loops, so they run on one thread; they are
embarrassingly parallel, so all cores would multiply their rate by up to the core count.
Prints a table and writes benchmarks/results/inference_speed.json.

    .venv/bin/python benchmarks/inference_speed.py [--seconds 2] [--problems 2d-block-v1,...]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from sidechannel.config import TrainConfig
from sidechannel.deploy.export import export_predictor, onnx_session
from sidechannel.deploy.predict import Predictor
from sidechannel.models import build_model
from sidechannel.normalize import Normalizer
from sidechannel.problems import get_problem
from sidechannel.problems.geometry import segments_hit
from sidechannel.problems.simulation import REACHED

PROBLEMS = ("2d-block-v1", "2d-indep-v1", "3d-block-v1", "simulation-v1")  # those whose exact label is one call
OUT = Path(__file__).parent / "results" / "inference_speed.json"


def timed(fn, seconds: float, min_reps: int = 1, warm=None) -> float:
    """Seconds per call of fn(): the median of repeated calls over about `seconds`, after
    one warm-up call of `warm` (default fn; allocations, JIT, caches)."""
    (warm or fn)()
    times, start = [], time.perf_counter()
    while len(times) < min_reps or time.perf_counter() - start < seconds:
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return float(np.median(times))


def exact_labels(problem, batch):
    """The generator's own exact label computation for rows of a batch of scenes."""
    dims = problem.side_dim // 2
    start, goal = batch.side[:, :dims].astype(np.float64), batch.side[:, dims:].astype(np.float64)
    tris = getattr(batch, "triangles", None)

    def label(rows=slice(None)) -> np.ndarray:
        if tris is not None:
            return (problem.simulate(tris[rows], start[rows], goal[rows]) == REACHED).astype(np.int64)
        return segments_hit(batch.main[rows], start[rows], goal[rows]).astype(np.int64)

    return label


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--problems", default=",".join(PROBLEMS))
    ap.add_argument("--arch", default="mixin")
    ap.add_argument("--batch", type=int, default=1024)
    ap.add_argument("--seconds", type=float, default=2.0, help="time per measurement")
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args()
    cores = os.cpu_count() or 1
    rows = []
    for pid in args.problems.split(","):
        problem = get_problem(pid)
        batch = problem.generate(args.batch, np.random.default_rng(0))
        exact = exact_labels(problem, batch)
        assert np.array_equal(exact(), batch.target), "not the generator's labels"
        torch.set_num_threads(1)
        exact_s = timed(exact, args.seconds)
        exact_1 = timed(lambda: exact(slice(0, 1)), args.seconds / 4, min_reps=5)
        torch.manual_seed(0)
        model = build_model(args.arch, main_shape=problem.main_shape, side_dim=problem.side_dim, out_dim=problem.out_dim, spec=problem.spec)
        cfg = TrainConfig(problem=pid, arch=args.arch, spec=problem.spec, device="cpu")
        preds = {
            prec: Predictor(model, problem, cfg, Normalizer(problem, torch.device("cpu")), precision=prec, batch_size=args.batch)
            for prec in ("fp32", "bf16")
        }
        main1, side1 = batch.main[:1], batch.side[:1]
        with tempfile.TemporaryDirectory() as tmp:
            onnx_file = export_predictor(preds["fp32"], "onnx", Path(tmp) / "m.onnx")
            mainf, sidef = batch.main.astype(np.float32), batch.side
            for threads in sorted({1, cores}):
                torch.set_num_threads(threads)
                row = {
                    "problem": pid,
                    "arch": args.arch,
                    "spec": problem.spec,
                    "threads": threads,
                    "exact_examples_per_s": len(batch) / exact_s,
                    "exact_latency_ms": exact_1 * 1e3,
                }
                # Throughput: warmed up on 64 examples, so a big network costs one full batch per row.
                for prec, p in preds.items():
                    row[f"torch_{prec}_latency_ms"] = timed(lambda: p.outputs(main1, side1), args.seconds / 2, 5) * 1e3
                    row[f"torch_{prec}_examples_per_s"] = len(batch) / timed(
                        lambda: p.outputs(batch.main, batch.side), args.seconds, warm=lambda: p.outputs(batch.main[:64], batch.side[:64])
                    )
                session = onnx_session(onnx_file, threads=threads)
                feed1 = {"main": mainf[:1], "side": sidef[:1]}
                feed = {"main": mainf, "side": sidef}
                row["onnx_fp32_latency_ms"] = timed(lambda: session.run(None, feed1), args.seconds / 2, 5) * 1e3
                row["onnx_fp32_examples_per_s"] = len(batch) / timed(
                    lambda: session.run(None, feed), args.seconds, warm=lambda: session.run(None, {"main": mainf[:64], "side": sidef[:64]})
                )
                rows.append(row)
                print(_line(row), flush=True)
                _write(args.out, cores, args.batch, rows)  # after every row: a long run keeps what it measured
    print(_table(rows))
    print(f"wrote {args.out}")


def _write(out: Path, cores: int, batch: int, rows: list[dict]) -> None:
    payload = {
        "machine": platform.processor() or platform.machine(),
        "cores": cores,
        "torch": torch.__version__,
        "batch": batch,
        "rows": rows,
    }
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    tmp.write_text(json.dumps(payload, indent=2) + "\n")
    os.replace(tmp, out)


def _line(r: dict) -> str:
    return f"{r['problem']} threads={r['threads']}: exact {r['exact_examples_per_s']:,.0f}/s, torch fp32 {r['torch_fp32_examples_per_s']:,.0f}/s"


def _table(rows: list[dict]) -> str:
    head = (
        "problem",
        "threads",
        "exact /s",
        "exact 1 (ms)",
        "torch fp32 /s",
        "torch bf16 /s",
        "onnx fp32 /s",
        "torch fp32 1 (ms)",
        "torch bf16 1 (ms)",
        "onnx fp32 1 (ms)",
        "model / exact",
    )
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        best = max(r["torch_fp32_examples_per_s"], r["torch_bf16_examples_per_s"], r["onnx_fp32_examples_per_s"])
        lines.append(
            "| "
            + " | ".join(
                [
                    r["problem"],
                    str(r["threads"]),
                    f"{r['exact_examples_per_s']:,.0f}",
                    f"{r['exact_latency_ms']:.3f}",
                    f"{r['torch_fp32_examples_per_s']:,.0f}",
                    f"{r['torch_bf16_examples_per_s']:,.0f}",
                    f"{r['onnx_fp32_examples_per_s']:,.0f}",
                    f"{r['torch_fp32_latency_ms']:.2f}",
                    f"{r['torch_bf16_latency_ms']:.2f}",
                    f"{r['onnx_fp32_latency_ms']:.2f}",
                    f"{best / r['exact_examples_per_s']:.3g}x",
                ]
            )
            + " |"
        )
    return "\n".join(lines)


if __name__ == "__main__":
    main()
