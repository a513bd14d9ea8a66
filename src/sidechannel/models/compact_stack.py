"""Compact stacking (proposed in the paper's Section VI): a small FC net maps the d side
inputs to k numbers, tiled as k constant channels onto the main channel, so the input
grows by k channels instead of stacking's d (Section III-D).

The paper: "a more compact stacking layer could be learned from a fully connected
network ... and stacked to augment the main-channel input". Memory: O((c + k) h w)."""

from __future__ import annotations

import torch

from sidechannel.errors import UserError
from sidechannel.models.base import SideChannelNet
from sidechannel.models.blocks import ConvStage, Head, mlp
from sidechannel.models.registry import register_model
from sidechannel.models.stack import tile


@register_model("compact-stack")
class CompactStack(SideChannelNet):
    """Options:
    channels: k, the channels stacked onto the main channel.
    hidden:   width of each hidden layer of the FC net side -> k.
    depth:    hidden layers of that net (0: a linear map).
    """

    needs_conv = "its side-channel code is stacked as channels for the convolutions"

    def __init__(self, *, main_shape, side_dim, out_dim, spec, channels: int = 2, hidden: int = 32, depth: int = 1):
        super().__init__(main_shape=main_shape, side_dim=side_dim, out_dim=out_dim, spec=spec)
        if channels < 1:
            raise UserError(f"compact-stack: channels must be >= 1, got {channels}")
        self.side_net = mlp(side_dim, [hidden] * depth, channels)
        r = self.resolved
        self.conv = ConvStage(r.conv, self.main_shape[0] + channels)
        self.head = Head(r.flat_features, r.fc, out_dim)

    def fuse(self, main: torch.Tensor, side: torch.Tensor) -> torch.Tensor:
        code = self.side_net(side)  # (B, k)
        x = torch.cat([main, tile(code, main.shape[2:])], dim=1)  # (B, c + k, *s)
        return self.head(self.conv(x))
