"""The trainer: determinism, resume after SIGKILL, divergence, bad resumes, DDP."""

from __future__ import annotations

import json
import signal
import socket
import subprocess
import sys
import time
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import pytest
import torch
from toy_problem import ddp_worker, tiny_config  # also registers the toy problems

from sidechannel.batches import batch_indices
from sidechannel.config import TrainConfig
from sidechannel.errors import UserError
from sidechannel.models import build_model
from sidechannel.runs import load_checkpoint
from sidechannel.streams import STREAM_ORDER, seeded
from sidechannel.tasks import CLASSIFICATION
from sidechannel.train import train

TESTS = Path(__file__).parents[1]
BASE = tiny_config(
    train_size=5000, val_size=2_000, test_size=400, batch_size=32, steps=300, eval_every=25, eval_subset=200, smooth=4,
    checkpoint_every=100, precision="fp32",
)  # fmt: skip


def weights(run: Path) -> dict[str, torch.Tensor]:
    return load_checkpoint(run / "checkpoint.pt")["model"]


def assert_same_weights(a: Path, b: Path) -> None:
    wa, wb = weights(a), weights(b)
    assert wa.keys() == wb.keys()
    for k in wa:
        torch.testing.assert_close(wa[k], wb[k], rtol=0, atol=0, msg=k)


def test_a_run_learns_and_reports(tmp_path):
    summary = train(replace(BASE, steps=600), tmp_path / "run", progress=False)
    assert summary["test_error"] < 0.1  # the grid alone gives about 25%
    assert summary["steps"] == 600 and summary["params"] > 0
    rows = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == list(range(25, 601, 25))
    # The smoothed error is the moving average of the last `smooth` raw errors.
    assert rows[-1]["smoothed_error"] == pytest.approx(np.mean([r["val_error"] for r in rows[-4:]]))
    preds = np.load(tmp_path / "run" / "predictions.npz")
    assert CLASSIFICATION.error(preds["prediction"], preds["target"]) == pytest.approx(summary["test_error"])
    assert json.loads((tmp_path / "run" / "config.json").read_text())["spec"] == "C3/4-F16"


def test_regression_error_is_rmse_in_problem_units(tmp_path):
    summary = train(replace(BASE, problem="toy-distance-v1", steps=400), tmp_path / "r", progress=False)
    preds = np.load(tmp_path / "r" / "predictions.npz")
    rmse = float(np.sqrt(np.mean((preds["prediction"] - preds["target"]) ** 2)))
    assert summary["test_error"] == pytest.approx(rmse, rel=1e-5)
    assert summary["test_error"] < 1.0  # range [0, 12]; predicting the mean gives about 1.9


def test_same_seed_same_run_and_seed_matters(tmp_path):
    for name, seed in (("a", 0), ("b", 0), ("c", 1)):
        train(replace(BASE, seed=seed, steps=100), tmp_path / name, progress=False)
    assert_same_weights(tmp_path / "a", tmp_path / "b")
    assert not torch.equal(weights(tmp_path / "a")["head.fc.0.weight"], weights(tmp_path / "c")["head.fc.0.weight"])


def test_batches_are_epoch_permutations():
    seen = np.concatenate([batch_indices(7, s, 100, 10) for s in range(10)])
    assert sorted(seen) == list(range(100))  # one epoch visits every example once
    assert not np.array_equal(batch_indices(7, 0, 100, 10), batch_indices(7, 10, 100, 10))


def test_an_epoch_permutation_is_drawn_once_and_is_the_streams(monkeypatch):
    import sidechannel.batches as batches

    draws = []
    monkeypatch.setattr(batches, "seeded", lambda *key: draws.append(key) or seeded(*key))
    batches.epoch_order.cache_clear()
    got = np.concatenate([batch_indices(3, s, 1000, 10) for s in range(150)])  # one and a half epochs
    assert draws == [(3, STREAM_ORDER, 0), (3, STREAM_ORDER, 1)]
    expected = [seeded(3, STREAM_ORDER, e).permutation(1000) for e in (0, 1)]
    np.testing.assert_array_equal(got, np.concatenate([expected[0], expected[1][:500]]))


def _train_in_subprocess(cfg: TrainConfig, run: Path, resume: bool = False) -> subprocess.Popen:
    # The killed run and its resumption are fresh processes, as a user's runs are: the
    # resumed run knows only what the checkpoint kept.
    code = (
        f"import sys, json, torch; torch.set_num_threads(1); sys.path.insert(0, {str(TESTS)!r}); import toy_problem; "
        "from sidechannel.config import config_from_dict; from sidechannel.train import train; "
        "train(config_from_dict(json.loads(sys.argv[1])), sys.argv[2], resume=sys.argv[3] == '1', progress=False)"
    )
    return subprocess.Popen([sys.executable, "-c", code, json.dumps(asdict(cfg)), str(run), "1" if resume else "0"])


