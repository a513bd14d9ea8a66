"""Activation map + mix-in, the hybrid the paper's conclusion suggests (Section VI): the
side channel both modulates the main channel through the activation map of Section
III-B and joins the flattened conv features before the FC stage as in mix-in (III-C)."""

from __future__ import annotations

from sidechannel.models.activation import ActivationMap
from sidechannel.models.registry import register_model


@register_model("hybrid")
class Hybrid(ActivationMap):
    """Options (as activation's):
    hidden:  neurons per hidden layer of the map net.
    depth:   hidden layers of the map net.
    out_act: nonlinearity on the map: "sigmoid" (default), "relu", "none".
    """

    def __init__(self, *, main_shape, side_dim, out_dim, spec, hidden: int = 1000, depth: int = 2, out_act: str = "sigmoid"):
        super().__init__(main_shape=main_shape, side_dim=side_dim, out_dim=out_dim, spec=spec, hidden=hidden, depth=depth, out_act=out_act)
        self._mix_side_into_the_head(side_dim, out_dim)  # the FC stage also sees x_s
