"""Grid geometry shared by the problem generators (paper Section IV).

Coordinates. A grid of shape (W0, W1[, W2]) covers the box [0, W0] x [0, W1] (x [0, W2]);
cell (i, j[, k]) is the unit box [i, i+1) x [j, j+1) (x [k, k+1)), so array axis a is
coordinate a. Every kernel here loops over examples in numba (one compiled loop, no
per-example Python), reading random numbers that the caller drew from its one
`np.random.Generator`, so the kernels themselves are deterministic.

Exact segment labels. Segment end points live on the lattice of multiples of
1 / LATTICE (2**-16 of a cell; exactly representable in float32 for grids up to 256
cells wide). On that lattice the traversal below compares crossing times by integer
cross-multiplication, so ties (a segment through a grid corner, along a grid line,
ending on a cell face) are decided exactly, not by rounding.
"""

from __future__ import annotations

import numba
import numpy as np

LATTICE = 2**16  # end points are multiples of 1 / LATTICE cells


def to_lattice(points: np.ndarray) -> np.ndarray:
    """(..., d) float coordinates -> int64 multiples of 1/LATTICE; they must be exact."""
    scaled = np.asarray(points, dtype=np.float64) * LATTICE
    ints = np.rint(scaled).astype(np.int64)
    if not np.array_equal(ints, scaled):
        raise ValueError("segment end points must be multiples of 1/LATTICE (see geometry.LATTICE)")
    return ints


