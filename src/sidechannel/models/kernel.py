"""Input-modulated kernel (paper Section III-E, Fig. 5): for each convolution of the
conv stage, fully connected nets map the side channel to the kernel weights, so every
example is convolved with its own kernels.

The paper convolved example by example and could not train this architecture on most
problems ("T!" in Table II). Here the batch is folded into the channel axis and run as
one grouped convolution (groups = batch), which computes exactly the per-example
convolutions in one call; `impl="loop"` keeps the per-example way as the reference.

Hypernetwork initialization: the last layer of each kernel net is scaled so that at
initialization the generated kernels have the variance of He initialization,
2 / fan_in, for side inputs uniform in [-1, 1] (the range the trainer normalizes to).
The scale uses E[h^2] of the hidden layer, estimated on a fixed sample of such inputs.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from sidechannel.errors import UserError
from sidechannel.models.base import SideChannelNet
from sidechannel.models.blocks import ConvStage, Head
from sidechannel.models.registry import register_model

_CONV = {2: F.conv2d, 3: F.conv3d}
_IMPLS = ("batched", "loop")


class ModulatedConv(nn.Module):
    """Valid convolution + ReLU whose out_ch kernels (and biases) come from out_ch
    independent nets side -> hidden -> in_ch * prod(kernel) + 1 (hidden=0: linear).

    The out_ch nets are stored as stacked weight tensors and evaluated with einsum, which
    keeps them independent (no shared weights) while running as a few large products."""

    def __init__(self, in_ch: int, out_ch: int, kernel: tuple[int, ...], *, side_dim: int, hidden: int = 32, impl: str = "batched"):
        super().__init__()
        if impl not in _IMPLS:
            raise UserError(f"kernel: impl must be one of {', '.join(_IMPLS)}, got {impl!r}")
        self.in_ch, self.out_ch, self.kernel, self.impl = in_ch, out_ch, tuple(kernel), impl
        fan_in = in_ch * math.prod(kernel)
        n_out = fan_in + 1  # kernel weights and the bias
        if hidden > 0:
            self.w1 = nn.Parameter(torch.randn(out_ch, side_dim, hidden) * math.sqrt(2.0 / side_dim))
            self.b1 = nn.Parameter(torch.zeros(out_ch, hidden))
            width = hidden
        else:
            self.register_parameter("w1", None)
            self.register_parameter("b1", None)
            width = side_dim
        self.w2 = nn.Parameter(torch.randn(out_ch, width, n_out))
        self.b2 = nn.Parameter(torch.zeros(out_ch, n_out))
        self._hyper_init(side_dim, width, target_var=2.0 / fan_in)

    @torch.no_grad()
    def _hyper_init(self, side_dim: int, width: int, target_var: float) -> None:
        probe = torch.rand(4096, side_dim, generator=torch.Generator().manual_seed(0)) * 2 - 1
        h = self._hidden(probe)  # (N, out_ch, width)
        second_moment = h.pow(2).mean().clamp_min(1e-8)
        self.w2.normal_(0.0, 1.0).mul_(math.sqrt(target_var / (width * second_moment)))

    def _hidden(self, side: torch.Tensor) -> torch.Tensor:
        if self.w1 is None:
            return side.unsqueeze(1).expand(-1, self.out_ch, -1)
        return torch.relu(torch.einsum("bd,odh->boh", side, self.w1) + self.b1)  # (B, O, H)

    def kernels(self, side: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, d) -> weights (B, out_ch, in_ch, *kernel) and biases (B, out_ch)."""
        out = torch.einsum("boh,ohw->bow", self._hidden(side), self.w2) + self.b2  # (B, O, fan_in + 1)
        weight = out[..., :-1].reshape(side.shape[0], self.out_ch, self.in_ch, *self.kernel)
        return weight, out[..., -1]

    def forward(self, x: torch.Tensor, side: torch.Tensor) -> torch.Tensor:
        weight, bias = self.kernels(side)
        conv = _CONV[len(self.kernel)]
        if self.impl == "loop":
            y = torch.cat([conv(x[i : i + 1], weight[i], bias[i]) for i in range(x.shape[0])])
        else:
            b = x.shape[0]
            y = conv(
                x.reshape(1, b * self.in_ch, *x.shape[2:]),  # (1, B*C, *s)
                weight.reshape(b * self.out_ch, self.in_ch, *self.kernel),  # (B*O, C, *k)
                bias.reshape(b * self.out_ch),
                groups=b,
            ).view(b, self.out_ch, *(s - k + 1 for s, k in zip(x.shape[2:], self.kernel)))
        return torch.relu(y)


@register_model("kernel")
class InputModulatedKernel(SideChannelNet):
    """Options:
    hidden: width of the hidden layer of each kernel net (0: kernels linear in the side input).
    impl:   "batched" (one grouped convolution per layer) or "loop" (one call per example).
    """

    def __init__(self, *, main_shape, side_dim, out_dim, spec, hidden: int = 32, impl: str = "batched"):
        super().__init__(main_shape=main_shape, side_dim=side_dim, out_dim=out_dim, spec=spec)
        r = self.resolved
        self.conv = ConvStage(r.conv, self.main_shape[0], side_dim=side_dim, conv_layer=ModulatedConv, hidden=hidden, impl=impl)
        self.head = Head(r.flat_features, r.fc, out_dim)

    def fuse(self, main: torch.Tensor, side: torch.Tensor) -> torch.Tensor:
        return self.head(self.conv(main, side))
