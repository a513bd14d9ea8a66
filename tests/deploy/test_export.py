"""`sidechannel export`: for every registered architecture, trained a few steps, onnxruntime's
and TorchScript's outputs on fresh examples equal the Predictor's (fp32, 1e-5), the kernel's
for every `impl`; an architecture whose graph fixes the batch size is refused by name, and
nothing is left at the output path. Every export starts as in a fresh `sidechannel export` process, where the export
is the models' first forward: a cache filled while the exporter traced once broke the
Predictor after it (issue 21). ONNX costs seconds per architecture: the default run exports
two (FAST_ONNX), `-m slow` all of them."""

from __future__ import annotations

import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from runners import fresh_process, in_process
from toy_problem import tiny_config  # also registers the toy problems

from sidechannel import Predictor
from sidechannel.deploy.export import export_run, run_onnx, run_torchscript
from sidechannel.errors import UserError
from sidechannel.models import list_models
from sidechannel.models.kernel import ModulatedConv
from sidechannel.train import train

TINY = tiny_config()
SMALL = {"activation": ":hidden=16", "hybrid": ":hidden=16", "kernel": ":hidden=8"}
FAST_ONNX = ("kernel", "activation")  # the per-example convolutions, and the paper's lead architecture


def _run(tmp_path: Path, arch: str, problem: str = "toy-lookup-v1", **fields) -> Path:
    run = tmp_path / "run"
    train(replace(TINY, problem=problem, arch=arch, **fields), run, progress=False)
    return run


def _fresh(predictor: Predictor, n: int = 9):
    batch = predictor.problem.generate(n, np.random.default_rng(123))
    return batch.main, batch.side


def _as_in_a_fresh_process() -> None:
    """Empty the models' caches, which training in this process has filled: `sidechannel
    export` runs in a process whose first forward is the export."""
    for name, module in list(sys.modules.items()):
        if name.startswith("sidechannel.models"):
            for obj in vars(module).values():
                if callable(getattr(obj, "cache_clear", None)):
                    obj.cache_clear()


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """arch -> a run of it trained a few steps (each trained once, for both formats)."""
    runs: dict[str, Path] = {}

    def get(arch: str) -> Path:
        if arch not in runs:
            runs[arch] = _run(tmp_path_factory.mktemp(arch), arch + SMALL.get(arch, ""))
        return runs[arch]

    return get


@pytest.mark.parametrize("arch", [a if a in FAST_ONNX else pytest.param(a, marks=pytest.mark.slow) for a in list_models()])
def test_onnx_file_of_a_trained_run_equals_the_predictor(tmp_path, trained, arch):
    run = trained(arch)
    _as_in_a_fresh_process()
    # optimize=False: the exporter's graph optimizer costs seconds and is tested once below.
    onnx_file = export_run(run, "onnx", tmp_path / "m.onnx", optimize=False)
    predictor = Predictor.from_run(run, device="cpu")
    main, side = _fresh(predictor)
    np.testing.assert_allclose(run_onnx(onnx_file, main, side), predictor.outputs(main, side), rtol=0, atol=1e-5)
    assert [p.name for p in tmp_path.iterdir()] == ["m.onnx"]  # one file, no side files


@pytest.mark.parametrize("arch", list_models())
def test_torchscript_file_of_a_trained_run_equals_the_predictor(tmp_path, trained, arch):
    run = trained(arch)
    _as_in_a_fresh_process()
    ts_file = export_run(run, "torchscript", tmp_path / "m.pt")
    predictor = Predictor.from_run(run, device="cpu")
    main, side = _fresh(predictor)
    np.testing.assert_allclose(run_torchscript(ts_file, main, side), predictor.outputs(main, side), rtol=0, atol=1e-5)
    assert [p.name for p in tmp_path.iterdir()] == ["m.pt"]


