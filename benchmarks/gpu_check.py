"""A GPU check in under 10 minutes on one CUDA device (issue 32 item 6): what a machine with
a GPU should run first, and the numbers to size the GPU presets from.

    1. tests      the precision (AMP) and CUDA tests of the suite, `pytest -q -k TESTS`
                  in a subprocess: passed, failed and skipped counts
    2. speed      the trainer's steps per second (`Run.train_step`: batch assembly,
                  normalization, autocast forward, fp32 loss, backward, Adam) for every
                  registered architecture as a paper-preset comparison names it on the
                  problem (`stack:at=1` where the paper stacked; activation at 1000 hidden)
                  on 2D Block and on Col 2D V's `efficient` and Table I networks, in bf16 and
                  fp32 (fp16 left out: its loss scaler is for GPUs without bf16), at the
                  paper preset's batch: 10 warm-up steps, then 50 timed on the wall clock
                  between two torch.cuda.synchronize() calls
    3. paper run  2D Block under the paper preset (100,000 steps of batch 100, a training
                  set of 1,000,000, precision auto: bf16) with activation:hidden=1000: the
                  paper's best architecture there (1.7%), so the run says how near the
                  paper's step count brings us to Table II's best figure, and (on the CPU,
                  benchmarks/train_speed.py) the costliest step of the paper's set after the
                  kernel's, so the steps it reaches bound those of the cheaper ones; capped
                  on the wall clock so that the whole script stays within --budget: the steps
                  reached, the time and the test error

Prints one table and writes JSON (benchmarks/results/gpu_check.json). Without a CUDA device
each part says in one line that it is skipped and the script exits 0, writing JSON only to
an explicit --json path; `--cpu-smoke` runs a tiny version of parts 2 and 3 on the CPU
(2 architectures, 5 timed steps, a 20-step run) so that the script itself is tested. Exits 1
when a test fails, a step raises or a loss is not finite.

    python benchmarks/gpu_check.py [--budget 560] [--json PATH] [--cpu-smoke]
"""

from __future__ import annotations

import argparse
import json
import math
import re
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, replace
from pathlib import Path

import torch

from sidechannel.config import TrainConfig
from sidechannel.experiments.compare import default_archs
from sidechannel.experiments.presets import PRESETS
from sidechannel.machine import machine_description
from sidechannel.models import arch_family
from sidechannel.problems import get_problem, problem_spec
from sidechannel.train import Run, train

ROOT = Path(__file__).resolve().parent
REPO = ROOT.parent
DEFAULT_JSON = ROOT / "results" / "gpu_check.json"
# The suite's tests of precision and devices, by name: autocast, bf16/fp16, the CUDA checks.
TESTS = "cuda or gpu or precision or bf16 or fp16 or autocast"
NETWORKS = (("2d-block", None), ("col2d-v", "efficient"), ("col2d-v", None))  # (problem, spec); None: Table I's
PRECISIONS = ("bf16", "fp32")
PAPER_PROBLEM = "2d-block"
PAPER_ARCH = "activation:hidden=1000"
RESERVE_S = 40.0  # of the budget, kept for the paper run's data (1.04M examples), final evaluations and the JSON


@dataclass(frozen=True)
class Sizes:
    """How much each part does: the GPU check's, or the CPU smoke's."""

    device: str
    archs: int | None  # architectures per network in the speed table; None: all
    warmup: int  # untimed steps before the timed ones
    steps: int  # timed steps
    batch: int | None  # the speed table's batch; None: the paper preset's
    paper: dict  # TrainConfig fields over the paper preset's for the paper run


GPU = Sizes(device="cuda", archs=None, warmup=10, steps=50, batch=None, paper={})
# Col 2D V's Table I network costs about 0.3 s a step at batch 20 on one CPU thread: batch 10.
SMOKE = Sizes(
    device="cpu",
    archs=2,
    warmup=1,
    steps=5,
    batch=10,
    paper={"steps": 20, "train_size": 2000, "val_size": 500, "test_size": 500, "eval_every": 10, "eval_subset": 200},
)


