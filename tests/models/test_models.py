"""Registry-wide tests of the architectures: shapes, gradients, batch independence, the
batched kernel against its per-example loop, and sizes against hand counts."""

from __future__ import annotations

import itertools

import pytest
import torch

from sidechannel.errors import UserError
from sidechannel.models import build_model, list_models, parse_arch
from sidechannel.models.summary import model_size

# Small networks in the spirit of Table I, one per grid rank.
SHAPES = {
    "2d": ((1, 12, 10), "C3/6-M2-C(2,3)/5-F16-F8", 4),
    "3d": ((1, 8, 9, 7), "C3/4-M2-C(2,2,1)/3-F12", 6),
}
TASKS = {"classification": 2, "regression": 1}
# Small options so every model builds fast; every option is still exercised somewhere.
SMALL = {"activation": {"hidden": 16}, "hybrid": {"hidden": 16}, "kernel": {"hidden": 8}}


def make(arch: str, grid: str, out_dim: int, **options) -> torch.nn.Module:
    shape, spec, d = SHAPES[grid]
    torch.manual_seed(0)
    return build_model(arch, main_shape=shape, side_dim=d, out_dim=out_dim, spec=spec, **{**SMALL.get(arch, {}), **options})


def inputs(model, batch: int = 5, seed: int = 1):
    gen = torch.Generator().manual_seed(seed)
    main = (torch.rand(batch, *model.main_shape, generator=gen) < 0.3).float()
    side = torch.rand(batch, model.side_dim, generator=gen) * 2 - 1
    return main, side


@pytest.mark.parametrize("task", TASKS)
@pytest.mark.parametrize("grid", SHAPES)
@pytest.mark.parametrize("arch", list_models())
def test_forward_shape_finite_and_gradients(arch, grid, task):
    model = make(arch, grid, TASKS[task])
    main, side = inputs(model)
    main.requires_grad_(True)
    side.requires_grad_(True)
    out = model(main, side)
    assert out.shape == (5, TASKS[task])
    assert torch.isfinite(out).all()
    out.square().sum().backward()
    assert main.grad is not None and main.grad.abs().sum() > 0
    if getattr(model, "uses_side", True):
        assert side.grad is not None and side.grad.abs().sum() > 0
    else:
        assert side.grad is None or side.grad.abs().sum() == 0
    assert all(p.grad is not None for p in model.parameters()), "a parameter gets no gradient"


