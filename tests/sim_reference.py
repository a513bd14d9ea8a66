"""A second, independent Simulation integrator for the tests: small fixed time steps,
each followed by a projection back onto the free space (projected gradient descent on
the distance to the goal, the classic time-stepping scheme for frictionless contact).

It shares no code with `sidechannel.problems.simulation`: no events, no tangent cones,
no contact tolerances beyond "strictly inside". As the step h -> 0 it converges to the
same overdamped sliding motion, so on examples far from a tie both methods agree.
"""

from __future__ import annotations

import math

import numba
import numpy as np


@numba.njit(cache=True)
def _inside(tris, x, y, margin):
    """Is (x, y) inside some triangle by more than `margin` from every edge?"""
    for t in range(tris.shape[0]):
        a = tris[t]
        orient = (a[1, 0] - a[0, 0]) * (a[2, 1] - a[0, 1]) - (a[1, 1] - a[0, 1]) * (a[2, 0] - a[0, 0])
        sign = 1.0 if orient > 0 else -1.0
        inside = True
        for e in range(3):
            x0, y0 = a[e, 0], a[e, 1]
            x1, y1 = a[(e + 1) % 3, 0], a[(e + 1) % 3, 1]
            s = sign * ((x1 - x0) * (y - y0) - (y1 - y0) * (x - x0)) / math.hypot(x1 - x0, y1 - y0)
            if s <= margin:
                inside = False
                break
        if inside:
            return True
    return False


@numba.njit(cache=True)
def _corners(tris):
    """Vertices of the free space's boundary: triangle vertices and edge-edge crossings
    that lie in no triangle."""
    m = tris.shape[0]
    pts = np.empty((3 * m + 9 * m * m, 2))
    k = 0
    for t in range(m):
        for e in range(3):
            pts[k] = tris[t, e]
            k += 1
    for t in range(m):
        for e in range(3):
            ax, ay = tris[t, e, 0], tris[t, e, 1]
            bx, by = tris[t, (e + 1) % 3, 0], tris[t, (e + 1) % 3, 1]
            for t2 in range(t + 1, m):
                for e2 in range(3):
                    cx, cy = tris[t2, e2, 0], tris[t2, e2, 1]
                    dx, dy = tris[t2, (e2 + 1) % 3, 0], tris[t2, (e2 + 1) % 3, 1]
                    den = (bx - ax) * (dy - cy) - (by - ay) * (dx - cx)
                    if den == 0.0:
                        continue
                    s = ((cx - ax) * (dy - cy) - (cy - ay) * (dx - cx)) / den
                    u = ((cx - ax) * (by - ay) - (cy - ay) * (bx - ax)) / den
                    if 0 <= s <= 1 and 0 <= u <= 1:
                        pts[k, 0] = ax + s * (bx - ax)
                        pts[k, 1] = ay + s * (by - ay)
                        k += 1
    keep = np.zeros(k, dtype=np.bool_)
    for i in range(k):
        keep[i] = not _inside(tris, pts[i, 0], pts[i, 1], 1e-9)
    return pts[:k][keep]


@numba.njit(cache=True)
def _project(tris, corners, qx, qy, reach):
    """Nearest free point to q within `reach`: the nearest point of the free boundary is
    the foot of q on some edge, or a boundary vertex."""
    bx, by, bd = qx, qy, 1e300
    for t in range(tris.shape[0]):
        for e in range(3):
            ax, ay = tris[t, e, 0], tris[t, e, 1]
            dx, dy = tris[t, (e + 1) % 3, 0] - ax, tris[t, (e + 1) % 3, 1] - ay
            s = min(1.0, max(0.0, ((qx - ax) * dx + (qy - ay) * dy) / (dx * dx + dy * dy)))
            px, py = ax + s * dx, ay + s * dy
            d = math.hypot(px - qx, py - qy)
            if d < bd and d <= reach and not _inside(tris, px, py, 1e-9):
                bx, by, bd = px, py, d
    for k in range(corners.shape[0]):
        d = math.hypot(corners[k, 0] - qx, corners[k, 1] - qy)
        if d < bd:
            bx, by, bd = corners[k, 0], corners[k, 1], d
    return bx, by


@numba.njit(cache=True)
def fine_step(tris, start, goal, h, max_steps):
    """1 if the point gets within h of the goal in max_steps steps of length h, else 0."""
    corners = _corners(tris)
    px, py = start[0], start[1]
    for _ in range(max_steps):
        dx, dy = goal[0] - px, goal[1] - py
        dist = math.hypot(dx, dy)
        if dist <= h:
            return 1
        qx, qy = px + h * dx / dist, py + h * dy / dist
        if _inside(tris, qx, qy, 0.0):
            qx, qy = _project(tris, corners, qx, qy, 2 * h)
        if math.hypot(qx - px, qy - py) < 1e-12:
            return 0  # a step that cannot move at all: stuck for good
        px, py = qx, qy
    return 0


@numba.njit(cache=True)
def fine_step_batch(tris, walls, start, goal, h, max_steps):
    n, k = tris.shape[0], tris.shape[1]
    out = np.empty(n, dtype=np.int64)
    for i in range(n):
        obst = np.empty((k + walls.shape[0], 3, 2))
        obst[:k] = tris[i]
        obst[k:] = walls
        out[i] = fine_step(obst, start[i], goal[i], h, max_steps)
    return out


def walls(size: float = 100.0) -> np.ndarray:
    """The square's four walls as big triangles, written out independently."""
    s, w = size, 1000.0
    return np.array(
        [
            [[-w, 0], [s + w, 0], [s / 2, -w]],
            [[-w, s], [s + w, s], [s / 2, s + w]],
            [[0, -w], [0, s + w], [-w, s / 2]],
            [[s, -w], [s, s + w], [s + w, s / 2]],
        ],
        dtype=np.float64,
    )
