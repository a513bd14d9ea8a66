"""The one interface every architecture has: `model(main, side) -> output`.

main: (B, c, h, w) or (B, c, l, w, h) float; side: (B, d) float; output: (B, out_dim),
logits for classification, values for regression. Inputs are checked before any
compute; the check costs two reductions and can be switched off (`check_inputs=False`).
"""

from __future__ import annotations

import torch
from torch import nn

from sidechannel.errors import UserError
from sidechannel.models.spec import ResolvedSpec, resolve_spec


class SideChannelNet(nn.Module):
    """Base class of the architectures. Subclasses implement `fuse(main, side)`.

    `needs_conv`: why the architecture means nothing without a convolution in its spec
    (its side channel enters at one), or "" where it works on a fully connected network.
    Building it on a spec without one (`F100-F100`) is then a UserError saying why."""

    needs_conv: str = ""

    def __init__(self, *, main_shape: tuple[int, ...], side_dim: int, out_dim: int, spec: str):
        super().__init__()
        if side_dim < 1 or out_dim < 1:
            raise UserError(f"side_dim and out_dim must be >= 1, got {side_dim} and {out_dim}")
        self.main_shape = tuple(int(v) for v in main_shape)
        self.side_dim = int(side_dim)
        self.out_dim = int(out_dim)
        self.spec = spec
        self.resolved: ResolvedSpec = resolve_spec(spec, self.main_shape)
        if self.needs_conv and not self.resolved.has_conv:
            name = getattr(type(self), "arch_name", type(self).__name__)
            raise UserError(
                f"{name} needs a convolution in its network: {self.needs_conv}; spec {spec} has none. Give a spec with a "
                "C layer (e.g. C3/16-F100-F100), or use mixin, which joins the side channel to the fully connected layers"
            )
        self.ndim = len(self.main_shape) - 1
        self.check_inputs = True

    def forward(self, main: torch.Tensor, side: torch.Tensor) -> torch.Tensor:
        if self.check_inputs:
            self._check(main, side)
        return self.fuse(main, side)

    def fuse(self, main: torch.Tensor, side: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def _check(self, main: torch.Tensor, side: torch.Tensor) -> None:
        name = type(self).__name__
        for label, t in (("main", main), ("side", side)):
            if not isinstance(t, torch.Tensor):
                raise UserError(f"{name}: {label} must be a torch.Tensor, got {type(t).__name__}")
            if not t.is_floating_point():
                raise UserError(f"{name}: {label} must be a floating tensor, got {t.dtype}")
        if main.dim() != len(self.main_shape) + 1 or tuple(main.shape[1:]) != self.main_shape:
            raise UserError(f"{name}: main has shape {tuple(main.shape)}, expected (B, {', '.join(map(str, self.main_shape))})")
        if side.dim() != 2 or side.shape[1] != self.side_dim:
            raise UserError(f"{name}: side has shape {tuple(side.shape)}, expected (B, {self.side_dim})")
        if side.shape[0] != main.shape[0]:
            raise UserError(f"{name}: main has batch {main.shape[0]} but side has batch {side.shape[0]}")
        for label, t in (("main", main), ("side", side)):
            if not torch.isfinite(t).all():
                raise UserError(f"{name}: {label} holds NaN or inf (check_inputs=False skips this test)")
