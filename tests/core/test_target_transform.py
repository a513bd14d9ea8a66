"""Regression targets through `target_transform` and the `loss` choice: the maps against
hand values, their inverse, and the Huber loss against its formula. The trainer's and the
Predictor's use of them is in deploy/test_predict.py and deploy/test_export.py."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from sidechannel.normalize import LOG_SPAN, network_to_target, target_to_network
from sidechannel.tasks import REGRESSION

LOW, SCALE = 10.0, 4000.0  # a target range [10, 4010]


@pytest.mark.parametrize(
    ("transform", "u", "z"),
    [
        ("linear", 0.25, 0.25),
        ("sqrt", 0.25, 0.5),
        ("sqrt", 0.01, 0.1),
        ("log", 1 / LOG_SPAN, math.log(2) / math.log(1 + LOG_SPAN)),
        ("log", 1.0, 1.0),
        ("log", 0.0, 0.0),
    ],
)
def test_each_transform_maps_a_target_as_its_formula_says(transform, u, z):
    t = torch.tensor([LOW + u * SCALE], dtype=torch.float64)
    assert target_to_network(t, LOW, SCALE, transform).item() == pytest.approx(z, rel=1e-6, abs=1e-7)


@pytest.mark.parametrize("transform", ["linear", "sqrt", "log"])
def test_the_inverse_gives_the_target_back_and_the_order_is_kept(transform):
    t = torch.from_numpy(np.concatenate([[LOW], np.geomspace(LOW + 0.5, LOW + SCALE, 200)])).float()
    z = target_to_network(t, LOW, SCALE, transform)
    assert z[0].item() == 0.0 and z[-1].item() == pytest.approx(1.0, abs=1e-6)
    assert torch.all(z[1:] > z[:-1])
    np.testing.assert_allclose(network_to_target(z, LOW, SCALE, transform).numpy(), t.numpy(), rtol=1e-4, atol=1e-3)


@pytest.mark.parametrize("transform", ["sqrt", "log"])
def test_an_output_below_zero_predicts_the_low_end(transform):
    assert network_to_target(torch.tensor([-0.3]), LOW, SCALE, transform).item() == LOW


def test_huber_is_quadratic_inside_delta_and_linear_beyond():
    out, target = torch.tensor([[0.0], [0.0], [0.5]]), torch.tensor([[0.02], [0.3], [0.5]])
    delta = 0.05
    by_hand = [0.5 * 0.02**2, delta * (0.3 - 0.5 * delta), 0.0]
    assert REGRESSION.loss("huber", delta)(out, target).item() == pytest.approx(np.mean(by_hand), rel=1e-6)
    assert REGRESSION.loss()(out, target).item() == pytest.approx(np.mean([0.02**2, 0.3**2, 0.0]), rel=1e-6)