def architectures(problem) -> list[str]:
    """Every registered architecture once, as a paper-preset comparison names it on
    `problem` (stacking where the paper stacked), activation at 1000 hidden only."""
    names = default_archs(problem, PRESETS["paper"], everything=True)
    return [a for a in names if arch_family(a) != "activation" or a == PAPER_ARCH]


def pytest_counts(line: str) -> dict:
    """The counts of pytest's last line: "3 failed, 50 passed, 1 skipped, 831 deselected in 40.1s"."""
    counts = {"passed": 0, "failed": 0, "skipped": 0, "errors": 0}
    for n, word in re.findall(r"(\d+) (passed|failed|skipped|errors?)\b", line):
        counts["errors" if word.startswith("error") else word] += int(n)
    return counts


def run_tests(timeout: float) -> dict:
    """Part 1: the selected tests, in a fresh process from the repository root."""
    cmd = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-k", TESTS, "tests"]
    t0 = time.perf_counter()
    try:
        done = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return {"selection": TESTS, **pytest_counts(""), "returncode": None, "timed_out": True, "seconds": timeout}
    lines = done.stdout.strip().splitlines() or [""]
    result = {"selection": TESTS, **pytest_counts(lines[-1]), "returncode": done.returncode, "timed_out": False}
    result["seconds"] = time.perf_counter() - t0
    if done.returncode != 0:
        result["failures"] = [ln for ln in lines if ln.startswith(("FAILED", "ERROR"))]
    return result


def speed_row(problem_id: str, spec: str | None, arch: str, precision: str, sizes: Sizes, tmp: Path) -> dict:
    """Part 2, one cell: steps per second of the trainer's own step on this network."""
    problem = get_problem(problem_id)
    batch = sizes.batch or PRESETS["paper"].budget(problem.id).batch_size
    row = {"problem": problem.id, "network": spec or "Table I", "spec": problem_spec(problem, spec), "arch": arch}
    row.update(precision=precision, batch=batch)
    cfg = TrainConfig(
        problem=problem.id,
        arch=arch,
        spec=spec,
        batch_size=batch,
        train_size=4 * batch,
        val_size=batch,
        test_size=10,
        device=sizes.device,
        precision=precision,
        steps=10**6,
    )
    try:
        run = Run(cfg, tmp / f"{problem.id}-{spec}-{arch}-{precision}", resume=False)
        try:
            if run.device.type == "cuda":
                torch.cuda.reset_peak_memory_stats(run.device)
            for s in range(sizes.warmup):
                run.train_step(s)
            _sync(run.device)
            t0 = time.perf_counter()
            for s in range(sizes.warmup, sizes.warmup + sizes.steps):
                loss = run.train_step(s)
            _sync(run.device)
            seconds = time.perf_counter() - t0
            row.update(params=run.params, memory_format="channels_last" if run.layout is not torch.contiguous_format else "contiguous")
            row.update(steps_per_second=sizes.steps / seconds, ms_per_step=1e3 * seconds / sizes.steps, loss=float(loss))
            row["examples_per_second"] = row["steps_per_second"] * batch
            if run.device.type == "cuda":
                row["peak_memory_mb"] = torch.cuda.max_memory_allocated(run.device) / 2**20
            if not math.isfinite(row["loss"]):
                row["error"] = f"loss {row['loss']} after {sizes.warmup + sizes.steps} steps"
        finally:
            run.train_source.close()
    except Exception as err:  # a check reports every cell, so one failing architecture does not hide the rest
        row["error"] = f"{type(err).__name__}: {str(err).splitlines()[0] if str(err) else ''}"
    if torch.cuda.is_available():
        torch.cuda.empty_cache()
    return row


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def speed_table(sizes: Sizes, deadline: float, tmp: Path) -> tuple[list[dict], int]:
    """Part 2: every cell, until `deadline` (perf_counter); the rows and how many were left out."""
    cells = []
    for problem_id, spec in NETWORKS:
        archs = architectures(get_problem(problem_id))[: sizes.archs]
        cells += [(problem_id, spec, arch, precision) for arch in archs for precision in PRECISIONS]
    rows = []
    for problem_id, spec, arch, precision in cells:
        if time.perf_counter() > deadline:
            break
        rows.append(speed_row(problem_id, spec, arch, precision, sizes, tmp))
        r = rows[-1]
        rate = f"{r['steps_per_second']:8.1f} steps/s" if "steps_per_second" in r else ""
        print(f"  {r['problem']:12s} {r['network']:9s} {arch:24s} {precision:5s} {rate} {r.get('error', '')}", flush=True)
    return rows, len(cells) - len(rows)


