"""Page faults in a large network's step, and two ways out: the trainer's fp32 step with the
process's allocator as it comes (`default`), with torch's THP_MEM_ALLOC_ENABLE=1 (`thp`: huge
pages asked for on every buffer of 2 MB or more) and with `sidechannel.heap.keep_freed_memory`
(`keep`: glibc keeps freed buffers in the heap), on each problem's Table I network and its
`efficient` one at the long preset's batch, torch on one thread. Why: glibc gives every freed
buffer over 32 MB back to the kernel, so a large network faults in its activations' pages afresh
at every step (Col Arm's Table I step spent 35-50% of its CPU seconds in the kernel); what pays
for it is per network (docs/guides/speed.md#page-faults).

Torch reads its variable and glibc its settings once per process, so every measurement is its
own process (this script again, with --worker); the settings alternate, `--rounds` times each,
and the table gives each setting's fastest median step in thread CPU time (the rounds' spread is
load from other processes, which falls on all alike), the share of the process's CPU time the
kernel took (page faults, mostly) and the minor page faults per step. The losses of the settings'
steps are compared too: where buffers lie changes nothing that is computed, so they must be equal.

    python benchmarks/page_faults.py [--problems col-arm,3d-block-paperbase] [--archs film,mixin]
                                     [--settings default,thp,keep] [--steps 6] [--rounds 2] [--json PATH]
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
SETTINGS = ("default", "thp", "keep")  # the first is what the others are measured against


def kernel_thp_mode() -> str | None:
    """The kernel's THP mode, the bracketed word of its file ("always", "madvise", "never")."""
    try:
        text = Path("/sys/kernel/mm/transparent_hugepage/enabled").read_text()
    except OSError:
        return None
    start, end = text.find("["), text.find("]")
    return text[start + 1 : end] if 0 <= start < end else None


def worker(problem_id: str, arch: str, spec: str | None, steps: int, setting: str) -> dict:
    """Runs in a fresh process, whose THP_MEM_ALLOC_ENABLE and SIDECHANNEL_HEAP the parent set
    (the trainer's Run takes the heap setting)."""
    import torch
    from train_speed import trainer  # the same timing run train_speed.py builds (this folder is on sys.path)

    from sidechannel import heap
    from sidechannel.experiments.presets import PRESETS

    torch.set_num_threads(1)
    batch = PRESETS["long"].budget(problem_id).batch_size
    with tempfile.TemporaryDirectory() as tmp:
        run = trainer(problem_id, arch, batch, "fp32", Path(tmp), spec=spec)
        if (heap.in_force() == "keep") != (setting == "keep"):
            raise SystemExit(f"error: the setting {setting} asked for, the heap is {heap.in_force()} (keep needs glibc's mallopt)")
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
        "peak_rss_mb": r1.ru_maxrss / 1024,  # KB on Linux: what keeping the heap costs in memory
        "losses": losses,
    }


def measure(problem_id: str, arch: str, spec: str | None, setting: str, steps: int) -> dict:
    env = {
        **os.environ,
        "THP_MEM_ALLOC_ENABLE": "1" if setting == "thp" else "0",
        "SIDECHANNEL_HEAP": "keep" if setting == "keep" else "default",
        "OMP_NUM_THREADS": "1",
    }
    cmd = [sys.executable, __file__, "--worker", problem_id, arch, spec or "", str(steps), setting]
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
    parser.add_argument(
        "--settings", default=",".join(SETTINGS), help=f"comma-separated, of {', '.join(SETTINGS)}; the first is the reference"
    )
    parser.add_argument("--json", type=Path, default=ROOT / "results" / "page_faults.json")
    parser.add_argument("--worker", nargs=5, metavar=("PROBLEM", "ARCH", "SPEC", "STEPS", "SETTING"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        problem_id, arch, spec, steps, setting = args.worker
        print(json.dumps(worker(problem_id, arch, spec or None, int(steps), setting)))
        return
    settings = args.settings.split(",")
    if args.steps < 1 or args.rounds < 1:
        parser.error("--steps and --rounds must be >= 1")
    if len(settings) < 2 or len(set(settings)) < len(settings) or not set(settings) <= set(SETTINGS):
        parser.error(f"--settings {args.settings}: give two or more of {', '.join(SETTINGS)}, each once")

    from sidechannel.machine import cpu_features, machine_description
    from sidechannel.problems import get_problem

    mode = kernel_thp_mode()
    print(f"{machine_description()} ({cpu_features()}); kernel THP mode: {mode}", flush=True)
    rows = []
    for problem_id in args.problems.split(","):
        specs = [None] + (["efficient"] if "efficient" in get_problem(problem_id).specs else [])
        for spec in specs:
            for arch in args.archs.split(","):
                got: dict[str, list[dict]] = {setting: [] for setting in settings}
                for _ in range(args.rounds):
                    for setting in settings:
                        got[setting].append(measure(problem_id, arch, spec, setting, args.steps))
                best = {setting: min(rs, key=lambda r: r["median_ms"]) for setting, rs in got.items()}
                first = got[settings[0]][0]["losses"]
                row = {
                    "problem": problem_id,
                    "network": spec or "Table I",
                    "arch": arch,
                    "batch": best[settings[0]]["batch"],
                    "settings": {
                        setting: {
                            "ms": b["median_ms"],
                            "speedup": best[settings[0]]["median_ms"] / b["median_ms"],
                            "kernel_share": b["kernel_share"],
                            "faults_per_step": b["faults_per_step"],
                            "peak_rss_mb": max(r["peak_rss_mb"] for r in got[setting]),
                        }
                        for setting, b in best.items()
                    },
                    "same_losses": all(r["losses"] == first for rs in got.values() for r in rs),
                }
                rows.append(row)
                cells = "  ".join(
                    f"{setting} {c['ms']:8.1f} ms (kernel {100 * c['kernel_share']:3.0f}%) x{c['speedup']:.2f}"
                    for setting, c in row["settings"].items()
                )
                print(
                    f"{problem_id:20s} {row['network']:9s} {arch:24s} b{row['batch']:<4d} {cells}  same losses: {row['same_losses']}",
                    flush=True,
                )
    print()
    print(
        "| problem | network | arch | batch | "
        + " | ".join(f"{setting}: ms/step (kernel)" for setting in settings)
        + " | faults/step "
        + " : ".join(settings)
        + " | peak MB "
        + " : ".join(settings)
        + " | same losses |"
    )
    print("|---|---|---|---|" + "---|" * len(settings) + "---|---|---|")
    for r in rows:
        cells = [
            f"{c['ms']:.1f} ({100 * c['kernel_share']:.0f}%)" + ("" if s == settings[0] else f" {c['speedup']:.2f}x")
            for s, c in r["settings"].items()
        ]
        faults = " : ".join(f"{c['faults_per_step']:,.0f}" for c in r["settings"].values())
        peaks = " : ".join(f"{c['peak_rss_mb']:,.0f}" for c in r["settings"].values())
        print(
            f"| {r['problem']} | {r['network']} | {r['arch']} | {r['batch']} | {' | '.join(cells)} "
            f"| {faults} | {peaks} | {'yes' if r['same_losses'] else 'NO'} |"
        )
    args.json.parent.mkdir(parents=True, exist_ok=True)
    meta = {
        "machine": f"{machine_description()} ({cpu_features()})",
        "cpu": platform.processor() or platform.machine(),
        "kernel_thp_mode": mode,
        "settings": settings,
    }
    args.json.write_text(json.dumps({**meta, "threads": 1, "precision": "fp32", "clock": "thread CPU time", "rows": rows}, indent=2) + "\n")
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
