"""`sidechannel.heap`: with `keep_freed_memory` the pages a freed buffer held serve the next
one, counted by the kernel's own minor page faults (an independent count: the allocator's
settings are invisible from Python), each case in a fresh process since the settings last for
the process; SIDECHANNEL_HEAP is refused before any folder where it names no setting, and each
run's summary says which setting it trained under."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
import toy_problem  # noqa: F401  (registers the toy problems)
from runners import fresh_env, fresh_process, in_process, one_line_error

from sidechannel import heap
from sidechannel.runs import read_summary

FILLS = """
import json, resource, sys
import torch
from sidechannel.heap import keep_freed_memory
kept = keep_freed_memory() if sys.argv[1] == "keep" else None
faults = []
for _ in range(40):
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    torch.ones(64 << 20, dtype=torch.uint8)  # 64 MB, over glibc's largest mmap threshold, freed at once
    faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
print(json.dumps({"kept": kept, "faults": faults}))
"""


def faults(setting: str) -> dict:
    done = subprocess.run([sys.executable, "-c", FILLS, setting], capture_output=True, text=True, check=True, timeout=120)
    return json.loads(done.stdout)


@pytest.mark.skipif(heap._glibc() is None, reason="the allocator settings are glibc's")
def test_kept_memory_is_not_faulted_in_again():
    default, kept = faults("default"), faults("keep")
    assert kept["kept"] is True
    # By hand: the default maps and faults in every fill afresh (16,384 pages of 4 KB each; fewer where the
    # kernel gives huge pages). The kept heap faults in the first fills only: until small allocations that
    # split a freed buffer have found room of their own (fill 8 at the latest in 25 processes here), a
    # buffer may not fit where the last one was. So the last 20 fills count.
    assert sum(default["faults"][-20:]) > 10 * sum(kept["faults"][-20:]) + 1000, (default, kept)


def test_nothing_is_changed_without_glibc(monkeypatch):
    monkeypatch.setattr(sys, "platform", "darwin")
    assert heap._glibc() is None
    assert heap.keep_freed_memory() is False


def test_a_bad_setting_is_one_line_before_any_folder(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv(heap.ENV, "always")
    for command in (["compare", "toy-lookup", "--arch", "mixin"], ["train", "--problem", "toy-lookup", "--arch", "mixin"]):
        out = tmp_path / command[0]
        result = in_process(monkeypatch, capsys, *command, "--steps", "4", "--out", out, "--device", "cpu")
        assert "SIDECHANNEL_HEAP='always': give keep" in one_line_error(result)
        assert not out.exists()


@pytest.mark.skipif(heap._glibc() is None, reason="the allocator settings are glibc's")
@pytest.mark.parametrize("setting", ["keep", "default", ""])
def test_each_run_records_the_setting_in_force(tmp_path, setting):
    # A fresh process each: once kept, the heap stays kept for the process.
    out = tmp_path / "run"
    tiny = ["--steps", "4", "--train-size", "200", "--val-size", "50", "--test-size", "50", "--eval-every", "4"]
    done = fresh_process(
        "train", "--problem", "2d-block", "--arch", "mixin", *tiny, "--out", out, "--device", "cpu", env={**fresh_env(), heap.ENV: setting}
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert read_summary(out)["heap"] == (setting or heap.DEFAULT)


BUILD_RUN = """
import sys, tempfile
from pathlib import Path
from sidechannel import heap
from sidechannel.config import TrainConfig
from sidechannel.train import Run
with tempfile.TemporaryDirectory() as tmp:
    Run(TrainConfig(problem="2d-block", arch="mixin", train_size=200, test_size=50, device="cpu"), Path(tmp) / "r", resume=False)
print(heap.in_force())
"""


@pytest.mark.skipif(heap._glibc() is None, reason="the allocator settings are glibc's")
@pytest.mark.parametrize("setting", ["keep", "default"])
def test_the_trainer_itself_takes_the_setting(setting):
    # The probes and benchmarks step a `Run` without `train`: they must step as runs do.
    env = {**fresh_env(), heap.ENV: setting}
    done = subprocess.run([sys.executable, "-c", BUILD_RUN], capture_output=True, text=True, check=True, timeout=120, env=env)
    assert done.stdout.split()[-1] == setting
