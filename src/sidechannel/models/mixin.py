"""Mix-in (paper Section III-C, Fig. 3): the side channel joins the flattened output of
the convolutional stage, before the fully connected stage."""

from __future__ import annotations

import torch

from sidechannel.models.base import SideChannelNet
from sidechannel.models.blocks import ConvStage, Head
from sidechannel.models.registry import register_model


@register_model("mixin")
class MixIn(SideChannelNet):
    def __init__(self, *, main_shape, side_dim, out_dim, spec):
        super().__init__(main_shape=main_shape, side_dim=side_dim, out_dim=out_dim, spec=spec)
        r = self.resolved
        self.conv = ConvStage(r.conv, self.main_shape[0])
        self.head = Head(r.flat_features + side_dim, r.fc, out_dim)

    def fuse(self, main: torch.Tensor, side: torch.Tensor) -> torch.Tensor:
        features = self.conv(main).flatten(1)  # (B, F)
        return self.head(torch.cat([features, side], dim=1))  # (B, F + d) -> (B, out)
