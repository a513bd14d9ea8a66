"""A motion planner that uses a learned checker (the application the paper motivates in
Section I: learned collision checks inside a sampling-based planner).

Lazy PRM. Nodes are free points of the scene's grid (start and goal included), and the
candidate edges join each node to its `neighbors` nearest ones. Three edge checkers:

    exact     every candidate edge is checked exactly, in one batched call; shortest
              path on the free ones (the textbook PRM).
    learned   every candidate edge is predicted by the trained model, in batches; the
              shortest path over the edges predicted free is then checked exactly, edge
              by edge where not yet known; an edge the model called free that is not is
              removed and the search repeats (repair). When the predicted graph has no
              path, the edges the model called blocked are checked exactly (its false
              "blocked" calls would otherwise lose paths) and the search runs again.
    lazy      every edge is assumed free and only path edges are checked (lazy PRM with
              no model: the learned planner with a model that always says free).

Every returned path is exactly valid: each of its edges passed the exact check. With the
same nodes the learned planner finds a path iff the exact one does (the fallback makes
its graph a superset of the exactly free one). When no path exists the roadmap grows
(nodes doubled) for up to `rounds` rounds.

Edges and their exact checks are the problems' own: on 2D Block (and 2D Indep) and 3D
Block an edge is a straight segment and its check the generator's exact grid traversal
(`geometry.segments_hit`); on Simulation an edge a -> b is a compliant motion, valid iff
the point mass released at a and pulled toward b reaches b (`Simulation.simulate`), so
edges are directed there and both directions are candidates. The model sees the edge as
an example of its problem: the scene's grid and the side vector (a, b).

On 3D Block the model was trained on segments from the top face to the bottom face; a
roadmap's edges end inside the volume, which the model never saw.
"""

from __future__ import annotations

import heapq
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from sidechannel.errors import UserError
from sidechannel.problems import Batch, Problem, list_problems
from sidechannel.problems.base import draw_grid, problem_class
from sidechannel.problems.geometry import LATTICE
from sidechannel.streams import STREAM_PLANNER, STREAM_PLANNER_SCENES, seeded

CHECKERS = ("exact", "learned", "lazy")


