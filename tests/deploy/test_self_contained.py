"""Runs that can be used anywhere, and checkpoints that cannot be edited (issue 21, items
2 and 3): a run trained on a dataset file keeps the problem description and the file's
fingerprint, so predict, evaluate, export and plan work after the file is gone and from
another folder, and a command that reads the file again refuses a replaced one; a
checkpoint without its checksum, or whose (re-signed) config does not build its
weights, is one line."""

from __future__ import annotations

import hashlib
import json
from dataclasses import replace
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
from toy_problem import tiny_config  # also registers the toy problems
from typer.testing import CliRunner

from sidechannel import Predictor, checkpoints
from sidechannel.cli import app
from sidechannel.data import import_arrays, write_dataset
from sidechannel.deploy.export import export_run, run_torchscript
from sidechannel.errors import UserError
from sidechannel.experiments.plots import plot_maps
from sidechannel.problems import get_problem
from sidechannel.runs import load_checkpoint
from sidechannel.train import evaluate_test, train

CFG = tiny_config(problem="toy", checkpoint_every=2, precision="fp32")  # trains on a file: train_size is not read
SIDE_RANGE = ["0,1", "-3,5"]


def _arrays(n: int, seed: int):
    """6x6 grids of density p ~ U(0.2, 0.8), side (threshold t, unused u); label: fuller than t."""
    rng = np.random.default_rng(seed)
    main = rng.random((n, 6, 6)) < rng.uniform(0.2, 0.8, (n, 1, 1))
    side = np.stack([rng.uniform(0.2, 0.8, n), rng.uniform(-3, 5, n)], 1).astype(np.float32)
    return main, side, (main.reshape(n, -1).mean(1) > side[:, 0]).astype(np.int64)


def _import(path: Path, main, side, target) -> Path:
    import_arrays(path, main, side, target, name="toy", task="classification", classes=2, side_range=SIDE_RANGE)
    return path


def _invoke(*args: str) -> str:
    result = CliRunner().invoke(app, list(args))
    assert result.exit_code == 0, (result.output, result.exception)
    return result.output


# --- a run on a dataset file needs it for nothing ----------------------------------------


def test_a_run_on_an_imported_file_is_used_after_the_file_is_gone(tmp_path, monkeypatch):
    home, elsewhere = tmp_path / "home", tmp_path / "elsewhere"
    home.mkdir(), elsewhere.mkdir()
    main, side, target = _arrays(300, 0)
    data = _import(home / "toy.h5", main, side, target)
    monkeypatch.chdir(home)
    run = tmp_path / "run"
    train(replace(CFG, data="toy.h5"), run, progress=False)  # a relative path, as typed

    source = json.loads((run / "source.json").read_text())
    raw = data.read_bytes()
    assert source["data"] == {"path": str(data.resolve()), "bytes": len(raw), "sha256": hashlib.sha256(raw).hexdigest()}
    assert source["test_data"] is None
    with h5py.File(data, "r") as f:
        assert source["problem"] == json.loads(f.attrs["problem"])  # the file's own description
    assert load_checkpoint(run / "checkpoint.pt")["source"] == source

    data.unlink()
    monkeypatch.chdir(elsewhere)
    # The trainer's own predictions on its held-out rows (the file's last 50) are what the
    # run gives without the file.
    stored = np.load(run / "predictions.npz")
    np.testing.assert_array_equal(stored["target"], target[-50:])
    predictor = Predictor.from_run(run, device="cpu")
    np.testing.assert_array_equal(predictor(main[-50:], side[-50:]).value, stored["prediction"])

    _import(elsewhere / "held.h5", main[-50:], side[-50:], target[-50:])  # those rows, as a user's new file
    wrong = float(np.mean(stored["prediction"] != target[-50:]))
    assert f"{100 * wrong:.2f}%" in _invoke("evaluate", str(run), "--data", "held.h5", "--device", "cpu")
    _invoke("predict", str(run), "--data", "held.h5", "--out", "preds.h5", "--device", "cpu")
    with h5py.File(elsewhere / "preds.h5", "r") as f:
        np.testing.assert_array_equal(f["prediction"][:], stored["prediction"])
    model = export_run(run, "torchscript", elsewhere / "m.pt")  # checked on inputs in the problem's ranges: no generator needed
    np.testing.assert_allclose(run_torchscript(model, main[:7], side[:7]), predictor.outputs(main[:7], side[:7]), rtol=0, atol=1e-5)


def test_plan_of_a_run_on_a_generated_file_needs_no_file(tmp_path, monkeypatch):
    data = tmp_path / "block.h5"
    write_dataset(data, get_problem("2d-block-v1"), 250, 0, workers=1, progress=False)
    cfg = replace(CFG, problem="2d-block-v1", spec="C3/4-M2-F8", data=str(data))
    train(cfg, tmp_path / "run", progress=False)
    source = json.loads((tmp_path / "run" / "source.json").read_text())
    assert source["problem"] is None and source["data"]["sha256"] == hashlib.sha256(data.read_bytes()).hexdigest()
    data.unlink()
    monkeypatch.chdir(tmp_path)
    out = _invoke("plan", "run", "--scenes", "2", "--nodes", "10", "--rounds", "1", "--picture", "p.png", "--json", "p.json")
    assert "Lazy PRM on 2 2D Block scenes" in out
    assert json.loads((tmp_path / "p.json").read_text())["problem"] == "2d-block-v1"