@numba.njit(cache=True)
def _segment_hits(occ, shape, p0, p1, scale):
    # occ (n, cells) bool, flattened C order over `shape`; p0, p1 (n, D) int64 in units of
    # 1/scale. Amanatides-Woo with exact rational crossing times num/den: the segment is
    # cut at every grid-plane crossing into open pieces, each inside one open cell; all
    # axes that cross at the same time step together, so a corner is passed diagonally
    # and the cells that only touch it are never visited.
    n, dims = p0.shape
    hit = np.zeros(n, dtype=np.bool_)
    stride = np.empty(dims, dtype=np.int64)
    s = 1
    for a in range(dims - 1, -1, -1):
        stride[a] = s
        s *= shape[a]
    cell = np.empty(dims, dtype=np.int64)
    num = np.empty(dims, dtype=np.int64)  # time to the next crossing on axis a is num/den
    den = np.empty(dims, dtype=np.int64)  # den == 0: axis a does not move
    step = np.empty(dims, dtype=np.int64)
    for e in range(n):
        on_plane = False
        for a in range(dims):
            x0 = p0[e, a]
            d = p1[e, a] - x0
            if d > 0:
                cell[a] = x0 // scale
                num[a] = (cell[a] + 1) * scale - x0
                den[a] = d
                step[a] = 1
            elif d < 0:
                cell[a] = -((-x0) // scale) - 1  # the cell below x0, also when x0 is on a face
                num[a] = x0 - cell[a] * scale
                den[a] = -d
                step[a] = -1
            else:
                if x0 % scale == 0:
                    on_plane = True  # the whole segment lies in a grid plane: no interior
                cell[a] = x0 // scale
                num[a] = 1
                den[a] = 0
                step[a] = 0
        if on_plane:
            continue
        while True:
            flat = 0
            for a in range(dims):
                flat += cell[a] * stride[a]
            if occ[e, flat]:
                hit[e] = True
                break
            # The earliest next crossing, compared as fractions num/den.
            best = -1
            for a in range(dims):
                if den[a] != 0 and (best < 0 or num[a] * den[best] < num[best] * den[a]):
                    best = a
            if best < 0 or num[best] >= den[best]:
                break  # no crossing before t = 1: the segment ends in this cell
            bn = num[best]
            bd = den[best]
            for a in range(dims):
                if den[a] != 0 and num[a] * bd == bn * den[a]:
                    cell[a] += step[a]
                    num[a] += scale
    return hit


def segments_hit(occ: np.ndarray, start: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """Whether each closed segment start->goal meets the interior of an occupied cell.

    occ: (n, *grid) bool/uint8; start, goal: (n, D) coordinates that are multiples of
    1/LATTICE inside the grid box. Returns (n,) bool. Touching a cell only on its
    boundary (a corner, an edge, a face) is not a hit."""
    occ = np.ascontiguousarray(occ)
    n = occ.shape[0]
    shape = np.asarray(occ.shape[1:], dtype=np.int64)
    p0, p1 = to_lattice(start), to_lattice(goal)
    upper = shape * LATTICE
    if (p0 < 0).any() or (p1 < 0).any() or (p0 > upper).any() or (p1 > upper).any():
        raise ValueError("segment end points must lie inside the grid box")
    return _segment_hits(occ.reshape(n, -1), shape, p0, p1, LATTICE)


def segments_hit_grid(grid: np.ndarray, start: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """`segments_hit` for many segments in one grid (a planner's candidate edges).

    grid: (*grid) bool/uint8; start, goal: (m, D) lattice coordinates. Returns (m,) bool.
    The grid is read through a stride-0 view, not copied once per segment."""
    flat = np.ascontiguousarray(grid).reshape(-1)
    shape = np.asarray(grid.shape, dtype=np.int64)
    p0, p1 = to_lattice(start), to_lattice(goal)
    upper = shape * LATTICE
    if (p0 < 0).any() or (p1 < 0).any() or (p0 > upper).any() or (p1 > upper).any():
        raise ValueError("segment end points must lie inside the grid box")
    return _segment_hits(np.broadcast_to(flat, (len(p0), flat.size)), shape, p0, p1, LATTICE)


@numba.njit(cache=True)
def _paint_boxes(flat, shape, lo, hi):
    n, nbox, dims = lo.shape
    s1 = shape[1]
    s2 = shape[2] if dims == 3 else 1
    for e in range(n):
        for b in range(nbox):
            for i in range(lo[e, b, 0], hi[e, b, 0]):
                for j in range(lo[e, b, 1], hi[e, b, 1]):
                    row = (i * s1 + j) * s2
                    if dims == 2:
                        flat[e, row] = 1
                    else:
                        for k in range(lo[e, b, 2], hi[e, b, 2]):
                            flat[e, row + k] = 1


def paint_boxes(occ: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> None:
    """Mark cells lo <= index < hi (per axis) of every box as occupied, in place.

    occ: (n, *grid) uint8 with 2 or 3 grid axes, C-contiguous; lo, hi: (n, B, D) int64."""
    if not occ.flags.c_contiguous:
        raise ValueError("paint_boxes writes in place and needs a C-contiguous grid")
    n = occ.shape[0]
    _paint_boxes(occ.reshape(n, -1), np.asarray(occ.shape[1:], dtype=np.int64), lo, hi)


@numba.njit(cache=True)
def pick_free_cells(free, u):
    """For each example, the flat index of a free cell chosen uniformly, or -1 if none.

    free (n, cells) bool; u (n,) uniform [0, 1) draws. The k-th free cell, k = floor(u *
    count), so every free cell is equally likely."""
    n, cells = free.shape
    out = np.full(n, -1, dtype=np.int64)
    for e in range(n):
        count = 0
        for c in range(cells):
            count += free[e, c]
        if count == 0:
            continue
        k = min(int(u[e] * count), count - 1)
        for c in range(cells):
            if free[e, c]:
                if k == 0:
                    out[e] = c
                    break
                k -= 1
    return out


@numba.njit(cache=True)
def _gap(c, lo):
    """Distance from the coordinate c to the cell's interval [lo, lo + 1] (0 inside it)."""
    return max(lo - c, c - (lo + 1), 0.0)


@numba.njit(cache=True)
def rasterize_disks(occ, centers, radii):
    """Mark every cell whose interior meets an open disk (conservative rasterization).

    occ (n, W0, W1) uint8, written in place; centers (n, K, 2), radii (n, K) float64.
    Cell (i, j) is occupied iff the distance from the centre to the box [i, i+1] x
    [j, j+1] is below the radius; only the cells in each disk's bounding box are tested."""
    n, k_disks, _ = centers.shape
    w0 = occ.shape[1]
    w1 = occ.shape[2]
    for e in range(n):
        for k in range(k_disks):
            cx = centers[e, k, 0]
            cy = centers[e, k, 1]
            r = radii[e, k]
            r2 = r * r
            i0 = max(int(np.floor(cx - r)), 0)
            i1 = min(int(np.floor(cx + r)), w0 - 1)
            j0 = max(int(np.floor(cy - r)), 0)
            j1 = min(int(np.floor(cy + r)), w1 - 1)
            for i in range(i0, i1 + 1):
                dx = _gap(cx, i)
                for j in range(j0, j1 + 1):
                    dy = _gap(cy, j)
                    if dx * dx + dy * dy < r2:
                        occ[e, i, j] = 1
