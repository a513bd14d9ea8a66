"""How an error and its spread over seeds are written (Table II's cells): the spread to the
decimals of the error beside it, checked against hand-written strings."""

from __future__ import annotations

import pytest

from sidechannel.experiments.report import fmt_mean_std
from sidechannel.tasks import CLASSIFICATION, REGRESSION


@pytest.mark.parametrize(
    ("mean", "std", "written"),
    [
        (0.94, 0.0784, "0.94 ± 0.078"),  # the mean to 3 significant digits (0.940), the spread to its 3 decimals
        (175.5, 12.34, "176 ± 12"),
        (11.2, 0.91, "11.2 ± 0.9"),
        (0.0123, 0.00456, "0.0123 ± 0.0046"),
        (2346.0, 56.7, "2.35e+03 ± 57"),  # no decimals past the units
        (0.0, 0.125, "0 ± 0.125"),  # no decimals to match: the spread as an error is written
    ],
)
def test_a_regression_spread_has_its_means_decimals(mean, std, written):
    assert fmt_mean_std(mean, std, REGRESSION) == written


def test_a_classification_spread_is_a_rate_like_its_mean():
    assert fmt_mean_std(0.018, 0.0021, CLASSIFICATION) == "1.8% ± 0.2%"
    assert fmt_mean_std(0.018, None, CLASSIFICATION) == "1.8%"
    assert fmt_mean_std(None, 0.1, CLASSIFICATION) == "-"
