"""SIGINT and SIGTERM to compare, reproduce, recipes and tune: the command stops within
seconds, ends its training processes, prints one "interrupted" line saying how to resume and
exits 130 or 143; the same command run again finishes, and the stopped run resumed from the
checkpoint it saved when it stopped.

Each command runs in a fresh process on the paced toy problem (`paced_problem`: a step
takes at least PACE seconds there, so a signal finds the run training however loaded the
machine); the waits poll for files. The resume runs in this process at full speed (the same
command line, the runs trained here), so that each test starts two fresh processes: the
command and its one training process."""

from __future__ import annotations

import os
import signal
import subprocess
import time
from pathlib import Path

import paced_problem
import pytest
from runners import alive, children, end_all, fresh_env, in_process, wait_until

import sidechannel.experiments.compare as compare_module
import sidechannel.experiments.recipes as recipes_module
import sidechannel.experiments.reproduce as reproduce_module
import sidechannel.train as train_module
from sidechannel.processes import Interrupted
from sidechannel.runs import last_step, load_checkpoint, read_comparison, read_metrics, read_summary

pytestmark = [
    pytest.mark.processes,
    pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads processes from /proc"),
]

PACE = "0.05"  # seconds a training step takes at least in the stopped command
SIZES = ["--train-size", "200", "--val-size", "50", "--test-size", "50", "--eval-subset", "50"]
STEPS = 200  # 10 s at the pace: the signal comes after the first evaluation, at step 5
RUN_FLAGS = ["--steps", str(STEPS), "--eval-every", "5", "--checkpoint-every", "100000", "--online", *SIZES, "--no-progress"]
STARTED = 240  # seconds for a fresh command and its training process to start (torch twice, on a busy 2-core machine)
EXITED = 60  # seconds for the command to end once signalled (typically 1 to 2: the trainer stops at its next step)


def _stop(args: list[str], run_of, sig: signal.Signals, log: Path) -> tuple[int, list[dict]]:
    """Start `sidechannel ARGS` (paced), wait until the run `run_of()` names has logged an
    evaluation, send `sig`; check the exit status, the one line and that no training
    process is left. Returns the step of the checkpoint the run saved as it stopped and its
    metrics rows up to there."""
    env = fresh_env()
    env.update({paced_problem.PACE: PACE, "PYTHONPATH": os.pathsep.join([str(paced_problem.TESTS), env["PYTHONPATH"]])})
    with open(log, "w") as err:
        proc = subprocess.Popen(paced_problem.command_line(*args), env=env, stdout=subprocess.DEVNULL, stderr=err)
    workers: list[int] = []
    try:
        started = wait_until(lambda: proc.poll() is not None or ((run := run_of()) is not None and last_step(run) > 0), STARTED)
        assert started and proc.poll() is None, log.read_text()[-3000:]
        workers = children(proc.pid)  # the training process (and multiprocessing's resource tracker)
        assert workers
        sent = time.monotonic()
        proc.send_signal(sig)
        proc.wait(EXITED)
        took = time.monotonic() - sent
    finally:
        end_all(proc, workers)  # if the test failed: no orphan of it trains on
    lines = log.read_text().splitlines()
    assert proc.returncode == 128 + sig, (proc.returncode, lines[-20:])
    said = [line for line in lines if "interrupted" in line]
    assert said == lines[-1:] and said[0].startswith("error: interrupted; ") and "run the same command again" in said[0], lines[-20:]
    assert wait_until(lambda: not any(alive(pid) for pid in workers), 30), [pid for pid in workers if alive(pid)]
    assert took < EXITED
    run = run_of()
    # The only checkpoint is the one the trainer saved on the signal (--checkpoint-every is
    # beyond the run): a worker killed instead would have left none.
    step = load_checkpoint(run / "checkpoint.pt")["step"]
    rows = [r for r in read_metrics(run) if r["step"] <= step]
    assert rows and step < STEPS and read_summary(run) is None and not (run / "failed.json").exists()
    return step, rows


def _resumed(run: Path, step: int, rows: list[dict], total: int | None = STEPS) -> None:
    """The run finished, and its log up to the checkpoint is the stopped run's, times and
    all (a run trained again from step 0 would have logged them anew)."""
    assert read_summary(run) is not None
    after = read_metrics(run)
    assert [r for r in after if r["step"] <= step] == rows
    assert after[-1]["step"] == total if total is not None else after[-1]["step"] > step


def _in_this_process(monkeypatch, module, name: str) -> None:
    """The command's runs train in this process (the test's second run, at full speed)."""
    real = getattr(module, name)
    monkeypatch.setattr(module, name, lambda *a, **kw: real(*a, **{**kw, "isolate": False}))


def _first_run(folder: Path):
    """The first run a comparison folder plans, once its compare.json is written."""
    try:
        return folder / read_comparison(folder)["runs"][0]["run"]
    except (OSError, ValueError, KeyError, IndexError):
        return None


def test_compare_stopped_by_sigint_resumes_its_run(tmp_path, monkeypatch, capsys):
    out = tmp_path / "c"
    args = ["compare", "toy-paced", "--arch", "mixin", "--device", "cpu", "--threads", "1", *RUN_FLAGS, "--out", str(out)]
    run = out / "toy-paced-v1__mixin__0"
    step, rows = _stop(args, lambda: run, signal.SIGINT, tmp_path / "stderr")
    _in_this_process(monkeypatch, compare_module, "compare")
    result = in_process(monkeypatch, capsys, *args)
    assert result.returncode == 0, result.stderr[-2000:]
    _resumed(run, step, rows)


