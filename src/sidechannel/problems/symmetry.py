"""Exact symmetries of the problems: the dihedral group of the square (beyond the paper,
which never used them; issue "training beyond the paper", item 2).

A problem whose label is a geometric property of the scene (a segment meets an
obstacle, a point slides to the goal, a ray hits a disk) keeps its label when the whole
scene, grid and side channel together, is rotated or mirrored by a symmetry of the
square workspace. The eight elements act on the centred coordinates u = x - size / 2 of
the first two axes as signed permutation matrices A (u' = A u); a third axis (3D Block's
height) is left alone. On the grid this is a transpose and flips of the array, on
points x' = size / 2 + A (x - size / 2) (computed as x or size - x, exact for the
lattice coordinates of the line problems), on velocities v' = A v.
"""

from __future__ import annotations

import numpy as np

# Names and matrices of the eight elements; rotations are counter-clockwise, flip_x
# mirrors x (x -> size - x), transpose swaps x and y.
SQUARE: tuple[str, ...] = (
    "identity",
    "rot90",
    "rot180",
    "rot270",
    "flip_x",
    "flip_y",
    "transpose",
    "antitranspose",
)
SQUARE_MATRICES = np.array(
    [
        [[1, 0], [0, 1]],
        [[0, -1], [1, 0]],
        [[-1, 0], [0, -1]],
        [[0, 1], [-1, 0]],
        [[-1, 0], [0, 1]],
        [[1, 0], [0, -1]],
        [[0, 1], [1, 0]],
        [[0, -1], [-1, 0]],
    ],
    dtype=np.int64,
)
SQUARE_MATRICES.setflags(write=False)


def square_index(matrix: np.ndarray) -> int:
    """Index in SQUARE of a 2x2 signed permutation matrix."""
    hits = np.flatnonzero((SQUARE_MATRICES == np.asarray(matrix)).all(axis=(1, 2)))
    if len(hits) != 1:
        raise ValueError(f"{matrix.tolist()} is not a symmetry of the square")
    return int(hits[0])


def square_compose(g: int, h: int) -> int:
    """The element 'g after h' (apply h first), as an index into SQUARE."""
    return square_index(SQUARE_MATRICES[g] @ SQUARE_MATRICES[h])


def square_inverse(g: int) -> int:
    """The inverse element of g, as an index into SQUARE."""
    return square_index(SQUARE_MATRICES[g].T)  # orthogonal: the inverse is the transpose


def _grid_one(grids: np.ndarray, g: int) -> np.ndarray:
    # grids (m, W, W, ...): new axis k is old axis perm[k], flipped where the sign is -1.
    a = SQUARE_MATRICES[g]
    perm = [int(np.flatnonzero(a[k])[0]) for k in range(2)]
    sign = [int(a[k, perm[k]]) for k in range(2)]
    out = np.transpose(grids, (0, 1 + perm[0], 1 + perm[1], *range(3, grids.ndim)))
    flips = tuple(1 + k for k in range(2) if sign[k] < 0)
    return np.flip(out, axis=flips) if flips else out


def square_transform_grid(grids: np.ndarray, element: np.ndarray) -> np.ndarray:
    """grids (n, W, W, ...) with square first two grid axes; element (n,) indices into
    SQUARE. Returns a new C-contiguous array of the same shape and dtype."""
    out = np.empty_like(grids)
    for g in np.unique(element):
        rows = element == g
        out[rows] = _grid_one(grids[rows], int(g))
    return out


def square_transform_side(
    side: np.ndarray, element: np.ndarray, *, size: float, points: tuple[int, ...], vectors: tuple[int, ...] = ()
) -> np.ndarray:
    """side (n, d): the columns points[i], points[i] + 1 are an (x, y) position in
    [0, size]^2, the columns vectors[i], vectors[i] + 1 an (x, y) vector; other columns
    are left as they are. element (n,) indices into SQUARE. Returns a new array, same dtype."""
    a = SQUARE_MATRICES[element]  # (n, 2, 2)
    perm = np.abs(a).argmax(axis=2)  # (n, 2): new coordinate k is old coordinate perm[:, k]
    sign = np.take_along_axis(a, perm[:, :, None], axis=2)[:, :, 0]  # (n, 2)
    rows = np.arange(len(side))[:, None]
    out = side.copy()
    wide = side.astype(np.float64)  # size - x is exact in float64 for float32 x
    for col in points:
        xy = wide[rows, col + perm]
        out[:, col : col + 2] = np.where(sign > 0, xy, size - xy)
    for col in vectors:
        out[:, col : col + 2] = sign * wide[rows, col + perm]
    return out
