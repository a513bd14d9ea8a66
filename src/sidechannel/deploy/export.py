"""Shipping a trained model outside Python: one ONNX or TorchScript file per run.

The file is the Predictor's `InferenceNet` (normalization inside), so it takes the inputs
in problem units and needs no sidechannel code to run:

    inputs   main   float32 (B, *grid)  occupancy, 0 free, 1 occupied; no channel axis
             side   float32 (B, d)      side channel as the problem states it
    output   probabilities  float32 (B, C)   classification
             value          float32 (B,)     regression

The batch size B is free. ONNX goes through `torch.onnx.export(dynamo=True)` (needs the
`onnx` extra: onnx, onnxscript, onnxruntime), TorchScript through `torch.jit.trace`.
Every file is checked before it is moved into place: run on fresh inputs at batch
sizes other than the one traced, it must give the Predictor's outputs (fp32, 1e-5). An
architecture whose graph cannot be exported, or whose traced graph fixes the batch size
(e.g. a per-example Python loop), fails that check and raises a UserError naming it;
nothing is left at the output path. (The kernel's `impl=loop` and `impl=grouped` export: a
traced kernel runs its `bmm` form, the same function, see sidechannel.models.kernel.) The file is written under the output policy
(sidechannel.fsio): into a temporary file, renamed over the output only once checked.
"""

from __future__ import annotations

import contextlib
import io
import logging
import re
import warnings
from pathlib import Path

import numpy as np
import torch

from sidechannel.deploy.predict import Predictor
from sidechannel.errors import UserError
from sidechannel.fsio import replacing
from sidechannel.outputs import check_output
from sidechannel.runs import run_inputs

FORMATS = ("onnx", "torchscript")
ATOL = 1e-5  # the fp32 agreement an exported file must reach


def output_name(predictor: Predictor) -> str:
    return "probabilities" if predictor.problem.task.classification else "value"


def _examples(predictor: Predictor, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """n inputs in the problem's ranges: cells occupied at random, side vectors uniform
    in the side range. Not the generator's examples: imported data has no generator,
    and the check needs only inputs the model is defined on."""
    rng = np.random.default_rng(seed)
    low, high = (np.asarray(a, dtype=np.float32) for a in predictor.problem.side_range())
    main = (rng.random((n, *predictor.problem.grid_shape)) < 0.5).astype(np.float32)
    side = (low + (high - low) * rng.random((n, len(low)))).astype(np.float32)
    return main, side


def _torch_inputs(main: np.ndarray, side: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
    return torch.from_numpy(main), torch.from_numpy(side)


def _write_onnx(predictor: Predictor, path: Path, optimize: bool) -> None:
    batch = torch.export.Dim("batch")
    example = _torch_inputs(*_examples(predictor, 2, 0))
    # The exporter reports its progress on stdout and warns about internals; a failure
    # still raises, and is reported as one line by the caller.
    log = logging.getLogger("torch.onnx")
    level = log.level
    log.setLevel(logging.ERROR)
    try:
        with contextlib.redirect_stdout(io.StringIO()), warnings.catch_warnings():
            warnings.simplefilter("ignore")
            torch.onnx.export(
                predictor.net,
                example,
                str(path),
                input_names=["main", "side"],
                output_names=[output_name(predictor)],
                dynamic_shapes=({0: batch}, {0: batch}),
                dynamo=True,
                optimize=optimize,
                external_data=False,
                verbose=False,
                report=False,
            )
    finally:
        log.setLevel(level)


def _write_torchscript(predictor: Predictor, path: Path, optimize: bool) -> None:
    example = _torch_inputs(*_examples(predictor, 2, 0))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        traced = torch.jit.trace(predictor.net, example, check_trace=False)
        torch.jit.save(traced, str(path))


def run_onnx(path: str | Path, main: np.ndarray, side: np.ndarray, *, threads: int | None = None) -> np.ndarray:
    """Run an exported ONNX file with onnxruntime on the CPU."""
    session = onnx_session(path, threads=threads)
    return session.run(None, {"main": main.astype(np.float32), "side": side.astype(np.float32)})[0]


def onnx_session(path: str | Path, *, threads: int | None = None):
    ort = _onnxruntime()
    options = ort.SessionOptions()
    if threads is not None:
        options.intra_op_num_threads = threads
        options.inter_op_num_threads = 1
    return ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])


