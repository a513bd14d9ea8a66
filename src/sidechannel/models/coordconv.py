"""CoordConv (Liu et al., 2018) plus mix-in, as a peer of the paper's architectures: one
coordinate channel per spatial axis, normalized to [-1, 1], stacked onto the main
channel; the side channel joins the flattened conv features as in mix-in (Section III-C).

From "An intriguing failing of convolutional neural networks and the CoordConv
solution": the coordinates let the convolutions tell where they are. The side inputs of
the paper's problems are positions in the grid, which the CNN can then relate to what it
sees at those positions."""

from __future__ import annotations

import torch

from sidechannel.models.base import SideChannelNet
from sidechannel.models.blocks import ConvStage, Head
from sidechannel.models.registry import register_model


def coordinates(spatial: tuple[int, ...]) -> torch.Tensor:
    """(len(spatial), *spatial): channel a holds -1 + 2 i / (n_a - 1) at index i of axis a
    (0 on an axis of size 1)."""
    axes = [torch.linspace(-1.0, 1.0, n) if n > 1 else torch.zeros(1) for n in spatial]
    return torch.stack(torch.meshgrid(*axes, indexing="ij"))


@register_model("coordconv")
class CoordConv(SideChannelNet):
    needs_conv = "its coordinate channels are read by the convolutions"

    def __init__(self, *, main_shape, side_dim, out_dim, spec):
        super().__init__(main_shape=main_shape, side_dim=side_dim, out_dim=out_dim, spec=spec)
        spatial = self.main_shape[1:]
        self.register_buffer("coords", coordinates(spatial), persistent=False)  # (ndim, *s)
        r = self.resolved
        self.conv = ConvStage(r.conv, self.main_shape[0] + len(spatial))
        self.head = Head(r.flat_features + side_dim, r.fc, out_dim)

    def fuse(self, main: torch.Tensor, side: torch.Tensor) -> torch.Tensor:
        coords = self.coords.to(main.dtype).expand(main.shape[0], *self.coords.shape)  # (B, ndim, *s)
        features = self.conv(torch.cat([main, coords], dim=1)).flatten(1)  # (B, F)
        return self.head(torch.cat([features, side], dim=1))  # (B, F + d) -> (B, out)
