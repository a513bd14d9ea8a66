"""Stacking (paper Section III-D, Fig. 4): the side channel is tiled into d constant
channels and stacked onto the main channel. With `at=k` it is stacked instead onto the
output of the k-th pooling layer: the paper's "*" variant for 3D Block and Col 2D V,
where stacking onto the input ran out of GPU memory."""

from __future__ import annotations

import math

import torch

from sidechannel.errors import UserError
from sidechannel.models.base import SideChannelNet
from sidechannel.models.blocks import ConvStage, Head
from sidechannel.models.registry import register_model


def tile(side: torch.Tensor, spatial: torch.Size | tuple[int, ...]) -> torch.Tensor:
    """(B, d) -> (B, d, *spatial), each channel the constant side value."""
    return side.view(*side.shape, *(1,) * len(spatial)).expand(*side.shape, *spatial)


@register_model("stack")
class Stack(SideChannelNet):
    """Options:
    at: 0 stacks onto the main-channel input (default); k >= 1 onto the output of the
        k-th pooling layer of the spec.
    """

    def __init__(self, *, main_shape, side_dim, out_dim, spec, at: int = 0):
        super().__init__(main_shape=main_shape, side_dim=side_dim, out_dim=out_dim, spec=spec)
        r = self.resolved
        pools = r.pool_indices
        if not 0 <= at <= len(pools):
            raise UserError(f"stack: at={at} but spec {spec!r} has {len(pools)} pooling layers (0..{len(pools)} allowed)")
        split = 0 if at == 0 else pools[at - 1] + 1
        self.at = at
        self.before = ConvStage(r.conv[:split], self.main_shape[0])
        mid_ch = r.shapes[split][0]
        self.after = ConvStage(r.conv[split:], mid_ch + side_dim)
        # Stacked after the last conv-stage layer, the side channels reach the head as they are.
        flat = r.flat_features if split < len(r.conv) else math.prod((mid_ch + side_dim, *r.shapes[split][1:]))
        self.head = Head(flat, r.fc, out_dim)

    def fuse(self, main: torch.Tensor, side: torch.Tensor) -> torch.Tensor:
        x = self.before(main)  # (B, c', *s)
        x = torch.cat([x, tile(side, x.shape[2:])], dim=1)  # (B, c' + d, *s)
        return self.head(self.after(x))