def test_options_that_change_the_forward_export(tmp_path):
    # The point map's learned heights and its side channel in the head (`mix`) take another
    # branch of its forward than the defaults the registry-wide test above trains.
    run = _run(tmp_path, "activation-points:points=4,heights=1,mix=1")
    _as_in_a_fresh_process()
    predictor = Predictor.from_run(run, device="cpu")
    main, side = _fresh(predictor)
    ts_file = export_run(run, "torchscript", tmp_path / "m.pt")
    np.testing.assert_allclose(run_torchscript(ts_file, main, side), predictor.outputs(main, side), rtol=0, atol=1e-5)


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


@pytest.mark.parametrize("transform", ["linear", "log"])
def test_regression_export_gives_values_in_problem_units(tmp_path, transform):
    run = _run(tmp_path, "stack", problem="toy-distance-v1", target_transform=transform)
    predictor = Predictor.from_run(run, device="cpu")
    main, side = _fresh(predictor)
    want = predictor(main, side).value
    got = run_onnx(export_run(run, "onnx", tmp_path / "m.onnx"), main, side)  # optimized graph
    assert got.shape == (9,)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-5)
    np.testing.assert_allclose(run_torchscript(export_run(run, "torchscript", tmp_path / "m.pt"), main, side), want, rtol=0, atol=1e-5)


@pytest.mark.parametrize("impl", ["loop", "grouped"])
def test_a_kernel_of_every_impl_exports_and_equals_its_own_eager_form(tmp_path, impl):
    # The trace runs bmm; the Predictor runs the run's own impl (one convolution per
    # example, or one grouped convolution), an independent computation of the same function.
    run = _run(tmp_path, f"kernel:hidden=8,impl={impl}")
    predictor = Predictor.from_run(run, device="cpu")
    main, side = _fresh(predictor)
    got = run_torchscript(export_run(run, "torchscript", tmp_path / "m.pt"), main, side)
    np.testing.assert_allclose(got, predictor.outputs(main, side), rtol=0, atol=1e-5)
    if impl == "loop":
        np.testing.assert_allclose(
            run_onnx(export_run(run, "onnx", tmp_path / "m.onnx", optimize=False), main, side), got, rtol=0, atol=1e-5
        )


def test_an_architecture_whose_trace_fixes_the_batch_is_refused_by_name(tmp_path, monkeypatch):
    run = _run(tmp_path, "kernel:hidden=8,impl=loop")
    # A kernel that loops over the examples in its trace too: the graph unrolls the traced batch.
    monkeypatch.setattr(ModulatedConv, "resolve_impl", lambda self, x: "loop")
    for fmt, name in (("onnx", "m.onnx"), ("torchscript", "m.pt")):
        with pytest.raises(UserError, match=f"architecture 'kernel:hidden=8,impl=loop' cannot be exported to {fmt}"):
            export_run(run, fmt, tmp_path / name, optimize=False)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]


def test_cli_unknown_format_is_one_line(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    result = in_process(monkeypatch, capsys, "export", tmp_path, "--format", "tflite", "--out", "m.x")
    assert result.returncode == 2
    assert result.stderr == "error: unknown export format 'tflite'; choose one of onnx, torchscript\n"
    assert not (tmp_path / "m.x").exists()


@pytest.mark.slow
def test_cli_exports_a_default_kernel_run_to_onnx(tmp_path):
    """The issue's report, end to end: `export --format onnx` of a default `kernel` run in
    its own process (the export is the first forward there), optimized graph."""
    run = _run(tmp_path, "kernel", problem="2d-block-v1")  # a registered problem: the command's process has no toy ones
    result = fresh_process("export", run, "--format", "onnx", "--out", "m.onnx", cwd=tmp_path)
    assert result.returncode == 0, result.stderr[-2000:]
    assert result.stdout.startswith("wrote m.onnx (") and "checked against the Predictor to 1e-5" in result.stdout
    predictor = Predictor.from_run(run, device="cpu")
    main, side = _fresh(predictor)
    np.testing.assert_allclose(run_onnx(tmp_path / "m.onnx", main, side), predictor.outputs(main, side), rtol=0, atol=1e-5)
