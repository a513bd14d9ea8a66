"""Input-modulated kernel (paper Section III-E, Fig. 5): for each convolution of the
conv stage, fully connected nets map the side channel to the kernel weights, so every
example is convolved with its own kernels.

The paper convolved example by example and could not train this architecture on most
problems ("T!" in Table II, Section V-C(d)). Here each layer picks one of three ways
to run its per-example convolutions (`impl`):

    bmm      the patches of each example (im2col, channels-last so that each copy moves
             whole channel vectors) times that example's kernel matrix, one batched
             matrix product for the whole batch. Fastest on a CPU for small layers.
    grouped  the batch folded into the channel axis, one grouped convolution with
             groups = batch (cuDNN/oneDNN do the rest).
    loop     one convolution call per example: the paper's way, and the reference the
             tests compare the others with.
    auto     (default) per layer: on a CPU, `bmm` while an example's convolution is
             small (< AUTO_LOOP_FLOPS forward FLOPs), else `loop`, since a convolution
             that big already runs at the CPU's convolution rate one example at a time
             and the batched forms only add copies; on a GPU, `grouped`.

All four compute the same function (values and gradients agree to float rounding;
on CUDA, `bmm`'s backward adds with atomics, so it is not bitwise reproducible there).
So a traced graph (torch.jit.trace, torch.onnx.export: `sidechannel export`) runs `bmm`
whatever `impl` says: `loop` and `grouped` would bake the traced batch size into the
graph, and `impl` chooses a speed, not a function. An exported `impl=loop` model is
checked against the eager loop like any other.
benchmarks/kernel_speed.py measures them against mix-in.

Kernel nets. Each of a layer's out_ch kernels (with its bias) comes from its own net
side -> hidden (ReLU) -> in_ch * prod(kernel) + 1, as the paper has it ("each kernel is
computed from an independent fully-connected network"). The out_ch nets are stored as
stacked weight tensors and evaluated as a few large matrix products; no weights are
shared between them. A net's outputs are laid out (kernel offset..., in_ch), then the
bias: the order the `bmm` patches use, so no kernel is ever transposed. hidden=0 makes
the kernels linear in the side input.

Hidden width (default 32). A kernel net's last layer costs O * H * (K*C + 1) per example
against the convolution's O * K*C * L (L output positions): on 2D Block, whose second
layer has L = 36, H = 32 takes a step of 100 from 0.66 (H = 0) to 1.08 GFLOP; on Col 2D
V (L >= 324) it is noise. Trained on 2D Block for 3000 steps (50K examples, one seed),
H = 0, 8, 32, 64 reached test errors of 9.9, 9.3, 10.1, 9.6% (mix-in: 14.8%), the same
within one seed's noise, so 32 stays; H = 8 is as good there with 3.3x fewer parameters.

Hypernetwork initialization: the last layer of each kernel net is drawn so that, at
initialization, the generated kernels have the variance of He initialization,
2 / fan_in, for side inputs uniform in [-1, 1] (the range the trainer normalizes to).
With last-layer weights iid N(0, s^2) and zero bias, a generated weight has variance
width * E[h^2] * s^2, h the hidden activations, so s^2 = (2 / fan_in) / (width * E[h^2]),
with E[h^2] estimated on a fixed sample of 4096 such inputs. The hidden layer is He
initialized. The generated biases get the same variance.
"""

from __future__ import annotations

import functools
import math

import torch
import torch.nn.functional as F
from torch import nn

from sidechannel.errors import UserError
from sidechannel.models.base import SideChannelNet
from sidechannel.models.blocks import ConvStage, Head, maybe_norm
from sidechannel.models.registry import register_model
from sidechannel.models.spec import conv_output

_CONV = {2: F.conv2d, 3: F.conv3d}
_IMPLS = ("auto", "bmm", "grouped", "loop")

# Forward FLOPs of one example's convolution above which `auto` loops on a CPU, from the
# per-layer table of benchmarks/kernel_speed.py (2-core x86 CPU, batch 100): `bmm` wins
# at 2D Block's layers (0.3 and 1.7 MFLOP), the loop at Col 2D V's (43, 320, 26) and at
# 3D Block's second (41); 3D Block's first (16) is about even, and near the threshold
# the implementations are within a few tens of percent of each other.
AUTO_LOOP_FLOPS = 20e6


