"""Activation map + mix-in, the hybrid the paper's conclusion suggests (Section VI): the
side channel both modulates the main channel through the activation map of Section
III-B and joins the flattened conv features before the FC stage as in mix-in (III-C)."""

from __future__ import annotations

import torch

from sidechannel.models.activation import ActivationMap
from sidechannel.models.blocks import Head
from sidechannel.models.registry import register_model


@register_model("hybrid")
class Hybrid(ActivationMap):
    """Options (as activation's):
    hidden:  neurons per hidden layer of the map net.
    depth:   hidden layers of the map net.
    out_act: nonlinearity on the map: "sigmoid" (default), "relu", "none".
    """

    def __init__(self, *, main_shape, side_dim, out_dim, spec, hidden: int = 1000, depth: int = 2, out_act: str = "sigmoid"):
        super().__init__(main_shape=main_shape, side_dim=side_dim, out_dim=out_dim, spec=spec, hidden=hidden, depth=depth, out_act=out_act)
        r = self.resolved
        self.head = Head(r.flat_features + side_dim, r.fc, out_dim)  # the FC stage also sees x_s

    def fuse(self, main: torch.Tensor, side: torch.Tensor) -> torch.Tensor:
        features = self.conv(main * self.activation_map(side)).flatten(1)  # (B, F)
        return self.head(torch.cat([features, side], dim=1))  # (B, F + d) -> (B, out)
