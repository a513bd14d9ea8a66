"""The deconvolutional activation map's initialization (issue 32 item 4): the side
channel must reach the map however many doublings the grid needs. Under torch's default
initialization of the transposed convolutions each doubling shrank the side channel's
part about 3x while the biases' fixed pattern stayed, so on Simulation's 100x100 grid
(5 doublings) the map was the same for every side input and training never left chance
(docs/results/plateaus.md)."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from sidechannel.models.activation_deconv import DeconvMap, init_deconv


@pytest.mark.parametrize("ndim", [2, 3])
def test_init_deconv_fan_in_is_the_inputs_each_output_cell_sums(ndim):
    """Hand count: with all-ones weights and input, an interior cell of a kernel-4,
    stride-2 transposed convolution sums in_ch * 2^ndim inputs, the fan-in the init uses."""
    deconv = {2: nn.ConvTranspose2d, 3: nn.ConvTranspose3d}[ndim](8, 4, 4, stride=2, padding=1)
    with torch.no_grad():
        deconv.weight.fill_(1.0)
        deconv.bias.zero_()
        out = deconv(torch.ones(1, 8, *[6] * ndim))
    interior = out[(0, 0, *[slice(2, -2)] * ndim)]
    assert torch.equal(interior, torch.full_like(interior, 8 * 2**ndim))
    init_deconv(deconv, relu=True)
    assert torch.equal(deconv.bias, torch.zeros(4))
    # 512 (3D: 2,048) normal weights: their sample std is within 10% of sqrt(2 / fan_in).
    assert deconv.weight.std().item() == pytest.approx((2 / (8 * 2**ndim)) ** 0.5, rel=0.1)


@pytest.mark.parametrize("main_shape", [(1, 100, 100), (1, 20, 20, 20), (1, 12, 10)])
def test_the_side_channel_reaches_the_map_through_every_doubling(main_shape):
    """The map's spread over a batch of side inputs keeps a good part of the code's: at
    least a fifth (init_deconv: 0.5-0.8; torch's default gave 0.002 on 100x100, 0.02 on
    20x20x20), and it is no small ripple on a fixed pattern (at least a tenth of the
    batch-mean map's spread over the cells; torch's default: 0.003 on 100x100)."""
    torch.manual_seed(0)
    net = DeconvMap(4, main_shape, hidden=64, depth=2, width=32, base=4)
    side = torch.rand(64, 4, generator=torch.Generator().manual_seed(1)) * 2 - 1
    with torch.no_grad():
        code = net.code_net(side)
        amap = net(side)
    assert amap.shape == (64, *main_shape)
    over_batch = amap.std(0).mean()
    assert over_batch > 0.2 * code.std(0).mean()
    assert over_batch > 0.1 * amap.mean(0).std()