def _per_axis(value: int | tuple[int, ...], ndim: int) -> tuple[int, ...]:
    value = (value,) if isinstance(value, int) else tuple(value)
    return value * ndim if len(value) == 1 else value


def _window_index(spatial: tuple[int, ...], kernel: tuple[int, ...], stride: tuple[int, ...], device: str) -> torch.Tensor:
    """(L * K,) flat input positions of the windows of an unpadded convolution: entry
    p * K + q is the input position under kernel offset q at output position p.

    Cached per (shape, kernel, stride, device), except while torch.export or torch.compile
    traces: there the tensor made is a FakeTensor, which, cached, would come back in
    every later eager call (an eager `kernel` model whose first forward was an ONNX
    export returned FakeTensors and `.numpy()` failed)."""
    if torch.compiler.is_compiling():
        return _windows(spatial, kernel, stride, device)
    return _cached_windows(spatial, kernel, stride, device)


def _windows(spatial: tuple[int, ...], kernel: tuple[int, ...], stride: tuple[int, ...], device: str) -> torch.Tensor:
    grid = torch.arange(math.prod(spatial)).view(spatial)
    out = conv_output(spatial, kernel, stride, (0,) * len(kernel))
    steps = tuple(g * z for g, z in zip(grid.stride(), stride))
    windows = grid.as_strided((*out, *kernel), (*steps, *grid.stride()))  # (*out, *kernel)
    return windows.reshape(-1).to(device)


_cached_windows = functools.lru_cache(maxsize=64)(_windows)


def conv_bmm(
    x: torch.Tensor,
    weight: torch.Tensor,
    bias: torch.Tensor,
    kernel: tuple[int, ...],
    stride: int | tuple[int, ...] = 1,
    padding: int | tuple[int, ...] = 0,
) -> torch.Tensor:
    """Per-example convolution as one batched matrix product.

    x (B, C, *s); weight (B, O, K*C) ordered (kernel offset..., channel); bias (B, O).
    Returns (B, O, *out), stored channels-last, which the next layer's patches want.

    The patches are gathered with index_select, whose backward (index_add) is the col2im
    the gradient needs; channels-last makes every gathered row a whole channel vector.
    Padding pads the channels-last copy, which stays channels-last."""
    stride, padding = _per_axis(stride, len(kernel)), _per_axis(padding, len(kernel))
    xl = x.movedim(1, -1)  # (B, *s, C); free when x is already channels-last
    if any(padding):
        xl = F.pad(xl, [0, 0, *(q for q in reversed(padding) for _ in range(2))])
    b, *spatial, c = xl.shape
    o = weight.shape[1]
    out = conv_output(spatial, kernel, stride, (0,) * len(kernel))
    xl = xl.reshape(b, -1, c)  # (B, S, C)
    index = _window_index(tuple(spatial), kernel, stride, str(x.device))
    patches = xl.index_select(1, index).view(b, math.prod(out), -1)  # (B, L, K*C)
    y = torch.baddbmm(bias.unsqueeze(1), patches, weight.transpose(1, 2))  # (B, L, O)
    return y.view(b, *out, o).movedim(-1, 1)


