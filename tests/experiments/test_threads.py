"""The torch threads of a run: --threads, else OMP_NUM_THREADS, else the cores split over
the jobs (and no more than the caller's own count); in every summary.json and report, and
the caller's count unchanged after runs in its process."""

from __future__ import annotations

import json

import pytest
import torch
import toy_problem  # noqa: F401  (registers the toy problems)
from runners import in_process, one_line_error

import sidechannel.experiments.launch as launch
import sidechannel.experiments.reproduce as reproduce_module
from sidechannel.errors import UserError
from sidechannel.experiments.compare import compare
from sidechannel.experiments.launch import threads_per_run
from sidechannel.experiments.probe import probe_costs
from sidechannel.machine import omp_threads, torch_threads

TINY = {"steps": 4, "train_size": 200, "val_size": 50, "test_size": 50, "batch_size": 16, "eval_every": 4, "eval_subset": 50}


@pytest.fixture
def real_threads(monkeypatch):
    """torch.set_num_threads as torch has it (conftest makes it a no-op for the session), and
    this process back on one thread after the test."""
    monkeypatch.setattr(torch, "set_num_threads", torch._C.set_num_threads)
    yield torch._C.set_num_threads
    torch._C.set_num_threads(1)


def test_the_rule_threads_then_the_environment_then_the_share_of_the_cores(monkeypatch):
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    monkeypatch.setattr(launch, "cpu_cores", lambda: 8)
    monkeypatch.setattr(torch, "get_num_threads", lambda: 8)  # the caller's count: torch's default on 8 cores
    # The share: jobs x threads <= cores, at least one each.
    assert [threads_per_run(None, jobs) for jobs in (1, 2, 3, 4, 8, 16)] == [8, 4, 2, 2, 1, 1]
    monkeypatch.setattr(torch, "get_num_threads", lambda: 3)  # a caller's torch.set_num_threads(3) caps every run
    assert [threads_per_run(None, jobs) for jobs in (1, 2, 3)] == [3, 3, 2]
    monkeypatch.setenv("OMP_NUM_THREADS", "5")  # the environment, however many jobs (the user's to choose)
    assert [threads_per_run(None, jobs) for jobs in (1, 4)] == [5, 5]
    assert threads_per_run(2, 4) == 2  # --threads wins over the environment
    for text, value in (("1", 1), (" 6 ", 6), ("4,2", 4), ("", None)):  # as torch reads it; empty is unset
        monkeypatch.setenv("OMP_NUM_THREADS", text)
        assert omp_threads() == value
    for text in ("abc", "0", "-2", "1.5", "257"):
        monkeypatch.setenv("OMP_NUM_THREADS", text)
        with pytest.raises(UserError, match="OMP_NUM_THREADS=.*not a number of threads"):
            threads_per_run(None, 1)


def test_a_bad_omp_num_threads_is_one_line_before_any_folder(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("OMP_NUM_THREADS", "many")
    out = tmp_path / "c"
    result = in_process(monkeypatch, capsys, "compare", "toy-lookup", "--arch", "mixin", "--steps", "4", "--out", out, "--device", "cpu")
    assert "OMP_NUM_THREADS='many': not a number of threads" in one_line_error(result)
    assert not out.exists()


def test_omp_num_threads_is_each_runs_count_and_the_callers_comes_back(tmp_path, monkeypatch, real_threads):
    """In this process (the inline executor), read back from summary.json: the caller on 2
    threads, OMP_NUM_THREADS=1 gives each run 1; --threads 3 wins over OMP_NUM_THREADS=2; the
    caller is on its own count again after each comparison."""
    kwargs = dict(archs=["mixin"], overrides=TINY, progress=False, isolate=False, device="cpu")
    real_threads(2)
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    compare("toy-lookup-v1", tmp_path / "env", **kwargs)
    assert json.loads((tmp_path / "env" / "toy-lookup-v1__mixin__0" / "summary.json").read_text())["threads"] == 1
    assert torch.get_num_threads() == 2
    real_threads(1)
    monkeypatch.setenv("OMP_NUM_THREADS", "2")
    compare("toy-lookup-v1", tmp_path / "given", threads=3, **kwargs)
    assert json.loads((tmp_path / "given" / "toy-lookup-v1__mixin__0" / "summary.json").read_text())["threads"] == 3
    assert torch.get_num_threads() == 1
    assert "; 3 torch threads per run; " in (tmp_path / "given" / "report.md").read_text()


def test_a_probe_and_a_failing_block_give_the_callers_count_back(real_threads):
    real_threads(1)
    fields = {k: v for k, v in TINY.items() if k != "steps"}
    probe_costs("toy-lookup-v1", "mixin", fields, 2, "cpu", steps=2, rounds=1)
    assert torch.get_num_threads() == 1
    with pytest.raises(RuntimeError), torch_threads(2):
        assert torch.get_num_threads() == 2
        raise RuntimeError("a run that fails")
    assert torch.get_num_threads() == 1


@pytest.mark.processes
def test_a_spawned_run_takes_omp_num_threads_not_the_share_of_the_cores(tmp_path, monkeypatch, capsys):
    """The command line end to end (one fresh process for the run): the caller's own count
    no cap here (two, as torch takes two cores), OMP_NUM_THREADS=1 in the environment, the
    run trains on one thread, its summary and the report say so, and the start line."""
    monkeypatch.setattr(torch, "get_num_threads", lambda: 2)
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    out = tmp_path / "c"
    args = ["compare", "toy-lookup", "--arch", "mixin", "--out", out, "--device", "cpu", "--no-progress"]
    args += [f"--{k.replace('_', '-')}={v}" for k, v in TINY.items()]
    result = in_process(monkeypatch, capsys, *args)
    assert result.returncode == 0, result.stderr[-2000:]
    assert json.loads((out / "toy-lookup-v1__mixin__0" / "summary.json").read_text())["threads"] == 1
    assert "; 1 torch thread per run; " in (out / "report.md").read_text()
    assert "each run stops at 4 steps; 1 torch thread per run, 1 at once" in result.stderr


def test_a_study_in_this_process_says_where_a_trial_stops_and_gives_the_threads_back(tmp_path, capsys, real_threads):
    pytest.importorskip("optuna")
    from sidechannel.experiments.tune import tune

    real_threads(2)
    fields = {k: v for k, v in TINY.items() if k != "steps"}
    tune("toy-lookup", tmp_path / "s", trials=1, steps=4, overrides=fields, progress=False, isolate=False, threads=1, start_from="none")
    assert torch.get_num_threads() == 2
    err = capsys.readouterr().err
    assert "each trial stops at 4 steps (or earlier, where the median pruner stops it); 1 torch thread per trial" in err


def test_the_equal_time_probe_measures_on_the_threads_its_runs_get(tmp_path, monkeypatch):
    """reproduce's Table I runs: the probe that sizes them on each run's count (here
    OMP_NUM_THREADS=3, as threads_per_run gives every run), not on one thread."""
    monkeypatch.setenv("OMP_NUM_THREADS", "3")
    seen = []
    monkeypatch.setattr(reproduce_module, "plan_table1", lambda folder, *, threads, device, seeds: seen.append(threads))
    assert reproduce_module._equal_time([tmp_path], [0], 2, None, "local", False, False, "cpu") == []
    assert seen == [3]
