"""Deconvolutional activation map (proposed in the paper's Section VI): the activation
map of Section III-B built by transposed convolutions from a small code, "to gradually
build larger and larger maps until the map has the same size as the main-channel input".

A fully connected net maps the side channel to a code of `width` channels on a coarse
grid; each of n transposed convolutions (kernel 4, stride 2, padding 1) doubles every
axis, halving the channels down to a floor of 8; the last one gives the main channel's
c channels. n is the fewest doublings that take the coarse grid (about `base` cells along
the longest axis) to at least the main-channel size; the result is cropped at the centre
to the exact size, so any grid works: non-square, 3D, odd sizes. Neighbouring cells of
the map share the kernels that produced them, so the map is spatially coherent, and the
parameter count no longer grows with c * h * w the way the FC map's last layer does.

The transposed convolutions start from He initialization with their true fan-in and zero
biases (`init_deconv`), not torch's default: that default divides by the wrong fan and
keeps a random bias, so each doubling shrank the side channel's part of the map 3 to 5x
while the biases' fixed pattern stayed; after the 5 doublings of a 100x100 grid the map
was the same for every side input (its spread over a batch 1/300 of the pattern's), and
Simulation never left chance (docs/results/plateaus.md). There the default sigmoid still
keeps it at chance: its 0.5 passes the grid through unmodulated, and on Simulation the
grid alone says next to nothing; `out_act=relu` (or `none`) leaves chance within a few
hundred steps.

    main 1x20x20:     code 32 x 3x3    -> 6x6 -> 12x12 -> 24x24, cropped to 20x20
    main 1x100x100:   code 32 x 4x4    -> ... (5 doublings) -> 128x128 -> 100x100
    main 1x52x52x34:  code 32 x 4x4x3  -> ... (4 doublings) -> 64x64x48 -> 52x52x34
"""

from __future__ import annotations

import math

import torch
from torch import nn

from sidechannel.errors import UserError
from sidechannel.models.activation import MapModulated, check_out_act
from sidechannel.models.blocks import mlp
from sidechannel.models.registry import register_model

_DECONV = {2: nn.ConvTranspose2d, 3: nn.ConvTranspose3d}
_MIN_WIDTH = 8


def deconv_plan(spatial: tuple[int, ...], base: int) -> tuple[tuple[int, ...], int]:
    """The coarse grid and the number of doublings that cover `spatial`."""
    doublings = max(0, math.ceil(math.log2(max(spatial) / base)))
    code = tuple(max(1, math.ceil(s / 2**doublings)) for s in spatial)
    return code, doublings


def init_deconv(layer: nn.Module, *, relu: bool) -> None:
    """He initialization of a transposed convolution, in place: weights normal with
    variance gain^2 / fan_in, bias 0, where fan_in = in_channels * prod(kernel / stride) is
    how many inputs each output cell sums (kernel 4, stride 2: 2 per axis) and gain is
    sqrt(2) before a ReLU, 1 before the map's output nonlinearity. Torch's default takes
    fan_in from the weight's second axis (the output channels, times the whole kernel) and
    ignores the stride, so a stack of them loses the input signal geometrically."""
    taps = math.prod(k // s for k, s in zip(layer.kernel_size, layer.stride))
    std = (2.0 if relu else 1.0) ** 0.5 / math.sqrt(layer.in_channels * taps)
    nn.init.normal_(layer.weight, 0.0, std)
    nn.init.zeros_(layer.bias)


class DeconvMap(nn.Module):
    """side (B, d) -> map (B, c, *spatial), before the output nonlinearity."""

    def __init__(self, side_dim: int, main_shape: tuple[int, ...], *, hidden: int, depth: int, width: int, base: int):
        super().__init__()
        c, *spatial = main_shape
        self.spatial = tuple(spatial)
        self.code, doublings = deconv_plan(self.spatial, base)
        self.width = width
        self.code_net = mlp(side_dim, [hidden] * depth, width * math.prod(self.code))
        deconv = _DECONV[len(spatial)]
        layers: list[nn.Module] = []
        ch = width
        for i in range(doublings):
            last = i == doublings - 1
            out = c if last else max(_MIN_WIDTH, ch // 2)
            layers.append(deconv(ch, out, 4, stride=2, padding=1))  # doubles every axis
            init_deconv(layers[-1], relu=not last)
            if not last:
                layers.append(nn.ReLU())
            ch = out
        if doublings == 0:  # the code grid already covers the map: mix its channels only
            layers.append(deconv(ch, c, 1))
            init_deconv(layers[-1], relu=False)
        self.grow = nn.Sequential(*layers)

    def forward(self, side: torch.Tensor) -> torch.Tensor:
        x = self.code_net(side).view(-1, self.width, *self.code)  # (B, width, *code)
        x = self.grow(x)  # (B, c, *code * 2**doublings), at least the map's size
        crop = tuple(slice((have - want) // 2, (have - want) // 2 + want) for have, want in zip(x.shape[2:], self.spatial))
        return x[(slice(None), slice(None), *crop)]


@register_model("activation-deconv")
class ActivationDeconv(MapModulated):
    """Options:
    hidden:  neurons per hidden layer of the code net.
    depth:   hidden layers of the code net.
    width:   channels of the coarse code (halved by each doubling, down to 8).
    base:    cells of the coarse code along the main channel's longest axis (at most).
    out_act: nonlinearity on the map: "sigmoid" (default), "relu", "none".
    """

    def __init__(
        self,
        *,
        main_shape,
        side_dim,
        out_dim,
        spec,
        hidden: int = 64,
        depth: int = 2,
        width: int = 32,
        base: int = 4,
        out_act: str = "sigmoid",
    ):
        super().__init__(main_shape=main_shape, side_dim=side_dim, out_dim=out_dim, spec=spec)
        check_out_act("activation-deconv", out_act)
        if width < 1 or base < 1:
            raise UserError(f"activation-deconv: width and base must be >= 1, got {width} and {base}")
        self._use_map(DeconvMap(side_dim, self.main_shape, hidden=hidden, depth=depth, width=width, base=base), out_act, out_dim)