class ModulatedConv(nn.Module):
    """Convolution (optional batch norm) + ReLU whose out_ch kernels (and biases) come
    from out_ch independent nets side -> hidden -> in_ch * prod(kernel) + 1 (see the
    module docstring). The generated biases stay with a norm: they differ per example.

    Parameters: w1 (O, d, H), b1 (O, H), w2 (O, H, K*C + 1), b2 (O, K*C + 1)."""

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
        hidden: int = 32,
        impl: str = "auto",
    ):
        super().__init__()
        if impl not in _IMPLS:
            raise UserError(f"kernel: impl must be one of {', '.join(_IMPLS)}, got {impl!r}")
        self.in_ch, self.out_ch, self.kernel, self.impl = in_ch, out_ch, tuple(kernel), impl
        self.stride, self.padding = _per_axis(stride, len(kernel)), _per_axis(padding, len(kernel))
        self.norm = maybe_norm(norm, out_ch, len(kernel))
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
        h = self._hidden(probe)  # (O, N, width)
        second_moment = h.pow(2).mean().clamp_min(1e-8)
        self.w2.normal_(0.0, 1.0).mul_(math.sqrt(target_var / (width * second_moment)))

    def _hidden(self, side: torch.Tensor) -> torch.Tensor:
        """(B, d) -> (O, B, H): every net's hidden layer, in one matrix product."""
        b, d = side.shape
        if self.w1 is None:
            return side.unsqueeze(0).expand(self.out_ch, b, d)
        w1 = self.w1.transpose(0, 1).reshape(d, -1)  # (d, O*H)
        h = torch.relu(torch.addmm(self.b1.view(-1), side, w1))  # (B, O*H)
        return h.view(b, self.out_ch, -1).transpose(0, 1)

    def _flat_kernels(self, side: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, d) -> weights (B, O, K*C) ordered (kernel offset..., channel), biases (B, O)."""
        out = torch.baddbmm(self.b2.unsqueeze(1), self._hidden(side), self.w2)  # (O, B, K*C + 1)
        weight, bias = out.transpose(0, 1).split([out.shape[-1] - 1, 1], dim=-1)
        return weight, bias.squeeze(-1)

    def kernels(self, side: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, d) -> weights (B, out_ch, in_ch, *kernel) and biases (B, out_ch)."""
        weight, bias = self._flat_kernels(side)
        weight = weight.reshape(side.shape[0], self.out_ch, *self.kernel, self.in_ch)
        return weight.movedim(-1, 2), bias

    def resolve_impl(self, x: torch.Tensor) -> str:
        """The implementation that runs at this input (B, C, *s): `impl`, what `auto`
        stands for, or `bmm` in a traced graph."""
        if torch.jit.is_tracing() or torch.compiler.is_exporting():
            return "bmm"  # the one form whose traced graph does not fix the batch size
        if self.impl != "auto":
            return self.impl
        if x.device.type != "cpu":
            return "grouped"
        positions = math.prod(conv_output(x.shape[2:], self.kernel, self.stride, self.padding))
        flops = 2 * self.out_ch * self.in_ch * math.prod(self.kernel) * positions
        return "loop" if flops >= AUTO_LOOP_FLOPS else "bmm"

    def forward(self, x: torch.Tensor, side: torch.Tensor) -> torch.Tensor:
        impl = self.resolve_impl(x)
        if impl == "bmm":
            weight, bias = self._flat_kernels(side)
            return torch.relu(self.norm(conv_bmm(x, weight, bias, self.kernel, self.stride, self.padding)))
        weight, bias = self.kernels(side)
        conv = functools.partial(_CONV[len(self.kernel)], stride=self.stride, padding=self.padding)
        b = x.shape[0]
        if impl == "loop":
            y = torch.cat([conv(xi, wi, bi) for xi, wi, bi in zip(x.split(1), weight.unbind(), bias.unbind())])
        else:
            y = conv(
                x.reshape(1, b * self.in_ch, *x.shape[2:]),  # (1, B*C, *s)
                weight.reshape(b * self.out_ch, self.in_ch, *self.kernel),  # (B*O, C, *k)
                bias.reshape(b * self.out_ch),
                groups=b,
            )
            y = y.reshape(b, self.out_ch, *y.shape[2:])
        return torch.relu(self.norm(y))


@register_model("kernel")
class InputModulatedKernel(SideChannelNet):
    """Options:
    hidden: width of the hidden layer of each kernel net (0: kernels linear in the side input).
    impl:   "auto" (default), "bmm", "grouped" or "loop"; see the module docstring (a traced
            or exported graph runs "bmm" whatever it says).
    """

    needs_conv = "the side channel computes each convolution's kernels, and without one it is unused"

    def __init__(self, *, main_shape, side_dim, out_dim, spec, hidden: int = 32, impl: str = "auto"):
        super().__init__(main_shape=main_shape, side_dim=side_dim, out_dim=out_dim, spec=spec)
        r = self.resolved
        self.conv = ConvStage(r.conv, self.main_shape[0], side_dim=side_dim, conv_layer=ModulatedConv, hidden=hidden, impl=impl)
        self.head = Head(r.flat_features, r.fc, out_dim)

    def fuse(self, main: torch.Tensor, side: torch.Tensor) -> torch.Tensor:
        return self.head(self.conv(main, side))
