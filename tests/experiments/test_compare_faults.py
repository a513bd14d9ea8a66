"""The comparison commands (compare, reproduce, recipes, tune) under hostile options and
faults: every bound checked before any folder exists and reported in one line, a failed
run's exit status, training workers that end with a killed parent, an unreachable Ray
cluster, and recipes' probe held to the budget."""

from __future__ import annotations

import importlib.util
import json
import os
import signal
import socket
import subprocess
import time
from pathlib import Path

import pytest
import toy_problem  # noqa: F401  (registers the toy problems)
from runners import alive, children, end_all, in_process, one_line_error, start_process, wait_until
from typer.testing import CliRunner

import sidechannel.experiments.compare as cmp
import sidechannel.experiments.launch as launch
import sidechannel.experiments.probe as probe_module
import sidechannel.experiments.recipes as recipes_module
import sidechannel.experiments.reproduce as reproduce_module
from sidechannel.cli import app
from sidechannel.config import SEED_MAX, TrainConfig
from sidechannel.errors import UserError
from sidechannel.experiments.launch import JOBS_MAX, SEEDS_MAX, THREADS_MAX, check_ray_address, check_run_options, parse_jobs, parse_seeds
from sidechannel.fsio import lock_is_held

TINY = {"steps": 6, "train_size": 200, "val_size": 50, "test_size": 50, "eval_every": 3, "eval_subset": 50, "time_limit": None}
TINY_FLAGS = ["--steps", "6", "--train-size", "200", "--val-size", "50", "--test-size", "50", "--eval-every", "3", "--eval-subset", "50"]


# --------------------------------------------------------------------------- bounds, one line

_HAS_OPTUNA = importlib.util.find_spec("optuna") is not None


@pytest.mark.parametrize(
    "args,message",
    [
        (["compare", "toy-lookup", "--seeds", str(10**23)], f"{10**23} is too large; a seed is at most 2**63 - 1"),
        (["compare", "toy-lookup", "--seeds", "9" * 5000], "is too large; a seed is at most 2**63 - 1"),  # no int() ValueError
        (["compare", "toy-lookup", "--seeds", ",".join(map(str, range(SEEDS_MAX + 1)))], "1,001 seeds; a comparison takes at most 1,000"),
        (["compare", "toy-lookup", "--threads", "1000000"], "--threads must be a whole number >= 1 and <= 256, got 1000000"),
        (["compare", "toy-lookup", "--jobs", "1000000"], "--jobs 1000000: runs at once must be an integer >= 1 and <= 256"),
        (["compare", "toy-lookup", "--jobs", "9" * 5000], "runs at once must be an integer >= 1 and <= 256"),
        (["reproduce", "--problems", "toy-lookup", "--threads", "257"], "--threads must be a whole number >= 1 and <= 256, got 257"),
        (["reproduce", "--problems", "toy-lookup", "--seeds", str(2**63)], "is too large"),
        (["recipes", "toy-lookup", "--arch", "mixin", "--jobs", "257"], "--jobs must be a whole number >= 1 and <= 256, got 257"),
        (["recipes", "toy-lookup", "--arch", "mixin", "--threads", "1000000"], "--threads must be a whole number >= 1 and <= 256"),
        (["recipes", "toy-lookup", "--arch", "mixin", "--seeds", str(10**23)], "is too large"),
        pytest.param(
            ["tune", "--problem", "toy-lookup", "--trials", "2", "--jobs", "300"],
            "--jobs must be a whole number >= 1 and <= 256, got 300",
            marks=pytest.mark.skipif(not _HAS_OPTUNA, reason="tune needs optuna"),
        ),
        (["train", "--problem", "toy-lookup", "--seed", str(10**23)], "seed must be a whole number >= 0 and <= 2**63 - 1"),
        # typer's own refusals, once a usage box: a bad number, an unknown, missing or extra argument
        (["compare", "toy-lookup", "--threads", "abc"], "Invalid value for '--threads'"),
        (["compare", "toy-lookup", "--bogus"], "No such option: --bogus"),
        (["recipes", "toy-lookup"], "Missing option '--arch'"),
        (["train", "--steps", "x"], "Invalid value for '--steps'"),
        (["models", "extra"], "unexpected extra argument"),
    ],
)
def test_a_bad_option_is_one_line_and_exit_2_before_any_folder(tmp_path, monkeypatch, capsys, args, message):
    monkeypatch.chdir(tmp_path)  # the default folders (runs/...) would appear here
    out = tmp_path / "out"
    err = one_line_error(in_process(monkeypatch, capsys, *args, *(["--out", str(out)] if args[0] not in ("models",) else [])))
    assert message in err, err  # one line, no usage box
    assert "Usage:" not in err and "╭" not in err and "Traceback" not in err
    assert not out.exists() and not (tmp_path / "runs").exists()


