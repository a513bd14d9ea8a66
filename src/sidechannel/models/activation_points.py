"""Point activation map (beyond the paper): the activation map of Section III-B as a sum
of Gaussian bumps around `points` positions in the grid, each position a function of the
side channel.

On the paper's robotic problems the side channel is, or determines, positions in the
grid: a path's start and goal, a swept arm's links. The cells that decide the label are
the ones near those positions or between them (a point of the segment start -> goal is
(1 - t) start + t goal, a linear function of the side channel). The fully connected map
(`activation`) must learn each cell's relevance separately and the coordinate map
(`activation-coord`) a function of cell and side at once; this map only learns where to
look, `points` positions per example, and looks there with bumps whose width it learns
too. Where the side channel begins with two points of the grid (a start and a goal),
`init=segment` starts the positions evenly along the segment between them, the map an
oracle would draw for a straight path; they are learned from there. From torch's random
initialization instead, the positions do not find the path on Simulation
(docs/results/plateaus.md). Where it begins with a position and a velocity (Col 2D V),
`init=ray` starts them along the ray ahead, position + s velocity, s evenly in
(0, `reach`]: point k then stands for the moment s (in the side channel's scaled units),
and with `heights` each bump's height is learned too, so the map can tell the CNN which
moment an occupied cell on the ray belongs to. `mix` also gives the FC stage the side
channel (as `hybrid` does): what the masked grid cannot show (the speed, a ray that
meets only the edge). The map is spatially coherent by construction, its
parameters do not grow with the grid, and its gradient reaches a position from every
occupied cell under its bump.

    p_k(side) = locate(side)[k]                    (k = 1 .. points; linear or an MLP)
    map[b, :, cell] = out_act( sum_k h_k exp(-|x(cell) - p_k(side[b])|^2 / (2 w_k^2)) )

x(cell) is the centre of the cell, each axis scaled to [-1, 1] as `scale_side` scales a
position over the grid's range (cell i of n at -1 + (2 i + 1) / n), so that a position of
the side channel whose range is the grid's (the path problems': 0 to n cells) and the
cell it lies in have the same coordinates. The widths w_k start at `width` cells (of the
grid's longest axis) and are learned; the heights h_k are 1, or learned from 1
(`heights`); the map is one value per cell shared by the main channel's channels. A
Gaussian is a product over the axes, so the map is a sum of outer products of per-axis
factors: B x points x cells multiply-adds and exponentials only along the axes.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from sidechannel.errors import UserError
from sidechannel.models.activation import MapModulated, check_out_act
from sidechannel.models.blocks import mlp
from sidechannel.models.registry import register_model

# init: what it needs of the side channel (for the error message).
_STARTS = {
    "random": "",
    "segment": "between the side channel's first two points",
    "ray": "along the ray from the side channel's first point along its second vector",
}


class PointsMap(nn.Module):
    """side (B, d) -> map (B, c, *spatial): a Gaussian bump of learned width around each
    of `points` positions that `locate` computes from the side channel, summed."""

    def __init__(
        self,
        side_dim: int,
        main_shape: tuple[int, ...],
        *,
        points: int,
        hidden: int,
        width: float,
        init: str = "random",
        reach: float = 2.0,
        heights: bool = False,
    ):
        super().__init__()
        c, *spatial = main_shape
        self.channels, self.spatial, self.points = c, tuple(spatial), points
        for axis, n in enumerate(self.spatial):  # each axis's cell centres, scaled to [-1, 1]
            self.register_buffer(f"centres{axis}", (2 * torch.arange(n, dtype=torch.float32) + 1) / n - 1, persistent=False)
        self.locate = mlp(side_dim, [hidden] if hidden > 0 else [], points * len(spatial))
        self.log_width = nn.Parameter(torch.full((points,), math.log(width * 2 / max(spatial))))  # cells -> [-1, 1] units
        self.height = nn.Parameter(torch.ones(points)) if heights else None
        if init == "segment":
            self._start_along(lambda t: (1 - t, t))
        elif init == "ray":
            self._start_along(lambda t: (1.0, reach * t))

    def _start_along(self, coefficients) -> None:
        """Point k (of K) at c_a a + c_b b, (c_a, c_b) = coefficients(t), t = (k + 1/2) / K,
        where a and b are the side channel's first two ndim-vectors: with (1 - t, t) the
        points lie evenly on the segment a -> b (a start and a goal), with (1, reach t)
        evenly on the ray from a along b (a position and a velocity)."""
        layer, nd = self.locate[-1], len(self.spatial)
        with torch.no_grad():
            layer.weight.zero_()
            layer.bias.zero_()
            for k in range(self.points):
                c_a, c_b = coefficients((k + 0.5) / self.points)
                for axis in range(nd):
                    layer.weight[k * nd + axis, axis] = c_a
                    layer.weight[k * nd + axis, nd + axis] = c_b

    def positions(self, side: torch.Tensor) -> torch.Tensor:
        """(B, points, ndim): where the map looks, in the cells' [-1, 1] coordinates."""
        return self.locate(side).view(side.shape[0], self.points, len(self.spatial))

    def forward(self, side: torch.Tensor) -> torch.Tensor:
        p = self.positions(side)
        inv = (0.5 * torch.exp(-2 * self.log_width))[None, :, None]
        # A Gaussian is a product over the axes, so the sum of bumps is a sum of outer
        # products: per axis (B, points, n) factors, joined by outer products and one
        # batched matrix product over the points (B x points x cells multiply-adds, and
        # exponentials only along the axes).
        g = [torch.exp(-((getattr(self, f"centres{a}").to(side.dtype) - p[:, :, a, None]) ** 2) * inv) for a in range(len(self.spatial))]
        acc = g[0] if self.height is None else g[0] * self.height[None, :, None]  # a grid has two axes or more
        for factor in g[1:-1]:
            acc = (acc[..., :, None] * factor[..., None, :]).flatten(2)  # (B, points, cells so far)
        m = acc.transpose(1, 2) @ g[-1]  # (B, cells of the other axes, n of the last)
        return m.reshape(side.shape[0], 1, *self.spatial).expand(-1, self.channels, *self.spatial)