@pytest.mark.parametrize("grid", SHAPES)
@pytest.mark.parametrize("arch", list_models())
def test_example_does_not_depend_on_its_batch(arch, grid):
    model = make(arch, grid, 2).eval()
    main, side = inputs(model, batch=6)
    full = model(main, side)
    alone = torch.cat([model(main[i : i + 1], side[i : i + 1]) for i in range(6)])
    shuffled = model(main.flip(0), side.flip(0)).flip(0)
    torch.testing.assert_close(full, alone, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(full, shuffled, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("impl", ["bmm", "grouped", "auto"])
@pytest.mark.parametrize("hidden", [0, 8])
@pytest.mark.parametrize("grid", SHAPES)
def test_batched_kernel_equals_per_example_loop(grid, hidden, impl):
    batched = make("kernel", grid, 2, hidden=hidden, impl=impl)
    loop = make("kernel", grid, 2, hidden=hidden, impl="loop")
    loop.load_state_dict(batched.state_dict())
    main, side = inputs(batched, batch=7, seed=3)
    torch.testing.assert_close(batched(main, side), loop(main, side), atol=1e-5, rtol=1e-5)
    # Gradients agree too, down to both inputs: the batched form is the same function.
    grads = []
    for model in (batched, loop):
        m, s = main.clone().requires_grad_(True), side.clone().requires_grad_(True)
        model(m, s).square().sum().backward()
        grads.append({"main": m.grad, "side": s.grad, **{n: p.grad for n, p in model.named_parameters()}})
    for name in grads[1]:
        torch.testing.assert_close(grads[0][name], grads[1][name], atol=1e-5, rtol=1e-4, msg=name)


@pytest.mark.parametrize("grid", SHAPES)
def test_kernel_layers_can_mix_implementations(grid):
    """`auto` may pick a different implementation per layer; the memory layouts they
    hand each other (bmm returns channels-last) must not change the result."""
    loop = make("kernel", grid, 2, hidden=8, impl="loop")
    main, side = inputs(loop, batch=4, seed=5)
    want = loop(main, side)
    layers = [b for b in loop.conv.blocks if hasattr(b, "impl")]
    for combo in itertools.product(["bmm", "grouped", "loop"], repeat=len(layers)):
        for layer, impl in zip(layers, combo):
            layer.impl = impl
        torch.testing.assert_close(loop(main, side), want, atol=1e-5, rtol=1e-5, msg=str(combo))


def test_kernel_flops_do_not_depend_on_the_implementation():
    """The counter's grouped-convolution weight gradient is corrected (summary.py): all
    implementations do the same arithmetic, and the count equals one by hand."""
    flops = {impl: model_size(make("kernel", "2d", 2, impl=impl, hidden=0)).flops_per_example for impl in ("bmm", "grouped", "loop")}
    assert flops["bmm"] == flops["grouped"] == flops["loop"]
    # 2d net, hidden=0: conv 1 -> 6 (3x3, 10x8 out), pool, conv 6 -> 5 ((2,3), 4x2 out), F16, F8, 2.
    conv1, conv2 = 2 * 80 * 6 * 9, 2 * 8 * 5 * 36  # forward, per example
    nets1, nets2 = 2 * 4 * 6 * 10, 2 * 4 * 5 * 37  # kernel nets d=4 -> weights + bias
    fc = 2 * (40 * 16 + 16 * 8 + 8 * 2)
    # Backward: twice forward, less the input gradient of the first conv (main needs none).
    assert flops["loop"] == 3 * (conv1 + conv2 + nets1 + nets2 + fc) - conv1


def test_kernel_auto_loops_only_over_big_convolutions_on_cpu():
    from sidechannel.models.kernel import AUTO_LOOP_FLOPS, ModulatedConv

    layer = ModulatedConv(1, 50, (7, 7), side_dim=4, hidden=0)
    # One example's forward FLOPs: 2 x 50 kernels x 49 weights x output positions.
    assert 2 * 50 * 49 * 94 * 94 >= AUTO_LOOP_FLOPS > 2 * 50 * 49 * 14 * 14
    assert layer.resolve_impl(torch.zeros(1, 1, 100, 100)) == "loop"
    assert layer.resolve_impl(torch.zeros(1, 1, 20, 20)) == "bmm"


def test_kernel_matches_an_explicit_convolution_per_example():
    """Second method: build each example's kernels by hand and convolve with conv2d."""
    model = make("kernel", "2d", 2, hidden=8)
    layer = model.conv.blocks[0]
    main, side = inputs(model, batch=3)
    got = layer(main, side)
    for i in range(3):
        h = torch.relu(torch.stack([side[i] @ layer.w1[o] + layer.b1[o] for o in range(layer.out_ch)]))
        flat = torch.stack([h[o] @ layer.w2[o] + layer.b2[o] for o in range(layer.out_ch)])
        w = flat[:, :-1].reshape(layer.out_ch, 1, 3, 3)
        want = torch.relu(torch.nn.functional.conv2d(main[i : i + 1], w, flat[:, -1]))
        torch.testing.assert_close(got[i : i + 1], want, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("hidden", [0, 32])
def test_hypernetwork_init_gives_he_variance(hidden):
    torch.manual_seed(0)
    model = build_model("kernel", main_shape=(1, 20, 20), side_dim=4, out_dim=2, spec="C3/50-M2-C4/30-M2-F100", hidden=hidden)
    side = torch.rand(2000, 4) * 2 - 1
    for layer in (model.conv.blocks[0], model.conv.blocks[2]):
        weight, _ = layer.kernels(side)
        fan_in = weight[0, 0].numel()
        assert weight.var().item() == pytest.approx(2.0 / fan_in, rel=0.25)


def test_activation_map_shape_and_use():
    model = make("activation", "3d", 2)
    _, side = inputs(model)
    amap = model.activation_map(side)
    assert amap.shape == (5, *SHAPES["3d"][0])
    assert ((amap > 0) & (amap < 1)).all()  # sigmoid by default


@pytest.mark.parametrize("at", [0, 1])
def test_stack_at_pooling_layer(at):
    model = make("stack", "2d", 2, at=at)
    first_conv = model.after.blocks[0].conv if at == 0 else model.before.blocks[0].conv
    assert first_conv.in_channels == (1 + 4 if at == 0 else 1)
    main, side = inputs(model)
    assert model(main, side).shape == (5, 2)
    with pytest.raises(UserError, match="at=2 but spec .* has 1 pooling layers"):
        make("stack", "2d", 2, at=2)


def test_stack_after_the_last_conv_layer_feeds_the_head_the_side_channels():
    """at = the last pooling layer with no conv layer after it: the tiled side channels go
    straight to the head. Main 1x10x10, side 2, C3/4-M2-F8: conv 40; flat (4 + 2) * 4 * 4 = 96;
    F8: 96 * 8 + 8 = 776; out 8 * 3 + 3 = 27 (tune met the shape error this once was)."""
    model = build_model("stack", main_shape=(1, 10, 10), side_dim=2, out_dim=3, spec="C3/4-M2-F8", at=1)
    assert sum(p.numel() for p in model.parameters()) == 40 + 776 + 27
    assert model(torch.zeros(5, 1, 10, 10), torch.zeros(5, 2)).shape == (5, 3)


def test_parameter_count_by_hand():
    # main 1x10x10, side 2, 3 outputs, spec C3/4-M2-F8:
    # conv 1*9*4 + 4 = 40; 8x8 -> pool -> 4x4, flat 64; F8: 64*8 + 8 = 520; out 8*3 + 3 = 27.
    kw = dict(main_shape=(1, 10, 10), side_dim=2, out_dim=3, spec="C3/4-M2-F8")
    count = {
        a: sum(p.numel() for p in build_model(a, **kw, **o).parameters())
        for a, o in {
            "baseline": {},
            "mixin": {},
            "stack": {},
            "activation": {"hidden": 5, "depth": 1},
            "kernel": {"hidden": 3},
        }.items()
    }
    assert count["baseline"] == 40 + 520 + 27
    assert count["mixin"] == 40 + (66 * 8 + 8) + 27  # flat 64 + side 2
    assert count["stack"] == (3 * 9 * 4 + 4) + 520 + 27  # 1 + 2 input channels
    assert count["activation"] == (2 * 5 + 5) + (5 * 100 + 100) + 587  # map net 2 -> 5 -> 100
    assert count["kernel"] == 4 * (2 * 3 + 3 + 3 * 10 + 10) + 520 + 27  # 4 nets 2 -> 3 -> 9+1


def test_stacking_memory_grows_with_side_dim():
    """The paper's O((c + d) h w): each extra side input adds one saved h x w float map."""
    sizes = {d: model_size(build_model("stack", main_shape=(1, 20, 20), side_dim=d, out_dim=2, spec="C3/8-M2-F16")) for d in (2, 6)}
    extra = sizes[6].activation_bytes_per_example - sizes[2].activation_bytes_per_example
    assert extra == pytest.approx(4 * 20 * 20 * 4, rel=0.02)
    mix = {d: model_size(build_model("mixin", main_shape=(1, 20, 20), side_dim=d, out_dim=2, spec="C3/8-M2-F16")) for d in (2, 6)}
    assert mix[6].activation_bytes_per_example - mix[2].activation_bytes_per_example < 100


def test_bad_inputs_are_rejected_with_a_clear_message():
    model = make("mixin", "2d", 2)
    main, side = inputs(model)
    with pytest.raises(UserError, match=r"main has shape \(5, 1, 12, 11\), expected \(B, 1, 12, 10\)"):
        model(torch.zeros(5, 1, 12, 11), side)
    with pytest.raises(UserError, match=r"side has shape \(5, 3\), expected \(B, 4\)"):
        model(main, side[:, :3])
    with pytest.raises(UserError, match="main has batch 5 but side has batch 4"):
        model(main, side[:4])
    with pytest.raises(UserError, match="main must be a floating tensor, got torch.uint8"):
        model(main.to(torch.uint8), side)
    side[2, 1] = float("nan")
    with pytest.raises(UserError, match="side holds NaN or inf"):
        model(main, side)
    model.check_inputs = False
    model(main, side)  # the check can be switched off


def test_unknown_architecture_and_option():
    with pytest.raises(UserError, match="unknown architecture 'foo'; known: baseline, activation"):
        make("foo", "2d", 2)
    with pytest.raises(UserError, match="activation has no option 'width'; its options: hidden, depth, out_act"):
        parse_arch("activation:width=3")
    with pytest.raises(UserError, match="mixin has no option bogus"):
        make("mixin", "2d", 2, bogus=1)
    with pytest.raises(UserError, match=r"option hidden of activation takes a value of type int like 1000, got .many."):
        parse_arch("activation:hidden=many")
    assert parse_arch("activation:hidden=10,depth=3") == ("activation", {"hidden": 10, "depth": 3})


def test_a_duplicate_registration_is_an_error():
    from sidechannel.models.registry import register_model

    with pytest.raises(ValueError, match="registered twice"):
        register_model("mixin")(type("Again", (torch.nn.Module,), {}))
