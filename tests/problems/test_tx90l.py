"""TX90L kinematics and capsules against the hand-computed values of shared/robots/tx90l.md,
and the 3D distance geometry against brute-force point sampling."""

import math

import numpy as np
import pytest

from sidechannel.problems import geometry3d as g3
from sidechannel.robots import tx90l

DEG = math.pi / 180


def test_zero_pose_link_origins():
    # Facts file 1.1, "Zero-pose world origins".
    _, t = tx90l.link_frames(np.zeros((1, 6)))
    expected = [
        (0, 0, 0),
        (0, 0, 0.478),
        (0.05, 0, 0.478),
        (0.05, 0.05, 0.978),
        (0.05, 0.05, 0.978),
        (0.05, 0.05, 1.528),
        (0.05, 0.05, 1.628),
    ]
    np.testing.assert_allclose(t[0], expected, atol=1e-12)


def test_bent_pose_wrist_and_tool_axis():
    # Facts file 1.1: at q = (0, 0, 90, 0, 90, 0) deg the wrist centre is at
    # (0.60, 0.05, 0.978) and the tool z axis points straight down.
    q = np.array([[0, 0, 90, 0, 90, 0]]) * DEG
    R, t = tx90l.link_frames(q)
    np.testing.assert_allclose(t[0, 5], (0.60, 0.05, 0.978), atol=1e-12)
    np.testing.assert_allclose(R[0, 6][:, 2], (0, 0, -1), atol=1e-12)
    np.testing.assert_allclose(tx90l.flange(q)[0], (0.60, 0.05, 0.878), atol=1e-12)


