"""A folder belongs to one configuration: compare, reproduce, recipes, scaling and tune
continue a folder of the same one, refuse (in one line, before any work, changing no byte
of what is there) one of another, add runs to it only when asked (`--add`, and the report
then covers all of them), and keep several studies in one tune folder apart. Reproduce's
folder takes one problem at a time, as the long campaign runs it."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import pytest
import toy_problem  # noqa: F401  (registers the toy problems)
from runners import fresh_env, in_process, one_line_error
from timed import use_tiny_timed_preset

import sidechannel.experiments.compare as compare_module
import sidechannel.experiments.reproduce as reproduce_module
from sidechannel.errors import UserError
from sidechannel.experiments.compare import compare, plan
from sidechannel.experiments.presets import PRESETS
from sidechannel.experiments.recipes import recipe_comparison
from sidechannel.experiments.reproduce import reproduce
from sidechannel.experiments.scaling import scaling
from sidechannel.runs import read_comparison

TINY = {"steps": 20, "train_size": 200, "val_size": 50, "test_size": 50, "eval_every": 10, "eval_subset": 50, "time_limit": None}
RESULTS = Path(__file__).resolve().parents[2] / "results"


def _bytes(folder: Path) -> dict[str, bytes]:
    """Every file under `folder` (lock files included), by its path inside it."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def _compare(out, archs, **kw):
    return compare("toy-lookup-v1", out, archs=archs, **{"overrides": TINY, **kw}, progress=False, isolate=False, device="cpu")


# --------------------------------------------------------------------------- compare


def test_compare_refuses_another_comparison_and_adds_runs_only_when_asked(tmp_path):
    out = tmp_path / "c"
    _compare(out, ["mixin"])
    before = _bytes(out)
    for kw, message in [
        ({"archs": ["stack"]}, "holds a comparison of mixin (seed 0), not stack (seed 0); give another --out, or --add"),
        ({"archs": ["mixin"], "seeds": [0, 1]}, "holds a comparison of mixin (seed 0), not mixin (seeds 0, 1)"),
        ({"archs": ["mixin"], "overrides": {**TINY, "lr": 0.01}}, "of another config (differs in lr (0.001 there, 0.01 here))"),
        ({"archs": ["stack"], "overrides": {**TINY, "steps": 30}, "add": True}, "of another config (differs in steps (20 there, 30 here))"),
        ({"archs": ["mixin"], "preset": "cpu"}, "holds a comparison under the preset quick, not cpu"),
    ]:
        with pytest.raises(UserError, match=message.replace("(", r"\(").replace(")", r"\)")):
            _compare(out, **kw)
        assert _bytes(out) == before, kw  # nothing of the first comparison changed
    # The same comparison again resumes it: nothing is retrained.
    _compare(out, ["mixin"])
    assert _bytes(out / "toy-lookup-v1__mixin__0") == {
        k.split("/", 1)[1]: v for k, v in before.items() if k.startswith("toy-lookup-v1__mixin__0/")
    }
    # --add: the folder's comparison takes the new run after its own; the report covers both.
    summaries = _compare(out, ["stack"], add=True)
    assert [s["arch"] for s in summaries] == ["mixin", "stack"]
    meta = read_comparison(out)
    assert meta["archs"] == ["mixin", "stack"] and [r["run"] for r in meta["runs"]] == [
        "toy-lookup-v1__mixin__0",
        "toy-lookup-v1__stack__0",
    ]
    assert [r["arch"] for r in json.loads((out / "table.json").read_text())["rows"]] == ["mixin", "stack"]
    assert (out / "toy-lookup-v1__mixin__0" / "summary.json").read_bytes() == before["toy-lookup-v1__mixin__0/summary.json"]
    # ... and is then the folder's: both again resume, one of them alone is refused.
    _compare(out, ["stack", "mixin"])
    with pytest.raises(UserError, match="holds a comparison of mixin, stack"):
        _compare(out, ["stack"])


