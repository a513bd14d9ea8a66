"""Activation map (paper Section III-B, Fig. 2): a fully connected net maps the side
channel to a map of the main channel's shape, which multiplies the main channel
elementwise before a standard CNN."""

from __future__ import annotations

import math

import torch
from torch import nn

from sidechannel.errors import UserError
from sidechannel.models.base import SideChannelNet
from sidechannel.models.blocks import ConvStage, Head, mlp
from sidechannel.models.registry import register_model

_OUT_ACT = {"sigmoid": torch.sigmoid, "relu": torch.relu, "none": lambda t: t}


def check_out_act(name: str, out_act: str) -> None:
    """An activation map's output nonlinearity is one of _OUT_ACT."""
    if out_act not in _OUT_ACT:
        raise UserError(f"{name}: out_act must be one of {', '.join(_OUT_ACT)}, got {out_act!r}")


class MapModulated(SideChannelNet):
    """What the activation-map architectures share: `map_net` takes the side channel (B, d)
    to the map before its nonlinearity `out_act` (any shape with the main channel's
    elements), which multiplies the main channel before the conv stage and the head.
    A subclass builds its map net and hands it to `_use_map`."""

    mix = False  # the FC stage sees the conv features only

    def _use_map(self, map_net: nn.Module, out_act: str, out_dim: int) -> None:
        self.out_act = out_act
        self.map_net = map_net
        r = self.resolved
        self.conv = ConvStage(r.conv, self.main_shape[0])
        self.head = Head(r.flat_features, r.fc, out_dim)

    def _mix_side_into_the_head(self, side_dim: int, out_dim: int) -> None:
        """The FC stage also sees the side channel, as in mix-in (III-C): a head with
        side_dim more inputs replaces the one `_use_map` built."""
        r = self.resolved
        self.head = Head(r.flat_features + side_dim, r.fc, out_dim)
        self.mix = True

    def activation_map(self, side: torch.Tensor) -> torch.Tensor:
        """(B, d) -> (B, *main_shape): the learned relevance of each main-channel element."""
        return _OUT_ACT[self.out_act](self.map_net(side)).view(-1, *self.main_shape)

    def fuse(self, main: torch.Tensor, side: torch.Tensor) -> torch.Tensor:
        features = self.conv(main * self.activation_map(side))
        if self.mix:
            features = torch.cat([features.flatten(1), side], dim=1)  # (B, F + d)
        return self.head(features)


@register_model("activation")
class ActivationMap(MapModulated):
    """Options:
    hidden:  neurons per hidden layer of the map net (the paper's "Activation X": 10, 1000, 2000).
    depth:   hidden layers of the map net (the paper does not say; 2 here).
    out_act: nonlinearity on the map: "sigmoid" (default; relevance in (0, 1)), "relu", "none".
    """

    def __init__(self, *, main_shape, side_dim, out_dim, spec, hidden: int = 1000, depth: int = 2, out_act: str = "sigmoid"):
        super().__init__(main_shape=main_shape, side_dim=side_dim, out_dim=out_dim, spec=spec)
        check_out_act("activation", out_act)
        self._use_map(mlp(side_dim, [hidden] * depth, math.prod(self.main_shape)), out_act, out_dim)
