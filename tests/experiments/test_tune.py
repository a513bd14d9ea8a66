"""`sidechannel tune`: a study that improves, survives kill -9 and a second process, runs on
Ray, never reads the test set before the end, and refuses bad spaces in one line."""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

optuna = pytest.importorskip("optuna")

import toy_problem  # noqa: E402,F401  (registers the toy problems)
from runners import in_process  # noqa: E402

from sidechannel.batches import Examples  # noqa: E402
from sidechannel.config import TrainConfig  # noqa: E402
from sidechannel.errors import UserError  # noqa: E402
from sidechannel.experiments.tune import counted, train_command, tune  # noqa: E402
from sidechannel.problems import Batch  # noqa: E402
from sidechannel.train import Run  # noqa: E402

SMALL = {"train_size": 3000, "val_size": 300, "test_size": 300, "eval_every": 25, "eval_subset": 200, "smooth": 3}
TESTS = Path(__file__).parents[1]


def _study(out: Path, name: str = "toy-lookup-v1"):
    return optuna.load_study(study_name=name, storage=f"sqlite:///{out / 'study.db'}")


@pytest.mark.studies
def test_a_small_study_improves_on_its_first_trial(tmp_path):
    report = tune("toy-lookup", tmp_path / "s", trials=6, steps=150, overrides=SMALL, progress=False, isolate=False, start_from="none")
    trials = _study(tmp_path / "s").trials
    assert len(trials) == 6 and all(counted(t) for t in trials)
    values = [t.value for t in trials if t.state.name == "COMPLETE"]
    assert trials[0].state.name == "COMPLETE" and min(values) < trials[0].value
    text = report.read_text()
    best = min((t for t in trials if t.state.name == "COMPLETE"), key=lambda t: t.value)
    assert f"Best trial: **{best.number}**" in text and "sidechannel train --problem toy-lookup-v1" in text
    cfg = json.loads((tmp_path / "s" / "best.json").read_text())
    assert cfg == json.loads((tmp_path / "s" / "trials" / f"{best.number:04d}" / "run" / "config.json").read_text())
    for name in ("history", "parallel", "pareto"):
        assert (tmp_path / "s" / f"tune_{name}.png").stat().st_size > 5_000
    # Run again with the same total: nothing more to do, nothing retrained.
    tune("toy-lookup", tmp_path / "s", trials=6, steps=150, overrides=SMALL, progress=False, isolate=False, start_from="none")
    assert len(_study(tmp_path / "s").trials) == 6


@pytest.mark.studies
def test_the_test_set_is_never_read_before_the_end(tmp_path, monkeypatch):
    """During the trials the test set's targets are NaN: had any trial (or the pruner, or the
    choice) read them, a value would be NaN. The best trial's test error, read at the end
    with the real targets, is finite; no other trial has one."""
    real = Run.test_set.fget
    phase = {"trials": True}

    def poisoned(self):
        ex = real(self)
        if not phase["trials"]:
            return ex
        b = ex.get(np.arange(len(ex)))
        return Examples(Batch(b.main, b.side, np.full(len(b.target), np.nan, dtype=np.float32)))

    import sidechannel.experiments.tune as tune_module

    finish = tune_module.finish

    def finish_after_trials(*args, **kwargs):
        phase["trials"] = False
        return finish(*args, **kwargs)

    monkeypatch.setattr(Run, "test_set", property(poisoned))
    monkeypatch.setattr(tune_module, "finish", finish_after_trials)
    tune("toy-distance", tmp_path / "s", trials=4, steps=60, overrides=SMALL, progress=False, isolate=False)
    trials = _study(tmp_path / "s", "toy-distance-v1").trials
    assert all(np.isfinite(t.value) for t in trials if t.value is not None)
    summaries = {
        t.number: json.loads((tmp_path / "s" / "trials" / f"{t.number:04d}" / "run" / "summary.json").read_text())
        for t in trials
        if t.state.name == "COMPLETE"
    }
    best = min((t for t in trials if t.state.name == "COMPLETE"), key=lambda t: t.value).number
    assert np.isfinite(summaries[best]["test_error"])
    assert all(s["test_error"] is None for n, s in summaries.items() if n != best)