def paper_run(sizes: Sizes, seconds: float, tmp: Path) -> dict:
    """Part 3: 2D Block under the paper preset, as `compare --preset paper` configures it,
    stopped by a wall-clock limit of `seconds` of training."""
    problem = get_problem(PAPER_PROBLEM)
    fields = {**PRESETS["paper"].budget(problem.id).config_fields(), **sizes.paper}
    cfg = TrainConfig(problem=problem.id, arch=PAPER_ARCH, device=sizes.device, **fields)
    cfg = replace(cfg, time_limit=seconds, clock="wall")
    t0 = time.perf_counter()
    summary = train(cfg, tmp / "paper-run", progress=False)
    rate = summary["steps"] / max(summary["train_seconds"], 1e-9)
    return {
        "problem": summary["problem"],
        "arch": summary["arch"],
        "precision": summary["precision"],
        "batch": cfg.batch_size,
        "train_size": cfg.train_size,
        "steps_target": cfg.steps,
        "steps": summary["steps"],
        "status": summary["status"],
        "time_limit_s": seconds,
        "seconds": summary["seconds"],
        "seconds_with_data_and_evaluation": time.perf_counter() - t0,
        "steps_per_second": rate,
        "seconds_for_all_steps": cfg.steps / rate,
        "test_error": summary["test_error"],
        "val_error": summary["val_error"],
        "train_error": summary["train_error"],
        "paper_error": summary["paper_error"],
        "peak_memory_mb": summary["peak_memory_mb"],
    }


def print_table(rows: list[dict]) -> None:
    """The speed table: one line per network and architecture, bf16 beside fp32."""
    cells = {(r["problem"], r["network"], r["arch"], r["precision"]): r for r in rows}
    lines = dict.fromkeys((r["problem"], r["network"], r["arch"]) for r in rows)
    print()
    print("| problem | network | architecture | bf16 steps/s | fp32 steps/s | bf16 / fp32 | bf16 ms | fp32 ms | peak MB (bf16) |")
    print("|---|---|---|---|---|---|---|---|---|")
    for key in lines:
        b, f = cells.get((*key, "bf16"), {}), cells.get((*key, "fp32"), {})
        ratio = f"{b['steps_per_second'] / f['steps_per_second']:.2f}x" if "steps_per_second" in b and "steps_per_second" in f else "-"
        peak = f"{b['peak_memory_mb']:.0f}" if "peak_memory_mb" in b else "-"
        print(
            f"| {key[0]} | {key[1]} | {key[2]} | {_rate(b)} | {_rate(f)} | {ratio} | {_ms(b)} | {_ms(f)} | {peak} |",
        )
    print()


def _rate(row: dict) -> str:
    return f"{row['steps_per_second']:.1f}" if "steps_per_second" in row else row.get("error", "-")


