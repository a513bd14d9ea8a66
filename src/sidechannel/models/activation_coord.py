"""Coordinate activation map (beyond the paper): the activation map of Section III-B
computed cell by cell by one small MLP of the cell's coordinates and the side channel,
the same MLP at every cell.

The paper's fully connected map has a free output per cell, so it must learn the map of
every cell separately; the deconvolutional map (`activation-deconv`) shares kernels
between neighbours but builds the map from a code through several doublings. On the
paper's problems the map that matters is geometric: the cells near the segment from the
start to the goal, or along the arm's sweep. Given the centre of a cell and the side
channel's positions, "how near is this cell to that segment" is a smooth low-dimensional
function, which one MLP can learn once for all cells. The map is spatially coherent by
construction (a continuous function of the coordinates), its parameters do not grow with
the grid, and it is translation-aware without being told where anything is.

    map[b, :, cell] = out_act( W_L relu( ... relu( W_c x(cell) + W_s side[b] + b_1 ) ... ) )

x(cell) is the centre of the cell, each axis scaled to [-1, 1] as `scale_side` scales a
position over the grid's range (cell i of n at -1 + (2 i + 1) / n). The first layer is
split into its coordinate and side parts, so it costs one matrix product per example
and one per cell, added by broadcasting; the deeper layers run on all cells at once
(B x cells x hidden activations, the map's whole cost: on a 100x100 grid `stride=2`
evaluates it on 50x50 blocks, each block's value shared by its 4 cells). The output nonlinearity defaults to `relu`, not the FC
map's sigmoid: a sigmoid map starts at 0.5 everywhere, which passes the bare grid through,
and where the grid alone tells little (Simulation) that keeps a map at chance
(docs/results/plateaus.md).
"""

from __future__ import annotations

import torch
from torch import nn

from sidechannel.errors import UserError
from sidechannel.models.activation import MapModulated, check_out_act
from sidechannel.models.blocks import mlp
from sidechannel.models.registry import register_model


def block_centres(spatial: tuple[int, ...], stride: int = 1) -> torch.Tensor:
    """(prod(blocks), len(spatial)): the centre of every block of `stride` cells per axis
    (the last block of an axis may be shorter), row-major, each axis of n cells scaled to
    [-1, 1]; with stride 1, cell i's centre, -1 + (2 i + 1) / n."""
    axes = []
    for n in spatial:
        first = torch.arange(0, n, stride, dtype=torch.float32)
        axes.append((first + torch.clamp(first + stride, max=n)) / n - 1)  # the block's mid-point
    return torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1).reshape(-1, len(spatial))


class CoordMap(nn.Module):
    """side (B, d) -> map (B, c, *spatial), before the output nonlinearity: evaluated at
    the centre of every block of `stride` cells per axis, each block's value given to all
    its cells."""

    def __init__(self, side_dim: int, main_shape: tuple[int, ...], *, hidden: int, depth: int, stride: int = 1, bilinear: bool = False):
        super().__init__()
        c, *spatial = main_shape
        self.spatial, self.stride = tuple(spatial), stride
        self.blocks = tuple(-(-n // stride) for n in spatial)
        self.register_buffer("centres", block_centres(self.spatial, stride), persistent=False)  # (N, ndim)
        self.coord_in = nn.Linear(len(spatial), hidden)
        self.side_in = nn.Linear(side_dim, hidden, bias=False)
        # bilinear: each hidden unit also sees (p . x)(q . side), products of a coordinate and a
        # side input, which a cross product such as (goal - start) x (cell - start) is made of.
        self.coord_gate = nn.Linear(len(spatial), hidden, bias=False) if bilinear else None
        self.side_gate = nn.Linear(side_dim, hidden, bias=False) if bilinear else None
        self.rest = mlp(hidden, [hidden] * (depth - 1), c)

    def forward(self, side: torch.Tensor) -> torch.Tensor:
        x = self.centres.to(side.dtype)
        h = self.coord_in(x)[None] + self.side_in(side)[:, None]  # (B, N, hidden)
        if self.coord_gate is not None:
            h = h + self.coord_gate(x)[None] * self.side_gate(side)[:, None]
        m = self.rest(torch.relu(h))  # (B, N, c)
        m = m.transpose(1, 2).reshape(side.shape[0], -1, *self.blocks)
        if self.stride > 1:
            for axis, n in enumerate(self.spatial):
                m = m.repeat_interleave(self.stride, dim=2 + axis).narrow(2 + axis, 0, n)
        return m


@register_model("activation-coord")
class ActivationCoord(MapModulated):
    """Options:
    hidden:  neurons per hidden layer of the per-cell MLP.
    depth:   hidden layers of the per-cell MLP (at least 1).
    stride:  cells per axis that share one value of the map (1: every cell its own; 2
             on a 100x100 grid: the MLP runs on 50x50 block centres, a quarter of the cost).
    bilinear: also give the first layer products of the coordinates and the side inputs.
    out_act: nonlinearity on the map: "relu" (default), "sigmoid", "none".
    """

    def __init__(
        self,
        *,
        main_shape,
        side_dim,
        out_dim,
        spec,
        hidden: int = 32,
        depth: int = 2,
        stride: int = 1,
        bilinear: bool = False,
        out_act: str = "relu",
    ):
        super().__init__(main_shape=main_shape, side_dim=side_dim, out_dim=out_dim, spec=spec)
        check_out_act("activation-coord", out_act)
        if hidden < 1 or depth < 1 or stride < 1:
            raise UserError(f"activation-coord: hidden, depth and stride must be >= 1, got {hidden}, {depth} and {stride}")
        self._use_map(CoordMap(side_dim, self.main_shape, hidden=hidden, depth=depth, stride=stride, bilinear=bilinear), out_act, out_dim)
