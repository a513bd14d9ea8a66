"""Arm collision distance prediction: Col Arm (paper Section IV-d, Table I, Fig. 8b).

A Staubli TX90L (kinematics and capsules of `sidechannel.robots.tx90l`) runs a fixed
closed joint-space path of 4726 steps among people, modelled as vertical cylinders
standing on the floor. The grid shows the cylinders and the robot itself at the current
step, "as though it were sensed by cameras"; the side channel is the step index; the
target is how many steps the robot can still go before it first collides.

Everything that is the same for every example (the robot's capsules at each step, their
bounding boxes over blocks of steps, the robot's voxels at each step) is computed once
and cached on disk in the user's cache folder, under a name that hashes the problem
version and every input of that computation, written atomically.

The kernels are serial numba loops over examples: the dataset writer runs generators
in forked worker processes, and numba's OpenMP thread pool does not survive a fork.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import warnings
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

import numba
import numpy as np

from sidechannel.errors import UserError
from sidechannel.fsio import atomic_write
from sidechannel.problems.base import Batch, Problem, register_problem
from sidechannel.problems.geometry3d import capsule_hits_cylinder, point_segment_dist2
from sidechannel.robots import tx90l
from sidechannel.tasks import REGRESSION, Task

STEPS = 4726  # path length of the paper
VOXEL = 0.06  # m: 52 x 52 x 34 voxels cover 3.12 m x 3.12 m x 2.04 m
GRID = (52, 52, 34)
MAX_CYLINDERS = 100  # people per example: bounded memory and rejection-sampling time
ORIGIN = np.array([-1.56, -1.56, 0.0])  # corner of voxel (0, 0, 0); the J1 axis is the box centre
BLOCK = 16  # steps per bounding box in the collision search

# The path: a closed curve in joint space, joint i = centre + amplitude * sin(2 pi f u +
# phase) for u in [0, 1), with integer frequencies f (so the curve closes), traversed so
# that the robot's surface sweeps the same volume at every step. Without that the curve
# slows down where several joints turn at once, or only the small wrist moves, and
# consecutive grids can be identical.
# (centre deg, amplitude deg, cycles per path, phase rad) per joint.
PATH_HARMONICS = (
    (0.0, 160.0, 4, 0.0),
    (15.0, 45.0, 9, 0.5),
    (60.0, 50.0, 13, 1.0),
    (0.0, 90.0, 5, 0.0),
    (30.0, 60.0, 11, 2.0),
    (0.0, 180.0, 2, 0.0),
)
_OVERSAMPLE = 16  # curve samples per step when measuring its length
_GEOMETRY_VERSION = 1  # bump when the cached arrays' meaning changes
_REDRAWS = 200  # rounds of redrawing never-hit people sets before giving up


def _curve(u: np.ndarray) -> np.ndarray:
    q = [c + a * np.sin(2 * np.pi * f * u + ph) for c, a, f, ph in PATH_HARMONICS]
    return np.deg2rad(np.stack(q, axis=1))


def arm_path(steps: int = STEPS) -> np.ndarray:
    """(steps, 6) joint angles in rad of the fixed path (ROS convention).

    Step s is the point of the curve where the swept-volume measure reaches s / steps of
    the loop's total; per curve sample the measure adds, over the links, the capsule's
    surface area times the mean displacement of its two end points."""
    m = steps * _OVERSAMPLE
    u = np.arange(m + 1) / m
    p0, p1 = tx90l.capsules(_curve(u))
    r = tx90l.CAPSULE_RADII
    area = 2 * np.pi * r * np.linalg.norm(p1[0] - p0[0], axis=-1) + 4 * np.pi * r**2  # (7,)
    move = (np.linalg.norm(np.diff(p0, axis=0), axis=-1) + np.linalg.norm(np.diff(p1, axis=0), axis=-1)) / 2
    arc = np.concatenate([[0.0], np.cumsum(move @ area)])
    return _curve(np.interp(np.arange(steps) / steps * arc[-1], arc, u))


def cache_dir() -> Path:
    """Where the path geometry is cached: $SIDECHANNEL_CACHE_DIR, else the user's cache
    folder (platformdirs)."""
    env = os.environ.get("SIDECHANNEL_CACHE_DIR")
    if env:
        return Path(env)
    import platformdirs

    return Path(platformdirs.user_cache_dir("sidechannel"))


@dataclass(frozen=True)
class PathGeometry:
    """The robot along the path, the same for every example.

    q (S, 6) rad; p0, p1 (S, 7, 3) capsule ends in m, radii (7,); box_lo, box_hi
    (ceil(S / BLOCK), 7, 3): per block of BLOCK steps and per link, the box holding that
    link's capsule at every step of the block; vox_offsets (S + 1,), vox_index: the flat
    (C-order) indices of the robot's voxels at step s are
    vox_index[vox_offsets[s]:vox_offsets[s + 1]].
    """

    q: np.ndarray
    p0: np.ndarray
    p1: np.ndarray
    radii: np.ndarray
    box_lo: np.ndarray
    box_hi: np.ndarray
    vox_offsets: np.ndarray
    vox_index: np.ndarray

    @property
    def steps(self) -> int:
        return len(self.q)

    def robot_voxels(self, step: int) -> np.ndarray:
        """(V,) flat voxel indices occupied by the robot at `step`."""
        return self.vox_index[self.vox_offsets[step] : self.vox_offsets[step + 1]]


def _key(steps: int) -> str:
    inputs = {
        "problem": "col-arm-v1",
        "geometry_version": _GEOMETRY_VERSION,
        "steps": steps,
        "harmonics": PATH_HARMONICS,
        "oversample": _OVERSAMPLE,
        "voxel": VOXEL,
        "grid": GRID,
        "origin": ORIGIN.tolist(),
        "block": BLOCK,
        "joints": tx90l.JOINT_ORIGINS.tolist(),
        "axes": tx90l.JOINT_AXES,
        "capsules": [tx90l.CAPSULE_P0.tolist(), tx90l.CAPSULE_P1.tolist(), tx90l.CAPSULE_RADII.tolist()],
    }
    return hashlib.sha256(json.dumps(inputs, sort_keys=True).encode()).hexdigest()[:16]


@numba.njit(cache=True)
def _capsule_voxels(p0, p1, r, origin, voxel, shape, mark, out, count):
    """Append to out[count:] the flat indices of voxels whose centre is in the capsule and
    not yet marked; returns the new count. mark is a (cells,) scratch array."""
    lo = np.empty(3, dtype=np.int64)
    hi = np.empty(3, dtype=np.int64)
    for a in range(3):
        lo[a] = max(0, int(math.floor((min(p0[a], p1[a]) - r - origin[a]) / voxel - 0.5)))
        hi[a] = min(shape[a] - 1, int(math.ceil((max(p0[a], p1[a]) + r - origin[a]) / voxel - 0.5)))
    r2 = r * r
    for i in range(lo[0], hi[0] + 1):
        x = origin[0] + (i + 0.5) * voxel
        for j in range(lo[1], hi[1] + 1):
            y = origin[1] + (j + 0.5) * voxel
            for k in range(lo[2], hi[2] + 1):
                z = origin[2] + (k + 0.5) * voxel
                flat = (i * shape[1] + j) * shape[2] + k
                if mark[flat] == 0 and point_segment_dist2(x, y, z, p0[0], p0[1], p0[2], p1[0], p1[1], p1[2]) <= r2:
                    mark[flat] = 1
                    out[count] = flat
                    count += 1
    return count


@numba.njit(cache=True)
def _voxelize_steps(p0, p1, radii, origin, voxel, shape, cap):
    """Robot voxels of every step: (S, cap) indices, padded, and (S,) counts."""
    steps = p0.shape[0]
    cells = shape[0] * shape[1] * shape[2]
    idx = np.empty((steps, cap), dtype=np.int32)
    counts = np.zeros(steps, dtype=np.int64)
    for s in range(steps):
        mark = np.zeros(cells, dtype=np.uint8)
        out = np.empty(cells, dtype=np.int64)
        c = 0
        for link in range(p0.shape[1]):
            c = _capsule_voxels(p0[s, link], p1[s, link], radii[link], origin, voxel, shape, mark, out, c)
        out[:c].sort()
        counts[s] = c
        for v in range(min(c, cap)):
            idx[s, v] = out[v]
    return idx, counts


def build_path_geometry(steps: int = STEPS) -> PathGeometry:
    """Compute the path geometry from scratch (what the cache holds)."""
    q = arm_path(steps)
    p0, p1 = tx90l.capsules(q)
    radii = tx90l.CAPSULE_RADII.copy()
    lo = np.minimum(p0, p1) - radii[:, None]
    hi = np.maximum(p0, p1) + radii[:, None]
    nblocks = -(-steps // BLOCK)
    pad = nblocks * BLOCK - steps
    lo = np.concatenate([lo, lo[-1:].repeat(pad, 0)]).reshape(nblocks, BLOCK, 7, 3).min(axis=1)
    hi = np.concatenate([hi, hi[-1:].repeat(pad, 0)]).reshape(nblocks, BLOCK, 7, 3).max(axis=1)
    shape = np.asarray(GRID, dtype=np.int64)
    cap = 4096
    while True:
        idx, counts = _voxelize_steps(p0, p1, radii, ORIGIN, VOXEL, shape, cap)
        if counts.max() <= cap:
            break
        cap = int(counts.max())
    offsets = np.zeros(steps + 1, dtype=np.int64)
    np.cumsum(counts, out=offsets[1:])
    vox = np.concatenate([idx[s, : counts[s]] for s in range(steps)])
    return PathGeometry(q, p0, p1, radii, lo, hi, offsets, vox)


def _save(path: Path, geom: PathGeometry) -> None:
    atomic_write(path, lambda f: np.savez(f, **{k: getattr(geom, k) for k in _FIELDS}))


_MEMO: dict[Path, PathGeometry] = {}
_FIELDS = ("q", "p0", "p1", "radii", "box_lo", "box_hi", "vox_offsets", "vox_index")


def cache_file(steps: int = STEPS) -> Path:
    """The cache file of the path geometry for the current code and folder."""
    return cache_dir() / f"col-arm-v1-path-{_key(steps)}.npz"


def path_geometry(steps: int = STEPS) -> PathGeometry:
    """The path geometry: from memory, else from the disk cache, else built and cached.

    The file is written through `sidechannel.fsio.atomic_write` (a temporary file in the
    same folder, flushed and renamed into place), so a reader never sees half a file, a
    write cut short leaves no cache behind, and concurrent builders just race to the same
    content."""
    path = cache_file(steps)
    if path in _MEMO:
        return _MEMO[path]
    geom = None
    if path.exists():
        try:
            with np.load(path) as f:
                geom = PathGeometry(*(f[k] for k in _FIELDS))
        except (OSError, KeyError, ValueError, EOFError, zipfile.BadZipFile):
            geom = None  # unreadable: rebuild and replace it
    if geom is None:
        geom = build_path_geometry(steps)
        try:
            _save(path, geom)
        except (OSError, UserError) as err:  # e.g. a read-only home: work from memory, rebuild next time
            warnings.warn(f"cannot cache the Col Arm path geometry in {path.parent} ({err})", stacklevel=2)
    _MEMO[path] = geom
    return geom


@numba.njit(cache=True)
def _hits_box(lo, hi, cx, cy, radius, height):
    """Does the axis-aligned box lo..hi meet the solid cylinder?"""
    if lo[2] > height or hi[2] < 0.0:
        return False
    dx = max(lo[0] - cx, 0.0, cx - hi[0])
    dy = max(lo[1] - cy, 0.0, cy - hi[1])
    return dx * dx + dy * dy <= radius * radius


@numba.njit(cache=True)
def _collides(s, cyl, ncyl, p0, p1, radii):
    for c in range(ncyl):
        cx, cy, radius, height = cyl[c, 0], cyl[c, 1], cyl[c, 2], cyl[c, 3]
        for link in range(p0.shape[1]):
            a, b = p0[s, link], p1[s, link]
            if capsule_hits_cylinder(a[0], a[1], a[2], b[0], b[1], b[2], radii[link], cx, cy, radius, height):
                return True
    return False


@numba.njit(cache=True)
def steps_to_collision(k, cyl, ncyl, p0, p1, radii, box_lo, box_hi, block):
    """Least j >= 0 such that the robot at step (k + j) mod S hits a cylinder, or -1.

    cyl (K, 4) rows (cx, cy, radius, height), first ncyl used. Blocks of `block` steps
    whose per-link boxes miss every cylinder are skipped whole."""
    steps = p0.shape[0]
    done = 0
    s = k
    while done < steps:
        b = s // block
        end = min((b + 1) * block, steps)
        near = False
        for c in range(ncyl):
            for link in range(p0.shape[1]):
                if _hits_box(box_lo[b, link], box_hi[b, link], cyl[c, 0], cyl[c, 1], cyl[c, 2], cyl[c, 3]):
                    near = True
                    break
            if near:
                break
        if near:
            for t in range(s, end):
                if done + (t - s) >= steps:
                    break
                if _collides(t, cyl, ncyl, p0, p1, radii):
                    return done + (t - s)
        done += end - s
        s = end % steps
    return -1


@numba.njit(cache=True)
def _label_batch(ks, cyl, ncyl, p0, p1, radii, box_lo, box_hi, block):
    n = ks.shape[0]
    out = np.empty(n, dtype=np.int64)
    for i in range(n):
        out[i] = steps_to_collision(ks[i], cyl[i], ncyl[i], p0, p1, radii, box_lo, box_hi, block)
    return out


@numba.njit(cache=True)
def _paint(occ, ks, vox_offsets, vox_index, cyl, ncyl, origin, voxel):
    """occ (n, W0, W1, W2) uint8 zeros -> robot voxels at step ks[i] plus every voxel
    whose centre lies in a cylinder (closed: on the surface counts)."""
    n, w0, w1, w2 = occ.shape
    for i in range(n):
        flat = occ[i].reshape(-1)
        for v in range(vox_offsets[ks[i]], vox_offsets[ks[i] + 1]):
            flat[vox_index[v]] = 1
        for c in range(ncyl[i]):
            cx, cy, radius, height = cyl[i, c, 0], cyl[i, c, 1], cyl[i, c, 2], cyl[i, c, 3]
            nz = min(w2, int(math.floor((height - origin[2]) / voxel + 0.5)))  # centres <= height
            i0 = max(0, int(math.floor((cx - radius - origin[0]) / voxel - 0.5)))
            i1 = min(w0 - 1, int(math.ceil((cx + radius - origin[0]) / voxel - 0.5)))
            j0 = max(0, int(math.floor((cy - radius - origin[1]) / voxel - 0.5)))
            j1 = min(w1 - 1, int(math.ceil((cy + radius - origin[1]) / voxel - 0.5)))
            for a in range(i0, i1 + 1):
                dx = origin[0] + (a + 0.5) * voxel - cx
                for b in range(j0, j1 + 1):
                    dy = origin[1] + (b + 0.5) * voxel - cy
                    if dx * dx + dy * dy <= radius * radius:
                        occ[i, a, b, :nz] = 1


# Per face direction: the unit-cube corners of that face, and a fixed light level.
_FACES = (
    ((1, 0, 0), ((1, 0, 0), (1, 1, 0), (1, 1, 1), (1, 0, 1)), 0.8),
    ((-1, 0, 0), ((0, 0, 0), (0, 1, 0), (0, 1, 1), (0, 0, 1)), 0.6),
    ((0, 1, 0), ((0, 1, 0), (1, 1, 0), (1, 1, 1), (0, 1, 1)), 0.7),
    ((0, -1, 0), ((0, 0, 0), (1, 0, 0), (1, 0, 1), (0, 0, 1)), 0.9),
    ((0, 0, 1), ((0, 0, 1), (1, 0, 1), (1, 1, 1), (0, 1, 1)), 1.0),
    ((0, 0, -1), ((0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0)), 0.5),
)


def _exposed_faces(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Faces of occupied voxels not shared with another occupied voxel: quads (F, 4, 3)
    in m and a light level (F,) per face. Far faster than `Axes3D.voxels`."""
    padded = np.pad(mask, 1)
    quads, shade = [], []
    for normal, corners, light in _FACES:
        neighbour = np.roll(padded, shift=[-c for c in normal], axis=(0, 1, 2))[1:-1, 1:-1, 1:-1]
        idx = np.argwhere(mask & ~neighbour)
        quads.append(ORIGIN + VOXEL * (idx[:, None, :] + np.asarray(corners)[None]))
        shade.append(np.full(len(idx), light))
    return np.concatenate(quads), np.concatenate(shade)