def test_the_command_line_refuses_in_one_line_and_exits_2(tmp_path, monkeypatch, capsys):
    out = tmp_path / "c"
    flags = ["--steps", "20", "--train-size", "200", "--val-size", "50", "--test-size", "50", "--eval-every", "10", "--eval-subset", "50"]
    flags += ["--device", "cpu", "--no-progress", "--out", str(out)]
    real = compare_module.compare
    monkeypatch.setattr(compare_module, "compare", lambda *a, **kw: real(*a, **{**kw, "isolate": False}))
    assert in_process(monkeypatch, capsys, "compare", "toy-lookup", "--arch", "mixin", *flags).returncode == 0
    before = _bytes(out)
    res = in_process(monkeypatch, capsys, "compare", "toy-lookup", "--arch", "stack", *flags)
    assert "or --add to add these runs to it" in one_line_error(res)
    assert _bytes(out) == before
    res = in_process(monkeypatch, capsys, "compare", "toy-lookup", "--arch", "stack", "--add", *flags)
    assert res.returncode == 0 and [r["arch"] for r in read_comparison(out)["runs"]] == ["mixin", "stack"]


# --------------------------------------------------------------------------- reproduce


@pytest.mark.studies
def test_reproduce_takes_one_problem_at_a_time_into_one_folder(tmp_path, monkeypatch):
    """As the long campaign runs: one problem, then another, then all of them for the table;
    each problem's runs are trained once. Another budget is refused for a problem there."""
    tiny = replace(PRESETS["quick"], name="tiny", activation_widths=(8,))
    monkeypatch.setitem(PRESETS, "tiny", tiny)
    out = tmp_path / "r"
    kw = dict(preset="tiny", overrides=TINY, device="cpu", progress=False, isolate=False)
    reproduce(["toy-lookup"], out, **kw)
    first = _bytes(out / "toy-lookup-v1")
    reproduce(["toy-distance"], out, **kw)
    assert _bytes(out / "toy-lookup-v1") == first  # the other problem's folder is left as it was
    table = reproduce(["toy-lookup", "toy-distance"], out, **kw).read_text()
    assert table.count("| Toy lookup |") == 2  # both problems (Toy distance keeps Toy lookup's name)
    assert len(list(out.glob("*/*/summary.json"))) == 2 * len(read_comparison(out / "toy-lookup-v1")["runs"])
    assert {k: v for k, v in _bytes(out / "toy-lookup-v1").items() if k.endswith("summary.json")} == {
        k: v for k, v in first.items() if k.endswith("summary.json")
    }  # reused, not retrained
    before = _bytes(out)
    with pytest.raises(UserError, match=r"toy-lookup-v1 holds a comparison of another config \(differs in steps"):
        reproduce(["toy-lookup"], out, **{**kw, "overrides": {**TINY, "steps": 30}})
    with pytest.raises(UserError, match=r"holds a comparison of .* \(seed 0\), not .* \(seeds 0, 1\)"):
        reproduce(["toy-distance"], out, **kw, seeds=[0, 1])
    assert _bytes(out) == before