def _script(out: Path, trials: int, steps: int) -> str:
    return textwrap.dedent(f"""
        import sys; sys.path.insert(0, {str(TESTS)!r})
        import toy_problem
        from sidechannel.experiments.tune import tune
        tune("toy-lookup", {str(out)!r}, trials={trials}, steps={steps}, overrides={SMALL!r}, progress=False, isolate=False, threads=1, start_from="none")
    """)


def _states_read_only(db: Path) -> list[tuple[int, str]]:
    """(number, state) of each trial, read with sqlite3 in read-only mode: polling through
    Optuna would create its tables beside the process that is creating them."""
    import sqlite3

    if not db.exists():
        return []
    try:
        with sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=5) as con:
            return [(row[0], row[1]) for row in con.execute("SELECT number, state FROM trials")]
    except sqlite3.OperationalError:  # no table yet, or locked for a moment
        return []


@pytest.mark.processes
def test_kill_9_mid_study_then_the_same_command_finishes_it(tmp_path):
    out = tmp_path / "s"
    proc = subprocess.Popen([sys.executable, "-c", _script(out, 4, 400)], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.time() + 120
        while time.time() < deadline:  # kill while the second (or a later) trial runs
            time.sleep(0.2)
            assert proc.poll() is None, proc.stderr.read().decode()
            rows = _states_read_only(out / "study.db")
            finished = sum(state in ("COMPLETE", "PRUNED") for _, state in rows)
            # A running trial whose run has started: its parameters are all drawn (a kill
            # while it was still drawing them would leave a part to draw again).
            training = [n for n, state in rows if state == "RUNNING" and (out / "trials" / f"{n:04d}" / "run" / "config.json").exists()]
            if finished >= 1 and training:
                break
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait(30)
    before = {t.number: (t.state.name, t.value) for t in _study(out).trials if t.state.name in ("COMPLETE", "PRUNED")}
    running = [t.number for t in _study(out).trials if t.state.name == "RUNNING"]
    assert before and running
    tune("toy-lookup", out, trials=4, steps=400, overrides=SMALL, progress=False, isolate=False, start_from="none")
    after = _study(out).trials
    assert sum(counted(t) for t in after) == 4
    assert {t.number: (t.state.name, t.value) for t in after if t.number in before} == before  # kept, not rerun
    killed = [t for t in after if t.number in running]
    assert all(t.state.name == "FAIL" and t.user_attrs["interrupted"] for t in killed)
    reruns = [t for t in after if "rerun_of" in t.user_attrs]
    assert sorted(t.user_attrs["rerun_of"] for t in reruns) == sorted(running)
    assert all(r.params == next(t for t in killed if t.number == r.user_attrs["rerun_of"]).params for r in reruns)
    # Each rerun trained in the killed trial's run folder: from its last checkpoint, where it had one.
    assert all(r.user_attrs["run"] == f"trials/{r.user_attrs['rerun_of']:04d}/run" for r in reruns)
    assert not any((out / "trials" / f"{r.number:04d}" / "run").exists() for r in reruns)


@pytest.mark.processes
def test_two_processes_on_one_study_reach_the_total_exactly(tmp_path):
    out = tmp_path / "s"
    procs = [subprocess.Popen([sys.executable, "-c", _script(out, 6, 100)], stderr=subprocess.PIPE, text=True) for _ in range(2)]
    for p in procs:
        _, err = p.communicate(timeout=240)
        assert p.returncode == 0, err
    trials = _study(out).trials
    assert len(trials) == 6 and all(counted(t) for t in trials)
    assert len({t.number for t in trials}) == 6


@pytest.mark.xdist_group("ray")
@pytest.mark.processes
def test_ray_executor_on_a_local_instance_gives_a_valid_study(tmp_path):
    ray = pytest.importorskip("ray")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        report = tune(
            "2d-block",
            tmp_path / "s",
            trials=3,
            steps=20,
            jobs=2,
            executor="ray",
            progress=False,
            overrides={**SMALL, "eval_every": 10, "eval_subset": 100, "train_size": 500},
            threads=1,
            start_from="none",
        )
    finally:
        ray.shutdown()
    trials = _study(tmp_path / "s", "2d-block-v1").trials
    assert len(trials) == 3 and all(counted(t) for t in trials)
    assert "Best trial" in report.read_text()


def test_every_trial_failing_is_recorded_and_reported(tmp_path):
    space = tmp_path / "space.toml"
    space.write_text("[arch.stack]\nat = [9]\n[train]\nlr = [0.001]\n")  # stack after a 9th pooling layer: none has one
    report = tune("toy-lookup", tmp_path / "s", trials=2, steps=20, space=space, overrides=SMALL, progress=False, isolate=False)
    trials = _study(tmp_path / "s").trials
    assert [t.state.name for t in trials] == ["FAIL", "FAIL"] and all("stack" in t.user_attrs["error"] for t in trials)
    text = report.read_text()
    assert "No trial completed" in text and "Failed trials" in text


@pytest.mark.parametrize(
    "text, message",
    [
        ("[arch.nope]\n", "unknown architecture 'nope'"),
        ("[arch.activation]\nwidth = [3]\n", "activation has no option width"),
        ("[arch.mixin]\n[train]\nsteps = [5]\n", "cannot search steps"),
        ("[arch.mixin]\n[train]\nlr = {low = 0.01, high = 0.001}\n", "needs low < high"),
        ("[arch.mixin]\n[train]\nlr = {low = 0.0, high = 0.1, log = true}\n", "log scale needs low > 0"),
        ("[arch.mixin]\n[train]\nbatch_size = [0]\n", "batch_size must be a whole number >= 1"),
        ("[arch.mixin]\n[train]\nlr = []\n", "empty list"),
        ("[arch.activation]\nhidden = ['many']\n", "hidden"),
        ("arch = 3 4\n", "not a TOML file"),
        ("[train]\nlr = [0.001]\n", "no architecture"),
    ],
)
def test_bad_space_files_are_one_line(tmp_path, monkeypatch, capsys, text, message):
    """In this process (a subprocess per case cost 4 s of start-up each); the message path is
    the CLI's own: main() turns the UserError into one line and exit status 2."""
    (tmp_path / "space.toml").write_text(text)
    monkeypatch.chdir(tmp_path)
    code, _, err = in_process(monkeypatch, capsys, "tune", "--problem", "2d-block", "--trials", "2", "--space", "space.toml", "--out", "s")
    assert code == 2, err
    assert message in err and len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert not (tmp_path / "s").exists()


def test_bad_storage_and_another_problems_study_are_one_line(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    res = in_process(monkeypatch, capsys, "tune", "--problem", "2d-block", "--trials", "2", "--storage", "nosuchdb://x", "--out", "s")
    assert res.returncode == 2 and "cannot be opened" in res.stderr and not (tmp_path / "s").exists()
    url = f"sqlite:///{tmp_path / 'shared.db'}"
    tune("toy-lookup", tmp_path / "a", trials=1, steps=20, storage=url, study="mine", overrides=SMALL, progress=False, isolate=False)
    with pytest.raises(UserError, match="started with another problem"):
        tune("toy-distance", tmp_path / "a", trials=1, steps=20, storage=url, study="mine", overrides=SMALL, progress=False, isolate=False)


def test_train_command_and_best_json_round_trip(tmp_path, monkeypatch, capsys):
    cfg = TrainConfig(
        problem="2d-block-v1",
        arch="activation:hidden=57,depth=1",
        spec="C3/4-M2-F16",
        lr=0.0004,
        online=True,
        steps=30,
        train_size=500,
        val_size=100,
        test_size=100,
        eval_every=10,
        eval_subset=50,
    )
    line = train_command(cfg)
    assert line.startswith("sidechannel train --problem 2d-block-v1 --arch activation:hidden=57,depth=1")
    assert "--online" in line and "--lr 0.0004" in line
    (tmp_path / "best.json").write_text(json.dumps(dataclasses.asdict(cfg)))
    monkeypatch.chdir(tmp_path)
    res = in_process(monkeypatch, capsys, "train", "--config", "best.json", "--steps", "10", "--no-progress", "--out", "run")
    assert res.returncode == 0, res.stderr
    saved = json.loads((tmp_path / "run" / "config.json").read_text())
    assert saved == json.loads(json.dumps({**dataclasses.asdict(cfg), "steps": 10}))  # the flag given beside the file wins
    bad = in_process(monkeypatch, capsys, "train", "--config", "nope.json")
    assert bad.returncode == 2 and "no such file" in bad.stderr


def test_recover_leaves_alone_a_trial_that_finished_after_the_list_was_read(tmp_path, monkeypatch):
    """The race CI met: a process lists the RUNNING trials, the trial's own process tells its
    end and lets go of its lock, and only then is the lock seen free. Recovering it would
    update a finished trial (Optuna refuses) or queue a finished trial again."""
    import types

    import optuna

    import sidechannel.experiments.tune as tune_module

    url = f"sqlite:///{tmp_path / 'study.db'}"
    study = optuna.create_study(study_name="s", storage=url)
    trial = study.ask()
    other = optuna.load_study(study_name="s", storage=optuna.storages.RDBStorage(url))  # the trial's own process

    def finished_meanwhile(folder):
        other.tell(trial.number, 0.5)
        return False

    monkeypatch.setattr(tune_module, "lock_is_held", finished_meanwhile)
    setup = types.SimpleNamespace(trial_dir=lambda n: tmp_path / "trials" / f"{n:04d}")
    setup.run_path = lambda trial: tune_module.Setup.run_path(setup, trial)
    tune_module._recover(study, setup)
    trials = optuna.load_study(study_name="s", storage=url).trials
    assert [(t.state.name, t.value) for t in trials] == [("COMPLETE", 0.5)]  # kept, nothing queued

    dead = study.ask()  # a trial whose process really died: failed and queued again
    monkeypatch.setattr(tune_module, "lock_is_held", lambda folder: False)
    tune_module._recover(study, setup)
    trials = optuna.load_study(study_name="s", storage=url).trials
    assert [t.state.name for t in trials] == ["COMPLETE", "FAIL", "WAITING"]
    assert trials[1].number == dead.number and trials[1].user_attrs["interrupted"]
    assert trials[2].user_attrs["rerun_of"] == dead.number
    assert trials[2].user_attrs["run"] == f"trials/{dead.number:04d}/run"  # the rerun resumes the dead trial's run folder


@pytest.mark.studies
def test_start_from_paper_queues_compares_set_first(tmp_path):
    """The first trials are compare's quick-preset set (the baseline aside: the space has no
    grid-only family), written out by hand, at the budget's training settings."""
    TINY = {**SMALL, "eval_every": 5}  # 10 steps a trial: the queue is what is tested, not the training
    tune("toy-lookup", tmp_path / "s", trials=6, steps=10, overrides=TINY, progress=False, isolate=False, start_from="paper")
    trials = _study(tmp_path / "s").trials
    configs = [t.user_attrs["config"] for t in trials]
    assert [c["arch"] for c in configs[:5]] == [
        "activation:hidden=10,depth=2",
        "activation:hidden=1000,depth=2",
        "mixin",
        "stack:at=0",
        "kernel:hidden=32",
    ]
    assert all(t.user_attrs.get("start") == "paper" for t in trials[:5]) and "start" not in trials[5].user_attrs
    base = {**dataclasses.asdict(TrainConfig()), **json.loads((tmp_path / "s" / "tune.json").read_text())["base"]}
    fields = ("lr", "batch_size", "weight_decay", "schedule", "online")
    assert all([c[f] for f in fields] == [base[f] for f in fields] for c in configs[:5])
    assert "started from compare's paper set: its first 5 trials" in (tmp_path / "s" / "report.md").read_text()
    # The queue is made once: a rerun with a larger total adds sampled trials, not the set again.
    tune("toy-lookup", tmp_path / "s", trials=7, steps=10, overrides=TINY, progress=False, isolate=False, start_from="paper")
    assert sum("start" in t.user_attrs for t in _study(tmp_path / "s").trials) == 5
    with pytest.raises(UserError, match=r"another start \(--start-from\) \(\"paper\", not \"none\"\)"):
        tune("toy-lookup", tmp_path / "s", trials=7, steps=10, overrides=TINY, progress=False, isolate=False, start_from="none")


def test_total_steps_stops_the_study_before_it_would_go_past(tmp_path):
    # 3 trials of 40 steps spend 120; a 4th would reach 160 > 130. The trial cap (10) is not reached.
    tune(
        "toy-lookup", tmp_path / "s", trials=10, steps=40, total_steps=130, pruner="none", overrides=SMALL, progress=False, isolate=False,
        start_from="none",
    )  # fmt: skip
    trials = _study(tmp_path / "s").trials
    assert [(t.state.name, t.user_attrs["steps"]) for t in trials] == [("COMPLETE", 40)] * 3
    assert "120 steps run in all (the study's budget: 130 steps" in (tmp_path / "s" / "report.md").read_text()
    with pytest.raises(UserError, match="--total-steps 39: less than one trial's 40 steps"):
        tune("toy-lookup", tmp_path / "t", trials=2, steps=40, total_steps=39, overrides=SMALL, progress=False, isolate=False)
    with pytest.raises(UserError, match="--start-from 'best': one of none, paper"):
        tune("toy-lookup", tmp_path / "t", trials=2, steps=40, start_from="best", overrides=SMALL, progress=False, isolate=False)
    assert not (tmp_path / "t").exists()


def test_a_pruned_trial_spends_only_the_steps_it_ran():
    """The budget by hand: pruned at 30 and 10, one complete (100), one interrupted (not
    counted), one running (holds its full 100)."""
    import types

    from sidechannel.experiments.tune import _over_budget

    def trial(state, steps=None, last=None, **attrs):
        return types.SimpleNamespace(
            state=types.SimpleNamespace(name=state), user_attrs={**({"steps": steps} if steps else {}), **attrs}, last_step=last
        )

    done = [trial("PRUNED", last=30), trial("PRUNED", last=10), trial("COMPLETE", steps=100), trial("FAIL", last=70, interrupted=True)]
    live = [trial("RUNNING", last=50)]
    setup = types.SimpleNamespace(total_steps=340, base={"steps": 100})  # spent 140 + 100 held: a 4th fits in 340
    assert not _over_budget(setup, done + live, live)
    setup.total_steps = 339
    assert _over_budget(setup, done + live, live)
    setup.total_steps = None
    assert not _over_budget(setup, done + live, live)


def test_an_interrupted_trial_runs_first_on_the_rerun(tmp_path, monkeypatch):
    """The trial a stop interrupted is queued again behind the start's trials; the rerun runs
    it first (Optuna would take the oldest waiting trial), so that with --trials short of the
    queue its checkpoint's steps are not lost."""
    import sidechannel.experiments.tune as tune_module
    from sidechannel.processes import Interrupted
    from sidechannel.train import RunInterrupted

    out, real = tmp_path / "s", tune_module.train

    def stopped(cfg, run, **kw):
        raise RunInterrupted(run, 0)  # as train raises it on SIGINT at a step boundary

    kw = dict(trials=1, steps=10, overrides=SMALL, progress=False, isolate=False, start_from="paper")
    monkeypatch.setattr(tune_module, "train", stopped)
    with pytest.raises(Interrupted):
        tune("toy-lookup", out, **kw)
    trials = _study(out).trials
    waiting = [t for t in trials if t.state.name == "WAITING"]
    assert trials[0].state.name == "FAIL" and trials[0].user_attrs["interrupted"]
    assert len(waiting) >= 2 and waiting[-1].user_attrs["rerun_of"] == 0  # behind the start's other trials
    monkeypatch.setattr(tune_module, "train", real)
    tune("toy-lookup", out, **kw)
    done = [t for t in _study(out).trials if t.state.name == "COMPLETE"]
    assert len(done) == 1 and done[0].user_attrs.get("rerun_of") == 0 and done[0].params == trials[0].params
    assert done[0].number == waiting[-1].number
