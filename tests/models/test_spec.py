"""The paper's layer notation: every Table I string parses and builds; malformed ones
are rejected with a message naming the bad token and the shape it met."""

from __future__ import annotations

import pytest
import torch

from sidechannel.errors import UserError
from sidechannel.models import build_model, list_models, parse_spec, resolve_spec
from sidechannel.models.spec import FC, Conv, Pool

# (spec, main shape, side dim) of each row of Table I.
TABLE_I = [
    ("C3/50-M2-C4/30-M2-F100-F100", (1, 20, 20), 4),
    ("C3/50-M2-C4/30-M2-F100-F100", (1, 20, 20, 20), 6),
    ("C15/50-M2-C14/30-M3-C5/20-M2-F100-F100", (1, 100, 100), 4),
    ("C7/50-M2-C6/50-M2-C4/50-M2-F1000-F100", (1, 100, 100), 4),
    ("C3/50-M2-C(2,2,3)/50-M2-C(3,3,2)/50-C3/50-F1000-F500", (1, 52, 52, 34), 1),
]


def test_parse_tokens():
    assert parse_spec("C3/50-M2-C(2,2,3)/30-F100") == [
        Conv((3,), 50, "C3/50"),
        Pool((2,), "M2"),
        Conv((2, 2, 3), 30, "C(2,2,3)/30"),
        FC(100, "F100"),
    ]


def test_shapes_by_hand():
    # 20 -C3-> 18 -M2-> 9 -C4-> 6 -M2-> 3, so the FC stage sees 30 * 3 * 3 = 270 features.
    r = resolve_spec("C3/50-M2-C4/30-M2-F100-F100", (1, 20, 20))
    assert r.shapes == [(1, 20, 20), (50, 18, 18), (50, 9, 9), (30, 6, 6), (30, 3, 3)]
    assert r.flat_features == 270 and r.fc == [100, 100]
    # Col Arm: 52x52x34 -> 50x50x32 -> 25x25x16 -> 24x24x14 -> 12x12x7 -> 10x10x6 -> 8x8x4.
    r = resolve_spec(TABLE_I[-1][0], (1, 52, 52, 34))
    assert r.shapes[-1] == (50, 8, 8, 4)
    assert r.pool_indices == [1, 3]


@pytest.mark.parametrize("spec,shape,d", TABLE_I)
def test_every_table_i_network_builds(spec, shape, d):
    for arch in list_models():
        options = {"activation": {"hidden": 8}, "hybrid": {"hidden": 8}, "kernel": {"hidden": 4}}.get(arch, {})
        model = build_model(arch, main_shape=shape, side_dim=d, out_dim=1, spec=spec, **options)
        assert model(torch.zeros(2, *shape), torch.zeros(2, d)).shape == (2, 1)


@pytest.mark.parametrize(
    "spec,shape,message",
    [
        ("C3/50-X2-F100", (1, 20, 20), r"bad layer token 'X2'"),
        ("C3-F100", (1, 20, 20), r"bad layer token 'C3'"),
        ("C3/50--F100", (1, 20, 20), r"bad layer token ''"),
        ("C3/0-F100", (1, 20, 20), r"'C3/0' .* has a zero size"),
        ("", (1, 20, 20), "empty layer spec"),
        ("C3/5-F10-C3/5", (1, 20, 20), r"'C3/5' .* comes after a fully connected layer"),
        ("C3/50-M2-C12/30", (1, 20, 20), r"kernel of 'C12/30' is larger than its input \(50, 9, 9\)"),
        ("C3/50-M20", (1, 20, 20), r"pool of 'M20' is larger than its input \(50, 18, 18\)"),
        ("C(2,2,3)/50-F10", (1, 20, 20), r"'C\(2,2,3\)/50' gives a 3-tuple but its input \(1, 20, 20\) has 2 spatial axes"),
        ("C3/5", (20, 20), r"main-channel shape \(20, 20\) must be"),
    ],
)
def test_malformed_specs_are_rejected(spec, shape, message):
    with pytest.raises(UserError, match=message):
        resolve_spec(spec, shape)
