"""`sidechannel export`: for every registered architecture, onnxruntime's and TorchScript's
outputs on fresh examples equal the Predictor's (fp32, 1e-5); an architecture whose graph
fixes the batch size is refused by name, and nothing is left at the output path."""

from __future__ import annotations

import os
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import toy_problem  # noqa: F401  (registers the toy problems)

from sidechannel import Predictor
from sidechannel.config import TrainConfig
from sidechannel.errors import UserError
from sidechannel.export import export_run, run_onnx, run_torchscript
from sidechannel.models import list_models
from sidechannel.train import train

TINY = TrainConfig(
    problem="toy-lookup-v1",
    arch="mixin",
    train_size=200,
    test_size=50,
    batch_size=16,
    steps=4,
    eval_every=4,
    eval_subset=50,
    smooth=1,
    device="cpu",
)
SMALL = {"activation": ":hidden=16", "hybrid": ":hidden=16", "kernel": ":hidden=8"}


def _run(tmp_path: Path, arch: str, problem: str = "toy-lookup-v1") -> Path:
    run = tmp_path / "run"
    train(replace(TINY, problem=problem, arch=arch), run, progress=False)
    return run


def _fresh(predictor: Predictor, n: int = 9):
    batch = predictor.problem.generate(n, np.random.default_rng(123))
    return batch.main, batch.side


@pytest.mark.parametrize("arch", list_models())
def test_exported_files_equal_the_predictor(tmp_path, arch):
    run = _run(tmp_path, arch + SMALL.get(arch, ""))
    predictor = Predictor.from_run(run, device="cpu")
    main, side = _fresh(predictor)
    want = predictor.outputs(main, side)
    # optimize=False: the exporter's graph optimizer costs seconds and is tested once below.
    onnx_file = export_run(run, "onnx", tmp_path / "m.onnx", optimize=False)
    ts_file = export_run(run, "torchscript", tmp_path / "m.pt")
    np.testing.assert_allclose(run_onnx(onnx_file, main, side), want, rtol=0, atol=1e-5)
    np.testing.assert_allclose(run_torchscript(ts_file, main, side), want, rtol=0, atol=1e-5)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.onnx", "m.pt", "run"]  # one file each, no side files


def test_strided_padded_normalized_layers_export(tmp_path):
    # Batch norm exports on its running statistics; the kernel's bmm gathers its own
    # strided, padded windows, and its traced graph must still take any batch size.
    run = tmp_path / "run"
    train(replace(TINY, arch="kernel:hidden=8", spec="C3/4s2pn-C2/4n-F16"), run, progress=False)
    predictor = Predictor.from_run(run, device="cpu")
    main, side = _fresh(predictor)
    want = predictor.outputs(main, side)
    np.testing.assert_allclose(run_onnx(export_run(run, "onnx", tmp_path / "m.onnx", optimize=False), main, side), want, rtol=0, atol=1e-5)
    np.testing.assert_allclose(run_torchscript(export_run(run, "torchscript", tmp_path / "m.pt"), main, side), want, rtol=0, atol=1e-5)


def test_regression_export_gives_values_in_problem_units(tmp_path):
    run = _run(tmp_path, "stack", problem="toy-distance-v1")
    predictor = Predictor.from_run(run, device="cpu")
    main, side = _fresh(predictor)
    want = predictor(main, side).value
    got = run_onnx(export_run(run, "onnx", tmp_path / "m.onnx"), main, side)  # optimized graph
    assert got.shape == (9,)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-5)
    np.testing.assert_allclose(run_torchscript(export_run(run, "torchscript", tmp_path / "m.pt"), main, side), want, rtol=0, atol=1e-5)


def test_an_architecture_that_fixes_the_batch_is_refused_by_name(tmp_path):
    run = _run(tmp_path, "kernel:hidden=8,impl=loop")  # one convolution per example: the trace unrolls the batch
    for fmt, name in (("onnx", "m.onnx"), ("torchscript", "m.pt")):
        with pytest.raises(UserError, match=f"architecture 'kernel:hidden=8,impl=loop' cannot be exported to {fmt}"):
            export_run(run, fmt, tmp_path / name, optimize=False)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]


def test_grouped_kernel_is_refused_too(tmp_path):
    run = _run(tmp_path, "kernel:hidden=8,impl=grouped")  # groups = the traced batch size
    with pytest.raises(UserError, match="architecture 'kernel:hidden=8,impl=grouped' cannot be exported to torchscript"):
        export_run(run, "torchscript", tmp_path / "m.pt")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]


def test_cli_unknown_format_is_one_line(tmp_path):
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).parents[1] / "src") + os.pathsep + os.environ.get("PYTHONPATH", "")}
    result = subprocess.run(
        [sys.executable, "-m", "sidechannel", "export", str(tmp_path), "--format", "tflite", "--out", "m.x"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
    )
    assert result.returncode == 2
    assert result.stderr == "error: unknown export format 'tflite'; choose one of onnx, torchscript\n"
    assert not (tmp_path / "m.x").exists()
