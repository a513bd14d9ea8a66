"""Sizes of a model, computed rather than guessed: parameters, forward+backward FLOPs per
example, and activation memory per example.

FLOPs come from `torch.utils.flop_counter.FlopCounterMode` over one forward and backward
pass: two per multiply-add of the convolutions (any stride and padding: it counts the
output positions there are) and of the matrix products. Elementwise work (ReLU, pooling,
batch norm, biases) is not counted: a few operations per activation, against a
convolution's 2 * prod(kernel) * in_channels per output. One correction: its formula
for a convolution's weight gradient ignores `groups` and so counts a grouped
convolution (the input-modulated kernel's `grouped` form, groups = batch) `groups`
times over; `_conv_backward_flop` divides that term back.
Activation memory is the bytes of the tensors autograd saves for the backward
pass (`torch.autograd.graph.saved_tensors_hooks`), taken at two batch sizes so that the
parameters, which autograd also saves, cancel out.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import nn
from torch.utils.flop_counter import FlopCounterMode, conv_backward_flop


@dataclass(frozen=True)
class ModelSize:
    params: int
    flops_per_example: float  # forward + backward
    activation_bytes_per_example: float

    def as_dict(self) -> dict:
        return asdict(self)


_torch_conv_backward_flop = conv_backward_flop.__wrapped__  # the formula on shapes


def _conv_backward_flop(
    grad_out_shape, x_shape, w_shape, bias, stride, padding, dilation, transposed, output_padding, groups, output_mask, out_shape, **kwargs
) -> int:
    args = (grad_out_shape, x_shape, w_shape, bias, stride, padding, dilation, transposed, output_padding, groups)
    total = _torch_conv_backward_flop(*args, output_mask, out_shape=out_shape)
    weight_term = _torch_conv_backward_flop(*args, [False, output_mask[1], False], out_shape=out_shape)
    return total - weight_term + weight_term // groups


_FLOP_FORMULAS = {torch.ops.aten.convolution_backward: _conv_backward_flop}


def _saved_bytes(model: nn.Module, main: torch.Tensor, side: torch.Tensor) -> int:
    seen: dict[tuple[int, int], int] = {}

    def pack(t: torch.Tensor) -> torch.Tensor:
        # Views of one storage are saved once; count the storage by its address.
        key = (t.untyped_storage().data_ptr(), t.untyped_storage().nbytes())
        seen[key] = t.untyped_storage().nbytes()
        return t

    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        model(main, side).sum().backward()
    model.zero_grad(set_to_none=True)
    return sum(seen.values())


def _inputs(model: nn.Module, batch: int) -> tuple[torch.Tensor, torch.Tensor]:
    gen = torch.Generator().manual_seed(0)
    main = torch.rand(batch, *model.main_shape, generator=gen)
    side = torch.rand(batch, model.side_dim, generator=gen) * 2 - 1
    return main, side.requires_grad_(True)


def model_size(model: nn.Module, batch: int = 2) -> ModelSize:
    """Measure `model` (a SideChannelNet) on random inputs of `batch` examples."""
    params = sum(p.numel() for p in model.parameters())
    main, side = _inputs(model, batch)
    with FlopCounterMode(display=False, custom_mapping=_FLOP_FORMULAS) as counter:
        model(main, side).sum().backward()
    model.zero_grad(set_to_none=True)
    flops = counter.get_total_flops() / batch
    one = _saved_bytes(model, *_inputs(model, 1))
    two = _saved_bytes(model, *_inputs(model, 2))
    return ModelSize(params, flops, float(two - one))