def test_a_replaced_data_file_is_refused_where_the_file_is_read_again(tmp_path):
    main, side, target = _arrays(300, 0)
    data = _import(tmp_path / "toy.h5", main, side, target)
    original = data.read_bytes()
    cfg = replace(CFG, arch="activation:hidden=8", data=str(data))
    run = tmp_path / "run"
    train(cfg, run, progress=False, test=False)  # the test rows are read later, as tune does

    _import(data, *_arrays(300, 1))  # same name, other rows
    was, now = hashlib.sha256(original).hexdigest(), hashlib.sha256(data.read_bytes()).hexdigest()
    assert was != now
    message = (
        f"{data} is not the file the run in {run} was trained on: its sha256 {now[:16]}... differs from the recorded "
        f"{was[:16]}... of {data.resolve()} ({len(original):,} bytes); give that file"
    )
    for reads_again in (lambda: evaluate_test(run), lambda: train(cfg, run, resume=True, progress=False)):
        with pytest.raises(UserError) as err:
            reads_again()
        assert str(err.value) == message
    with pytest.raises(UserError, match=r"is not the file the run in .* was trained on"):
        plot_maps(run, tmp_path / "maps.png", n=2)
    assert json.loads((run / "summary.json").read_text())["test_error"] is None  # nothing was evaluated

    data.write_bytes(original)  # the original file back: all three read it
    summary = evaluate_test(run)
    np.testing.assert_array_equal(np.load(run / "predictions.npz")["target"], target[-50:])
    assert summary["test_error"] == pytest.approx(np.mean(np.load(run / "predictions.npz")["prediction"] != target[-50:]))
    plot_maps(run, tmp_path / "maps.png", n=2)
    assert (tmp_path / "maps.png").read_bytes()[:4] == b"\x89PNG"


# --- checkpoints that were edited ---------------------------------------------------------


def test_a_checkpoint_whose_checksum_was_removed_is_refused(tmp_path):
    path = tmp_path / "checkpoint.pt"
    weight = torch.full((8,), 1.5)
    checkpoints.save(path, {"model": {"w": weight}, "step": 1})
    checkpoints.save(path, {"model": {"w": weight}, "step": 2})
    state = torch.load(path, weights_only=True)
    del state["sha256"]
    state["model"]["w"] = weight * 100  # edited weights, with nothing left to check them against
    torch.save(state, path)
    with pytest.raises(UserError) as err:
        load_checkpoint(path)
    assert str(err.value) == (
        f"{path} has no sha256 checksum entry, so its contents cannot be verified; refused as a corrupted one is; "
        f"the last good checkpoint is {tmp_path / 'checkpoint.prev.pt'} (step 1): copy it over checkpoint.pt to resume from there"
    )


TOY = replace(CFG, problem="toy-lookup-v1", train_size=200, spec="C3/4-F16")  # mixin: conv (4, 1, 3, 3), fc (16, 66), (2, 16)


@pytest.mark.parametrize(
    "change, message",
    [
        (
            {"spec": "C3/8-F16"},
            "conv.blocks.0.conv.weight is (8, 1, 3, 3) in the mixin network C3/8-F16 on toy-lookup-v1 that its config builds, (4, 1, 3, 3) in the checkpoint",
        ),
        (
            {"problem": "toy-distance-v1"},
            "head.fc.2.weight is (1, 16) in the mixin network C3/4-F16 on toy-distance-v1 that its config builds, (2, 16) in the checkpoint",
        ),
        (
            {"arch": "stack"},
            "the stack network C3/4-F16 on toy-lookup-v1 that its config builds has a parameter after.blocks.0.conv.weight "
            "that the checkpoint lacks (and 3 more names differ)",
        ),
    ],
)
def test_a_resigned_config_that_does_not_build_the_weights_is_one_line(tmp_path, change, message):
    run = tmp_path / "run"
    train(TOY, run, progress=False)
    path = run / "checkpoint.pt"
    state = torch.load(path, weights_only=True)
    state.pop("sha256")
    state["config"].update(change)
    checkpoints.save(path, state)  # signed again: the checksum holds, the config lies
    expected = f"{path}: its weights do not fit its config: {message}"
    with pytest.raises(UserError) as err:
        Predictor.from_run(run, device="cpu")
    assert str(err.value) == expected
    with pytest.raises(UserError) as err:  # resuming with that config
        train(replace(TOY, **change), run, resume=True, progress=False)
    assert str(err.value) == expected