def test_the_bounds_are_the_ones_every_seed_and_thread_count_meets(tmp_path):
    """At the edges: the largest seed trains (torch and the streams take it), one more is
    refused; 256 threads and jobs are taken, 257 refused."""
    assert parse_seeds(f"0,{SEED_MAX}") == [0, SEED_MAX] == [0, 2**63 - 1]
    with pytest.raises(UserError, match="too large"):
        parse_seeds(str(SEED_MAX + 1))
    assert parse_seeds(",".join(map(str, range(SEEDS_MAX)))) == list(range(1000))
    assert parse_jobs(" 256 ") == 256 == JOBS_MAX
    for bad in ("257", "0", "-1", "2.5", ""):
        with pytest.raises(UserError, match="runs at once"):
            parse_jobs(bad)
    check_run_options(preset="quick", jobs=JOBS_MAX, threads=THREADS_MAX, executor="local", device="cpu")
    for jobs, threads in ((JOBS_MAX + 1, None), (1, THREADS_MAX + 1), (True, None), (1, 0)):
        with pytest.raises(UserError):
            check_run_options(preset="quick", jobs=jobs, threads=threads, executor="local", device="cpu")
    from sidechannel.train import train

    summary = train(TrainConfig(problem="toy-lookup-v1", arch="mixin", seed=SEED_MAX, device="cpu", **TINY), tmp_path, progress=False)
    assert summary["steps"] == TINY["steps"]


# --------------------------------------------------------------------------- exit status of failed runs


def _fail_mixin(monkeypatch, archs=("mixin",)):
    """Every run of these architectures (all, for archs=None) fails in training; every run
    trains in this process so that the fault reaches it."""
    from sidechannel.train import TrainingDiverged

    real_train = launch.train

    def train_or_diverge(cfg, out, **kw):
        if archs is None or cfg.arch in archs:
            raise TrainingDiverged(f"loss became nan at step 3 of {cfg.arch}")
        return real_train(cfg, out, **kw)

    monkeypatch.setattr(launch, "train", train_or_diverge)
    for module, name in ((cmp, "compare"), (reproduce_module, "reproduce"), (recipes_module, "recipe_comparison")):
        real = getattr(module, name)
        monkeypatch.setattr(module, name, lambda *a, _real=real, **kw: _real(*a, **{**kw, "isolate": False}))
    return real_train


def test_compare_exits_1_when_a_run_failed_with_the_report_written(tmp_path, monkeypatch, capsys):
    real_train = _fail_mixin(monkeypatch)
    out = tmp_path / "c"
    args = ["compare", "toy-lookup", "--arch", "baseline", "--arch", "mixin", "--device", "cpu", "--no-progress", "--out", str(out)]
    result = in_process(monkeypatch, capsys, *args, *TINY_FLAGS)
    assert result.returncode == 1, result.stderr
    assert (  # the last line of stderr: the runs' progress lines come first (--no-progress: plain lines, not none)
        result.stderr.splitlines()[-1]
        == "error: 1 of 2 runs failed, toy-lookup-v1__mixin__0: loss became nan at step 3 of mixin; the report lists every one; run the same command again to retry them"
    )
    rows = {r["arch"]: r["status"] for r in json.loads((out / "table.json").read_text())["rows"]}
    assert rows == {"baseline": "done", "mixin": "failed: loss became nan at step 3 of mixin"}
    assert "| mixin |" in (out / "report.md").read_text()
    # Without the fault the rerun retries the failed run and exits 0.
    monkeypatch.setattr(launch, "train", real_train)
    result = in_process(monkeypatch, capsys, *args, *TINY_FLAGS)
    assert result.returncode == 0, result.stderr
    assert {r["status"] for r in json.loads((out / "table.json").read_text())["rows"]} == {"done"}


