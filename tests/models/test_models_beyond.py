"""Behaviour of the architectures beyond the paper (issue 6): the extensions its
Section VI proposes (activation-deconv, hybrid, compact-stack) and the modern peers
(film, coordconv). Shapes, gradients and batch independence are in test_models.py,
which runs over the whole registry; what each does on a network without a convolution, at
the end."""

from __future__ import annotations

import itertools
import math

import pytest
import torch

from sidechannel.errors import UserError
from sidechannel.models import build_model, list_models
from sidechannel.models.activation_deconv import deconv_plan
from sidechannel.models.coordconv import coordinates
from sidechannel.models.registry import model_class
from sidechannel.models.summary import model_size

BLOCK_2D = dict(main_shape=(1, 20, 20), side_dim=4, out_dim=2, spec="C3/50-M2-C4/30-M2-F100-F100")


def n_params(module: torch.nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def side_batch(batch: int, d: int, seed: int = 0) -> torch.Tensor:
    return torch.rand(batch, d, generator=torch.Generator().manual_seed(seed)) * 2 - 1


# --- activation-deconv -------------------------------------------------------------


@pytest.mark.parametrize(
    "spatial,code,doublings",
    [
        ((20, 20), (3, 3), 3),  # 3x3 -> 24x24, cropped to 20x20
        ((100, 100), (4, 4), 5),  # -> 128x128
        ((52, 52, 34), (4, 4, 3), 4),  # Col Arm: -> 64x64x48
        ((20, 20, 20), (3, 3, 3), 3),
        ((12, 10), (3, 3), 2),  # non-square: -> 12x12, cropped to 12x10
        ((3, 2), (3, 2), 0),  # already no bigger than the code
    ],
)
def test_deconv_plan_by_hand(spatial, code, doublings):
    assert deconv_plan(spatial, base=4) == (code, doublings)


@pytest.mark.parametrize(
    "main_shape,spec",
    [
        ((1, 52, 52, 34), "C3/2-M4-F4"),
        ((1, 100, 100), "C3/2-M4-F4"),
        ((1, 20, 20, 20), "C3/2-F4"),
        ((2, 12, 10), "C3/2-F4"),
        ((1, 3, 2), "C2/2-F4"),
    ],
)
def test_deconv_map_has_the_main_channel_shape(main_shape, spec):
    torch.manual_seed(0)
    model = build_model("activation-deconv", main_shape=main_shape, side_dim=3, out_dim=1, spec=spec)
    side = side_batch(2, 3)
    amap = model.activation_map(side)
    assert amap.shape == (2, *main_shape)
    assert ((amap > 0) & (amap < 1)).all()  # sigmoid
    assert not torch.allclose(amap[0], amap[1])  # it depends on the side input


def test_deconv_map_parameters_by_hand_and_against_the_fc_map():
    torch.manual_seed(0)
    deconv = build_model("activation-deconv", **BLOCK_2D)
    # Code net 4 -> 64 -> 64 -> 32 x 3x3; transposed convs (kernel 4x4) 32 -> 16 -> 8 -> 1.
    code_net = (4 * 64 + 64) + (64 * 64 + 64) + (64 * 288 + 288)
    grow = (32 * 16 * 16 + 16) + (16 * 8 * 16 + 8) + (8 * 1 * 16 + 1)
    assert n_params(deconv.map_net) == code_net + grow == 33_593
    fc_map = build_model("activation", **BLOCK_2D).map_net  # the paper's Activation 1000
    assert n_params(fc_map) > 40 * n_params(deconv.map_net)
    # The FC map's last layer grows with h * w; the deconv map's size barely moves.
    big = build_model("activation-deconv", main_shape=(1, 100, 100), side_dim=4, out_dim=1, spec="C7/4-M8-F8")
    assert n_params(big.map_net) < 1.5 * n_params(deconv.map_net)


# --- activation-coord --------------------------------------------------------------


def naive_coord_map(model, side: torch.Tensor, centre_of) -> torch.Tensor:
    """The per-cell MLP evaluated cell by cell, on the concatenation [coordinates, side]
    with the two first-layer matrices joined into one: a second method for the map."""
    net = model.map_net
    first = torch.nn.Linear(net.coord_in.in_features + net.side_in.in_features, net.coord_in.out_features)
    with torch.no_grad():
        first.weight.copy_(torch.cat([net.coord_in.weight, net.side_in.weight], dim=1))
        first.bias.copy_(net.coord_in.bias)
    c, *spatial = model.main_shape
    out = torch.empty(side.shape[0], c, *spatial)
    for index in torch.cartesian_prod(*[torch.arange(n) for n in spatial]).reshape(-1, len(spatial)).tolist():
        x = torch.tensor(centre_of(index, spatial), dtype=torch.float32).expand(side.shape[0], -1)
        h = first(torch.cat([x, side], dim=1))
        if net.coord_gate is not None:  # the bilinear terms, cell by cell
            h = h + net.coord_gate(x) * net.side_gate(side)
        value = net.rest(torch.relu(h))  # (B, c)
        out[(slice(None), slice(None), *index)] = value
    return out


@pytest.mark.parametrize("bilinear", [False, True])
def test_coord_map_equals_the_mlp_evaluated_cell_by_cell(bilinear):
    torch.manual_seed(0)
    model = build_model("activation-coord", main_shape=(1, 5, 4), side_dim=3, out_dim=2, spec="C2/2-F4", bilinear=bilinear)
    side = side_batch(3, 3)
    centre = lambda index, spatial: [-1 + (2 * i + 1) / n for i, n in zip(index, spatial)]  # noqa: E731
    with torch.no_grad():
        torch.testing.assert_close(model.map_net(side), naive_coord_map(model, side, centre))
    amap = model.activation_map(side)
    assert amap.shape == (3, 1, 5, 4) and (amap >= 0).all()  # relu by default
    assert not torch.allclose(amap[0], amap[1])  # it depends on the side input


def test_coord_map_with_a_stride_gives_each_block_its_centre_value():
    """Blocks of 2 cells per axis on a 5x3x3 grid, the last block of each axis one cell:
    every cell takes the MLP's value at its block's mid-point, counted by hand."""
    torch.manual_seed(0)
    model = build_model("activation-coord", main_shape=(1, 5, 3, 3), side_dim=2, out_dim=1, spec="C2/2-F4", stride=2)
    side = side_batch(2, 2)

    def centre(index, spatial):
        lo = [2 * (i // 2) for i in index]
        return [(a + min(a + 2, n)) / n - 1 for a, n in zip(lo, spatial)]

    with torch.no_grad():
        torch.testing.assert_close(model.map_net(side), naive_coord_map(model, side, centre))
    # Its parameters do not grow with the grid.
    big = build_model("activation-coord", main_shape=(1, 100, 100), side_dim=4, out_dim=1, spec="C7/4-M8-F8")
    small = build_model("activation-coord", main_shape=(1, 20, 20), side_dim=4, out_dim=1, spec="C3/4-M2-F8")
    assert n_params(big.map_net) == n_params(small.map_net) == (2 * 32 + 32) + 4 * 32 + (32 * 32 + 32) + (32 + 1)


def test_coord_map_options_are_checked():
    with pytest.raises(UserError, match="stride must be >= 1"):
        build_model("activation-coord", **BLOCK_2D, stride=0)
    with pytest.raises(UserError, match="out_act must be one of"):
        build_model("activation-coord", **BLOCK_2D, out_act="tanh")


# --- activation-points -------------------------------------------------------------


def naive_points_map(model, side: torch.Tensor) -> torch.Tensor:
    """The sum of Gaussian bumps evaluated cell by cell, the distance in all axes at once."""
    net = model.map_net
    spatial = net.spatial
    positions = net.positions(side)  # (B, points, ndim)
    widths = torch.exp(net.log_width)
    heights = torch.ones(net.points) if net.height is None else net.height
    out = torch.zeros(side.shape[0], 1, *spatial)
    for index in itertools.product(*(range(n) for n in spatial)):
        centre = torch.tensor([-1 + (2 * i + 1) / n for i, n in zip(index, spatial)])
        d2 = ((positions - centre) ** 2).sum(-1)  # (B, points)
        out[(slice(None), 0, *index)] = (heights * torch.exp(-d2 / (2 * widths**2))).sum(1)
    return out


@pytest.mark.parametrize(("shape", "hidden", "heights"), [((1, 6, 5), 0, 0), ((1, 4, 3, 5), 8, 0), ((1, 2, 7), 0, 1), ((1, 3, 4, 2), 0, 1)])
def test_points_map_equals_the_bumps_summed_cell_by_cell(shape, hidden, heights):
    torch.manual_seed(0)
    model = build_model(
        "activation-points", main_shape=shape, side_dim=3, out_dim=2, spec="C2/2-F4", points=5, hidden=hidden, heights=heights
    )
    if heights:  # heights of their own, not the ones they start at
        with torch.no_grad():
            model.map_net.height.copy_(torch.tensor([1.0, -0.5, 2.0, 0.25, 3.0]))
    side = side_batch(3, 3)
    with torch.no_grad():
        torch.testing.assert_close(model.map_net(side), naive_points_map(model, side))
    assert not torch.allclose(model.activation_map(side)[0], model.activation_map(side)[1])  # it depends on the side input


def test_a_point_at_a_cell_centre_is_one_there_and_falls_by_the_width_in_cells():
    """One point placed by hand at cell (3, 7)'s centre of a 20x20 grid, width 2 cells: the
    map is 1 there and exp(-1/2) two cells away along either axis."""
    model = build_model("activation-points", **BLOCK_2D, points=1, width=2.0)
    layer = model.map_net.locate[0]
    with torch.no_grad():
        layer.weight.zero_()
        layer.bias.copy_(torch.tensor([-1 + 7 / 20, -1 + 15 / 20]))  # cells 3 and 7: -1 + (2 i + 1) / 20
    amap = model.activation_map(side_batch(1, 4))[0, 0]
    torch.testing.assert_close(amap[3, 7], torch.tensor(1.0))
    torch.testing.assert_close(amap[5, 7], torch.tensor(math.exp(-0.5)))
    torch.testing.assert_close(amap[3, 5], torch.tensor(math.exp(-0.5)))
    assert amap.argmax() == 3 * 20 + 7
    # The widths are learned, the map's parameters do not grow with the grid.
    assert model.map_net.log_width.requires_grad
    big = build_model("activation-points", main_shape=(1, 100, 100), side_dim=4, out_dim=1, spec="C7/4-M8-F8")
    assert n_params(big.map_net) == n_params(build_model("activation-points", **BLOCK_2D).map_net) == (4 + 1) * 32 * 2 + 32


def test_segment_init_puts_the_points_evenly_between_start_and_goal():
    """On a 3D grid, side (start, goal) = (a, b): point k of 4 at a + (k + 1/2) / 4 (b - a),
    so the map's largest cell is on the segment and the grid's far corner sees nothing."""
    model = build_model("activation-points", main_shape=(1, 20, 20, 20), side_dim=6, out_dim=2, spec="C3/4-M2-F8", points=4, init="segment")
    a, b = torch.tensor([-0.8, -0.6, -0.4]), torch.tensor([0.6, 0.2, 0.8])
    side = torch.cat([a, b])[None]
    expected = torch.stack([a + (k + 0.5) / 4 * (b - a) for k in range(4)])
    torch.testing.assert_close(model.map_net.positions(side)[0], expected)
    amap = model.activation_map(side)[0, 0]
    peak = torch.stack(torch.unravel_index(amap.argmax(), amap.shape))
    centre = -1 + (2 * peak + 1) / 20
    distance_to_line = torch.linalg.vector_norm(torch.linalg.cross(centre - a, b - a)) / torch.linalg.vector_norm(b - a)
    assert distance_to_line < 0.1  # within a cell of the segment
    assert amap[19, 19, 0] < 1e-6


def test_ray_init_puts_the_points_ahead_of_the_position_along_the_velocity():
    """Side (position, velocity) = (a, u) on a 2D grid, reach 1.5: point k of 3 at
    a + 1.5 (k + 1/2) / 3 u; the map is largest ahead of the position, nothing behind it."""
    model = build_model(
        "activation-points", main_shape=(1, 40, 40), side_dim=4, out_dim=1, spec="C3/4-M2-F8", points=3, init="ray", reach=1.5
    )
    a, u = torch.tensor([-0.5, 0.25]), torch.tensor([0.4, -0.2])
    expected = torch.stack([a + 1.5 * (k + 0.5) / 3 * u for k in range(3)])
    torch.testing.assert_close(model.map_net.positions(torch.cat([a, u])[None])[0], expected)
    amap = model.activation_map(torch.cat([a, u])[None])[0, 0]
    ahead, behind = (((p + 1) * 20).long() for p in (a + 0.75 * u, a - 0.75 * u))  # [-1, 1] -> the cell it lies in, of 40
    assert amap[ahead[0], ahead[1]] > 0.9
    assert amap[behind[0], behind[1]] < 1e-3


def test_heights_are_learned_and_mix_gives_the_head_the_side_channel():
    torch.manual_seed(0)
    plain = build_model("activation-points", **BLOCK_2D, points=4)
    both = build_model("activation-points", **BLOCK_2D, points=4, heights=1, mix=1)
    assert plain.map_net.height is None
    torch.testing.assert_close(both.map_net.height, torch.ones(4))
    assert n_params(both) - n_params(plain) == 4 + 4 * both.head.fc[0].out_features  # 4 heights, 4 side inputs to the first FC layer
    # An empty grid: the masked main channel is zero whatever the side channel, so only
    # the head's side inputs can tell two side vectors apart.
    empty, side = torch.zeros(2, *BLOCK_2D["main_shape"]), side_batch(2, 4)
    with torch.no_grad():
        assert torch.allclose(plain(empty, side)[0], plain(empty, side)[1])
        assert not torch.allclose(both(empty, side)[0], both(empty, side)[1])
    both(empty, side).sum().backward()
    assert both.map_net.height.grad is not None


def test_points_map_options_are_checked():
    with pytest.raises(UserError, match="points must be >= 1"):
        build_model("activation-points", **BLOCK_2D, points=0)
    with pytest.raises(UserError, match="width > 0"):
        build_model("activation-points", **BLOCK_2D, width=0.0)
    with pytest.raises(UserError, match="out_act must be one of"):
        build_model("activation-points", **BLOCK_2D, out_act="tanh")
    with pytest.raises(UserError, match="init must be one of random, segment, ray, got 'grid'"):
        build_model("activation-points", **BLOCK_2D, init="grid")
    with pytest.raises(UserError, match="heights and mix must be 0 or 1 and reach > 0, got 2, 0 and 2.0"):
        build_model("activation-points", **BLOCK_2D, heights=2)
    with pytest.raises(UserError, match="reach > 0, got 0, 0 and -1.0"):
        build_model("activation-points", **BLOCK_2D, init="ray", reach=-1.0)
    with pytest.raises(UserError, match="init=ray starts the positions along the ray .* got hidden=4 and 4"):
        build_model("activation-points", **BLOCK_2D, init="ray", hidden=4)
    with pytest.raises(
        UserError, match="init=segment .* needs hidden=0 and a side channel of at least 4 numbers on a 2D grid, got hidden=8 and 4"
    ):
        build_model("activation-points", **BLOCK_2D, init="segment", hidden=8)
    with pytest.raises(UserError, match="at least 6 numbers on a 3D grid, got hidden=0 and 1"):
        build_model("activation-points", main_shape=(1, 8, 8, 8), side_dim=1, out_dim=1, spec="C3/2-F4", init="segment")


# --- hybrid ------------------------------------------------------------------------


def test_hybrid_also_mixes_the_side_channel_in():
    """On an empty main channel the activation map has nothing to modulate, so the
    activation architecture's output cannot depend on x_s; the hybrid's still does,
    through its mix-in path."""
    torch.manual_seed(0)
    opts = dict(BLOCK_2D, hidden=16)
    act, hyb = build_model("activation", **opts), build_model("hybrid", **opts)
    assert hyb.head.fc[0].in_features == act.head.fc[0].in_features + 4
    empty, side = torch.zeros(3, 1, 20, 20), side_batch(3, 4)
    out_act, out_hyb = act(empty, side), hyb(empty, side)
    torch.testing.assert_close(out_act, out_act[:1].expand(3, -1))
    assert (out_hyb - out_hyb[:1]).abs().max() > 1e-4
    torch.testing.assert_close(hyb.activation_map(side), torch.sigmoid(hyb.map_net(side)).view(3, 1, 20, 20))


# --- compact-stack -----------------------------------------------------------------


@pytest.mark.parametrize("k", [1, 3])
def test_compact_stack_stacks_k_constant_channels(k):
    torch.manual_seed(0)
    model = build_model("compact-stack", **BLOCK_2D, channels=k)
    first = model.conv.blocks[0].conv
    assert first.in_channels == 1 + k
    seen = {}
    first.register_forward_hook(lambda mod, args, out: seen.update(x=args[0]))
    main, side = torch.rand(2, 1, 20, 20), side_batch(2, 4)
    model(main, side)
    x = seen["x"]
    assert x.shape == (2, 1 + k, 20, 20)
    torch.testing.assert_close(x[:, :1], main)
    code = model.side_net(side)  # (2, k)
    torch.testing.assert_close(x[:, 1:], code[:, :, None, None].expand(2, k, 20, 20))


def test_compact_stack_memory_grows_with_k_not_with_d():
    """Stacking's O((c + d) h w) becomes O((c + k) h w)."""
    kw = dict(main_shape=(1, 20, 20), out_dim=2, spec="C3/8-M2-F16")
    mem = lambda d, k: model_size(build_model("compact-stack", side_dim=d, channels=k, **kw)).activation_bytes_per_example  # noqa: E731
    assert abs(mem(6, 2) - mem(2, 2)) < 100  # d changes only the tiny side net
    assert mem(2, 6) - mem(2, 2) == pytest.approx(4 * 20 * 20 * 4, rel=0.02)  # 4 more saved h x w float maps


# --- film --------------------------------------------------------------------------


def _plain_twin(film: torch.nn.Module) -> torch.nn.Module:
    """The baseline CNN with the FiLM net's conv and FC weights."""
    base = build_model("baseline", main_shape=film.main_shape, side_dim=film.side_dim, out_dim=film.out_dim, spec=film.spec)
    missing, unexpected = base.load_state_dict(film.state_dict(), strict=False)
    assert not missing and all(".generator." in k for k in unexpected)
    return base


@pytest.mark.parametrize("main_shape,spec", [((1, 20, 20), BLOCK_2D["spec"]), ((1, 12, 10, 9), "C3/6-M2-C(2,2,1)/5-F12")])
def test_film_starts_as_the_plain_cnn(main_shape, spec):
    torch.manual_seed(0)
    film = build_model("film", main_shape=main_shape, side_dim=4, out_dim=2, spec=spec)
    base = _plain_twin(film)
    main, side = (torch.rand(6, *main_shape) < 0.3).float(), side_batch(6, 4)
    # Near zero at initialization (gamma and beta of std ~0.003 here; a default-initialized
    # generator misses by ~0.014 on outputs of size ~0.1).
    torch.testing.assert_close(film(main, side), base(main, side), atol=2e-3, rtol=0)
    for block in film.conv.blocks:
        if hasattr(block, "generator"):
            torch.nn.init.zeros_(block.generator[-1].weight)
    # With the generators' last layers at zero, it is exactly the plain CNN.
    torch.testing.assert_close(film(main, side), base(main, side), atol=1e-6, rtol=1e-6)


def test_film_scales_and_shifts_each_channel():
    torch.manual_seed(0)
    film = build_model("film", **BLOCK_2D, hidden=0)
    layer = film.conv.blocks[0]  # 1 -> 50 channels, generator linear: side -> 100
    gamma, beta = torch.linspace(-0.5, 0.5, 50), torch.linspace(-1.0, 1.0, 50)
    with torch.no_grad():
        layer.generator[-1].weight.zero_()
        layer.generator[-1].bias.copy_(torch.cat([gamma, beta]))
    x, side = torch.rand(2, 1, 20, 20), side_batch(2, 4)
    want = torch.relu((1 + gamma.view(1, 50, 1, 1)) * layer.conv(x) + beta.view(1, 50, 1, 1))
    torch.testing.assert_close(layer(x, side), want)


# --- coordconv ---------------------------------------------------------------------


def test_coordinate_channels_on_the_col_arm_grid_by_hand():
    c = coordinates((52, 52, 34))
    assert c.shape == (3, 52, 52, 34)
    torch.testing.assert_close(c[:, 0, 0, 0], torch.tensor([-1.0, -1.0, -1.0]))
    torch.testing.assert_close(c[:, 51, 51, 33], torch.tensor([1.0, 1.0, 1.0]))
    for i, j, k in [(10, 40, 7), (25, 3, 33), (51, 0, 17)]:
        want = torch.tensor([-1 + 2 * i / 51, -1 + 2 * j / 51, -1 + 2 * k / 33])
        torch.testing.assert_close(c[:, i, j, k], want)
    # Channel a varies along axis a only.
    for a in range(3):
        others = tuple(ax for ax in range(3) if ax != a)
        assert torch.equal(c[a], c[a].amax(dim=others, keepdim=True).expand_as(c[a]))
    # Non-square 2D, and an axis of size 1.
    c2 = coordinates((12, 10))
    torch.testing.assert_close(c2[0, :, 0], torch.linspace(-1, 1, 12))
    torch.testing.assert_close(c2[1, 0, :], torch.linspace(-1, 1, 10))
    assert torch.equal(coordinates((1, 5))[0], torch.zeros(1, 5))


def test_coordconv_feeds_coordinates_and_mixes_the_side_in():
    torch.manual_seed(0)
    model = build_model("coordconv", main_shape=(1, 52, 52, 34), side_dim=1, out_dim=1, spec="C3/4-M4-F8")
    first = model.conv.blocks[0].conv
    assert first.in_channels == 1 + 3
    assert model.head.fc[0].in_features == 4 * 12 * 12 * 8 + 1
    seen = {}
    first.register_forward_hook(lambda mod, args, out: seen.update(x=args[0]))
    main = torch.rand(2, 1, 52, 52, 34)
    model(main, side_batch(2, 1))
    torch.testing.assert_close(seen["x"][:, :1], main)
    torch.testing.assert_close(seen["x"][:, 1:], coordinates((52, 52, 34)).expand(2, -1, -1, -1, -1))
    assert "coords" not in model.state_dict()  # derived from the shape, not a weight


# --- the architectures whose side channel enters at a convolution ------------------


@pytest.mark.parametrize("arch", ["coordconv", "compact-stack", "film", "kernel"])
@pytest.mark.parametrize("main_shape, spec", [((1, 8, 8), "F100-F100"), ((1, 6, 6, 6), "F50"), ((1, 8, 8), "M2-F10")])
def test_an_architecture_that_needs_a_convolution_is_refused_without_one(arch, main_shape, spec):
    with pytest.raises(UserError, match=f"{arch} needs a convolution in its network: .*; spec {spec} has none") as err:
        build_model(arch, main_shape=main_shape, side_dim=3, out_dim=2, spec=spec)
    assert "\n" not in str(err.value) and "mixin" in str(err.value)


@pytest.mark.parametrize("arch", ["coordconv", "compact-stack", "film", "kernel"])
def test_with_one_convolution_it_builds_and_uses_the_side_channel(arch):
    torch.manual_seed(0)
    model = build_model(arch, main_shape=(1, 8, 8), side_dim=3, out_dim=2, spec="C3/4-F10")
    main = torch.rand(5, 1, 8, 8)
    a, b = model(main, torch.zeros(5, 3)), model(main, torch.ones(5, 3))
    assert a.shape == (5, 2) and not torch.allclose(a, b)  # the side channel changes the output


@pytest.mark.parametrize("arch", list_models())
def test_every_architecture_runs_on_a_network_without_a_convolution_or_says_why_not(arch):
    # The four above crashed on one (a shape mismatch in the head) or left the side
    # channel unused; every other one must run there.
    if model_class(arch).needs_conv:
        with pytest.raises(UserError, match="needs a convolution"):
            build_model(arch, main_shape=(1, 6, 6, 6), side_dim=2, out_dim=3, spec="F12")
        return
    model = build_model(arch, main_shape=(1, 6, 6, 6), side_dim=2, out_dim=3, spec="F12")
    assert model(torch.rand(4, 1, 6, 6, 6), side_batch(4, 2)).shape == (4, 3)
