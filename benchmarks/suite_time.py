"""How long the test suite takes on this machine: each tier of `make test` (the unit tests,
then the tier of the `processes` and `studies` tests), its wall time, the CPU seconds of its process tree and the test
counts, with the CPU named (`lscpu` model and speed flags). The budget is the unit tier's:
at most 5 minutes of pytest on a 2-core CPU without bf16 (docs/development.md).

    .venv/bin/python benchmarks/suite_time.py            # both tiers, about 10 minutes on 2 cores

Run it on an otherwise idle machine: other load lengthens the wall times (the CPU seconds stay
comparable). Prints a table; writes benchmarks/results/suite_time.json (one entry per CPU model,
the latest run of each kept).
"""

from __future__ import annotations

import json
import re
import resource
import subprocess
import sys
import time
from pathlib import Path

from sidechannel.machine import cpu_features, machine_description

ROOT = Path(__file__).resolve().parents[1]
PYTEST = [sys.executable, "-m", "pytest", "-q", "-n", "2", "--dist", "loadgroup", "--maxschedchunk", "1", "-p", "no:cacheprovider"]
TIERS = {"unit": ["-m", "not processes and not studies"], "processes": ["-m", "processes or studies"]}
BUDGET_S = 300.0  # the unit tier's, on a 2-core CPU without bf16


def children_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def run_tier(args: list[str]) -> dict:
    cpu0, t0 = children_cpu(), time.perf_counter()
    done = subprocess.run(PYTEST + args, cwd=ROOT, capture_output=True, text=True)
    wall, cpu = time.perf_counter() - t0, children_cpu() - cpu0
    last = done.stdout.strip().splitlines()[-1] if done.stdout.strip() else ""
    counts = {k: int(n) for n, k in re.findall(r"(\d+) (passed|failed|skipped|errors?)", last)}
    return {"wall_s": round(wall, 1), "cpu_s": round(cpu, 1), "exit_status": done.returncode, "counts": counts, "summary": last}


def main() -> None:
    if len(sys.argv) > 1:
        print("error: suite_time.py takes no arguments", file=sys.stderr)
        sys.exit(2)
    machine = f"{machine_description()} ({cpu_features()})"
    rows = {name: run_tier(args) for name, args in TIERS.items()}
    print(f"test suite on {machine}")
    print("| tier | tests passed | wall | CPU s (all processes) | exit |")
    print("|---|---|---|---|---|")
    for name, r in rows.items():
        print(f"| {name} | {r['counts'].get('passed', 0):,} | {r['wall_s'] / 60:.1f} min | {r['cpu_s']:,.0f} | {r['exit_status']} |")
    unit = rows["unit"]["wall_s"]
    print(f"unit tier {'within' if unit <= BUDGET_S else 'over'} the {BUDGET_S / 60:.0f}-minute budget ({unit / 60:.1f} min)")
    path = ROOT / "benchmarks" / "results" / "suite_time.json"
    results = json.loads(path.read_text()) if path.is_file() else {}
    results[machine] = {"date": time.strftime("%Y-%m-%d"), "tiers": rows, "budget_s": BUDGET_S}
    path.write_text(json.dumps(results, indent=1) + "\n")
    print(f"wrote {path}")
    sys.exit(max(r["exit_status"] for r in rows.values()))


if __name__ == "__main__":
    main()