@pytest.mark.parametrize(
    "variant",
    [{}, {"precision": "bf16"}, {"online": True, "augment": False, "schedule": "cosine", "warmup": 100, "weight_decay": 0.01}],
    ids=["fp32", "bf16", "online-cosine-adamw"],
)
@pytest.mark.processes
def test_sigkill_then_resume_gives_the_uninterrupted_weights(tmp_path, variant):
    cfg = replace(BASE, steps=800, checkpoint_every=100, eval_every=200, **variant)
    run = tmp_path / "killed"
    proc = _train_in_subprocess(cfg, run)
    deadline = time.time() + 120
    while not (run / "checkpoint.pt").exists():
        assert proc.poll() is None and time.time() < deadline, "training ended before its first checkpoint"
        time.sleep(0.01)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    killed_at = load_checkpoint(run / "checkpoint.pt")["step"]
    assert 0 < killed_at < cfg.steps, "the kill must land mid-training"
    resumed = _train_in_subprocess(cfg, run, resume=True)
    # Meanwhile the uninterrupted run, in this process (on one thread, as the fresh ones:
    # conftest), so the reference costs no process start.
    train(cfg, tmp_path / "straight", progress=False)
    assert resumed.wait() == 0
    assert_same_weights(run, tmp_path / "straight")
    steps = [json.loads(line)["step"] for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert steps == list(range(200, 801, 200))  # no duplicate or missing log lines


def test_nan_loss_stops_with_a_clear_message_and_keeps_the_checkpoint(tmp_path, monkeypatch):
    # A learning rate large enough to overflow is refused up front (lr <= 10), so the blow-up
    # is made by hand: after each Adam step every weight is multiplied by 1e10 (still finite),
    # which gives outputs past float32's range, so the second step's loss is inf on any CPU.
    adam_step = torch.optim.Adam.step

    def exploding_step(self, *args, **kwargs):
        result = adam_step(self, *args, **kwargs)
        with torch.no_grad():
            for group in self.param_groups:
                for p in group["params"]:
                    p.mul_(1e10)
        return result

    monkeypatch.setattr(torch.optim.Adam, "step", exploding_step)
    cfg = replace(BASE, steps=2000, checkpoint_every=1, arch="mixin", problem="toy-distance-v1")
    with pytest.raises(UserError, match=r"loss became (nan|inf) at step 1 .* last good checkpoint \(step 1\)"):
        train(cfg, tmp_path / "nan", progress=False)
    state = load_checkpoint(tmp_path / "nan" / "checkpoint.pt")
    assert all(torch.isfinite(v).all() for v in state["model"].values())


def test_bad_resumes_and_folders(tmp_path):
    train(replace(BASE, steps=50), tmp_path / "run", progress=False)
    with pytest.raises(UserError, match="differs in lr"):
        train(replace(BASE, steps=50, lr=0.5), tmp_path / "run", resume=True, progress=False)
    with pytest.raises(UserError, match="already holds a run; pass --resume"):
        train(replace(BASE, steps=50), tmp_path / "run", progress=False)
    with pytest.raises(UserError, match="no checkpoint at"):
        train(BASE, tmp_path / "nothing", resume=True, progress=False)
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "checkpoint.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(UserError, match="not a readable sidechannel checkpoint"):
        train(BASE, tmp_path / "bad", resume=True, progress=False)
    with pytest.raises(UserError, match="unknown architecture"):
        train(replace(BASE, arch="nope"), tmp_path / "x", progress=False)
    with pytest.raises(UserError, match="unknown problem"):
        train(replace(BASE, problem="nope"), tmp_path / "y", progress=False)
    with pytest.raises(UserError, match="larger than its input"):
        train(replace(BASE, spec="C9/4-F8"), tmp_path / "z", progress=False)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.processes
def test_ddp_two_processes_equal_one_process_on_the_union(tmp_path):
    cfg = replace(BASE, steps=20, batch_size=16, eval_every=10, checkpoint_every=10)
    torch.multiprocessing.spawn(ddp_worker, args=(2, _free_port(), asdict(cfg), str(tmp_path / "ddp")), nprocs=2, join=True)
    train(cfg, tmp_path / "single", progress=False)
    wa, wb = weights(tmp_path / "ddp"), weights(tmp_path / "single")
    for k in wa:
        torch.testing.assert_close(wa[k], wb[k], rtol=1e-5, atol=1e-6, msg=k)
    # ... and they did move: the weights are not just both the initialization.
    torch.manual_seed(cfg.seed)
    init = build_model(cfg.arch, main_shape=(1, 6, 6), side_dim=2, out_dim=2, spec="C3/4-F16").state_dict()
    assert not torch.allclose(init["head.fc.0.weight"], wa["head.fc.0.weight"])


@pytest.mark.processes
def test_ddp_ranks_stop_on_rank_zeros_clock_and_agree_on_the_rate(tmp_path):
    # Each rank's own clock would stop them at different steps and hang the gradient
    # all-reduce; rank 0's reading is broadcast, so both stop together, annealed.
    cfg = replace(BASE, steps=10**6, batch_size=16, eval_every=10**5, schedule="cosine-time", time_limit=1.0, clock="cpu")
    torch.multiprocessing.spawn(ddp_worker, args=(2, _free_port(), asdict(cfg), str(tmp_path / "ddp")), nprocs=2, join=True)
    summary = json.loads((tmp_path / "ddp" / "summary.json").read_text())
    assert summary["status"] == "time limit" and 0 < summary["steps"] < 10**6
    from sidechannel.runs import load_checkpoint

    assert load_checkpoint(tmp_path / "ddp" / "checkpoint.pt")["optim"]["param_groups"][0]["lr"] < 0.05 * cfg.lr


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
@pytest.mark.processes
def test_a_stop_signal_saves_a_checkpoint_and_train_resume_finishes_the_run(tmp_path, monkeypatch, capsys, sig):
    """SIGINT or SIGTERM to `sidechannel train` stops it at its next step with a checkpoint
    (the only one: --checkpoint-every is beyond the run), one line saying how to resume, and
    exit 130 or 143; `train --out RUN --resume`, no flag repeated, finishes the run from
    there (its log up to the checkpoint is the stopped run's, times and all). The stopped
    process trains the paced toy problem, so that the signal finds it training."""
    import paced_problem
    from runners import fresh_env, in_process, wait_until

    from sidechannel.runs import last_step, read_metrics, read_summary

    run = tmp_path / "run"
    args = ["train", "--problem", "toy-paced", "--arch", "mixin", "--steps", "200", "--eval-every", "5", "--online", "--batch-size", "16"]
    args += ["--train-size", "200", "--val-size", "50", "--test-size", "50", "--eval-subset", "50", "--checkpoint-every", "100000"]
    env = fresh_env()
    env.update({paced_problem.PACE: "0.05", "PYTHONPATH": f"{paced_problem.TESTS}:{env['PYTHONPATH']}"})
    proc = subprocess.Popen(
        paced_problem.command_line(*args, "--no-progress", "--device", "cpu", "--out", str(run)), env=env, stderr=subprocess.PIPE, text=True
    )
    try:
        assert wait_until(lambda: proc.poll() is not None or last_step(run) > 0, 240) and proc.poll() is None
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 128 + sig, err[-2000:]
    lines = err.strip().splitlines()
    assert "Traceback" not in err and lines[-1].startswith("error: interrupted at step "), lines[-5:]
    assert lines[-1].endswith(f"continue with: sidechannel train --out {run} --resume")
    step = load_checkpoint(run / "checkpoint.pt")["step"]
    assert f"interrupted at step {step:,};" in lines[-1] and 0 < step < 200
    rows = [r for r in read_metrics(run) if r["step"] <= step]
    result = in_process(monkeypatch, capsys, "train", "--out", run, "--resume", "--no-progress")
    assert result.returncode == 0, result.stderr[-2000:]
    assert read_summary(run)["steps"] == 200 and [r for r in read_metrics(run) if r["step"] <= step] == rows


def test_run_interrupted_is_a_class_that_survives_a_process_boundary():
    """A worker sends its exception back pickled: the class, the step and the signal survive
    (a comparison tells a stopped run from a failed one by the class)."""
    import pickle

    from sidechannel.processes import Interrupted
    from sidechannel.train import RunInterrupted

    err = pickle.loads(pickle.dumps(RunInterrupted("runs/x", 1234, signal.SIGTERM)))
    assert isinstance(err, RunInterrupted) and isinstance(err, Interrupted) and isinstance(err, UserError)
    assert (err.step, err.signum, err.exit_code) == (1234, signal.SIGTERM, 143)
    assert str(err) == "interrupted at step 1,234; checkpoint saved, continue with: sidechannel train --out runs/x --resume"


def test_a_run_that_died_before_its_first_checkpoint_is_refused_without_resume_and_restarted_with_it(tmp_path, monkeypatch, capsys):
    """A folder with config.json and metrics but no checkpoint (killed before the first one)
    is a run: `train` without --resume refuses it in one line, changing nothing; with
    --resume it starts again from step 0 (nothing to resume from) and finishes."""
    from runners import in_process, one_line_error

    from sidechannel.problems import get_problem, problem_spec
    from sidechannel.runs import read_metrics, read_summary, write_config

    run = tmp_path / "run"
    cfg = tiny_config(steps=8, eval_every=2)
    write_config(run, replace(cfg, spec=problem_spec(get_problem(cfg.problem), cfg.spec)))  # as train writes it
    (run / "metrics.jsonl").write_text('{"step": 2, "val_error": 0.5}\n')
    before = {p.name: p.read_bytes() for p in run.iterdir()}
    with pytest.raises(
        UserError, match="holds a run that stopped before its first checkpoint; pass --resume to start it again from step 0"
    ):
        train(cfg, run, progress=False)
    assert {p.name: p.read_bytes() for p in run.iterdir() if p.name != ".lock"} == before  # the lock: the refused call held it
    assert "stopped before its first checkpoint" in one_line_error(in_process(monkeypatch, capsys, "train", "--out", run, "--no-progress"))
    with pytest.raises(UserError, match="cannot resume .*: its config.json is of another config \\(differs in steps\\)"):
        train(replace(cfg, steps=9), run, resume=True, progress=False)
    summary = train(cfg, run, resume=True, progress=False)
    assert summary["steps"] == 8 and read_summary(run) is not None
    assert [r["step"] for r in read_metrics(run)] == [2, 4, 6, 8]  # the dead run's row replaced by the new run's
    with pytest.raises(UserError, match="holds no run to resume|checkpoint"):
        train(cfg, tmp_path / "nothing", resume=True, progress=False)


def test_train_refuses_a_folder_of_another_command(tmp_path, monkeypatch, capsys):
    """`train --out` a comparison, tune, reproduction, recipe or scaling folder is refused in
    one line naming what the folder holds, before any file is written."""
    from runners import in_process, one_line_error

    (tmp_path / "c").mkdir()
    (tmp_path / "c" / "compare.json").write_text("{}")
    (tmp_path / "t").mkdir()
    (tmp_path / "t" / "tune.json").write_text("{}")
    (tmp_path / "r" / "toy-lookup-v1").mkdir(parents=True)
    (tmp_path / "r" / "toy-lookup-v1" / "compare.json").write_text('{"problem": "toy-lookup-v1"}')
    for folder, what in (("c", "a comparison"), ("t", "a tune study"), ("r", "a reproduction")):
        before = sorted(p.name for p in (tmp_path / folder).rglob("*"))
        message = one_line_error(in_process(monkeypatch, capsys, "train", "--problem", "toy-lookup", "--out", tmp_path / folder))
        assert f"holds {what} (made by `sidechannel " in message, message
        assert sorted(p.name for p in (tmp_path / folder).rglob("*")) == before


def test_train_threads_and_its_progress_without_a_terminal(tmp_path, monkeypatch, capsys):
    """`train --threads 2` trains on two threads (summary.json) and gives the caller its own
    count back; with stdout no terminal, the progress is plain lines on stderr: the first
    evaluation's, then none within PLAIN_EVERY seconds, and the last one held back at the end."""
    from runners import in_process, one_line_error

    monkeypatch.setattr(torch, "set_num_threads", torch._C.set_num_threads)  # the real one (conftest's is a no-op)
    torch._C.set_num_threads(1)
    args = ["train", "--problem", "toy-lookup", "--steps", "20", "--eval-every", "5", "--train-size", "200", "--val-size", "50"]
    args += ["--test-size", "50", "--batch-size", "16", "--eval-subset", "50", "--precision", "fp32", "--device", "cpu"]
    try:
        result = in_process(monkeypatch, capsys, *args, "--threads", "2", "--out", tmp_path / "run")
        assert result.returncode == 0, result.stderr[-2000:]
        assert json.loads((tmp_path / "run" / "summary.json").read_text())["threads"] == 2
        assert torch.get_num_threads() == 1
    finally:
        torch._C.set_num_threads(1)
    lines = result.stderr.splitlines()
    assert [line.split(" steps")[0] for line in lines] == ["[toy-lookup-v1 mixin [fp32]] 5/20", "[toy-lookup-v1 mixin [fp32]] 20/20"]
    assert all("  loss " in line and "  val " in line and line.endswith(" s") for line in lines), lines
    assert one_line_error(in_process(monkeypatch, capsys, *args, "--threads", "0")).startswith("error: --threads ")
