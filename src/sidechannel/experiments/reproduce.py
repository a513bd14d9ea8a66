"""Table II reproduced (Section V): `compare` on each of the paper's problems, one
comparison folder per problem, all their runs sharing one pool of jobs; then Table II
over them in table2.md.

Each problem's folder is a comparison folder (`sidechannel.experiments.compare`): run again,
the same command resumes it, and a folder of another budget or runs is refused (`add`
adds runs to it). Another list of problems into the same folder is fine, each problem's
folder its own: a campaign may run one problem at a time, then all of them for the table.

Where a comparison ran on a problem's compute-efficient network (`--preset fast`), its
best architecture is trained again on the Table I network at equal CPU time
(`sidechannel.experiments.equal_time`), and table2.md gets a section that sets the two
side by side.

`table_only` writes Table II over the comparisons already in a folder and trains nothing:
a campaign run in pieces (one problem at a time, runs added with `compare --add`) gets its
table from what is finished.
"""

from __future__ import annotations

from pathlib import Path

from sidechannel.data.read import config_problem
from sidechannel.errors import UserError
from sidechannel.experiments.compare import failed_runs, plan_on_clock, write_meta
from sidechannel.experiments.equal_time import equal_time_section, plan_table1, table1_folder
from sidechannel.experiments.launch import INTERRUPTED, check_run_options, execute, parse_problems, threads_per_run
from sidechannel.experiments.presets import PAPER_PROBLEMS
from sidechannel.experiments.report import write_report, write_table2
from sidechannel.fsio import check_file_target, folder_locks, locks_folder
from sidechannel.outputs import TABLE2, check_folder_kind, folder_of
from sidechannel.problems import get_problem
from sidechannel.processes import stops_on_signals
from sidechannel.runs import check_comparison_files, has_comparison, read_comparison


@stops_on_signals(INTERRUPTED)
@locks_folder("out", "reproduction folder", check=folder_of("reproduction"))
def reproduce(
    problem_ids: list[str],
    out: str | Path,
    *,
    preset: str = "quick",
    seeds: list[int] = (0,),
    overrides: dict | None = None,
    device: str = "auto",
    progress: bool = True,
    threads: int | None = None,
    jobs: int = 1,
    executor: str = "local",
    isolate: bool = True,
    add: bool = False,
) -> Path:
    """`compare` on each problem (one comparison folder per problem in `out`), all runs
    sharing one pool of `jobs`; then Table II over them in out/table2.md, which it returns.
    add: add the runs to a problem's comparison of the same budget already in `out`."""
    check_run_options(preset=preset, jobs=jobs, threads=threads, executor=executor, device=device)
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise UserError(f"--out {out}: exists and is not a folder; a reproduction folder is a folder")
    check_folder_kind(out, "reproduction")
    problem_ids = parse_problems(",".join(problem_ids))  # registered ids with their version: the folders' names
    # Each problem's folder is a comparison folder too: held, so that no `compare` into one writes meanwhile.
    with folder_locks([out / pid for pid in problem_ids], "comparison folder"):
        plans = [
            plan_on_clock(
                pid,
                out / pid,
                threads=threads_per_run(threads, jobs),
                preset=preset,
                seeds=list(seeds),
                overrides=overrides,
                device=device,
                existing="add" if add else "refuse",
            )
            for pid in problem_ids
        ]
        check_file_target(out / TABLE2)
        for meta, _ in plans:
            check_comparison_files(out / meta["problem"])
        for meta, _ in plans:
            write_meta(out / meta["problem"], meta)
        every = [run for _, runs in plans for run in runs]
        execute(every, jobs=jobs, threads=threads, executor=executor, progress=progress, isolate=isolate)
        folders = [out / meta["problem"] for meta, _ in plans]
        for folder in folders:
            write_report(folder)
        section = _equal_time(folders, list(seeds), jobs, threads, executor, progress, isolate, device)
        return write_table2(folders, out / TABLE2, sections=[section])


def _equal_time(folders: list[Path], seeds: list[int], jobs, threads, executor, progress, isolate, device) -> list[str]:
    """Where a comparison ran on an efficient network, its best architecture on the Table I
    network at equal CPU time, on `seeds` (this reproduction's); the lines of Table II's section on it."""
    per_run = threads_per_run(threads, jobs)
    planned = [(folder, t) for folder in folders if (t := plan_table1(folder, threads=per_run, device=device, seeds=seeds)) is not None]
    if not planned:
        return []
    for _, (meta, runs) in planned:
        write_meta(runs[0].path.parent, meta)
    execute(
        [r for _, (_, runs) in planned for r in runs], jobs=jobs, threads=threads, executor=executor, progress=progress, isolate=isolate
    )
    pairs = [(folder, runs[0].path.parent) for folder, (_, runs) in planned]
    for _, t_folder in pairs:
        write_report(t_folder)
    return equal_time_section(pairs)


def _existing_reproduction_folder(out: Path) -> None:
    """`table_only`'s check before its lock (which would otherwise create a folder a typo named)."""
    if not out.is_dir():
        raise UserError(f"--out {out}: no such folder; --table-only writes Table II over the comparisons already in one")
    check_folder_kind(out, "reproduction")


@locks_folder("out", "reproduction folder", check=_existing_reproduction_folder)  # held: no reproduce writes meanwhile
def table_only(problem_ids: list[str] | None, out: str | Path) -> tuple[Path, list[str]]:
    """Table II over the finished comparisons in `out`, training nothing: out/table2.md, and
    one line per problem left out (no folder, or runs without a summary). `problem_ids`
    (registered ids) picks and orders the problems; None takes every comparison folder in
    `out` in Table II's order. A `-table1` folder beside a comparison gives the
    equal-time section its finished runs."""
    out = Path(out)
    check_folder_kind(out, "reproduction")  # again, under the lock
    if problem_ids is None:
        order = [get_problem(p).id for p in PAPER_PROBLEMS]
        # Every comparison folder but the equal-time ones (`table1_folder`'s names), which join their problem's.
        found = [f for f in sorted(out.iterdir()) if has_comparison(f) and not f.name.endswith("-table1")]
        # A variant (`-paperbase`) sits where the problem it varies does.
        problems = {f: config_problem(read_comparison(f)["config"]) for f in found}
        kinds = {f: p.variant_of or p.id for f, p in problems.items()}
        problem_ids = [f.name for f in sorted(found, key=lambda f: order.index(kinds[f]) if kinds[f] in order else len(order))]
    finished, skipped = [], []
    for pid in problem_ids:
        left, total = failed_runs([out / pid])
        if not total:
            skipped.append(f"{pid}: no comparison in {out}")
        elif left:
            skipped.append(f"{pid}: {len(left)} of {total} runs not finished")
        else:
            finished.append(out / pid)
    if not finished:
        why = "; ".join(skipped) or "it holds no comparison folder"
        raise UserError(f"--table-only: no finished comparison in {out} ({why})")
    check_file_target(out / TABLE2)
    pairs = [(f, table1_folder(f)) for f in finished if has_comparison(table1_folder(f))]  # its unfinished runs are left out
    return write_table2(finished, out / TABLE2, sections=[equal_time_section(pairs)] if pairs else []), skipped