def test_table_only_writes_the_table_reproduce_wrote_from_the_finished_folders(tmp_path, monkeypatch, capsys):
    """`reproduce --table-only` trains nothing: over the folders reproduce left, its table2.md
    is byte for byte the one reproduce wrote; a problem with a run left is named and left
    out; a run option, a missing folder or one with nothing finished is refused in one line
    (exit 2) and changes no byte."""
    tiny = replace(PRESETS["quick"], name="tiny", activation_widths=(8,))
    monkeypatch.setitem(PRESETS, "tiny", tiny)
    out = tmp_path / "r"
    wrote = reproduce(["toy-lookup", "toy-distance"], out, preset="tiny", overrides=TINY, device="cpu", progress=False, isolate=False)
    table = wrote.read_text()
    wrote.unlink()
    trained = sorted(out.glob("*/*/summary.json"))
    code, stdout, stderr = in_process(
        monkeypatch, capsys, "reproduce", "--table-only", "--out", out, "--problems", "toy-lookup,toy-distance"
    )
    assert code == 0, stderr
    assert wrote.read_text() == table and table in stdout
    assert sorted(out.glob("*/*/summary.json")) == trained  # nothing trained again

    left = next((out / "toy-distance-v1").glob("*/summary.json"))
    left.unlink()
    code, _, stderr = in_process(monkeypatch, capsys, "reproduce", "--table-only", "--out", out)
    assert code == 0, stderr
    runs = len(read_comparison(out / "toy-distance-v1")["runs"])
    assert f"left out: toy-distance-v1: 1 of {runs} runs not finished" in stderr
    assert wrote.read_text().count("| Toy lookup |") == 1  # toy-lookup's row only (toy-distance shares its name)

    before = _bytes(out)
    empty = tmp_path / "empty"
    empty.mkdir()
    for args, message in [
        (["--out", out, "--steps", "5"], "--table-only trains nothing and takes no run option; drop --steps"),
        (["--out", out, "--add"], "drop --add"),
        (["--out", out, "--problems", "toy-distance"], "no finished comparison in"),
        (["--out", tmp_path / "none"], "no such folder"),
        (["--out", empty], "(it holds no comparison folder)"),
        ([], "--table-only needs --out"),
    ]:
        assert message in one_line_error(in_process(monkeypatch, capsys, "reproduce", "--table-only", *args))
    assert _bytes(out) == before and not (tmp_path / "none").exists() and not any(empty.iterdir())


@pytest.mark.skipif(not (RESULTS / "table2-long" / "table2.md").exists(), reason="no committed campaign")
def test_the_committed_long_table_is_what_table_only_writes_over_its_folders(tmp_path):
    """results/table2-long/table2.md is the tool's, not a hand's: `reproduce --table-only` over
    a copy of the committed folders (every problem there, in Table II's order) writes it
    byte for byte."""
    from sidechannel.experiments.reproduce import table_only

    src = RESULTS / "table2-long"
    dst = tmp_path / src.name
    shutil.copytree(src, dst, ignore=shutil.ignore_patterns("*.png", "*.log", "table2.md"))
    path, _ = table_only(None, dst)
    assert path.read_text() == (src / "table2.md").read_text()


@pytest.mark.skipif(not (RESULTS / "table2-long" / "3d-block-paperbase-v1" / "compare.json").exists(), reason="no committed campaign")
def test_the_committed_long_campaign_folder_continues_under_this_code(tmp_path):
    """results/table2-long is continued by `reproduce --preset long --add` one problem at a
    time (run.sh): its 3D Block folder (the plan, with the seeds `compare --add` put in it,
    and each run's config) must plan as this code plans it."""
    src = RESULTS / "table2-long" / "3d-block-paperbase-v1"
    dst = tmp_path / src.name
    dst.mkdir()
    shutil.copy(src / "compare.json", dst)
    for cfg in src.glob("*/config.json"):
        (dst / cfg.parent.name).mkdir()
        shutil.copy(cfg, dst / cfg.parent.name)
    saved = read_comparison(dst)
    meta, runs = plan("3d-block-paperbase", dst, preset="long", seeds=[0], device="auto", costs=saved["costs"], existing="add")
    assert [r.name for r in runs] == [r["run"] for r in saved["runs"]]


# --------------------------------------------------------------------------- recipes