def test_reproduce_stopped_by_sigterm_resumes_its_run(tmp_path, monkeypatch, capsys):
    out = tmp_path / "r"
    args = ["reproduce", "--problems", "toy-paced", "--device", "cpu", "--threads", "1", *RUN_FLAGS, "--out", str(out)]
    step, rows = _stop(args, lambda: _first_run(out / "toy-paced-v1"), signal.SIGTERM, tmp_path / "stderr")
    _in_this_process(monkeypatch, reproduce_module, "reproduce")
    result = in_process(monkeypatch, capsys, *args)
    assert result.returncode == 0, result.stderr[-2000:]
    _resumed(_first_run(out / "toy-paced-v1"), step, rows)
    assert (out / "table2.md").exists()


def test_recipes_stopped_by_sigterm_resumes_its_run(tmp_path, monkeypatch, capsys):
    """The fast arm (online, so paced) is stopped; its budget is CPU seconds, so its steps are
    the clock's, not a count."""
    out = tmp_path / "rc"
    args = ["recipes", "toy-paced", "--arch", "mixin", "--seconds", "1", "--batch-size", "20", *SIZES, "--out", str(out)]
    run = out / "fast" / "mixin" / "toy-paced-v1__mixin__0"
    step, rows = _stop(args, lambda: run, signal.SIGTERM, tmp_path / "stderr")
    assert read_summary(out / "paper" / "mixin" / "toy-paced-v1__mixin__0") is not None  # the run before it finished
    _in_this_process(monkeypatch, recipes_module, "recipe_comparison")
    result = in_process(monkeypatch, capsys, *args)
    assert result.returncode == 0, result.stderr[-2000:]
    _resumed(run, step, rows, total=None)
    assert "| fast | mixin | 0 |" in (out / "recipes.md").read_text()


def test_tune_stopped_by_sigint_resumes_its_trial(tmp_path, monkeypatch, capsys):
    """The stopped trial is failed as interrupted (not counted) and queued again with its run
    folder: the rerun continues that run."""
    optuna = pytest.importorskip("optuna")
    import sidechannel.experiments.tune as tune_module

    space = tmp_path / "space.toml"
    space.write_text("[arch.mixin]\n[train]\nonline = [true]\nlr = [0.001]\n")  # online: every step paced
    out = tmp_path / "t"
    flags = [f for f in RUN_FLAGS if f != "--online"]
    args = ["tune", "--problem", "toy-paced", "--trials", "1", "--start-from", "none", "--space", str(space), "--threads", "1", *flags]
    args += ["--out", str(out)]
    run = out / "trials" / "0000" / "run"
    step, rows = _stop(args, lambda: run, signal.SIGINT, tmp_path / "stderr")
    study = optuna.load_study(study_name="toy-paced-v1", storage=f"sqlite:///{out / 'study.db'}")
    assert [(t.state.name, t.user_attrs.get("interrupted"), t.user_attrs.get("run")) for t in study.trials] == [
        ("FAIL", True, None),
        ("WAITING", None, "trials/0000/run"),
    ]
    _in_this_process(monkeypatch, tune_module, "tune")
    result = in_process(monkeypatch, capsys, *args)
    assert result.returncode == 0, result.stderr[-2000:]
    _resumed(run, step, rows)
    trials = optuna.load_study(study_name="toy-paced-v1", storage=f"sqlite:///{out / 'study.db'}").trials
    assert [t.state.name for t in trials] == ["FAIL", "COMPLETE"] and trials[1].user_attrs["rerun_of"] == 0


def test_sigterm_to_a_run_training_in_this_process_stops_it_at_its_next_step(tmp_path, monkeypatch):
    """isolate=False: the trainer's own handler is in place, and SIGTERM reaches it as a first
    Ctrl-C (a checkpoint at the step), not as an interruption in the middle of a step."""
    real, calls = train_module.Run.evaluate, []

    def evaluate_then_terminate(*args, **kw):
        calls.append(1)
        if len(calls) == 2:
            signal.raise_signal(signal.SIGTERM)
        return real(*args, **kw)

    def unhandled(signum, frame):  # the test's own: had compare taken no SIGTERM, this (not the default) would end it
        raise AssertionError("SIGTERM reached no handler of the command")

    monkeypatch.setattr(train_module.Run, "evaluate", evaluate_then_terminate)
    previous = signal.signal(signal.SIGTERM, unhandled)
    try:
        with pytest.raises(Interrupted) as stopped:
            compare_module.compare(
                "toy-paced", tmp_path / "c", archs=["mixin"], overrides={"steps": 40, "eval_every": 5, "checkpoint_every": 1000,
                "train_size": 200, "val_size": 50, "test_size": 50, "eval_subset": 50}, device="cpu", progress=False, isolate=False,
            )  # fmt: skip
        assert signal.getsignal(signal.SIGTERM) is unhandled  # put back as it was
    finally:
        signal.signal(signal.SIGTERM, previous)
    assert stopped.value.exit_code == 128 + signal.SIGTERM and str(stopped.value).startswith("interrupted; ")
    run = tmp_path / "c" / "toy-paced-v1__mixin__0"
    assert load_checkpoint(run / "checkpoint.pt")["step"] == 10 and not (run / "failed.json").exists()
