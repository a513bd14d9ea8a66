"""Transparent huge pages for torch's CPU buffers: the trainer's fp32 step with torch's
THP_MEM_ALLOC_ENABLE=0 and =1 (huge pages asked for on every buffer of 2 MB or more), on
each problem's Table I network and its `efficient` one at the long preset's batch, torch on
one thread. Why: glibc gives every freed buffer over 32 MB back to the kernel, so a large
network faults in its activations' pages afresh at every step (Col Arm's Table I step spent
35-50% of its CPU seconds in the kernel); whether huge pages pay for that is per network
(docs/guides/speed.md#huge-pages).

Torch reads the variable once per process, so every measurement is its own process (this
script again, with --worker); the two settings alternate, `--rounds` times each, and the
table gives each setting's fastest median step in thread CPU time (the rounds' spread is
load from other processes, which falls on both alike), the share of the process's CPU time
the kernel took (page faults, mostly) and the minor page faults per step. The losses of the
two settings' steps are compared too: huge pages change where buffers lie, not what is
computed, so they must be equal.

    python benchmarks/huge_pages.py [--problems col-arm,3d-block-paperbase] [--archs film,mixin]
                                    [--steps 6] [--rounds 2] [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent
PROBLEMS = ("2d-block-paperbase", "3d-block-paperbase", "col2d-v-paperbase", "col-arm")
ARCHS = ("film", "mixin", "activation:hidden=1000")


def kernel_thp_mode() -> str | None:
    """The kernel's THP mode, the bracketed word of its file ("always", "madvise", "never")."""
    try:
        text = Path("/sys/kernel/mm/transparent_hugepage/enabled").read_text()
    except OSError:
        return None
    start, end = text.find("["), text.find("]")
    return text[start + 1 : end] if 0 <= start < end else None


def worker(problem_id: str, arch: str, spec: str | None, steps: int) -> dict:
    """Runs in a fresh process, whose THP_MEM_ALLOC_ENABLE the parent set."""
    import torch
    from train_speed import trainer  # the same timing run train_speed.py builds (this folder is on sys.path)

    from sidechannel.experiments.presets import PRESETS

    torch.set_num_threads(1)
    batch = PRESETS["long"].budget(problem_id).batch_size
    with tempfile.TemporaryDirectory() as tmp:
        run = trainer(problem_id, arch, batch, "fp32", Path(tmp), spec=spec)
        run.train_step(0)  # warm-up: oneDNN builds its kernels on first use
        run.state.step = 1
        r0, times, losses = resource.getrusage(resource.RUSAGE_SELF), [], []
        for _ in range(steps):
            c0 = time.thread_time()
            losses.append(float(run.train_step(run.state.step)))
            times.append(time.thread_time() - c0)
            run.state.step += 1
        r1 = resource.getrusage(resource.RUSAGE_SELF)
        run.train_source.close()
    user, system = r1.ru_utime - r0.ru_utime, r1.ru_stime - r0.ru_stime
    return {
        "batch": batch,
        "median_ms": 1e3 * statistics.median(times),
        "kernel_share": system / max(user + system, 1e-9),
        "faults_per_step": (r1.ru_minflt - r0.ru_minflt) / steps,
        "losses": losses,
    }


def measure(problem_id: str, arch: str, spec: str | None, thp: bool, steps: int) -> dict:
    env = {**os.environ, "THP_MEM_ALLOC_ENABLE": "1" if thp else "0", "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, __file__, "--worker", problem_id, arch, spec or "", str(steps)]
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, check=False)
    if done.returncode != 0:
        raise SystemExit(f"error: {problem_id} {arch} ({spec or 'Table I'}): the worker failed:\n{done.stderr[-2000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--problems", default=",".join(PROBLEMS))
    parser.add_argument("--archs", default=",".join(ARCHS))
    parser.add_argument("--steps", type=int, default=6, help="measured steps per process (after one warm-up step)")
    parser.add_argument("--rounds", type=int, default=2, help="processes per setting")
    parser.add_argument("--json", type=Path, default=ROOT / "results" / "huge_pages.json")
    parser.add_argument("--worker", nargs=4, metavar=("PROBLEM", "ARCH", "SPEC", "STEPS"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        problem_id, arch, spec, steps = args.worker
        print(json.dumps(worker(problem_id, arch, spec or None, int(steps))))
        return
    if args.steps < 1 or args.rounds < 1:
        parser.error("--steps and --rounds must be >= 1")

    from sidechannel.machine import cpu_features, machine_description
    from sidechannel.problems import get_problem

    mode = kernel_thp_mode()
    print(f"{machine_description()} ({cpu_features()}); kernel THP mode: {mode}", flush=True)
    rows = []
    for problem_id in args.problems.split(","):
        specs = [None] + (["efficient"] if "efficient" in get_problem(problem_id).specs else [])
        for spec in specs:
            for arch in args.archs.split(","):
                got: dict[bool, list[dict]] = {False: [], True: []}
                for _ in range(args.rounds):
                    for thp in (False, True):
                        got[thp].append(measure(problem_id, arch, spec, thp, args.steps))
                best = {thp: min(rs, key=lambda r: r["median_ms"]) for thp, rs in got.items()}
                row = {
                    "problem": problem_id,
                    "network": spec or "Table I",
                    "arch": arch,
                    "batch": best[False]["batch"],
                    "off_ms": best[False]["median_ms"],
                    "on_ms": best[True]["median_ms"],
                    "speedup": best[False]["median_ms"] / best[True]["median_ms"],
                    "off_kernel_share": best[False]["kernel_share"],
                    "on_kernel_share": best[True]["kernel_share"],
                    "off_faults_per_step": best[False]["faults_per_step"],
                    "on_faults_per_step": best[True]["faults_per_step"],
                    "same_losses": all(r["losses"] == got[False][0]["losses"] for r in got[False] + got[True]),
                }
                rows.append(row)
                print(
                    f"{problem_id:20s} {row['network']:9s} {arch:24s} b{row['batch']:<4d} off {row['off_ms']:8.1f} ms "
                    f"(kernel {100 * row['off_kernel_share']:3.0f}%)  on {row['on_ms']:8.1f} ms "
                    f"(kernel {100 * row['on_kernel_share']:3.0f}%)  x{row['speedup']:.2f}  same losses: {row['same_losses']}",
                    flush=True,
                )
    print()
    print(
        "| problem | network | arch | batch | THP off: ms/step (kernel) | THP on: ms/step (kernel) | speed-up | faults/step off : on | same losses |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['problem']} | {r['network']} | {r['arch']} | {r['batch']} | {r['off_ms']:.1f} ({100 * r['off_kernel_share']:.0f}%) "
            f"| {r['on_ms']:.1f} ({100 * r['on_kernel_share']:.0f}%) | {r['speedup']:.2f}x "
            f"| {r['off_faults_per_step']:,.0f} : {r['on_faults_per_step']:,.0f} | {'yes' if r['same_losses'] else 'NO'} |"
        )
    args.json.parent.mkdir(parents=True, exist_ok=True)
    meta = {
        "machine": f"{machine_description()} ({cpu_features()})",
        "cpu": platform.processor() or platform.machine(),
        "kernel_thp_mode": mode,
    }
    args.json.write_text(json.dumps({**meta, "threads": 1, "precision": "fp32", "clock": "thread CPU time", "rows": rows}, indent=2) + "\n")
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
