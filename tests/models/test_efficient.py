"""Compute-efficient networks beyond the paper: the layer notation's stride (`s`), 'same'
padding (`p`) and batch norm (`n`) suffixes, their sizes by hand, every architecture on
every large problem's `efficient` network, and `--spec NAME` resolving through the problem."""

from __future__ import annotations

from dataclasses import dataclass, replace

import pytest
import torch
from torch.utils.flop_counter import FlopCounterMode
from toy_problem import ToyLookup, tiny_config
from typer.testing import CliRunner

from sidechannel.cli import app
from sidechannel.errors import UserError
from sidechannel.experiments.compare import plan
from sidechannel.experiments.tune import tune
from sidechannel.models import build_model, list_models, parse_spec, resolve_spec
from sidechannel.models.kernel import ModulatedConv
from sidechannel.models.spec import Conv, Pool
from sidechannel.models.summary import _FLOP_FORMULAS, model_size
from sidechannel.problems import ProblemCheckError, check_problem, get_problem, list_problems, problem_spec, register_problem
from sidechannel.runs import load_config
from sidechannel.train import Run, train


@dataclass(frozen=True)
class ToyNamed(ToyLookup):
    """Toy lookup with a named network, for `--spec NAME`.

    | Item         | Value                                                            |
    |--------------|------------------------------------------------------------------|
    | Main channel | as Toy lookup                                                    |
    | Side channel | as Toy lookup                                                    |
    | Target       | as Toy lookup                                                    |

    Version history: v1, first version.
    """

    id = "toy-named-v1"
    specs = {"efficient": "C3/4s2pn-C2/4n-F16"}


if ToyNamed.id not in list_problems():
    register_problem(ToyNamed)

LARGE = ["3d-block", "simulation", "col2d-f", "col2d-v", "col-arm"]
SMALL_OPTIONS = {"activation": {"hidden": 8}, "hybrid": {"hidden": 8}, "kernel": {"hidden": 4}}


def test_suffixes_parse():
    assert parse_spec("C5/32s2-C3/32p-C3/32s2pn-C(2,2,1)/8s(2,2,1)n-M2-F10")[:4] == [
        Conv((5,), 32, "C5/32s2", (2,)),
        Conv((3,), 32, "C3/32p", (1,), same=True),
        Conv((3,), 32, "C3/32s2pn", (2,), same=True, norm=True),
        Conv((2, 2, 1), 8, "C(2,2,1)/8s(2,2,1)n", (2, 2, 1), norm=True),
    ]
    assert parse_spec("C3/50")[0] == Conv((3,), 50, "C3/50")  # no suffix: the paper's valid convolution
    assert parse_spec("C5/8p")[0].padding == (2,)


def test_shapes_by_hand_and_as_torch_computes_them():
    # 17x16, k3 q1 z2: (17 + 2 - 3) // 2 + 1 = 9, (16 + 2 - 3) // 2 + 1 = 8; then k4 z3 valid:
    # (9 - 4) // 3 + 1 = 2, (8 - 4) // 3 + 1 = 2; M2 -> 1x1.
    r = resolve_spec("C3/8s2pn-C4/16s3-M2-F10", (1, 17, 16))
    assert r.shapes == [(1, 17, 16), (8, 9, 8), (16, 2, 2), (16, 1, 1)]
    assert r.conv[0] == Conv((3, 3), 8, "C3/8s2pn", (2, 2), same=True, norm=True) and r.conv[2] == Pool((2, 2), "M2")
    for shape, spec in [((1, 17, 16), "C3/8s2pn-C4/16s3-M2-C3/4p-F10"), ((1, 11, 10, 9), "C3/4s2pn-C(2,2,1)/4s(2,1,2)-C3/4pn-F10")]:
        model = build_model("baseline", main_shape=shape, side_dim=2, out_dim=2, spec=spec)
        x, seen = torch.zeros(1, *shape), []
        for block in model.conv.blocks:
            x = block(x) if isinstance(block, (torch.nn.MaxPool2d, torch.nn.MaxPool3d)) else block(x, None)
            seen.append(tuple(x.shape[1:]))
        assert seen == model.resolved.shapes[1:]


def test_params_and_flops_by_hand():
    # main 1x9x9, C3/4s2pn: 9 -> (9 + 2 - 3) // 2 + 1 = 5; C3/6n valid: 5 -> 3; 6 * 3 * 3 = 54 features.
    model = build_model("baseline", main_shape=(1, 9, 9), side_dim=3, out_dim=2, spec="C3/4s2pn-C3/6n-F5")
    params = (4 * 9 + 2 * 4) + (6 * 4 * 9 + 2 * 6) + (54 * 5 + 5) + (5 * 2 + 2)  # no conv bias under a norm
    # FLOPs: 2 per multiply-add; backward = weight gradient + input gradient (none at the
    # first layer, whose input needs none); norms, ReLU and pools are not counted.
    conv1 = 2 * (5 * 5) * 4 * 9 * 1
    conv2 = 2 * (3 * 3) * 6 * 9 * 4
    fc = 2 * 54 * 5 + 2 * 5 * 2
    size = model_size(model)
    assert size.params == params == 559
    assert size.flops_per_example == 2 * conv1 + 3 * conv2 + 3 * fc == 16944


