"""The standard CNN on the main channel alone (paper Section III-A, Fig. 1): the
"Base" column of Table II."""

from __future__ import annotations

import torch

from sidechannel.models.base import SideChannelNet
from sidechannel.models.blocks import ConvStage, Head
from sidechannel.models.registry import register_model


@register_model("baseline")
class Baseline(SideChannelNet):
    """Conv stage -> flatten -> FC stage. The side channel is accepted and ignored."""

    uses_side = False

    def __init__(self, *, main_shape, side_dim, out_dim, spec):
        super().__init__(main_shape=main_shape, side_dim=side_dim, out_dim=out_dim, spec=spec)
        r = self.resolved
        self.conv = ConvStage(r.conv, self.main_shape[0])
        self.head = Head(r.flat_features, r.fc, out_dim)

    def fuse(self, main: torch.Tensor, side: torch.Tensor) -> torch.Tensor:
        return self.head(self.conv(main))