def run_torchscript(path: str | Path, main: np.ndarray, side: np.ndarray) -> np.ndarray:
    """Run an exported TorchScript file on the CPU."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)  # TorchScript is deprecated, still the C++-loadable format
        module = torch.jit.load(str(path), map_location="cpu")
    with torch.no_grad():
        return module(*_torch_inputs(main.astype(np.float32), side.astype(np.float32))).numpy()


def _onnxruntime():
    try:
        import onnxruntime
    except ImportError:
        raise UserError("ONNX export needs the onnx extra: pip install 'sidechannel[onnx]'") from None
    return onnxruntime


def check_format(fmt: str) -> None:
    if fmt not in FORMATS:
        raise UserError(f"unknown export format {fmt!r}; choose one of {', '.join(FORMATS)}")
    if fmt == "onnx":
        _onnxruntime()
        try:
            import onnx  # noqa: F401
            import onnxscript  # noqa: F401
        except ImportError:
            raise UserError("ONNX export needs the onnx extra: pip install 'sidechannel[onnx]'") from None


def export_predictor(predictor: Predictor, fmt: str, out: str | Path, *, optimize: bool = True) -> Path:
    """Write `predictor` as one `fmt` file at `out`, checked against the Predictor.

    optimize: let the ONNX exporter fold and fuse the graph (slower to export, faster to
    run; the file is checked either way)."""
    check_format(fmt)
    out = check_output(out)
    if predictor.precision != "fp32":
        raise UserError(f"export writes fp32 files; load the run with precision fp32, not {predictor.precision}")
    arch = predictor.arch
    with replacing(out) as tmp:
        try:
            (_write_onnx if fmt == "onnx" else _write_torchscript)(predictor, tmp, optimize)
        except Exception as err:
            raise UserError(f"architecture {arch!r} cannot be exported to {fmt}: {_first_line(err)}") from None
        _verify(predictor, fmt, tmp)
    return out


def _first_line(err: Exception) -> str:
    """An exporter's error as one plain line (they print colour codes and pages of advice)."""
    text = re.sub(r"\x1b\[[0-9;]*m", "", str(err)).strip()
    line = text.splitlines()[0] if text else type(err).__name__
    return re.split(r"(?<=\.)\s", line)[0][:300]  # the first sentence


def _verify(predictor: Predictor, fmt: str, path: Path) -> None:
    """The file must reproduce the Predictor at batch sizes it was not traced at."""
    for n, seed in ((1, 1), (5, 2)):
        main, side = _examples(predictor, n, seed)
        want = predictor.outputs(main, side)
        try:
            got = run_onnx(path, main, side) if fmt == "onnx" else run_torchscript(path, main, side)
        except UserError:
            raise
        except Exception as err:
            raise UserError(
                f"architecture {predictor.arch!r} cannot be exported to {fmt}: the exported graph fails at batch size {n} "
                f"({_first_line(err)})"
            ) from None
        if got.shape != want.shape or not np.allclose(got, want, rtol=0, atol=ATOL):
            raise UserError(
                f"architecture {predictor.arch!r} cannot be exported to {fmt}: the exported graph does not reproduce the "
                f"model at batch size {n} (its trace depends on the batch it was traced with)"
            )


def export_run(run: str | Path, fmt: str, out: str | Path, *, optimize: bool = True) -> Path:
    """`sidechannel export`: the run folder's model as one file (see the module docstring)."""
    check_format(fmt)
    check_output(out, inputs=run_inputs(run))
    return export_predictor(Predictor.from_run(run, device="cpu", precision="fp32"), fmt, out, optimize=optimize)