@dataclass(frozen=True)
class Scene:
    """One planning query: the problem's example `i` (grid, start -> goal)."""

    problem: Problem
    grid: np.ndarray  # (*grid) uint8 occupancy
    start: np.ndarray  # (D,) float64
    goal: np.ndarray  # (D,) float64
    triangles: np.ndarray | None = None  # Simulation: (K, 3, 2) obstacles

    @property
    def directed(self) -> bool:
        return self.problem.directed

    def exact(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """(m,) bool: edge a[i] -> b[i] is exactly valid; a, b (m, D)."""
        if len(a) == 0:
            return np.zeros(0, dtype=bool)
        return self.problem.edges_valid(self.grid, self.triangles, a, b)

    def sample(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """(n, D) uniform points in free cells, on the 1/LATTICE lattice, never on a
        face (so the segment traversal's exact arithmetic applies, and on Simulation
        they lie outside every triangle, since a free cell meets none)."""
        free = np.flatnonzero(self.grid.reshape(-1) == 0)
        cells = free[rng.integers(0, len(free), size=n)]
        index = np.stack(np.unravel_index(cells, self.grid.shape), axis=-1)
        return (index * LATTICE + rng.integers(1, LATTICE, size=index.shape)) / LATTICE


def _plannable() -> str:
    """The plannable problems (their variants aside), in words: "2d-block, ... and simulation"."""
    classes = [problem_class(pid) for pid in list_problems()]
    names = [c.id.rsplit("-v", 1)[0] for c in classes if c.plannable and c.variant_of is None]
    return ", ".join(names[:-1]) + f" and {names[-1]}" if len(names) > 1 else "".join(names)


def scenes(problem: Problem, n: int, seed: int) -> list[Scene]:
    """`n` planning queries drawn by the problem's own generator (grid, start, goal)."""
    if not problem.plannable:
        raise UserError(f"plan supports {_plannable()} runs, not {problem.id}")
    batch: Batch = problem.generate(n, seeded(seed, STREAM_PLANNER_SCENES))
    dims = problem.side_dim // 2
    tris = getattr(batch, "triangles", None)
    return [
        Scene(
            problem,
            batch.main[i],
            batch.side[i, :dims].astype(np.float64),
            batch.side[i, dims:].astype(np.float64),
            None if tris is None else tris[i],
        )
        for i in range(n)
    ]


@dataclass
class Plan:
    """The outcome of one query and what it cost."""

    success: bool
    path: list[int]  # node indices, start (0) to goal (1); empty on failure
    nodes: np.ndarray  # (N, D)
    edges: np.ndarray  # (E, 2) candidate edges (from, to)
    known: dict[int, bool]  # edge id -> exact result, for the edges checked exactly
    predicted: np.ndarray | None  # (E,) predicted free (learned), else None
    exact_checks: int = 0
    learned_checks: int = 0
    wrong_free: int = 0  # path edges the model called free that were not (repaired)
    wrong_blocked: int = 0  # edges the model called blocked that were free (fallback)
    seconds: float = 0.0
    exact_seconds: float = 0.0
    learned_seconds: float = 0.0
    rounds: int = 0

    def points(self) -> np.ndarray:
        return self.nodes[self.path]


def _candidate_edges(nodes: np.ndarray, k: int, directed: bool) -> np.ndarray:
    """(E, 2) pairs joining each node to its k nearest (both directions if directed)."""
    d2 = ((nodes[:, None, :] - nodes[None, :, :]) ** 2).sum(-1)
    np.fill_diagonal(d2, np.inf)
    k = min(k, len(nodes) - 1)
    near = np.argpartition(d2, k - 1, axis=1)[:, :k]
    i = np.repeat(np.arange(len(nodes)), k)
    j = near.reshape(-1)
    pairs = np.unique(np.stack([np.minimum(i, j), np.maximum(i, j)], axis=1), axis=0)
    if directed:
        pairs = np.concatenate([pairs, pairs[:, ::-1]])
    return pairs


def _shortest_path(n: int, edges: np.ndarray, usable: np.ndarray, length: np.ndarray, directed: bool) -> list[int] | None:
    """Dijkstra from node 0 to node 1 over the usable edges; a list of edge ids or None."""
    adj: list[list[tuple[int, int]]] = [[] for _ in range(n)]
    for e in np.flatnonzero(usable):
        a, b = edges[e]
        adj[a].append((b, e))
        if not directed:
            adj[b].append((a, e))
    dist = np.full(n, np.inf)
    via = np.full(n, -1)
    dist[0] = 0.0
    heap = [(0.0, 0)]
    while heap:
        d, u = heapq.heappop(heap)
        if u == 1:
            break
        if d > dist[u]:
            continue
        for v, e in adj[u]:
            nd = d + length[e]
            if nd < dist[v]:
                dist[v], via[v] = nd, e
                heapq.heappush(heap, (nd, v))
    if not np.isfinite(dist[1]):
        return None
    path, u = [], 1
    while u != 0:
        e = via[u]
        path.append(e)
        a, b = edges[e]
        u = a if b == u else b
    return path[::-1]


def _node_path(edges: np.ndarray, edge_path: list[int]) -> list[int]:
    nodes = [0]
    for e in edge_path:
        a, b = edges[e]
        nodes.append(b if a == nodes[-1] else a)
    return nodes


def plan(
    scene: Scene,
    checker: str,
    *,
    predict: Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray] | None = None,
    seed: int = 0,
    nodes: int = 50,
    neighbors: int = 10,
    rounds: int = 3,
) -> Plan:
    """Plan from scene.start to scene.goal with the given checker (see the module docstring).

    predict(grid, a, b) -> (m,) bool "free" for the learned checker. The same seed gives the
    same nodes for every checker, so the checkers are compared on the same roadmaps."""
    if checker not in CHECKERS:
        raise UserError(f"unknown checker {checker!r}; choose one of {', '.join(CHECKERS)}")
    if nodes < 1 or neighbors < 1 or rounds < 1:
        raise UserError(f"nodes, neighbors and rounds must be >= 1, got {nodes}, {neighbors}, {rounds}")
    if checker == "learned" and predict is None:
        raise ValueError("the learned checker needs predict")
    t0 = time.perf_counter()
    rng = seeded(seed, STREAM_PLANNER)
    pts = np.stack([scene.start, scene.goal])
    result = None
    known: dict[tuple[int, int], bool] = {}  # (from, to) -> exact, kept across rounds
    pred_of: dict[tuple[int, int], bool] = {}
    counts = {"exact": 0, "learned": 0, "wrong_free": 0, "wrong_blocked": 0, "t_exact": 0.0, "t_learned": 0.0}

    def exact(pairs: list[tuple[int, int]]) -> None:
        if not pairs:
            return
        idx = np.asarray(pairs)
        t = time.perf_counter()
        ok = scene.exact(pts[idx[:, 0]], pts[idx[:, 1]])
        counts["t_exact"] += time.perf_counter() - t
        counts["exact"] += len(pairs)
        for p, v in zip(pairs, ok):
            known[p] = bool(v)

    for r in range(rounds):
        target = nodes * 2**r
        pts = np.concatenate([pts, scene.sample(target + 2 - len(pts), rng)])
        edges = _candidate_edges(pts, neighbors, scene.directed)
        keys = [tuple(map(int, e)) for e in edges]
        length = np.linalg.norm(pts[edges[:, 0]] - pts[edges[:, 1]], axis=1)
        new = [k for k in keys if k not in known and k not in pred_of]
        if checker == "exact":
            exact(new)
        elif checker == "learned" and new:
            idx = np.asarray(new)
            t = time.perf_counter()
            free = predict(scene.grid, pts[idx[:, 0]], pts[idx[:, 1]])
            counts["t_learned"] += time.perf_counter() - t
            counts["learned"] += len(new)
            pred_of.update(zip(new, map(bool, free)))
        elif checker == "lazy":
            pred_of.update((k, True) for k in new)
        fallback_done = checker == "exact"
        while True:
            usable = np.array([known.get(k, pred_of.get(k, False)) for k in keys], dtype=bool)
            path = _shortest_path(len(pts), edges, usable, length, scene.directed)
            if path is None:
                if fallback_done:
                    break
                blocked = [k for k in keys if k not in known and not pred_of.get(k, False)]
                exact(blocked)
                counts["wrong_blocked"] += sum(known[k] for k in blocked)
                fallback_done = True
                continue
            unknown = [keys[e] for e in path if keys[e] not in known]
            exact(unknown)
            wrong = [k for k in unknown if not known[k]]
            counts["wrong_free"] += len(wrong) if checker == "learned" else 0
            if not wrong:
                result = (path, edges, keys)
                break
        if result is not None:
            break
    edge_path, edges, keys = result if result is not None else ([], edges, keys)
    key_id = {k: i for i, k in enumerate(keys)}
    predicted = None
    if checker == "learned":
        predicted = np.array([pred_of.get(k, False) for k in keys], dtype=bool)
    return Plan(
        success=result is not None,
        path=_node_path(edges, edge_path) if result is not None else [],
        nodes=pts,
        edges=edges,
        known={key_id[k]: v for k, v in known.items() if k in key_id},
        predicted=predicted,
        exact_checks=counts["exact"],
        learned_checks=counts["learned"],
        wrong_free=counts["wrong_free"],
        wrong_blocked=counts["wrong_blocked"],
        seconds=time.perf_counter() - t0,
        exact_seconds=counts["t_exact"],
        learned_seconds=counts["t_learned"],
        rounds=r + 1,
    )


def path_is_valid(scene: Scene, points: np.ndarray) -> bool:
    """Whether consecutive points (P, D) form an exactly valid path from start to goal."""
    if len(points) < 2 or not (np.array_equal(points[0], scene.start) and np.array_equal(points[-1], scene.goal)):
        return False
    return bool(scene.exact(points[:-1], points[1:]).all())


def learned_edge_check(predictor, valid_class: int | None = None) -> Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]:
    """predict(grid, a, b) -> (m,) bool "free" from a classification Predictor of the
    scene's problem: the edge is an example (grid, side = (a, b)). Free is class 0
    (no collision) on the line problems, class 1 (reached) on Simulation."""
    problem = predictor.problem
    if not problem.task.classification:
        raise UserError(f"plan needs a classification run, not a {problem.task} one")
    if valid_class is None:
        valid_class = problem.valid_class

    def predict(grid: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        main = np.broadcast_to(grid, (len(a), *grid.shape))
        side = np.concatenate([a, b], axis=1).astype(np.float32)
        return predictor(main, side).value == valid_class

    return predict


def draw(ax, scene: Scene, result: Plan, title: str = "") -> None:
    """The grid, the roadmap (edges known free grey, found blocked red, predicted and
    unchecked light blue), the path (green; on Simulation the simulated motions), start
    (circle) and goal (square)."""
    dims = scene.grid.ndim
    pts, edges = result.nodes, result.edges
    checked_free = [e for e, v in result.known.items() if v]
    checked_blocked = [e for e, v in result.known.items() if not v]
    unchecked = [] if result.predicted is None else [e for e in np.flatnonzero(result.predicted) if e not in result.known]
    if dims == 2:
        draw_grid(ax, scene.grid, vmax=1.6)
        if scene.triangles is not None:
            for tri in scene.triangles:
                ax.fill(tri[:, 0], tri[:, 1], facecolor="none", edgecolor="black", lw=0.6)
        for ids, color, lw in ((unchecked, "tab:blue", 0.4), (checked_free, "0.45", 0.6), (checked_blocked, "tab:red", 0.6)):
            for e in ids:
                a, b = pts[edges[e]]
                ax.plot([a[0], b[0]], [a[1], b[1]], color=color, lw=lw, alpha=0.6)
        ax.plot(pts[2:, 0], pts[2:, 1], ".", color="0.3", ms=2)
        if result.success:
            path = result.points()
            motion = np.concatenate([scene.problem.edge_motion(scene.triangles, a, b) for a, b in zip(path[:-1], path[1:])])
            ax.plot(motion[:, 0], motion[:, 1], color="tab:green", lw=2.2)
        ax.plot(*scene.start, "o", color="tab:green", ms=8, mec="black", ls="none", label="start")
        ax.plot(*scene.goal, "s", color="tab:green", ms=8, mec="black", ls="none", label="goal")
    else:
        ax.voxels(scene.grid.astype(bool), facecolors=(0.3, 0.3, 0.3, 0.12), edgecolor=(0, 0, 0, 0.05), linewidth=0.2)
        for ids, color, lw in ((checked_blocked, "tab:red", 0.5), (checked_free, "0.45", 0.5)):
            for e in ids:
                a, b = pts[edges[e]]
                ax.plot(*zip(a, b), color=color, lw=lw, alpha=0.5)
        if result.success:
            path = result.points()
            ax.plot(path[:, 0], path[:, 1], path[:, 2], color="tab:green", lw=2.5, zorder=10)
        ax.scatter(*([v] for v in scene.start), color="tab:green", marker="o", s=30, label="start")
        ax.scatter(*([v] for v in scene.goal), color="tab:green", marker="s", s=30, label="goal")
        for axis, size in zip("xyz", scene.grid.shape):
            getattr(ax, f"set_{axis}lim")(0, size)
        ax.set_box_aspect((1, 1, 1))
        ax.set_xticks([])
        ax.set_yticks([])
    ax.legend(loc="upper right", fontsize=7, framealpha=0.8)
    ax.set_title(title, fontsize=9)
