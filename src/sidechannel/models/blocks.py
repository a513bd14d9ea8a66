"""Building blocks shared by every architecture: the convolutional stage and the fully
connected stage of a standard CNN (paper Section III-A, Fig. 1), 2D or 3D."""

from __future__ import annotations

from typing import Protocol

import torch
from torch import nn

from sidechannel.models.spec import Conv, Pool


def conv_nd(ndim: int) -> type[nn.Module]:
    return {2: nn.Conv2d, 3: nn.Conv3d}[ndim]


def pool_nd(ndim: int) -> type[nn.Module]:
    return {2: nn.MaxPool2d, 3: nn.MaxPool3d}[ndim]


def norm_nd(ndim: int) -> type[nn.Module]:
    return {2: nn.BatchNorm2d, 3: nn.BatchNorm3d}[ndim]


def maybe_norm(norm: bool, channels: int, ndim: int) -> nn.Module:
    """The batch norm of a spec's `n` suffix, or the identity."""
    return norm_nd(ndim)(channels) if norm else nn.Identity()


class ConvLayer(Protocol):
    """What a conv-stage convolution is constructed with; `forward(x, side)`.

    stride and padding (per axis) and norm (batch norm before the ReLU) come from the
    spec's suffixes (see `spec`). Architectures that condition the convolutions on the
    side channel (input-modulated kernel, FiLM) pass their own type implementing this."""

    def __init__(
        self,
        in_ch: int,
        out_ch: int,
        kernel: tuple[int, ...],
        *,
        side_dim: int,
        stride: tuple[int, ...],
        padding: tuple[int, ...],
        norm: bool,
        **options,
    ): ...


class PlainConv(nn.Module):
    """A standard convolution (valid unless padded), optional batch norm, ReLU; ignores
    the side channel. With the norm the convolution has no bias (the norm's shift is one)."""

    def __init__(
        self,
        in_ch: int,
        out_ch: int,
        kernel: tuple[int, ...],
        *,
        side_dim: int = 0,
        stride: int | tuple[int, ...] = 1,
        padding: int | tuple[int, ...] = 0,
        norm: bool = False,
    ):
        super().__init__()
        self.conv = conv_nd(len(kernel))(in_ch, out_ch, kernel, stride=stride, padding=padding, bias=not norm)
        self.norm = maybe_norm(norm, out_ch, len(kernel))

    def forward(self, x: torch.Tensor, side: torch.Tensor | None = None) -> torch.Tensor:
        return torch.relu(self.norm(self.conv(x)))


class ConvStage(nn.Module):
    """The conv/pool layers of a resolved spec, run in order.

    in_ch overrides the channel count of the first layer's input (stacking adds channels).
    conv_layer is the type of each convolution (default: PlainConv)."""

    def __init__(
        self,
        layers: list[Conv | Pool],
        in_ch: int,
        *,
        side_dim: int = 0,
        conv_layer: type[nn.Module] = PlainConv,
        **conv_options,
    ):
        super().__init__()
        blocks: list[nn.Module] = []
        ch = in_ch
        for layer in layers:
            if isinstance(layer, Conv):
                geometry = {"stride": layer.stride, "padding": layer.padding, "norm": layer.norm}
                blocks.append(conv_layer(ch, layer.channels, layer.kernel, side_dim=side_dim, **geometry, **conv_options))
                ch = layer.channels
            else:
                blocks.append(pool_nd(len(layer.rate))(layer.rate))
        self.blocks = nn.ModuleList(blocks)

    def forward(self, x: torch.Tensor, side: torch.Tensor | None = None) -> torch.Tensor:
        for block in self.blocks:
            x = block(x) if isinstance(block, (nn.MaxPool2d, nn.MaxPool3d)) else block(x, side)
        return x


def mlp(in_features: int, widths: list[int], out_features: int | None = None) -> nn.Sequential:
    """Fully connected layers with ReLU after each hidden layer; a final linear layer
    of `out_features` without activation when given."""
    layers: list[nn.Module] = []
    for width in widths:
        layers += [nn.Linear(in_features, width), nn.ReLU()]
        in_features = width
    if out_features is not None:
        layers.append(nn.Linear(in_features, out_features))
    return nn.Sequential(*layers)


class Head(nn.Module):
    """Flatten, then the spec's fully connected layers and the output layer."""

    def __init__(self, in_features: int, widths: list[int], out_dim: int):
        super().__init__()
        self.fc = mlp(in_features, widths, out_dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc(x.flatten(1))