_RECIPES_TINY = ["--seconds", "0.2", "--batch-size", "20", "--train-size", "200", "--val-size", "50", "--test-size", "50"]


@pytest.mark.parametrize(
    "args,written",
    [
        (["reproduce", "--problems", "toy-lookup", "--device", "cpu", "--no-progress", *TINY_FLAGS], "table2.md"),
        (["recipes", "toy-lookup", "--arch", "mixin", *_RECIPES_TINY], "recipes.md"),
    ],
)
def test_reproduce_and_recipes_exit_1_when_runs_failed_with_the_report_written(tmp_path, monkeypatch, args, written):
    _fail_mixin(monkeypatch, archs=None)  # every run fails: fast, and the report must still come
    out = tmp_path / "o"
    result = CliRunner().invoke(app, [*args, "--out", str(out)])
    assert result.exit_code == 1, result.output
    runs = 2 if args[0] == "recipes" else len(json.loads((out / "toy-lookup-v1" / "compare.json").read_text())["runs"])
    # The last line of stderr (recipes has no --no-progress: its board logs each failure above).
    assert result.stderr.splitlines()[-1].startswith(f"error: {runs} of {runs} runs failed, ")
    assert (out / written).stat().st_size > 0


# --------------------------------------------------------------------------- kill -9 of compare --jobs 2


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads processes from /proc")
@pytest.mark.processes
def test_kill_9_of_compare_ends_its_training_workers(tmp_path):
    """`compare --jobs 2` killed with SIGKILL: both training processes end within seconds,
    and their run locks are free for the next `compare`."""
    out = tmp_path / "c"
    args = ["compare", "2d-block", "--arch", "baseline", "--arch", "mixin", "--jobs", "2", "--threads", "1", "--device", "cpu"]
    args += ["--steps", "1000000", "--time-limit", "600", "--train-size", "200", "--val-size", "50", "--test-size", "50"]
    args += ["--eval-every", "1000000", "--checkpoint-every", "1000000", "--no-progress", "--out", str(out)]
    proc = start_process(*args, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    runs = [out / "2d-block-v1__baseline__0", out / "2d-block-v1__mixin__0"]
    workers: list[int] = []
    try:
        # Both runs training: each worker holds its run folder's lock (generous: two fresh torch processes).
        started = wait_until(lambda: all(lock_is_held(r) for r in runs) or proc.poll() is not None, 120)
        assert started and proc.poll() is None, proc.stderr.read().decode()[-2000:] if proc.poll() is not None else "not started"
        workers = children(proc.pid)
        assert len(workers) >= 2, workers  # the two training processes (and multiprocessing's resource tracker)
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
        assert wait_until(lambda: not any(alive(pid) for pid in workers), 15), [pid for pid in workers if alive(pid)]
        assert not any(lock_is_held(r) for r in runs)
    finally:
        end_all(proc, workers)  # if the test failed: no orphan of it trains on
        proc.stderr.close()


# --------------------------------------------------------------------------- Ray


def test_a_ray_address_is_checked_by_a_connection():
    """The check is a real connection: a listening port passes, the same port closed fails."""
    with socket.socket() as server:
        server.bind(("127.0.0.1", 0))
        server.listen()
        port = server.getsockname()[1]
        os.environ["RAY_ADDRESS"] = f"127.0.0.1:{port}"
        try:
            check_ray_address(timeout=5)
            os.environ["RAY_ADDRESS"] = f"ray://127.0.0.1:{port}"
            check_ray_address(timeout=5)
        finally:
            del os.environ["RAY_ADDRESS"]
    for address, message in ((f"127.0.0.1:{port}", "no Ray cluster reachable there"), ("nohost:x", "not an address")):
        os.environ["RAY_ADDRESS"] = address
        try:
            with pytest.raises(UserError, match=message):
                check_ray_address(timeout=5)
        finally:
            del os.environ["RAY_ADDRESS"]


def test_an_unreachable_ray_address_is_one_line_fast_and_leaves_no_folder(tmp_path, monkeypatch):
    pytest.importorskip("ray")
    monkeypatch.setenv("RAY_ADDRESS", "127.0.0.1:1")
    t0 = time.monotonic()
    with pytest.raises(UserError, match=r"RAY_ADDRESS=127.0.0.1:1: no Ray cluster reachable there"):
        cmp.compare("toy-lookup-v1", tmp_path / "c", archs=["mixin"], overrides=TINY, executor="ray", progress=False)
    with pytest.raises(UserError, match="no Ray cluster reachable"):
        reproduce_module.reproduce(["toy-lookup-v1"], tmp_path / "r", overrides=TINY, executor="ray", progress=False)
    assert time.monotonic() - t0 < 30
    assert not (tmp_path / "c").exists() and not (tmp_path / "r").exists()


# --------------------------------------------------------------------------- recipes' probe


def _probe_fields() -> dict:
    from sidechannel.problems import get_problem

    problem = get_problem("toy-lookup-v1")
    common = {"batch_size": 20, "val_size": 50, "test_size": 50, "eval_subset": 50, "smooth": 10, "time_limit": None, "clock": "wall"}
    return {**common, **recipes_module.recipe_overrides("paper", problem, 1000), "device": "cpu"}


def test_the_recipe_probe_stops_at_its_limit(monkeypatch):
    """Steps counted in the trainer: without a limit, 2 of warm-up and 5 rounds of 8; with a
    spent limit, the floor of 1 and 1; with steps of 0.1 s and a limit of 0.35 s, no step
    starts after the limit (at most 4 before it, and the one running when it passes)."""
    from sidechannel.train import Run

    real_step, calls, pause = Run.train_step, [], [0.0]

    def counted(self, step):
        calls.append(step)
        time.sleep(pause[0])
        return real_step(self, step)

    monkeypatch.setattr(Run, "train_step", counted)
    costs = probe_module.probe_costs("toy-lookup-v1", "mixin", _probe_fields(), 1, "wall")
    assert calls == list(range(2 + probe_module.PROBE_ROUNDS * probe_module.PROBE_STEPS))
    assert costs["step"] > 0 and costs["evaluation"] > 0
    calls.clear()
    probe_module.probe_costs("toy-lookup-v1", "mixin", _probe_fields(), 1, "wall", limit=0.0)
    assert calls == [0, 1]
    calls.clear()
    pause[0] = 0.1
    t0 = time.perf_counter()
    costs = probe_module.probe_costs("toy-lookup-v1", "mixin", _probe_fields(), 1, "wall", limit=0.35)
    assert 2 <= len(calls) <= 5 and costs["step"] >= 0.1
    assert time.perf_counter() - t0 < 0.35 + 0.1 + 5  # the limit, the step running at it, the set-up and one evaluation


def test_a_probe_takes_the_median_round_so_a_burst_of_load_is_not_the_plan(monkeypatch):
    """Two of the five rounds slowed by 0.1 s a step (the first two, as when the probe starts
    while other work is still ending): their mean would be above 0.04 s a step, the median
    round is one of the three untouched ones."""
    from sidechannel.train import Run

    real_step = Run.train_step
    slow = range(2, 2 + 2 * probe_module.PROBE_STEPS)

    def loaded(self, step):
        if step in slow:
            time.sleep(0.1)
        return real_step(self, step)

    monkeypatch.setattr(Run, "train_step", loaded)
    costs = probe_module.probe_costs("toy-lookup-v1", "mixin", _probe_fields(), 1, "wall")
    assert costs["step"] < 0.02


def test_recipes_caps_each_probe_by_its_budget_before_any_folder(tmp_path, monkeypatch):
    limits = []

    def probe(*args, limit, **kw):
        limits.append(limit)
        raise UserError("probed")

    monkeypatch.setattr(recipes_module, "probe_costs", probe)
    with pytest.raises(UserError, match="probed"):
        recipes_module.recipe_comparison("toy-lookup-v1", tmp_path / "r", archs=["mixin"], seconds=40, train_size=200)
    assert limits == [recipes_module.PROBE_SHARE * 40] == [4.0]
    assert not (tmp_path / "r").exists()  # the probes come before the folder
