"""Exact 3D distance geometry for the Col Arm problem (paper Section IV-d).

Capsules (segment + radius) model the robot links, vertical solid cylinders standing
on the floor (z in [0, height]) model people. Everything here is numba-compiled
(cache=True) scalar code that the problem's batched kernels call in their loops.
"""

from __future__ import annotations

import math

from numba import njit

_GOLDEN = (math.sqrt(5.0) - 1.0) / 2.0


@njit(cache=True)
def point_segment_dist2(px, py, pz, ax, ay, az, bx, by, bz):
    """Squared distance from point p to segment ab."""
    dx, dy, dz = bx - ax, by - ay, bz - az
    L2 = dx * dx + dy * dy + dz * dz
    t = 0.0
    if L2 > 0.0:
        t = ((px - ax) * dx + (py - ay) * dy + (pz - az) * dz) / L2
        t = min(1.0, max(0.0, t))
    ex, ey, ez = ax + t * dx - px, ay + t * dy - py, az + t * dz - pz
    return ex * ex + ey * ey + ez * ez


@njit(cache=True)
def _dot(u, v):
    return u[0] * v[0] + u[1] * v[1] + u[2] * v[2]


@njit(cache=True)
def segment_segment_distance(p0, p1, q0, q1):
    """Distance between segments p0p1 and q0q1 (3-vectors); Ericson, RTCD 5.1.9."""
    d1 = p1 - p0
    d2 = q1 - q0
    r = p0 - q0
    a = _dot(d1, d1)
    e = _dot(d2, d2)
    f = _dot(d2, r)
    eps = 1e-18
    if a <= eps and e <= eps:
        s, t = 0.0, 0.0
    elif a <= eps:
        s = 0.0
        t = min(1.0, max(0.0, f / e))
    else:
        c = _dot(d1, r)
        if e <= eps:
            t = 0.0
            s = min(1.0, max(0.0, -c / a))
        else:
            b = _dot(d1, d2)
            denom = a * e - b * b
            s = min(1.0, max(0.0, (b * f - c * e) / denom)) if denom > eps else 0.0
            t = (b * s + f) / e
            if t < 0.0:
                t = 0.0
                s = min(1.0, max(0.0, -c / a))
            elif t > 1.0:
                t = 1.0
                s = min(1.0, max(0.0, (b - c) / a))
    diff = (p0 + s * d1) - (q0 + t * d2)
    return math.sqrt(_dot(diff, diff))


@njit(cache=True)
def point_cylinder_distance(px, py, pz, cx, cy, radius, height):
    """Distance from a point to the solid vertical cylinder of axis (cx, cy), z in [0, height]."""
    rho = math.hypot(px - cx, py - cy)
    dr = max(0.0, rho - radius)
    dz = max(0.0, pz - height, -pz)
    return math.sqrt(dr * dr + dz * dz)


@njit(cache=True)
def _segment_xy_closest(ax, ay, bx, by, cx, cy):
    """Parameter t in [0, 1] of the point of segment ab closest to c, in the xy plane."""
    dx, dy = bx - ax, by - ay
    L2 = dx * dx + dy * dy
    if L2 <= 0.0:
        return 0.0
    return min(1.0, max(0.0, ((cx - ax) * dx + (cy - ay) * dy) / L2))


@njit(cache=True)
def segment_cylinder_distance(ax, ay, az, bx, by, bz, cx, cy, radius, height):
    """Distance between segment ab and the solid vertical cylinder (cx, cy, radius, z in [0, height]).

    The distance to a convex set is convex along the segment. Where the segment point
    closest to the axis in plan view lies within the cylinder's height, that point is
    the minimiser and the distance is exact in closed form; otherwise the convex 1D
    function is minimised by golden-section search to ~1e-15 of the segment length.
    """
    t = _segment_xy_closest(ax, ay, bx, by, cx, cy)
    z = az + t * (bz - az)
    if 0.0 <= z <= height:
        rho = math.hypot(ax + t * (bx - ax) - cx, ay + t * (by - ay) - cy)
        return max(0.0, rho - radius)
    lo, hi = 0.0, 1.0
    x1 = hi - _GOLDEN * (hi - lo)
    x2 = lo + _GOLDEN * (hi - lo)
    f1 = point_cylinder_distance(ax + x1 * (bx - ax), ay + x1 * (by - ay), az + x1 * (bz - az), cx, cy, radius, height)
    f2 = point_cylinder_distance(ax + x2 * (bx - ax), ay + x2 * (by - ay), az + x2 * (bz - az), cx, cy, radius, height)
    for _ in range(75):
        if f1 <= f2:
            hi, x2, f2 = x2, x1, f1
            x1 = hi - _GOLDEN * (hi - lo)
            f1 = point_cylinder_distance(ax + x1 * (bx - ax), ay + x1 * (by - ay), az + x1 * (bz - az), cx, cy, radius, height)
        else:
            lo, x1, f1 = x1, x2, f2
            x2 = lo + _GOLDEN * (hi - lo)
            f2 = point_cylinder_distance(ax + x2 * (bx - ax), ay + x2 * (by - ay), az + x2 * (bz - az), cx, cy, radius, height)
    best = min(f1, f2)
    # The ends are candidates too: the search brackets the minimiser only to its tolerance.
    best = min(best, point_cylinder_distance(ax, ay, az, cx, cy, radius, height))
    best = min(best, point_cylinder_distance(bx, by, bz, cx, cy, radius, height))
    return best


@njit(cache=True)
def capsule_hits_cylinder(ax, ay, az, bx, by, bz, r, cx, cy, radius, height):
    """True iff the capsule (segment ab, radius r) and the closed solid cylinder intersect."""
    # Plan-view rejection: every point of the cylinder is within `radius` of the axis.
    t = _segment_xy_closest(ax, ay, bx, by, cx, cy)
    rho = math.hypot(ax + t * (bx - ax) - cx, ay + t * (by - ay) - cy)
    if rho > radius + r:
        return False
    if min(az, bz) > height + r:
        return False
    return segment_cylinder_distance(ax, ay, az, bx, by, bz, cx, cy, radius, height) <= r