def test_recipes_refuse_other_architectures_and_add_them_when_asked(tmp_path):
    out = tmp_path / "rc"
    kw = dict(seconds=0.3, batch_size=20, spec="C3/4-M2-F16", train_size=200, val_size=50, test_size=50, isolate=False)
    recipe_comparison("2d-block", out, archs=["mixin"], **kw)
    before = _bytes(out)
    with pytest.raises(
        UserError, match=r"holds a recipe comparison of mixin \(seed 0\), not stack \(seed 0\); give another --out, or --add"
    ):
        recipe_comparison("2d-block", out, archs=["stack"], **kw)
    with pytest.raises(UserError, match=r"with other settings \(differs in batch_size\)"):
        recipe_comparison("2d-block", out, archs=["mixin"], **{**kw, "batch_size": 10})
    assert _bytes(out) == before
    report = recipe_comparison("2d-block", out, archs=["stack"], add=True, **kw).read_text()
    assert report.count("| paper | mixin | 0 |") == 1 and report.count("| paper | stack | 0 |") == 1
    assert json.loads((out / "plan.json").read_text())["archs"] == ["mixin", "stack"]
    assert (out / "paper" / "mixin" / "2d-block-v1__mixin__0" / "summary.json").read_bytes() == before[
        "paper/mixin/2d-block-v1__mixin__0/summary.json"
    ]


# --------------------------------------------------------------------------- scaling


def test_scaling_refuses_a_folder_of_another_study(tmp_path, monkeypatch):
    use_tiny_timed_preset(monkeypatch)
    out = tmp_path / "s"
    kw = dict(budgets="0.1,0.2,0.8", preset="tiny-long", progress=False, isolate=False, threads=1)
    scaling("toy-lookup-v1", out, archs=["mixin"], **kw)
    before = _bytes(out)
    with pytest.raises(UserError, match=r"holds a scaling study of mixin at 0.1, 0.2, 0.8 CPU s \(seeds 0\), not mixin, baseline"):
        scaling("toy-lookup-v1", out, archs=["mixin", "baseline"], **kw)
    with pytest.raises(UserError, match="not mixin at 0.1, 0.2, 1.6 CPU s"):
        scaling("toy-lookup-v1", out, archs=["mixin"], **{**kw, "budgets": "0.1,0.2,1.6"})
    assert _bytes(out) == before


# --------------------------------------------------------------------------- tune


SMALL = {"train_size": 300, "val_size": 50, "test_size": 50, "eval_every": 10, "eval_subset": 50, "smooth": 2}


@pytest.mark.studies
def test_two_studies_in_one_folder_keep_their_trials_and_reports_apart(tmp_path):
    optuna = pytest.importorskip("optuna")
    from sidechannel.experiments.tune import tune

    out = tmp_path / "s"
    kw = dict(trials=2, steps=20, overrides=SMALL, progress=False, isolate=False, start_from="none")
    tune("toy-lookup", out, **kw)
    first = {k: v for k, v in _bytes(out).items() if k != "study.db"}  # the database holds both studies
    assert {"report.md", "best.json", "tune.json", "tune_trials.json", "trials/0000/run/summary.json"} <= set(first)
    second = tune("toy-lookup", out, study="second", seed=1, **kw)
    assert second == out / "studies" / "second" / "report.md" and "Tuning study `second`" in second.read_text()
    assert {k: v for k, v in _bytes(out).items() if k in first} == first  # not a byte of the first study changed
    home = out / "studies" / "second"
    assert json.loads((home / "tune.json").read_text())["seed"] == 1 and (home / "best.json").exists()
    for name in ("toy-lookup-v1", "second"):
        trials = optuna.load_study(study_name=name, storage=f"sqlite:///{out / 'study.db'}").trials
        assert [t.state.name for t in trials] == ["COMPLETE", "COMPLETE"]
    assert len(list(home.glob("trials/*/run/summary.json"))) == 2
    # The same study with another seed is refused; each study run again resumes (nothing to do).
    with pytest.raises(UserError, match="study 'second' was started with another"):
        tune("toy-lookup", out, study="second", seed=2, **kw)
    assert tune("toy-lookup", out, **kw) == out / "report.md"
    assert tune("toy-lookup", out, study="second", seed=1, **kw) == second


