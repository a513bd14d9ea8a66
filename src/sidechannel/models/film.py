"""FiLM (Perez et al., 2018), the usual modern way to condition a CNN on a vector, as a
peer of the paper's architectures: after every convolution, a per-channel scale and
shift predicted from the side channel.

From "FiLM: Visual Reasoning with a General Conditioning Layer", without its batch norm:

    y = ReLU((1 + gamma(x_s)) * conv(x) + beta(x_s)),    gamma, beta in R^{out_ch},

each conv layer with its own generator net side -> hidden -> 2 * out_ch. The generator
predicts 1 + gamma, and its last layer starts near zero (weights of std 0.01 / sqrt(H),
zero bias), so the network starts as the plain CNN it modulates, with gradients already
reaching the side channel. There is no normalization layer, as in the paper's CNNs,
unless the spec asks for one (`n`): then the batch norm comes between the convolution and
FiLM, where Perez et al. have it.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from sidechannel.models.base import SideChannelNet
from sidechannel.models.blocks import ConvStage, Head, conv_nd, maybe_norm, mlp
from sidechannel.models.registry import register_model

INIT_STD = 0.01  # of gamma and beta at initialization, for unit-scale hidden features


class FiLMConv(nn.Module):
    """Convolution, optional batch norm, FiLM, ReLU: a `blocks.ConvLayer` for ConvStage."""

    def __init__(
        self,
        in_ch: int,
        out_ch: int,
        kernel: tuple[int, ...],
        *,
        side_dim: int,
        stride: int | tuple[int, ...] = 1,
        padding: int | tuple[int, ...] = 0,
        norm: bool = False,
        hidden: int = 64,
    ):
        super().__init__()
        self.conv = conv_nd(len(kernel))(in_ch, out_ch, kernel, stride=stride, padding=padding, bias=not norm)
        self.norm = maybe_norm(norm, out_ch, len(kernel))
        self.generator = mlp(side_dim, [hidden] if hidden > 0 else [], 2 * out_ch)
        last = self.generator[-1]
        nn.init.normal_(last.weight, 0.0, INIT_STD / math.sqrt(last.in_features))
        nn.init.zeros_(last.bias)

    def forward(self, x: torch.Tensor, side: torch.Tensor) -> torch.Tensor:
        y = self.norm(self.conv(x))  # (B, O, *s)
        gamma, beta = self.generator(side).view(side.shape[0], 2, -1, *(1,) * (y.dim() - 2)).unbind(1)  # (B, O, 1...)
        return torch.relu((1 + gamma) * y + beta)


@register_model("film")
class FiLM(SideChannelNet):
    """Options:
    hidden: width of the hidden layer of each layer's generator net (0: linear in x_s).
    """

    needs_conv = "the side channel scales and shifts each convolution's output, and without one it is unused"

    def __init__(self, *, main_shape, side_dim, out_dim, spec, hidden: int = 64):
        super().__init__(main_shape=main_shape, side_dim=side_dim, out_dim=out_dim, spec=spec)
        r = self.resolved
        self.conv = ConvStage(r.conv, self.main_shape[0], side_dim=side_dim, conv_layer=FiLMConv, hidden=hidden)
        self.head = Head(r.flat_features, r.fc, out_dim)

    def fuse(self, main: torch.Tensor, side: torch.Tensor) -> torch.Tensor:
        return self.head(self.conv(main, side))
