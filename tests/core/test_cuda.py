"""Training and prediction on a CUDA device, in each precision (run where a GPU is at hand,
e.g. by `make gpu-check`; skipped elsewhere): the trainer's autocast and gradient scaler on
the device, and a CUDA-trained run predicting the same on the GPU as on the CPU."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import toy_problem  # noqa: F401  (registers the toy problems)

from sidechannel.config import TrainConfig
from sidechannel.deploy.predict import Predictor
from sidechannel.problems import get_problem
from sidechannel.runs import read_metrics
from sidechannel.train import train

pytestmark = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")

TINY = dict(problem="toy-lookup-v1", arch="mixin", steps=60, batch_size=32, train_size=800, val_size=200, test_size=200)
TINY.update(eval_every=20, eval_subset=100, checkpoint_every=30, device="cuda")


@pytest.mark.parametrize("precision", ["fp32", "bf16", "fp16"])
def test_cuda_training_in_each_precision_learns_with_finite_losses(tmp_path, precision):
    summary = train(TrainConfig(**TINY, precision=precision), tmp_path / "run", progress=False)
    assert summary["device"].startswith("cuda") and summary["precision"] == precision
    losses = [row["loss"] for row in read_metrics(tmp_path / "run")]
    assert losses and all(math.isfinite(v) for v in losses)
    assert losses[-1] < losses[0]  # it learns: the loss falls from the first evaluation to the last


def test_cuda_trained_run_predicts_the_same_on_the_gpu_and_the_cpu(tmp_path):
    train(TrainConfig(**TINY, precision="fp32"), tmp_path / "run", progress=False)
    problem = get_problem("toy-lookup-v1")
    batch = problem.generate(300, np.random.default_rng(7))
    gpu = Predictor.from_run(tmp_path / "run", device="cuda").outputs(batch.main, batch.side)
    cpu = Predictor.from_run(tmp_path / "run", device="cpu").outputs(batch.main, batch.side)
    np.testing.assert_allclose(gpu, cpu, atol=1e-4)