def test_an_in_memory_storage_is_refused_in_one_line(tmp_path, monkeypatch, capsys):
    pytest.importorskip("optuna")
    monkeypatch.chdir(tmp_path)
    for url in ("sqlite://", "sqlite:///:memory:"):
        res = in_process(monkeypatch, capsys, "tune", "--problem", "toy-lookup", "--trials", "1", "--storage", url, "--out", "s")
        assert "an in-memory database lives in one process" in one_line_error(res)
    assert not (tmp_path / "s").exists()


def test_the_commands_add_flag_reaches_the_library(tmp_path, monkeypatch):
    """--add on compare and reproduce (recipes': test_recipes_refuse...) is the library's `add`."""
    from typer.testing import CliRunner

    from sidechannel.cli import app

    seen = {}

    def record(name):
        def fake(*args, **kw):
            seen[name] = kw["add"]
            path = tmp_path / f"{name}.md"
            path.write_text("")
            return path

        return fake

    monkeypatch.setattr(compare_module, "compare", record("compare"))
    monkeypatch.setattr(reproduce_module, "reproduce", record("reproduce"))
    monkeypatch.chdir(tmp_path)
    runner = CliRunner()
    assert runner.invoke(app, ["compare", "toy-lookup", "--add", "--no-progress"]).exit_code == 0
    assert runner.invoke(app, ["reproduce", "--problems", "toy-lookup", "--no-progress"]).exit_code == 0
    assert seen == {"compare": True, "reproduce": False}


# --------------------------------------------------------------------------- one command's folder, one process at a time


def _made(tmp_path: Path) -> dict[str, Path]:
    """A folder of each kind, as its command leaves it before its first run finishes (the
    marker files it writes first; no training)."""
    folders = {kind: tmp_path / kind for kind in ("comparison", "tune", "recipes", "scaling", "reproduction")}
    for folder in folders.values():
        folder.mkdir()
    (folders["comparison"] / "compare.json").write_text('{"problem": "toy-lookup-v1"}')
    (folders["tune"] / "tune.json").write_text("{}")
    (folders["recipes"] / "plan.json").write_text("{}")
    (folders["scaling"] / "cpu60").mkdir()
    (folders["scaling"] / "cpu60" / "compare.json").write_text('{"problem": "toy-lookup-v1"}')
    (folders["reproduction"] / "toy-lookup-v1").mkdir()
    (folders["reproduction"] / "toy-lookup-v1" / "compare.json").write_text('{"problem": "toy-lookup-v1"}')
    return folders


def test_a_command_refuses_the_folder_of_another_command(tmp_path, monkeypatch, capsys):
    """compare into a tune folder, tune into a comparison folder, recipes into a comparison
    folder, scaling into either, reproduce into a comparison: one line naming what the
    folder holds, before any work, no byte of the folder changed."""
    pytest.importorskip("optuna")
    folders = _made(tmp_path)
    commands = {
        "compare": ["compare", "toy-lookup", "--arch", "mixin", "--steps", "5", "--no-progress"],
        "tune": ["tune", "--problem", "toy-lookup", "--trials", "1", "--steps", "5", "--no-progress"],
        "recipes": ["recipes", "toy-lookup", "--arch", "mixin", "--seconds", "1"],
        "scaling": ["scaling", "toy-lookup", "--arch", "mixin", "--budgets", "1,4,16"],
        "reproduce": ["reproduce", "--problems", "toy-lookup", "--steps", "5", "--no-progress"],
    }
    for command, kind, what in [
        ("compare", "tune", "a tune study (made by `sidechannel tune`)"),
        ("compare", "recipes", "a recipe comparison (made by `sidechannel recipes`)"),
        ("tune", "comparison", "a comparison (made by `sidechannel compare`)"),
        ("recipes", "comparison", "a comparison"),
        ("scaling", "comparison", "a comparison"),
        ("scaling", "tune", "a tune study"),
        ("reproduce", "comparison", "a comparison"),
        ("compare", "reproduction", "a reproduction"),
        ("compare", "scaling", "a scaling study"),
    ]:
        before = _bytes(folders[kind])
        message = one_line_error(in_process(monkeypatch, capsys, *commands[command], "--out", folders[kind]))
        assert f"--out {folders[kind]} holds {what}" in message, (command, kind, message)
        assert _bytes(folders[kind]) == before, (command, kind)


