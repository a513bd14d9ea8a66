"""Staubli TX90L kinematics and single-capsule link model (paper Section IV-d, Fig. 8b).

Source: the robot's data sheet and the ROS-Industrial model, as the documentation's robot
page gives them (docs/guides/robot.md). The kinematic chain is the ROS-Industrial joint
table (the recommended reference): every joint origin has rpy = 0, so each
link frame is its parent's frame translated by a fixed offset and rotated about one
axis. At q = 0 the arm stands vertical ("candle") with all frames parallel to
`base_link` (x forward, z up, origin on the J1 axis in the mounting plane z = 0).

Links are indexed 0..6 = base_link, link_1, ..., link_6. The collision model is one
capsule per link (section 2.2: the minimum capsule around each link's convex
collision hull, so it contains the whole link). Units: metres and radians.
"""

from __future__ import annotations

import numpy as np

LINK_NAMES = ("base_link", "link_1", "link_2", "link_3", "link_4", "link_5", "link_6")
NUM_JOINTS = 6

# joint i (1-based) connects link i-1 to link i: origin xyz in the parent frame, axis.
JOINT_ORIGINS = np.array(
    [
        [0.0, 0.0, 0.478],
        [0.050, 0.0, 0.0],
        [0.0, 0.050, 0.500],
        [0.0, 0.0, 0.0],
        [0.0, 0.0, 0.550],
        [0.0, 0.0, 0.100],
    ]
)
JOINT_AXES = "zyyzyz"

# Position limits (ROS values; J2 = [-130, +147.5] deg, see the facts file's note on Klamp't).
JOINT_LIMITS = np.deg2rad(
    np.array(
        [
            [-180.0, 180.0],
            [-130.0, 147.5],
            [-145.0, 145.0],
            [-270.0, 270.0],
            [-115.0, 140.0],
            [-270.0, 270.0],
        ]
    )
)

# One capsule per link, endpoints in the link's own frame (facts file section 2.2).
CAPSULE_P0 = np.array(
    [
        [0.004, 0.0, 0.046],
        [-0.002, 0.022, -0.138],
        [0.0, 0.208, 0.000],
        [0.0, 0.036, -0.031],
        [-0.004, 0.0, 0.215],
        [0.0, 0.0, -0.013],
        [0.0, 0.0, -0.009],
    ]
)
CAPSULE_P1 = np.array(
    [
        [0.004, 0.0, 0.135],
        [0.050, 0.041, 0.000],
        [0.0, 0.208, 0.472],
        [0.001, 0.007, 0.060],
        [-0.004, 0.0, 0.549],
        [0.0, 0.0, 0.059],
        [0.0, 0.0, -0.009],
    ]
)
CAPSULE_RADII = np.array([0.165, 0.168, 0.129, 0.123, 0.095, 0.050, 0.040])

# Link pairs whose capsules are not checked against each other for self-collision:
# adjacent links always touch at their joint, and the link_4 fork always surrounds the
# link_6 flange (facts file section 2.4). Every other pair, including the link_2/link_4
# false positive at |q3| > ~132 deg, is checked.
SELF_COLLISION_IGNORED = frozenset({(i, i + 1) for i in range(6)} | {(4, 6)})
SELF_COLLISION_PAIRS = tuple((i, j) for i in range(7) for j in range(i + 1, 7) if (i, j) not in SELF_COLLISION_IGNORED)


def _rotation(axis: str, angle: np.ndarray) -> np.ndarray:
    """(N, 3, 3) rotations about the x, y or z axis."""
    c, s = np.cos(angle), np.sin(angle)
    one, zero = np.ones_like(angle), np.zeros_like(angle)
    if axis == "z":
        rows = [[c, -s, zero], [s, c, zero], [zero, zero, one]]
    elif axis == "y":
        rows = [[c, zero, s], [zero, one, zero], [-s, zero, c]]
    else:
        rows = [[one, zero, zero], [zero, c, -s], [zero, s, c]]
    return np.stack([np.stack(r, axis=-1) for r in rows], axis=-2)


def link_frames(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World rotation and origin of every link frame.

    q: (N, 6) joint angles in rad (ROS convention). Returns R (N, 7, 3, 3) and
    t (N, 7, 3) for base_link, link_1, ..., link_6; link_6 is also `tool0`.
    """
    q = np.asarray(q, dtype=np.float64)
    if q.ndim != 2 or q.shape[1] != NUM_JOINTS:
        raise ValueError(f"q must have shape (N, 6), got {q.shape}")
    n = len(q)
    R = np.empty((n, 7, 3, 3))
    t = np.empty((n, 7, 3))
    R[:, 0] = np.eye(3)
    t[:, 0] = 0.0
    for i in range(NUM_JOINTS):
        # child = parent * Trans(origin) * Rot(axis, q_i): origins are fixed in the parent.
        t[:, i + 1] = t[:, i] + R[:, i] @ JOINT_ORIGINS[i]
        R[:, i + 1] = R[:, i] @ _rotation(JOINT_AXES[i], q[:, i])
    return R, t


def capsules(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World endpoints of the seven link capsules.

    q: (N, 6). Returns p0, p1: (N, 7, 3); the radii are `CAPSULE_RADII` (7,).
    """
    R, t = link_frames(q)
    p0 = np.einsum("nkij,kj->nki", R, CAPSULE_P0) + t
    p1 = np.einsum("nkij,kj->nki", R, CAPSULE_P1) + t
    return p0, p1


def wrist_centre(q: np.ndarray) -> np.ndarray:
    """(N, 3) intersection of the J4, J5 and J6 axes (the link_5 origin)."""
    return link_frames(q)[1][:, 5]


def flange(q: np.ndarray) -> np.ndarray:
    """(N, 3) centre of the flange face (the link_6 / tool0 origin)."""
    return link_frames(q)[1][:, 6]