def _dh_tool(q):
    """link_6 pose from the modified-DH table of facts file 1.3 (an independent chain)."""
    table = [  # alpha_{i-1}, a_{i-1}, d_i, theta offset
        (0, 0, 0.478, 0),
        (-90, 0.050, 0.050, -90),
        (0, 0.500, 0, -90),
        (-90, 0, 0.550, 0),
        (90, 0, 0, 0),
        (-90, 0, 0.100, 180),
    ]
    T = np.eye(4)
    for (alpha, a, d, off), qi in zip(table, q):
        ca, sa = math.cos(alpha * DEG), math.sin(alpha * DEG)
        th = qi + off * DEG
        ct, st = math.cos(th), math.sin(th)
        rx = np.array([[1, 0, 0, 0], [0, ca, -sa, 0], [0, sa, ca, 0], [0, 0, 0, 1]])
        tx = np.eye(4)
        tx[0, 3] = a
        rz = np.array([[ct, -st, 0, 0], [st, ct, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
        tz = np.eye(4)
        tz[2, 3] = d
        T = T @ rx @ tx @ rz @ tz
    return T


def test_fk_matches_modified_dh_table():
    rng = np.random.default_rng(0)
    lo, hi = tx90l.JOINT_LIMITS.T
    q = rng.uniform(lo, hi, size=(50, 6))
    R, t = tx90l.link_frames(q)
    for k in range(len(q)):
        T = _dh_tool(q[k])
        np.testing.assert_allclose(t[k, 6], T[:3, 3], atol=1e-12)
        np.testing.assert_allclose(R[k, 6], T[:3, :3], atol=1e-12)


def test_zero_pose_capsules_match_facts_file():
    # Facts file 2.2, "World positions at zero pose".
    p0, p1 = tx90l.capsules(np.zeros((1, 6)))
    np.testing.assert_allclose(p0[0, 3], (0.05, 0.086, 0.947), atol=1e-12)
    np.testing.assert_allclose(p1[0, 3], (0.051, 0.057, 1.038), atol=1e-12)
    np.testing.assert_allclose(p0[0, 4], (0.046, 0.05, 1.193), atol=1e-12)
    np.testing.assert_allclose(p1[0, 4], (0.046, 0.05, 1.527), atol=1e-12)
    np.testing.assert_allclose(p0[0, 6], (0.05, 0.05, 1.619), atol=1e-12)
    assert tx90l.CAPSULE_RADII.tolist() == [0.165, 0.168, 0.129, 0.123, 0.095, 0.050, 0.040]


def test_self_collision_pairs_skip_adjacent_and_wrist_fork():
    pairs = set(tx90l.SELF_COLLISION_PAIRS)
    assert (4, 6) not in pairs and (2, 3) not in pairs
    assert {(0, 4), (0, 5), (0, 6), (1, 4), (2, 4)} <= pairs
    assert len(pairs) == 21 - 6 - 1


def _random_segment_and_cylinder(rng):
    c = rng.uniform(-0.5, 0.5, 2)
    radius = rng.uniform(0.1, 0.4)
    height = rng.uniform(0.5, 1.5)
    a = rng.uniform([-1, -1, -0.5], [1, 1, 2.0])
    b = a + rng.normal(size=3) * rng.uniform(0.05, 0.8)
    return a, b, c, radius, height


def test_segment_cylinder_distance_vs_point_sampling():
    rng = np.random.default_rng(1)
    above = 0
    for _ in range(300):
        a, b, c, radius, height = _random_segment_and_cylinder(rng)
        brute, spacing = _sampled_distance(a, b, c, radius, height)
        exact = g3.segment_cylinder_distance(*a, *b, *c, radius, height)
        # Sampling overestimates by at most half a sample spacing (distance is 1-Lipschitz).
        assert exact <= brute + 1e-12
        assert brute - exact <= spacing / 2 + 1e-12
        above += max(a[2], b[2]) > height and exact > 0
    assert above > 30  # the golden-section branch (closest point above the top) is exercised


def test_point_cylinder_distance_vs_surface_sampling():
    # Distance to the solid cylinder = distance to its nearest surface point when outside.
    rng = np.random.default_rng(2)
    th = np.linspace(0, 2 * np.pi, 721)[:-1]
    for _ in range(50):
        c, radius, height = rng.uniform(-0.5, 0.5, 2), rng.uniform(0.1, 0.4), rng.uniform(0.5, 1.5)
        p = rng.uniform([-1.5, -1.5, -0.8], [1.5, 1.5, 2.5])
        z = np.linspace(0, height, 301)
        rr = np.linspace(0, radius, 101)
        side = np.stack(np.broadcast_arrays(c[0] + radius * np.cos(th)[:, None], c[1] + radius * np.sin(th)[:, None], z[None]), -1)
        caps = np.concatenate(
            [
                np.stack(np.broadcast_arrays(c[0] + rr[:, None] * np.cos(th), c[1] + rr[:, None] * np.sin(th), zz), -1).reshape(-1, 3)
                for zz in (0.0, height)
            ]
        )
        surface = np.concatenate([side.reshape(-1, 3), caps])
        inside = np.hypot(p[0] - c[0], p[1] - c[1]) <= radius and 0 <= p[2] <= height
        d = g3.point_cylinder_distance(*p, *c, radius, height)
        if inside:
            assert d == 0.0
        else:
            brute = np.linalg.norm(surface - p, axis=1).min()
            assert d <= brute + 1e-12 and brute - d < 0.01


def _sampled_distance(a, b, c, radius, height, samples=4001):
    pts = a + np.linspace(0, 1, samples)[:, None] * (b - a)
    dr = np.maximum(0, np.hypot(pts[:, 0] - c[0], pts[:, 1] - c[1]) - radius)
    dz = np.maximum(0, np.maximum(pts[:, 2] - height, -pts[:, 2]))
    return np.sqrt(dr**2 + dz**2).min(), np.linalg.norm(b - a) / (samples - 1)


def test_capsule_hits_cylinder_vs_sampled_capsule():
    # A capsule hits the cylinder iff a sphere centred on its axis does; sample the axis.
    rng = np.random.default_rng(3)
    hits = misses = 0
    for _ in range(2000):
        a, b, c, radius, height = _random_segment_and_cylinder(rng)
        r = rng.uniform(0.02, 0.3)
        brute, spacing = _sampled_distance(a, b, c, radius, height)
        if abs(brute - r) <= spacing:
            continue  # too close to tangent for a sampled check
        hit = g3.capsule_hits_cylinder(*a, *b, r, *c, radius, height)
        assert hit == (brute <= r)
        hits += hit
        misses += not hit
    assert hits > 150 and misses > 150  # both outcomes are exercised


def test_segment_segment_distance_vs_sampling():
    rng = np.random.default_rng(4)
    s = np.linspace(0, 1, 401)
    for _ in range(150):
        p0, p1, q0, q1 = rng.normal(size=(4, 3))
        P = p0 + s[:, None] * (p1 - p0)
        Q = q0 + s[:, None] * (q1 - q0)
        brute = np.sqrt(((P[:, None] - Q[None]) ** 2).sum(-1)).min()
        exact = g3.segment_segment_distance(p0, p1, q0, q1)
        assert exact <= brute + 1e-12
        # Each sampled closest point is at most half a spacing from the true one.
        bound = (np.linalg.norm(p1 - p0) + np.linalg.norm(q1 - q0)) / (2 * (len(s) - 1))
        assert brute - exact <= bound + 1e-12


@pytest.mark.parametrize("q_deg", [(0, 0, 0, 0, 0, 0), (30, -20, 100, 45, 60, 10)])
def test_capsules_contain_link_origins_of_their_joints(q_deg):
    # Every joint axis point between two links lies inside at least one of the two capsules
    # (the capsules were fitted to hulls that enclose the joint housings).
    q = np.array([q_deg]) * DEG
    _, t = tx90l.link_frames(q)
    p0, p1 = tx90l.capsules(q)
    for joint in (2, 3, 5):
        o = t[0, joint]
        d = [math.sqrt(g3.point_segment_dist2(*o, *p0[0, k], *p1[0, k])) - tx90l.CAPSULE_RADII[k] for k in (joint - 1, joint)]
        assert min(d) <= 0