def _ms(row: dict) -> str:
    return f"{row['ms_per_step']:.2f}" if "ms_per_step" in row else "-"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--budget", type=float, default=560.0, help="seconds the whole check may take (the paper run gets the rest)")
    parser.add_argument(
        "--json", type=Path, default=None, help=f"default {DEFAULT_JSON.relative_to(REPO)} (written only after a GPU check)"
    )
    parser.add_argument("--cpu-smoke", action="store_true", help="a tiny version of parts 2 and 3 on the CPU: tests the script")
    args = parser.parse_args()
    start = time.perf_counter()
    end = start + args.budget
    cuda = torch.cuda.is_available() and not args.cpu_smoke
    sizes = GPU if cuda else SMOKE
    if args.cpu_smoke:
        torch.set_num_threads(1)
    reason = "no CUDA device" if not torch.cuda.is_available() else "--cpu-smoke"
    meta = {
        "machine": machine_description(),
        "gpu": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
        "torch": torch.__version__,
        "cuda": torch.version.cuda,
        "cudnn": torch.backends.cudnn.version() if torch.cuda.is_available() else None,
        "mode": "gpu" if cuda else "cpu-smoke",
        "device": sizes.device,
        "budget_s": args.budget,
        "warmup_steps": sizes.warmup,
        "timed_steps": sizes.steps,
        "clock": "wall, torch.cuda.synchronize() before and after the timed steps" if cuda else "wall",
    }
    print(f"machine: {meta['machine']}; torch {meta['torch']}, CUDA {meta['cuda']}", flush=True)
    skipped: list[str] = []
    if not cuda:
        skipped = [
            f"{reason}: skipping the {part}" for part in ("CUDA and AMP tests", "steps-per-second table", "paper-length 2D Block run")
        ]
        print("\n".join(skipped), flush=True)
        if not args.cpu_smoke:
            if args.json is None:
                print(f"no CUDA device: not writing {DEFAULT_JSON.relative_to(REPO)} (give --json PATH for a record of the skip)")
            else:
                _write(args.json, {"meta": meta, "skipped": skipped, "tests": None, "speed": [], "paper_run": None, "ok": True})
            return 0
        print(
            f"--cpu-smoke: parts 2 and 3 in miniature on the CPU ({SMOKE.archs} architectures, {SMOKE.steps} timed steps, a {SMOKE.paper['steps']}-step run)"
        )

    tests = None
    if cuda:
        print(f"1. tests: pytest -q -k '{TESTS}'", flush=True)
        tests = run_tests(timeout=0.25 * args.budget)
        print(
            f"   {tests['passed']} passed, {tests['failed']} failed, {tests['skipped']} skipped, {tests['errors']} errors in {tests['seconds']:.0f} s",
            flush=True,
        )
        for line in tests.get("failures", []):
            print(f"   {line}")
    with tempfile.TemporaryDirectory() as tmp:
        print(f"2. steps per second ({sizes.warmup} warm-up, {sizes.steps} timed steps, on {sizes.device})", flush=True)
        speed, left_out = speed_table(sizes, start + 0.5 * args.budget if cuda else math.inf, Path(tmp))
        if left_out:
            skipped.append(f"steps-per-second table: {left_out} cells left out at half the budget")
            print(skipped[-1])
        seconds = max(10.0, end - time.perf_counter() - RESERVE_S) if cuda else 600.0
        print(f"3. {PAPER_PROBLEM} with {PAPER_ARCH} under the paper preset, at most {seconds:.0f} s of training", flush=True)
        try:
            paper = paper_run(sizes, seconds, Path(tmp))
        except Exception as err:  # reported with the rest, as a speed cell's error is
            paper = {"problem": PAPER_PROBLEM, "arch": PAPER_ARCH, "error": f"{type(err).__name__}: {err}"}
    print_table(speed)
    if "error" in paper:
        print(f"paper run: {PAPER_PROBLEM} {PAPER_ARCH} failed: {paper['error']}")
    else:
        print(
            f"paper run: {paper['problem']} {paper['arch']} [{paper['precision']}]: {paper['steps']:,} of {paper['steps_target']:,} steps "
            f"in {paper['seconds']:.0f} s ({paper['steps_per_second']:.0f} steps/s, all steps in {paper['seconds_for_all_steps'] / 60:.1f} min), "
            f"test error {paper['test_error']:.4g} (paper {paper['paper_error']})"
        )
    bad_cells = [r for r in speed if "error" in r]
    ok = not bad_cells and (tests is None or tests["returncode"] == 0)
    ok = ok and "error" not in paper and math.isfinite(paper["test_error"])
    meta["seconds"] = time.perf_counter() - start
    result = {"meta": meta, "skipped": skipped, "tests": tests, "speed": speed, "paper_run": paper, "ok": ok}
    if args.json is not None or cuda:
        _write(args.json or DEFAULT_JSON, result)
    else:
        print("--cpu-smoke: no JSON written (give --json PATH)")
    print(f"{'ok' if ok else 'FAILED'} in {meta['seconds']:.0f} s")
    return 0 if ok else 1


def _write(path: Path, result: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {path}")


if __name__ == "__main__":
    sys.exit(main())