@pytest.mark.parametrize(
    "spec,shape,message",
    [
        ("C4/8p-F10", (1, 20, 20), r"^layer token 'C4/8p' in spec 'C4/8p-F10': 'same' padding \(p\) needs an odd kernel$"),
        ("C3/8s0-F10", (1, 20, 20), r"'C3/8s0' .* has a zero size"),
        ("C3/8np-F10", (1, 20, 20), r"bad layer token 'C3/8np'"),
        ("C3/8s2-C5/8-F10", (1, 10, 10), r"^kernel of 'C5/8' is larger than its input \(8, 4, 4\)$"),
        ("C3/8s(2,2,2)-F10", (1, 10, 10), r"'C3/8s\(2,2,2\)' gives a 3-tuple but its input \(1, 10, 10\) has 2 spatial axes"),
    ],
)
def test_what_does_not_fit_is_one_line(spec, shape, message):
    with pytest.raises(UserError, match=message) as err:
        resolve_spec(spec, shape)
    assert "\n" not in str(err.value)


def test_padded_kernel_fits_any_input():
    # With 'same' padding a kernel larger than its input still has an output cell.
    assert resolve_spec("C5/2p-F4", (1, 3, 3)).shapes[-1] == (2, 3, 3)


@pytest.mark.parametrize("shape", [(1, 9, 8), (2, 7, 6, 5)])
def test_modulated_kernel_impls_agree_with_stride_padding_norm(shape):
    # `loop` is torch's own convolution per example; `bmm` gathers its own strided,
    # padded windows; `grouped` folds the batch into the channels.
    kernel = (3,) * (len(shape) - 1)
    torch.manual_seed(0)
    layer = ModulatedConv(shape[0], 4, kernel, side_dim=3, stride=2, padding=1, norm=True, hidden=4)
    x, side = torch.rand(3, *shape), torch.rand(3, 3) * 2 - 1
    results = {}
    for impl in ("loop", "bmm", "grouped"):
        layer.impl = impl
        xi, si = x.clone().requires_grad_(True), side.clone().requires_grad_(True)
        y = layer(xi, si)
        (y * torch.arange(y.numel()).view_as(y).sin()).sum().backward()
        results[impl] = (y.detach(), xi.grad, si.grad, layer.w2.grad.clone())
        layer.zero_grad()
    assert results["loop"][0].shape[2:] == tuple((s + 2 - 3) // 2 + 1 for s in shape[1:])
    for impl in ("bmm", "grouped"):
        for got, want in zip(results[impl], results["loop"]):
            torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-5)


def _archs(problem) -> list[str]:
    archs = list_models()
    return archs + [f"stack:at={problem.paper_stack_at}"] if problem.paper_stack_at else archs


@pytest.mark.parametrize("problem_id", LARGE)
def test_every_architecture_trains_a_step_on_the_efficient_network(problem_id):
    problem = get_problem(problem_id)
    spec = problem_spec(problem, "efficient")
    assert spec == problem.specs["efficient"] != problem.spec
    gen = torch.Generator().manual_seed(0)
    main = (torch.rand(2, *problem.main_shape, generator=gen) < 0.2).float()
    side = torch.rand(2, problem.side_dim, generator=gen) * 2 - 1
    task = problem.task
    target = torch.tensor([0, 1]) if task.classification else torch.rand(2, generator=gen)
    for arch in _archs(problem):
        torch.manual_seed(0)
        model = build_model(
            arch,
            main_shape=problem.main_shape,
            side_dim=problem.side_dim,
            out_dim=problem.out_dim,
            spec=spec,
            **SMALL_OPTIONS.get(arch, {}),
        )
        opt = torch.optim.Adam(model.parameters(), lr=1e-2)
        out = model(main, side)
        loss = task.loss()(out if task.classification else out.squeeze(1), target)
        before = [p.detach().clone() for p in model.parameters()]
        opt.zero_grad()
        loss.backward()
        opt.step()
        assert torch.isfinite(loss), arch
        assert sum(not torch.equal(a, p) for a, p in zip(before, model.parameters())) == len(before), arch
        model.eval()
        assert torch.isfinite(model(main, side)).all(), arch  # batch norm on its running statistics


def _training_flops(arch: str, problem, spec: str) -> float:
    """Forward + backward FLOPs per example, as `model_size` counts them, on the meta
    device: shapes only, no arithmetic (the Table I networks cost GFLOPs)."""
    model = build_model(
        arch, main_shape=problem.main_shape, side_dim=problem.side_dim, out_dim=problem.out_dim, spec=spec, **SMALL_OPTIONS.get(arch, {})
    )
    model.to("meta").check_inputs = False
    main, side = torch.empty(2, *problem.main_shape, device="meta"), torch.empty(2, problem.side_dim, device="meta", requires_grad=True)
    with FlopCounterMode(display=False, custom_mapping=_FLOP_FORMULAS) as counter:
        model(main, side).sum().backward()
    return counter.get_total_flops() / 2