@register_model("activation-points")
class ActivationPoints(MapModulated):
    """Options:
    points:  positions per example the map looks at (one Gaussian bump each).
    hidden:  neurons of the hidden layer computing the positions from the side channel
             (0: the positions are linear in it, as a segment's points are in its ends).
    width:   the bumps' initial width (standard deviation), in cells of the grid's longest
             axis; each bump's width is learned from there.
    init:    where the positions start: "random" (default; torch's initialization of the
             layer), "segment": evenly along the segment between the side channel's
             first two positions, for a side channel that begins with two points of the
             grid (a start and a goal: 2D Block, 2D Indep, 3D Block, Simulation), or
             "ray": evenly along position + s velocity, 0 < s <= reach, for one that
             begins with a position and a velocity (Col 2D V). Both need hidden=0; the
             positions are learned from there.
    reach:   with init=ray, how far ahead the last point starts, in the side channel's
             scaled units (on Col 2D V, 1 is 10 time units: the default 2 reaches the
             grid's width at the top speed, 20 cells at the slowest).
    heights: 1 = each bump's height is learned (from 1; else every bump has height 1).
    mix:     1 = the FC stage also sees the side channel, as in mix-in (`hybrid`).
    out_act: nonlinearity on the summed bumps: "none" (default; the sum is >= 0 while the
             heights are), "sigmoid", "relu".
    """

    def __init__(
        self,
        *,
        main_shape,
        side_dim,
        out_dim,
        spec,
        points: int = 32,
        hidden: int = 0,
        width: float = 2.0,
        init: str = "random",
        reach: float = 2.0,
        heights: int = 0,
        mix: int = 0,
        out_act: str = "none",
    ):
        super().__init__(main_shape=main_shape, side_dim=side_dim, out_dim=out_dim, spec=spec)
        check_out_act("activation-points", out_act)
        if points < 1 or hidden < 0 or not width > 0:
            raise UserError(f"activation-points: points must be >= 1, hidden >= 0 and width > 0, got {points}, {hidden} and {width}")
        if init not in _STARTS:
            raise UserError(f"activation-points: init must be one of {', '.join(_STARTS)}, got {init!r}")
        if heights not in (0, 1) or mix not in (0, 1) or not reach > 0:
            raise UserError(f"activation-points: heights and mix must be 0 or 1 and reach > 0, got {heights}, {mix} and {reach}")
        nd = len(self.main_shape) - 1
        if init != "random" and (hidden != 0 or side_dim < 2 * nd):
            raise UserError(
                f"activation-points: init={init} starts the positions {_STARTS[init]}, "
                f"so it needs hidden=0 and a side channel of at least {2 * nd} numbers on a {nd}D grid, got hidden={hidden} and {side_dim}"
            )
        map_net = PointsMap(
            side_dim, self.main_shape, points=points, hidden=hidden, width=width, init=init, reach=reach, heights=bool(heights)
        )
        self._use_map(map_net, out_act, out_dim)
        if mix:
            self._mix_side_into_the_head(side_dim, out_dim)  # the FC stage also sees x_s