@dataclass(frozen=True)
class ColArmBatch(Batch):
    """A `Batch` that also keeps the exact cylinders (n, K, 4) rows (cx, cy, radius,
    height) with unused rows NaN, for pictures and checks; dataset files store only
    main, side and target."""

    cylinders: np.ndarray | None = None


@register_problem
@dataclass(frozen=True)
class ColArm(Problem):
    """Col Arm: steps until a TX90L on a fixed path hits a person (Fig. 8b).

    | Item         | Value                                                                  |
    |--------------|------------------------------------------------------------------------|
    | Main channel | (52, 52, 34) uint8 voxels of 0.06 m over x, y in [-1.56, 1.56] m and z |
    |              | in [0, 2.04] m (the J1 axis at the centre, the floor at z = 0); voxel  |
    |              | (i, j, k) is occupied iff its centre lies in a cylinder or in a robot  |
    |              | capsule at the current step                                            |
    | Side channel | (k,) float32: the current step index, in [0, 4725]                     |
    | Robot        | TX90L: ROS joint table, one capsule per link, base included            |
    |              | (docs/guides/robot.md: joint table, link capsules)                     |
    | Path         | 4726 steps of a closed joint-space curve, joint i = c + A sin(2 pi f u |
    |              | + phase) with integer f (`PATH_HARMONICS`), stepped so that the        |
    |              | robot's surface sweeps the same volume at every step (`arm_path`). J1  |
    |              | sweeps +-160 deg four times; the flange reaches 0.02..1.13 m from the  |
    |              | J1 axis and 0.09..1.62 m high. At most 3.6 deg per joint per step;     |
    |              | each step changes 2..33 robot voxels (median 12) of ~470, so           |
    |              | consecutive grids always differ. Free of self-collision (every capsule |
    |              | pair except adjacent links and link_4/link_6 stays >= 3 cm apart);     |
    |              | every moving capsule stays >= 6 cm above the floor                     |
    | Obstacles    | people: `num_cylinders` ([1, 4], uniform) vertical cylinders standing  |
    |              | on the floor, radius uniform in `radius` ([0.2, 0.3]) m, height        |
    |              | uniform in `height` ([1.5, 1.9]) m; axis uniform over the positions    |
    |              | where the whole cylinder is inside the box and at least `clearance`    |
    |              | (0.25 m) from the J1 axis, so it never touches the base or link_1      |
    |              | whatever J1 is; cylinders may overlap                                  |
    | Collision    | exact capsule-cylinder distance <= the capsule radius (touching        |
    |              | counts)                                                                |
    | Kept sets    | only people sets that the robot hits somewhere on the path             |
    |              | (`require_collision`, as the paper does for Col 2D F); the others are  |
    |              | redrawn                                                                |
    | Target       | float32: the least j >= 0 such that the robot at step (k + j) mod 4726 |
    |              | collides; the path repeats, so j <= 4725. With `require_collision`     |
    |              | off, a set never hit gets 4725 (the cap: at least a whole cycle minus  |
    |              | one)                                                                   |
    | Distribution | measured (the share of zeros, median, mean, std, the best grid-only    |
    |              | RMSE): docs/guides/problems.md                                         |
    | Symmetries   | none declared: the fixed joint path (a mirror would need q1 -> -q1     |
    |              | with the other joints' phases kept) breaks the workspace's symmetries  |
    | Variants     | none calibrated to the paper's Base cell (104): the grid shows the     |
    |              | robot, so it decodes the step, and its best RMSE is that of both       |
    |              | channels, which the paper's Activation cell (84) bounds from above (a  |
    |              | grid-only RMSE within 15% of 104 would make that cell impossible;      |
    |              | docs/results/paperbase.md)                                             |
    | Network      | C3/50-M2-C(2,2,3)/50-M2-C(3,3,2)/50-C3/50-F1000-F500 (Table I)         |
    | Efficient    | `efficient` (beyond the paper): C4/16s4n-C3/32s2p-C3/64s2p-F200-F100,  |
    |              | batch norm after the stem only (after every convolution it swamps      |
    |              | mix-in's side inputs); why, and its training FLOPs against the Table I |
    |              | network: docs/guides/architectures.md                                  |

    The path geometry is cached in the user's cache folder (`cache_file()`; override
    with $SIDECHANNEL_CACHE_DIR), built on first use (its size and build time:
    docs/guides/problems.md).

    Version history: v1, first version.
    """

    id: ClassVar[str] = "col-arm-v1"
    name: ClassVar[str] = "Col Arm"
    grid_shape: ClassVar[tuple[int, ...]] = GRID
    side_dim: ClassVar[int] = 1
    task: ClassVar[Task] = REGRESSION
    target_range: ClassVar[tuple[float, float]] = (0.0, float(STEPS - 1))
    spec: ClassVar[str] = "C3/50-M2-C(2,2,3)/50-M2-C(3,3,2)/50-C3/50-F1000-F500"
    # Beyond the paper: a 4x4x4 patch stem with batch norm, then two strided 'same'
    # convolutions (a stride-2 stem and a max pool at 26x26x17 took 6x the step time).
    specs: ClassVar[dict[str, str]] = {"efficient": "C4/16s4n-C3/32s2p-C3/64s2p-F200-F100"}
    paper_errors: ClassVar[dict[str, float | None]] = {
        "activation": 84.0,
        "mixin": 139.0,
        "stack": 280.0,
        "kernel": None,
        "baseline": 104.0,
    }
    no_collision: ClassVar[float] = float(STEPS - 1)

    num_cylinders: tuple[int, int] = (1, 4)
    """Inclusive range of the number of people (cylinders) per example."""
    radius: tuple[float, float] = (0.2, 0.3)
    """Range of a cylinder's radius, in m."""
    height: tuple[float, float] = (1.5, 1.9)
    """Range of a cylinder's height, in m."""
    clearance: float = 0.25
    """Least distance from the J1 axis to a cylinder's surface, in m."""
    require_collision: bool = True
    """Keep only cylinder sets that the robot hits somewhere on the path (as the paper
    does for Col 2D F); redraw the others."""

    def __post_init__(self):
        lo, hi = self.num_cylinders
        if not 0 <= lo <= hi <= MAX_CYLINDERS:
            raise UserError(f"num_cylinders must be (min, max) with 0 <= min <= max <= {MAX_CYLINDERS}, got {self.num_cylinders}")
        if self.require_collision and hi == 0:
            raise UserError("require_collision needs at least one cylinder (num_cylinders max >= 1)")
        half = -ORIGIN[0]
        r = self.radius[1]
        if not 0 < self.radius[0] <= r or math.sqrt(2) * (half - r) <= self.clearance + r:
            # The box corners must leave room for the widest cylinder beyond the clearance.
            raise UserError(
                f"radius must be (min, max) with 0 < min <= max, and the widest cylinder must fit in "
                f"the {2 * half} m box at least clearance ({self.clearance} m) from the J1 axis; got {self.radius}"
            )
        if not 0 < self.height[0] <= self.height[1]:
            raise UserError(f"height must be (min, max) with 0 < min <= max, got {self.height}")
        if self.clearance < 0:
            raise UserError(f"clearance must be >= 0, got {self.clearance}")

    def side_range(self) -> tuple[np.ndarray, np.ndarray]:
        return np.zeros(1, dtype=np.float32), np.full(1, STEPS - 1, dtype=np.float32)

    def geometry(self) -> PathGeometry:
        """The cached robot geometry along the path."""
        return path_geometry(STEPS)

    def cylinders(self, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Cylinders (n, K_max, 4) rows (cx, cy, radius, height), unused rows NaN, and
        their counts (n,)."""
        kmax = self.num_cylinders[1]
        count = rng.integers(self.num_cylinders[0], kmax + 1, size=n)
        radius = rng.uniform(*self.radius, size=(n, kmax))
        height = rng.uniform(*self.height, size=(n, kmax))
        half = -ORIGIN[0]
        centre = np.empty((n, kmax, 2))
        todo = np.ones((n, kmax), dtype=bool)
        while todo.any():  # rejection: uniform over the allowed part of the footprint
            m = int(todo.sum())
            lim = half - radius[todo]
            c = (rng.random((m, 2)) * 2 - 1) * lim[:, None]
            centre[todo] = c
            ok = np.hypot(c[:, 0], c[:, 1]) >= self.clearance + radius[todo]
            todo[todo] = ~ok
        cyl = np.concatenate([centre, radius[..., None], height[..., None]], axis=-1)
        cyl[np.arange(kmax)[None, :] >= count[:, None]] = np.nan
        return cyl, count

    def steps_to_collision(self, ks: np.ndarray, cyl: np.ndarray, count: np.ndarray) -> np.ndarray:
        """(n,) int64 least j >= 0 with a collision at step (ks + j) mod 4726, or -1 if
        the cylinders (n, K, 4) are never hit."""
        g = self.geometry()
        return _label_batch(
            np.ascontiguousarray(ks, dtype=np.int64),
            np.ascontiguousarray(cyl, dtype=np.float64),
            np.ascontiguousarray(count, dtype=np.int64),
            g.p0,
            g.p1,
            g.radii,
            g.box_lo,
            g.box_hi,
            BLOCK,
        )

    def grids(self, ks: np.ndarray, cyl: np.ndarray, count: np.ndarray) -> np.ndarray:
        """Occupancy (n, 52, 52, 34) uint8 of the robot at steps ks and the cylinders."""
        g = self.geometry()
        occ = np.zeros((len(ks), *GRID), dtype=np.uint8)
        _paint(
            occ,
            np.asarray(ks, dtype=np.int64),
            g.vox_offsets,
            g.vox_index,
            np.ascontiguousarray(cyl, dtype=np.float64),
            np.asarray(count, dtype=np.int64),
            ORIGIN,
            VOXEL,
        )
        return occ

    def generate(self, n: int, rng: np.random.Generator) -> Batch:
        cyl, count = self.cylinders(n, rng)
        ks = rng.integers(0, STEPS, size=n)
        j = self.steps_to_collision(ks, cyl, count)
        for _ in range(_REDRAWS):
            if not (self.require_collision and (j < 0).any()):
                break
            rows = np.flatnonzero(j < 0)  # never hit: draw those people again
            cyl[rows], count[rows] = self.cylinders(len(rows), rng)
            j[rows] = self.steps_to_collision(ks[rows], cyl[rows], count[rows])
        else:
            raise UserError(
                f"{self.id}: after {_REDRAWS} redraws some people sets still never meet the robot; "
                "with these parameters collisions are too rare for require_collision=true"
            )
        target = np.where(j < 0, self.no_collision, j).astype(np.float32)
        main = self.grids(ks, cyl, count)
        side = ks.astype(np.float32)[:, None]
        return ColArmBatch(main=main, side=side, target=target, cylinders=cyl)

    def axes_kwargs(self) -> dict:
        return {"projection": "3d"}

    def draw(self, ax, batch: Batch, i: int) -> None:
        """Fig. 8b: the grid's voxels (robot orange, people grey), the flange's path
        (thin red) and the robot where it first collides (translucent red)."""
        from mpl_toolkits.mplot3d.art3d import Poly3DCollection

        g = self.geometry()
        k = int(round(float(batch.side[i, 0])))
        j = float(batch.target[i])
        occ = batch.main[i].astype(bool)
        robot = np.zeros(occ.size, dtype=bool)
        robot[g.robot_voxels(k)] = True
        robot = robot.reshape(GRID) & occ
        for mask, rgb in ((occ & ~robot, (0.62, 0.62, 0.62)), (robot, (1.0, 0.5, 0.05))):
            quads, shade = _exposed_faces(mask)
            if len(quads):
                colors = np.clip(np.asarray(rgb)[None] * shade[:, None], 0, 1)
                ax.add_collection3d(Poly3DCollection(quads, facecolors=colors, edgecolors="none"))
        flange = tx90l.flange(g.q)
        ax.plot(flange[:, 0], flange[:, 1], flange[:, 2], color="red", lw=0.5, alpha=0.6)
        hit = j < self.no_collision
        if hit and j > 0:  # the robot where it first collides, as a translucent ghost
            ghost = np.zeros(occ.size, dtype=bool)
            ghost[g.robot_voxels((k + int(j)) % STEPS)] = True
            quads, shade = _exposed_faces(ghost.reshape(GRID))
            colors = np.concatenate([np.clip(np.array([0.85, 0.1, 0.1])[None] * shade[:, None], 0, 1), np.full((len(shade), 1), 0.35)], 1)
            ax.add_collection3d(Poly3DCollection(quads, facecolors=colors, edgecolors="none"))
        half = -ORIGIN[0]
        ax.set_xlim(-half, half)
        ax.set_ylim(-half, half)
        ax.set_zlim(0, VOXEL * GRID[2])
        ax.set_box_aspect((GRID[0], GRID[1], GRID[2]))
        ax.view_init(elev=25, azim=-60)
        ax.set_xticks([])
        ax.set_yticks([])
        ax.set_zticks([])
        label = f"collides in {int(j)} steps" if hit else f"no collision within {int(j)} steps"
        ax.set_title(f"step {k}: {label}", fontsize=9)