@pytest.mark.parametrize("problem_id", LARGE)
def test_the_efficient_network_costs_at_most_a_fifth(problem_id):
    # The bound against the problem's Table I network: on mix-in, whose cost is all the
    # spec's, and on the kernel, whose kernel nets add their own.
    problem = get_problem(problem_id)
    for arch in ("mixin", "kernel"):
        table_i, efficient = (_training_flops(arch, problem, s) for s in (problem.spec, problem.specs["efficient"]))
        assert efficient <= table_i / 5, (arch, table_i, efficient)


def test_the_col2d_efficient_network_by_hand():
    # 25x25x16 from 4x4 patches, 25x25x32, pool to 12x12, 12x12x64, stride 2 to 6x6x64,
    # then F200 (on 2304 features + the 4 side inputs), F100 and the output.
    problem = get_problem("col2d-v")
    stem = 625 * 16 * 16
    macs = stem + 625 * 32 * 9 * 16 + 144 * 64 * 9 * 32 + 36 * 64 * 9 * 64 + (2304 + 4) * 200 + 200 * 100 + 100
    mixin = build_model("mixin", main_shape=problem.main_shape, side_dim=4, out_dim=1, spec=problem.specs["efficient"])
    assert mixin.resolved.shapes[-1] == (64, 6, 6)
    assert model_size(mixin).flops_per_example == 2 * (3 * macs - stem)  # the stem has no input gradient
    assert (
        _training_flops("mixin", problem, problem.spec)
        == model_size(build_model("mixin", main_shape=problem.main_shape, side_dim=4, out_dim=1, spec=problem.spec)).flops_per_example
    )


def test_a_problem_without_the_name_lists_its_names():
    block = get_problem("2d-block")
    with pytest.raises(UserError, match=r"^problem 2d-block-v1 has no network named 'efficient'; its named networks: \(none\)"):
        problem_spec(block, "efficient")
    with pytest.raises(UserError, match=r"has no network named 'wide'; its named networks: efficient \("):
        problem_spec(get_problem("col2d-v"), "wide")
    assert problem_spec(block, None) == problem_spec(block, "") == block.spec
    assert problem_spec(block, "C3/4-F8") == "C3/4-F8"  # a layer string passes through


def test_models_command_takes_the_name():
    runner = CliRunner()
    result = runner.invoke(app, ["models", "--problem", "2d-block", "--spec", "efficient", "--arch", "mixin"])
    assert isinstance(result.exception, UserError)  # main() prints it as one line, exit status 2
    assert (
        str(result.exception)
        == "problem 2d-block-v1 has no network named 'efficient'; its named networks: (none) (or give a layer string such as C3/50-M2-F100)"
    )
    result = runner.invoke(app, ["models", "--problem", "toy-named", "--spec", "efficient", "--arch", "mixin"], terminal_width=200)
    assert result.exit_code == 0, result.output
    assert "C3/4s2pn-C2/4n-F16" in result.output


TINY = tiny_config(
    problem="toy-named-v1", train_size=64, val_size=32, test_size=32, steps=2, eval_every=2, eval_subset=32, checkpoint_every=2,
)  # fmt: skip


def test_a_run_saves_the_layer_string_and_resumes_by_name(tmp_path):
    run = tmp_path / "run"
    cfg = replace(TINY, spec="efficient")
    train(cfg, run, progress=False, test=False)
    assert load_config(run).spec == "C3/4s2pn-C2/4n-F16"
    for spec in ("efficient", "C3/4s2pn-C2/4n-F16"):  # either spelling is the same config
        assert Run(replace(TINY, spec=spec), run, resume=True).cfg.spec == "C3/4s2pn-C2/4n-F16"
    with pytest.raises(UserError, match="differs in spec"):
        Run(TINY, run, resume=True)  # the Table I network is another config


def test_a_comparison_plans_the_layer_string(tmp_path):
    meta, runs = plan("toy-named", tmp_path / "cmp", archs=["mixin", "kernel"], overrides={"spec": "efficient"}, device="cpu")
    assert meta["config"]["spec"] == "C3/4s2pn-C2/4n-F16"
    assert {r.config.spec for r in runs} == {"C3/4s2pn-C2/4n-F16"}
    with pytest.raises(UserError, match="has no network named 'efficient'"):
        plan("toy-lookup", tmp_path / "cmp2", archs=["mixin"], overrides={"spec": "efficient"}, device="cpu")


def test_tune_refuses_a_missing_name_before_any_folder(tmp_path):
    with pytest.raises(UserError, match="problem toy-lookup-v1 has no network named 'efficient'"):
        tune("toy-lookup", tmp_path / "s", trials=1, steps=2, overrides={"spec": "efficient"}, progress=False, isolate=False)
    assert not (tmp_path / "s").exists()


def test_the_problem_checker_refuses_a_bad_name():
    @dataclass(frozen=True)
    class BadName(ToyNamed):
        specs = {"Efficient": "C3/4-F8"}  # upper case: it would read as a layer token

    with pytest.raises(ProblemCheckError, match="rule 'attributes': specs must map lower-case names"):
        check_problem(BadName())
    check_problem(ToyNamed())