def _hold_lock(folder: Path) -> subprocess.Popen:
    """A second process holding `folder`'s writer's lock (as a running command does) until
    its stdin closes; returned once it holds it."""
    code = (
        "import sys; from sidechannel.fsio import folder_lock\n"
        f"with folder_lock({str(folder)!r}):\n    print('held', flush=True); sys.stdin.read()"
    )
    proc = subprocess.Popen([sys.executable, "-c", code], env=fresh_env(), stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "held"
    return proc


@pytest.mark.parametrize("command", ["reproduce", "recipes", "compare"])
def test_a_second_process_on_a_folder_in_use_is_refused_naming_it(tmp_path, monkeypatch, capsys, command):
    """reproduce, recipes and compare hold their folder (and reproduce its problem folders)
    while they run: another process on it is refused in one line naming the holder's
    process id, and changes nothing."""
    out = tmp_path / "out"
    held = out / "toy-lookup-v1" if command == "reproduce" else out  # reproduce: one of its problem folders
    args = {
        "reproduce": ["reproduce", "--problems", "toy-lookup", "--steps", "5", "--no-progress"],
        "recipes": ["recipes", "toy-lookup", "--arch", "mixin", "--seconds", "1"],
        "compare": ["compare", "toy-lookup", "--arch", "mixin", "--steps", "5", "--no-progress"],
    }[command]
    holder = _hold_lock(held)
    try:
        before = _bytes(out)
        message = one_line_error(in_process(monkeypatch, capsys, *args, "--out", out))
        assert f"{held} is in use by process {holder.pid} " in message, message
        # Nothing changed: the holder's lock names it as it wrote it, and the lock file that reproduce
        # made in its own folder before it met the held one is gone again.
        assert _bytes(out) == before and before[str(held.relative_to(out) / ".lock")] == f"{holder.pid}\n".encode()
    finally:
        holder.stdin.close()
        holder.wait(30)


def test_a_comparison_started_from_python_continues_from_the_command_line(tmp_path, monkeypatch, capsys):
    """`compare(overrides={"steps": 20, "time_limit": None, ...})` and `--steps 20` plan the
    same runs (checkpoint_every follows the steps in both): the command line resumes the
    folder Python started, retraining nothing."""
    out = tmp_path / "c"
    sizes = {"train_size": 200, "val_size": 50, "test_size": 50, "eval_subset": 50}
    compare(
        "toy-lookup-v1",
        out,
        archs=["mixin"],
        overrides={"steps": 20, **sizes, "time_limit": None},
        progress=False,
        isolate=False,
        device="cpu",
    )
    run = out / "toy-lookup-v1__mixin__0"
    summary = (run / "summary.json").read_bytes()
    flags = [x for k, v in sizes.items() for x in (f"--{k.replace('_', '-')}", str(v))]
    monkeypatch.setattr(compare_module, "compare", lambda *a, **kw: compare(*a, **{**kw, "isolate": False}))
    result = in_process(
        monkeypatch,
        capsys,
        "compare",
        "toy-lookup",
        "--arch",
        "mixin",
        "--steps",
        "20",
        *flags,
        "--device",
        "cpu",
        "--no-progress",
        "--out",
        out,
    )
    assert result.returncode == 0, result.stderr[-2000:]
    assert "reused" in result.stderr and (run / "summary.json").read_bytes() == summary
    assert read_comparison(out)["config"]["checkpoint_every"] == 50  # the quick preset's eval_every: max(50, 20 // 10)
