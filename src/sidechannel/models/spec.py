"""The paper's layer notation (Table I), parsed and checked against a main-channel shape.

`C3/50-M2-C4/30-M2-F100-F100` reads: a convolution with 50 kernels of side 3, a 2x
max-pool, a convolution with 30 kernels of side 4, a 2x max-pool, then two fully
connected layers of width 100. `Cx/y` takes a scalar side or a tuple shape such as
`C(2,2,3)/50`; `Mx` pools with rate x per side (a tuple is accepted as well); `Fx` is a
fully connected layer of width x. Convolutions are valid (unpadded) and every layer is
followed by ReLU, as in the paper (Section III-A). The output layer is not written: its
size follows from the task.

Beyond the paper, what compute-efficient CNNs use, opt-in by suffixes of a convolution,
written in this order: `Cx/y[sz][p][n]`.

    s z   stride z per axis (a side or a tuple, like the kernel): `C5/32s2`, `C2/16s(2,2,1)`
    p     'same' padding: (k - 1) / 2 zeros on both sides of every axis, so with stride 1
          the output keeps the input's size; odd kernels only (an even one is rejected)
    n     batch norm between the convolution and its ReLU; the convolution then has no
          bias of its own (the norm's shift replaces it), except where its kernels are
          generated per example (the input-modulated kernel)

An axis of size s under kernel k, padding q (0, or (k - 1) / 2 with `p`) and stride z
gives floor((s + 2q - k) / z) + 1 cells, as torch's convolutions do. `C3/32s2pn` on
1x100x100 gives 32x50x50. Without a suffix a token means what the paper's does, so every
Table I network builds exactly as before.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

from sidechannel.errors import UserError
from sidechannel.limits import MAX_LAYER_SIZE, MAX_SPEC_CHARS, digits, short


@dataclass(frozen=True)
class Conv:
    kernel: tuple[int, ...]  # one entry per spatial axis
    channels: int
    token: str
    stride: tuple[int, ...] = (1,)
    same: bool = False  # 'same' padding, (k - 1) / 2 per side (`p`)
    norm: bool = False  # batch norm before the ReLU (`n`)

    @property
    def padding(self) -> tuple[int, ...]:
        """Zeros added on each side of every axis."""
        return tuple((k - 1) // 2 if self.same else 0 for k in self.kernel)


@dataclass(frozen=True)
class Pool:
    rate: tuple[int, ...]
    token: str


@dataclass(frozen=True)
class FC:
    width: int
    token: str


Layer = Conv | Pool | FC

_SIZE = r"(\d+|\(\s*\d+(?:\s*,\s*\d+)*\s*\))"
_CONV = re.compile(rf"C{_SIZE}/(\d+)(?:s{_SIZE})?(p?)(n?)")
_POOL = re.compile(rf"M{_SIZE}")
_FC = re.compile(r"F(\d+)")


def _size(text: str) -> tuple[int, ...]:
    return tuple(_number(v) for v in text.strip("()").split(","))


class _TooLarge(Exception):
    """A number in a token above MAX_LAYER_SIZE (its text is the message)."""


def _number(text: str) -> int:
    # Checked on the digits, before int() (which refuses more than 4,300 of them).
    digits = text.strip().lstrip("0")
    if len(digits) > len(str(MAX_LAYER_SIZE)) or int(digits or 0) > MAX_LAYER_SIZE:
        raise _TooLarge(text.strip())
    return int(digits or 0)


def _tokens(spec: str) -> list[str]:
    # Split on '-' outside parentheses; no token contains a '-' of its own.
    if not isinstance(spec, str) or not spec.strip():
        raise UserError("empty layer spec; expected tokens like C3/50-M2-F100")
    if len(spec) > MAX_SPEC_CHARS:
        raise UserError(f"layer spec {short(spec)} is longer than {MAX_SPEC_CHARS:,} characters (sidechannel.limits.MAX_SPEC_CHARS)")
    return [t.strip() for t in spec.strip().split("-")]


def parse_spec(spec: str) -> list[Layer]:
    """Parse a layer string into layers, without any shape check."""
    layers: list[Layer] = []
    for token in _tokens(spec):
        try:
            layer = _layer(token)
        except _TooLarge as err:
            raise UserError(
                f"layer token {short(token)} in spec {short(spec, 80)} has a size {digits(str(err))} above "
                f"{MAX_LAYER_SIZE:,} (sidechannel.limits.MAX_LAYER_SIZE)"
            ) from None
        if layer is None:
            raise UserError(
                f"bad layer token {short(token)} in spec {short(spec, 80)}; expected Cx/y (x a side or a "
                "tuple like (2,2,3), y kernels; then optionally sz stride, p same padding, n batch norm, "
                "in that order), Mx (pool rate) or Fx (width)"
            )
        if isinstance(layer, Conv) and layer.same and any(k % 2 == 0 for k in layer.kernel):
            raise UserError(f"layer token {short(token)} in spec {short(spec, 80)}: 'same' padding (p) needs an odd kernel")
        if any(v <= 0 for v in _values(layer)):
            raise UserError(f"layer token {token!r} in spec {spec!r} has a zero size")
        if layers and isinstance(layers[-1], FC) and not isinstance(layer, FC):
            raise UserError(
                f"layer token {token!r} in spec {spec!r} comes after a fully connected layer; convolutions and pools must all come first"
            )
        layers.append(layer)
    return layers


def _layer(token: str) -> Layer | None:
    if m := _CONV.fullmatch(token):
        stride = _size(m[3]) if m[3] else (1,)
        return Conv(_size(m[1]), _number(m[2]), token, stride, same=bool(m[4]), norm=bool(m[5]))
    if m := _POOL.fullmatch(token):
        return Pool(_size(m[1]), token)
    if m := _FC.fullmatch(token):
        return FC(_number(m[1]), token)
    return None


def _values(layer: Layer) -> tuple[int, ...]:
    if isinstance(layer, Conv):
        return (*layer.kernel, layer.channels, *layer.stride)
    if isinstance(layer, Pool):
        return layer.rate
    return (layer.width,)


@dataclass(frozen=True)
class ResolvedSpec:
    """A spec checked against a main-channel shape.

    conv:   the Conv/Pool layers, each with its kernel, stride or rate expanded to the grid's rank.
    fc:     widths of the fully connected layers.
    shapes: the (channels, *spatial) tensor shape before the first layer and after each
            conv-stage layer; shapes[-1] is what the FC stage flattens.
    """

    conv: list[Conv | Pool]
    fc: list[int]
    shapes: list[tuple[int, ...]]

    @property
    def flat_features(self) -> int:
        return math.prod(self.shapes[-1])

    @property
    def has_conv(self) -> bool:
        """Whether the network convolves the grid at all (a spec of F layers alone reads it flat)."""
        return any(isinstance(layer, Conv) for layer in self.conv)

    @property
    def pool_indices(self) -> list[int]:
        """Position in `conv` of each pooling layer, in order."""
        return [i for i, layer in enumerate(self.conv) if isinstance(layer, Pool)]


def conv_output(spatial, kernel, stride, padding) -> tuple[int, ...]:
    """Output size per axis of a convolution: floor((s + 2q - k) / z) + 1."""
    return tuple((s + 2 * q - k) // z + 1 for s, k, z, q in zip(spatial, kernel, stride, padding))


def _expand(size: tuple[int, ...], rank: int, token: str, shape: tuple[int, ...]) -> tuple[int, ...]:
    if len(size) == 1:
        return size * rank
    if len(size) != rank:
        raise UserError(f"layer {token!r} gives a {len(size)}-tuple but its input {shape} has {rank} spatial axes")
    return size


def resolve_spec(spec: str | list[Layer], main_shape: tuple[int, ...]) -> ResolvedSpec:
    """Check `spec` against `main_shape` = (c, *spatial) and compute every layer's shape.

    Raises UserError naming the token and the shape it met when a kernel or pool is
    larger than its input or a tuple has the wrong rank."""
    layers = parse_spec(spec) if isinstance(spec, str) else list(spec)
    if len(main_shape) not in (3, 4):
        raise UserError(f"main-channel shape {tuple(main_shape)} must be (c, h, w) or (c, l, w, h)")
    rank = len(main_shape) - 1
    shape = tuple(int(v) for v in main_shape)
    shapes = [shape]
    conv: list[Conv | Pool] = []
    fc: list[int] = []
    for layer in layers:
        if isinstance(layer, FC):
            fc.append(layer.width)
            continue
        if isinstance(layer, Conv):
            k = _expand(layer.kernel, rank, layer.token, shape)
            z = _expand(layer.stride, rank, layer.token, shape)
            layer = Conv(k, layer.channels, layer.token, z, layer.same, layer.norm)
            if any(ki > si + 2 * qi for ki, si, qi in zip(k, shape[1:], layer.padding)):
                raise UserError(f"kernel of {layer.token!r} is larger than its input {shape}")
            shape = (layer.channels, *conv_output(shape[1:], k, z, layer.padding))
            conv.append(layer)
        else:
            r = _expand(layer.rate, rank, layer.token, shape)
            if any(ri > si for ri, si in zip(r, shape[1:])):
                raise UserError(f"pool of {layer.token!r} is larger than its input {shape}")
            shape = (shape[0], *(si // ri for si, ri in zip(shape[1:], r)))
            conv.append(Pool(r, layer.token))
        shapes.append(shape)
    return ResolvedSpec(conv, fc, shapes)


def default_spec(grid_shape: tuple[int, ...]) -> str:
    """The network for a grid (h, w) or (l, w, h) when none is given (`build_model`
    without `spec`, `sidechannel import` without `--spec`): the paper's 2D Block network
    (Table I, `C3/50-M2-C4/30-M2-F100-F100`) grown or shrunk to the grid.

    Rule: conv-pool stages `C3/k-M2` (50 kernels in the first, 30 after, as in that
    network) are added while the largest side of the feature map is above 8 cells and
    the smallest is at least 6 (so the next 3-wide kernel and 2x pool fit), at most four
    stages; then `F100-F100`. Why: every Table I network pools its grid down to a map of
    3 to 9 cells a side before the fully connected layers (20x20 to 3x3 in two stages,
    100x100 to 9x9 in three), which keeps the flattened features, and so the parameter
    count, small whatever the grid size. 20x20 gets `C3/50-M2-C3/30-M2-F100-F100` (a 3x3
    map, as the paper's), 100x100 four stages down to 4x4, 52x52x34 three down to 4x4x2;
    a grid whose smallest side is 3 to 5 gets one unpooled `C3/50`.

    A grid with a side below 3 cells has no room for a convolution: a network without
    one ignores what the grid's cells are next to, and on a grid with a side of 1 it is
    most often a channel axis taken for a grid axis. It is a UserError asking for a
    network (a spec such as `F100-F100`), never a silent fully connected default."""
    sides = [int(s) for s in grid_shape]
    if len(sides) not in (2, 3) or min(sides) < 1:
        raise UserError(f"grid shape {tuple(grid_shape)} must be (h, w) or (l, w, h) of positive sizes, without a channel axis")
    if min(sides) < 3:
        grid = "x".join(map(str, sides))
        channel = "; a side of 1 is most often a channel axis, which grids do not have: drop it" if 1 in sides else ""
        raise UserError(
            f"a {grid} grid has a side below 3 cells, too small for the default network's first convolution (C3){channel}; "
            "for a network without a convolution give one, e.g. spec F100-F100 (--spec)"
        )
    tokens = []
    while len(tokens) < 4 and min(sides) >= 6 and (not tokens or max(sides) > 8):
        tokens.append(f"C3/{50 if not tokens else 30}-M2")
        sides = [(s - 2) // 2 for s in sides]
    if not tokens:
        tokens.append("C3/50")
    return "-".join([*tokens, "F100-F100"])
