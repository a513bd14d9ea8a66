"""Why Simulation plateaus, and why activation-deconv sat at chance on it (issue 32 item 4;
docs/results/plateaus.md). Three measurements, each a table:

map     The deconvolutional activation map at initialization on 2D Block, 3D Block and
        Simulation (their paper-Base variants): how much of the map depends on the side
        channel (its spread over a batch of side inputs, before the sigmoid) against its
        fixed pattern (the spread over the cells of the batch-mean map), under torch's
        default initialization of the transposed convolutions (`reset_parameters`) and
        under the library's `init_deconv`.
grads   The gradient norms of the map net, the conv stage and the head over the first 50
        Adam steps (batch 32, lr 1e-3, no warm-up) on simulation-paperbase with its
        `efficient` network, both initializations, and the map's spread over the batch.
train   Short training runs of activation-deconv on simulation-paperbase (600 steps of 32
        from a fixed pool, Adam 1e-3, no schedule, validation error on 1,000 other
        examples): torch's default init against `init_deconv`, each output nonlinearity,
        and two diagnostics: the sigmoid map centred (sigmoid - 0.5, not an option of the
        architecture) and the efficient stem without its batch norm.
floors  What the side channel alone, and the start-goal segment, tell on a Simulation
        problem: the base rate; the side-only Bayes error (per query, scenes drawn with
        its start and goal cells free, each weighed 1/free_cells^2 as the generator draws
        the end points, labels simulated; plug-in estimate, low in expectation, and a
        held-out majority, high in expectation, as benchmarks/problem_stats.py does for the
        grid alone); a side-only MLP trained on the 4 numbers; the straight segment
        start -> goal against the exact triangles (how often it is free, how often those
        and the others reach the goal, the error of "free -> reached"); and a privileged
        MLP given the side channel plus features of the exact geometry along the segment
        (its length, the triangles it meets, the fraction of it inside them, where it
        first enters one). The privileged model is an attainable error, so the Bayes error
        of grid + side is at most about that.
oracle  Does the efficient network, its stride-4 stem included, see what the label depends
        on, once it is shown where to look? mix-in (the side channel joins after the convs)
        trained on the grid itself (the plateau's control) and on the grid times an oracle
        activation map: 1 on the cells the straight segment start -> goal passes through
        (sampled at 400 points), or on those and their 8 neighbours, 0 elsewhere; the same
        on a stem of stride 2 (4 times the cells after it). `--oracle-steps` steps of 32
        from a pool of `--oracle-pool` examples (Adam 1e-3, no schedule), validation error
        on 2,000 other examples. An oracle run far below the control means the network can
        read the obstacles along the path and the plateau is the map that is not learned;
        one on the control's level means the network (its stem) loses them.
learned The learned maps on the oracle section's examples, steps and validation set:
        activation-deconv with `out_act=relu`, and activation-coord (one MLP of a cell's
        coordinates and the side channel, at every 2x2 block).
points  The same for activation-points (a Gaussian bump around each of 16 or 32 positions
        computed from the side channel, linearly or through a hidden layer of 64), from
        torch's random start and from the segment start -> goal (`init=segment`).

Prints the tables and writes benchmarks/results/simulation_probe.json (with the CPU
seconds of each section and the machine); with `--only`, the sections run replace theirs
in that file and the others stay. One torch thread.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/simulation_probe.py [--problem simulation-paperbase]
        [--queries 200] [--scenes 200] [--train 40000] [--steps 600] [--oracle-steps 3000]
        [--oracle-pool 30000] [--only map grads train floors oracle learned points]
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn

from sidechannel.machine import cpu_model
from sidechannel.models import build_model
from sidechannel.models.blocks import mlp
from sidechannel.normalize import Normalizer, scale_side
from sidechannel.problems import Batch, get_problem, problem_spec
from sidechannel.problems.simulation import REACHED

_DECONV = (nn.ConvTranspose2d, nn.ConvTranspose3d)


def torch_default_init(model: nn.Module) -> None:
    """Put the map's transposed convolutions back to torch's own initialization (what
    activation-deconv used before `init_deconv`)."""
    for layer in model.map_net.grow:
        if isinstance(layer, _DECONV):
            layer.reset_parameters()


def deconv_model(problem, init: str, spec: str | None = None, seed: int = 0) -> nn.Module:
    """activation-deconv on `problem` (its Table I network unless `spec` names another)."""
    torch.manual_seed(seed)
    spec = problem_spec(problem, spec)
    model = build_model("activation-deconv", main_shape=problem.main_shape, side_dim=problem.side_dim, out_dim=problem.out_dim, spec=spec)
    if init == "torch default":
        torch_default_init(model)
    return model


def map_spread(model: nn.Module, side: torch.Tensor) -> tuple[float, float]:
    """(spread over the batch, spread over the cells of the batch mean) of the map before
    its output nonlinearity."""
    with torch.no_grad():
        m = model.map_net(side)
    return float(m.std(0).mean()), float(m.mean(0).std())


def section_map(problems: list[str]) -> list[dict]:
    rows = []
    for pid in problems:
        p = get_problem(pid)
        side = torch.rand(256, p.side_dim, generator=torch.Generator().manual_seed(0)) * 2 - 1
        for init in ("torch default", "init_deconv"):
            model = deconv_model(p, init)
            batch, cells = map_spread(model, side)
            rows.append(dict(problem=pid, grid="x".join(map(str, p.grid_shape)), doublings=sum(isinstance(m, _DECONV) for m in model.map_net.grow),
                             init=init, side_part=batch, fixed_part=cells, ratio=batch / cells))  # fmt: skip
    return rows


def grad_norm(module: nn.Module) -> float:
    return float(sum(q.grad.norm() ** 2 for q in module.parameters() if q.grad is not None) ** 0.5)


def section_grads(pid: str, steps: int = 50, every: int = 10) -> list[dict]:
    p = get_problem(pid)
    pool = p.generate(steps * 32, np.random.default_rng(1))
    norm = Normalizer(p, torch.device("cpu"))
    rows = []
    for init in ("torch default", "init_deconv"):
        model = deconv_model(p, init, "efficient")
        opt = torch.optim.Adam(model.parameters(), lr=1e-3)
        for step in range(steps + 1):
            rows_i = slice(32 * (step % steps), 32 * (step % steps) + 32)
            batch = Batch(main=pool.main[rows_i], side=pool.side[rows_i], target=pool.target[rows_i])
            main, side = norm.inputs(batch)
            loss = nn.functional.cross_entropy(model(main, side), norm.target(batch))
            opt.zero_grad()
            loss.backward()
            if step % every == 0:
                spread, _ = map_spread(model, side)
                rows.append(dict(init=init, step=step, loss=loss.item(), map_grad=grad_norm(model.map_net), conv_grad=grad_norm(model.conv),
                                 head_grad=grad_norm(model.head), map_spread=spread))  # fmt: skip
            opt.step()
    return rows


# (label, arch, init, spec, centred): the train section's variants.
TRAIN_VARIANTS = [
    ("sigmoid, torch default init", "activation-deconv", "torch default", "efficient", False),
    ("sigmoid", "activation-deconv", "init_deconv", "efficient", False),
    ("relu, torch default init", "activation-deconv:out_act=relu", "torch default", "efficient", False),
    ("relu", "activation-deconv:out_act=relu", "init_deconv", "efficient", False),
    ("none", "activation-deconv:out_act=none", "init_deconv", "efficient", False),
    ("sigmoid - 0.5 (diagnostic)", "activation-deconv", "init_deconv", "efficient", True),
    ("sigmoid, stem without batch norm", "activation-deconv", "init_deconv", "C4/16s4-C3/32p-M2-C3/64p-C3/64s2p-F100-F100", False),
]


def train_steps(
    model: nn.Module, norm: Normalizer, main: np.ndarray, pool: Batch, order: np.ndarray, val: tuple, steps: int, evals: int
) -> dict:
    """`steps` Adam steps (lr 1e-3) of 32 examples, `order`'s rows of `main` (the pool's grids,
    or what replaces them) with the pool's side channel and labels; the validation error
    (val: main, side, labels, as the network sees them) `evals` times: {"error@STEP": ...}."""
    val_main, val_side, val_y = val
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    errors = {}
    for step in range(steps):
        rows = order[32 * step : 32 * step + 32]
        batch = Batch(main=main[rows], side=pool.side[rows], target=pool.target[rows])
        x, side = norm.inputs(batch)
        loss = nn.functional.cross_entropy(model(x, side), norm.target(batch))
        opt.zero_grad()
        loss.backward()
        opt.step()
        if (step + 1) % (steps // evals) == 0:
            model.eval()
            with torch.no_grad():
                out = torch.cat([model(val_main[i : i + 250], val_side[i : i + 250]) for i in range(0, len(val_y), 250)])
            model.train()
            errors[f"error@{step + 1}"] = float((out.argmax(1) != val_y).float().mean())
    return errors


def section_train(pid: str, steps: int, evals: int = 4) -> list[dict]:
    p = get_problem(pid)
    rng = np.random.default_rng(5)
    pool, val = p.generate(steps * 32, rng), p.generate(1000, rng)
    norm = Normalizer(p, torch.device("cpu"))
    val_main, val_side = norm.inputs(val)
    val_y = torch.as_tensor(val.target)
    rows = []
    for label, arch, init, spec, centred in TRAIN_VARIANTS:
        torch.manual_seed(0)
        model = build_model(arch, main_shape=p.main_shape, side_dim=p.side_dim, out_dim=p.out_dim, spec=problem_spec(p, spec))
        if init == "torch default":
            torch_default_init(model)
        if centred:
            model.activation_map = lambda side, m=model: torch.sigmoid(m.map_net(side)) - 0.5
        t0, row = time.process_time(), dict(variant=label)
        row.update(train_steps(model, norm, pool.main, pool, np.arange(steps * 32), (val_main, val_side, val_y), steps, evals))
        row["map_spread"] = map_spread(model, val_side[:256])[0]
        row["cpu_s"] = time.process_time() - t0
        rows.append(row)
        print(rows[-1], flush=True)
    return rows


def cross(p: np.ndarray, q: np.ndarray, r: np.ndarray) -> np.ndarray:
    """(q - p) x (r - p) over the last axis: positive iff r lies left of p -> q."""
    return (q[..., 0] - p[..., 0]) * (r[..., 1] - p[..., 1]) - (q[..., 1] - p[..., 1]) * (r[..., 0] - p[..., 0])


def segment_features(tris: np.ndarray, start: np.ndarray, goal: np.ndarray, samples: int = 400) -> np.ndarray:
    """(n, 4) features of the exact geometry along each segment start -> goal: its length,
    the number of triangles it meets, the fraction of it inside a triangle and the fraction
    of the way at which it first enters one (1 if never). tris (n, K, 3, 2)."""
    t = (np.arange(samples) + 0.5) / samples
    pts = start[:, None, :] + t[None, :, None] * (goal - start)[:, None, :]  # (n, S, 2)
    inside = np.zeros(pts.shape[:2], dtype=bool)
    meets = np.zeros(len(tris), dtype=np.int64)
    for k in range(tris.shape[1]):
        a, b, c = (tris[:, k, v][:, None, :] for v in range(3))
        d1, d2, d3 = cross(a, b, pts), cross(b, c, pts), cross(c, a, pts)
        in_k = ((d1 > 0) & (d2 > 0) & (d3 > 0)) | ((d1 < 0) & (d2 < 0) & (d3 < 0))
        inside |= in_k
        meets += in_k.any(1)
    first = np.where(inside.any(1), inside.argmax(1) / samples, 1.0)
    length = np.linalg.norm(goal - start, axis=1)
    return np.stack([length, meets, inside.mean(1), first], axis=1)


def fit_mlp(x: np.ndarray, y: np.ndarray, x_test: np.ndarray, y_test: np.ndarray, steps: int = 4000, seed: int = 0) -> float:
    """Test error of a 2x128 ReLU MLP (Adam 1e-3, batch 256, cosine) on standardized x."""
    mu, sd = x.mean(0), x.std(0) + 1e-8
    xt, xv = (torch.as_tensor((v - mu) / sd, dtype=torch.float32) for v in (x, x_test))
    yt = torch.as_tensor(y)
    torch.manual_seed(seed)
    net = mlp(x.shape[1], [128, 128], 2)
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)
    gen = torch.Generator().manual_seed(seed)
    for _ in range(steps):
        idx = torch.randint(0, len(xt), (256,), generator=gen)
        loss = nn.functional.cross_entropy(net(xt[idx]), yt[idx])
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
    with torch.no_grad():
        return float((net(xv).argmax(1).numpy() != y_test).mean())


def side_only_bayes(p, queries: int, scenes: int, rng: np.random.Generator) -> dict:
    """Side-only Bayes error (module docstring): a pool of scenes, reused by every query."""
    tris, occ = p.obstacles(4 * scenes, rng)
    nfree = (occ == 0).reshape(len(occ), -1).sum(1).astype(np.float64)
    q = p.generate(queries, rng)
    low, high = [], []
    for s, g in zip(q.side[:, :2].astype(np.float64), q.side[:, 2:].astype(np.float64)):
        ok = np.flatnonzero((occ[:, int(s[0]), int(s[1])] == 0) & (occ[:, int(g[0]), int(g[1])] == 0))[:scenes]
        y = (p.simulate(tris[ok], np.repeat(s[None], len(ok), 0), np.repeat(g[None], len(ok), 0)) == REACHED).astype(float)
        w = 1.0 / nfree[ok] ** 2
        pr = (w * y).sum() / w.sum()
        low.append(min(pr, 1 - pr))
        h = len(ok) // 2
        guess = (w[:h] * y[:h]).sum() / w[:h].sum() > 0.5
        high.append((w[h:] * (y[h:] != guess)).sum() / w[h:].sum())
    low, high = np.array(low), np.array(high)
    k = np.sqrt(queries)
    return dict(side_only_bayes_plugin=float(low.mean()), side_only_bayes_plugin_se=float(low.std() / k),
                side_only_bayes_holdout=float(high.mean()), side_only_bayes_holdout_se=float(high.std() / k))  # fmt: skip


def section_floors(pid: str, queries: int, scenes: int, train: int) -> dict:
    p = get_problem(pid)
    rng = np.random.default_rng(2)
    out = side_only_bayes(p, queries, scenes, rng)
    data = p.generate(train + train // 4, rng)
    y = data.target
    start, goal = data.side[:, :2].astype(np.float64), data.side[:, 2:].astype(np.float64)
    feats = segment_features(data.triangles, start, goal)
    side = scale_side(data.side, p)
    tr, te = slice(0, train), slice(train, None)
    free = feats[:, 1] == 0
    out.update(
        examples=len(y),
        base_rate=float(y.mean()),
        majority_error=float(min(y[te].mean(), 1 - y[te].mean())),
        segment_free=float(free.mean()),
        reached_if_free=float(y[free].mean()),
        reached_if_blocked=float(y[~free].mean()),
        free_rule_error=float((free[te].astype(np.int64) != y[te]).mean()),
        side_only_mlp_error=fit_mlp(side[tr], y[tr], side[te], y[te]),
        privileged_mlp_error=fit_mlp(np.hstack([side, feats])[tr], y[tr], np.hstack([side, feats])[te], y[te]),
    )
    return out


def segment_cells(side: np.ndarray, shape: tuple[int, int], samples: int = 400, near: bool = False) -> np.ndarray:
    """(n, *shape) uint8: 1 on the cells the segment (x0, y0) -> (x1, y1) passes through
    (cell (i, j) is [i, i+1) x [j, j+1)), sampled at `samples` points; `near`: those cells
    and their 8 neighbours."""
    n = len(side)
    t = (np.arange(samples) + 0.5) / samples
    start, goal = side[:, None, :2].astype(np.float64), side[:, None, 2:].astype(np.float64)
    cells = np.clip(np.floor(start + t[None, :, None] * (goal - start)).astype(np.int64), 0, np.array(shape) - 1)
    mask = np.zeros((n, *shape), np.uint8)
    mask[np.repeat(np.arange(n), samples), cells[..., 0].ravel(), cells[..., 1].ravel()] = 1
    if near:
        padded = np.pad(mask, ((0, 0), (1, 1), (1, 1)))
        mask = np.max([padded[:, 1 + di : 1 + di + shape[0], 1 + dj : 1 + dj + shape[1]] for di in (-1, 0, 1) for dj in (-1, 0, 1)], axis=0)
    return mask


ORACLE_VARIANTS = [  # label, architecture, what multiplies the grid (None: nothing), network
    ("grid (control)", "mixin", None, "efficient"),
    ("grid x segment cells", "mixin", "path", "efficient"),
    ("grid x segment cells and neighbours", "mixin", "near", "efficient"),
    ("grid x segment cells, stem stride 2", "mixin", "path", "C4/16s2n-C3/32p-M2-C3/64p-C3/64s2p-F100-F100"),
]
LEARNED_VARIANTS = [  # the maps that are learned, on the oracle section's examples and steps
    ("activation-deconv, relu", "activation-deconv:out_act=relu", None, "efficient"),
    ("activation-coord, stride 2", "activation-coord:stride=2", None, "efficient"),
    ("activation-coord, stride 2, bilinear", "activation-coord:stride=2,bilinear=true", None, "efficient"),
    ("activation-coord, stride 2, bilinear, hidden 64", "activation-coord:stride=2,bilinear=true,hidden=64", None, "efficient"),
]
POINTS_VARIANTS = [  # the point map (bumps at positions computed from the side channel), same examples and steps
    ("activation-points (16, linear)", "activation-points:points=16", None, "efficient"),
    ("activation-points (16, hidden 64)", "activation-points:points=16,hidden=64", None, "efficient"),
    ("activation-points (32, linear, width 4)", "activation-points:points=32,width=4", None, "efficient"),
    ("activation-points (32, started on the segment)", "activation-points:points=32,init=segment", None, "efficient"),
]


def section_oracle(pid: str, steps: int, pool_size: int, variants: list[tuple], evals: int = 4) -> list[dict]:
    p = get_problem(pid)
    rng = np.random.default_rng(7)
    pool, val = p.generate(pool_size, rng), p.generate(2000, rng)
    norm = Normalizer(p, torch.device("cpu"))
    val_y = torch.as_tensor(val.target)
    kinds = {kind for _, _, kind, _ in variants if kind is not None}
    masks = {kind: (segment_cells(pool.side, p.grid_shape, near=kind == "near"), segment_cells(val.side, p.grid_shape, near=kind == "near"))
             for kind in kinds}  # fmt: skip
    rows = []
    for label, arch, kind, spec in variants:
        torch.manual_seed(0)
        model = build_model(arch, main_shape=p.main_shape, side_dim=p.side_dim, out_dim=p.out_dim, spec=problem_spec(p, spec))
        train_main = pool.main if kind is None else pool.main * masks[kind][0]
        val_main, val_side = norm.inputs(
            Batch(main=val.main if kind is None else val.main * masks[kind][1], side=val.side, target=val.target)
        )
        order = np.random.default_rng(0).permutation(np.resize(np.arange(pool_size), steps * 32))
        t0, row = time.process_time(), dict(variant=label, arch=arch, spec=spec)
        row.update(train_steps(model, norm, train_main, pool, order, (val_main, val_side, val_y), steps, evals))
        row["cpu_s"] = time.process_time() - t0
        rows.append(row)
        print(rows[-1], flush=True)
    return rows


SECTIONS = ["map", "grads", "train", "floors", "oracle", "learned", "points"]


def table(rows: list[dict]) -> str:
    keys = list(rows[0])
    fmt = lambda v: f"{v:.3g}" if isinstance(v, float) else str(v)  # noqa: E731
    return "\n".join(
        ["| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)] + ["| " + " | ".join(fmt(r[k]) for k in keys) + " |" for r in rows]
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--problem", default="simulation-paperbase")
    ap.add_argument("--queries", type=int, default=200, help="side-only Bayes: queries (start, goal)")
    ap.add_argument("--scenes", type=int, default=200, help="side-only Bayes: scenes per query")
    ap.add_argument("--train", type=int, default=40000, help="training examples of the MLPs (a quarter more to test)")
    ap.add_argument("--steps", type=int, default=600, help="train: steps per variant")
    ap.add_argument("--oracle-steps", type=int, default=3000, help="oracle: steps per variant")
    ap.add_argument("--oracle-pool", type=int, default=30000, help="oracle: training examples (reused when the steps need more)")
    ap.add_argument("--only", nargs="+", choices=SECTIONS, default=SECTIONS)
    ap.add_argument("--json", type=Path, default=Path(__file__).parent / "results" / "simulation_probe.json")
    args = ap.parse_args()
    torch.set_num_threads(1)
    # Sections not run this time keep their earlier results (each carries its own CPU seconds).
    result = json.loads(args.json.read_text()) if args.json.exists() else {}
    result["meta"] = dict(cpu=cpu_model(), python=platform.python_version(), torch=torch.__version__, problem=args.problem, threads=1)
    for name in args.only:
        t0 = time.process_time()
        if name == "map":
            rows = section_map(["2d-block-paperbase", "3d-block-paperbase", args.problem])
        elif name == "grads":
            rows = section_grads(args.problem)
        elif name == "train":
            rows = section_train(args.problem, args.steps)
        elif name in ("oracle", "learned", "points"):
            variants = {"oracle": ORACLE_VARIANTS, "learned": LEARNED_VARIANTS, "points": POINTS_VARIANTS}[name]
            rows = section_oracle(args.problem, args.oracle_steps, args.oracle_pool, variants)
        else:
            rows = [section_floors(args.problem, args.queries, args.scenes, args.train)]
        result[name] = dict(rows=rows, cpu_s=time.process_time() - t0)
        print(f"## {name} ({result[name]['cpu_s']:.0f} CPU s)\n\n{table(rows)}\n", flush=True)
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
