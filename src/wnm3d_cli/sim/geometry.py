"""The frame conventions every module shares, in one place.

World: planar, z up, metres; yaw counter-clockwise from +x, wrapped to [-pi, pi).
Occupancy maps: pixel (row, col) covers world x in [col*res, (col+1)*res) and y in
[row*res, (row+1)*res); the map origin is world (0, 0), so row grows with +y (plot with
``origin="lower"``). Local (action) frame: anchored at a pose, +x forward, +y left.
"""

from __future__ import annotations

import math

import numpy as np


def wrap_angle(angle):
    """Wrap radians to [-pi, pi)."""
    return (np.asarray(angle) + np.pi) % (2.0 * np.pi) - np.pi


def world_to_pixel(xy, resolution: float) -> np.ndarray:
    """World (..., 2) x/y in metres -> integer (..., 2) row/col pixel indices."""
    xy = np.asarray(xy, dtype=np.float64)
    return np.stack([np.floor(xy[..., 1] / resolution), np.floor(xy[..., 0] / resolution)], axis=-1).astype(np.int64)


def world_cell(x: float, y: float, resolution: float) -> tuple[int, int]:
    """The (row, col) of one world point, as plain ints (the scalar form of `world_to_pixel`)."""
    return int(math.floor(y / resolution)), int(math.floor(x / resolution))


def pixel_to_world(rc, resolution: float) -> np.ndarray:
    """Integer (..., 2) row/col -> world (..., 2) x/y of the pixel centre."""
    rc = np.asarray(rc, dtype=np.float64)
    return np.stack([(rc[..., 1] + 0.5) * resolution, (rc[..., 0] + 0.5) * resolution], axis=-1)


def rotation(yaw) -> np.ndarray:
    """Planar rotation matrices (..., 2, 2) mapping local (forward, left) to world axes."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)


def local_to_world(pose, local_xy) -> np.ndarray:
    """Points (N, 2) in the local frame of `pose` = (x, y, yaw) -> world (N, 2)."""
    pose = np.asarray(pose, dtype=np.float64)
    return pose[:2] + np.asarray(local_xy, dtype=np.float64) @ rotation(pose[2]).T


def world_to_local(pose, world_xy) -> np.ndarray:
    """World points (N, 2) -> the local frame of `pose` = (x, y, yaw)."""
    pose = np.asarray(pose, dtype=np.float64)
    return (np.asarray(world_xy, dtype=np.float64) - pose[:2]) @ rotation(pose[2])


def integrate_actions(pose, actions) -> np.ndarray:
    """Poses (N + 1, 3) reached by local increments (N, 3) anchored at `pose` (paper eq. app_world_trajectory).

    All XY increments live in the one fixed frame of the anchor; yaw increments accumulate
    separately and never rotate later XY increments.
    """
    pose = np.asarray(pose, dtype=np.float64)
    actions = np.asarray(actions, dtype=np.float64).reshape(-1, 3)
    xy = np.vstack([np.zeros((1, 2)), np.cumsum(actions[:, :2], axis=0)])
    yaw = pose[2] + np.concatenate([[0.0], np.cumsum(actions[:, 2])])
    out = np.empty((len(actions) + 1, 3))
    out[:, :2] = local_to_world(pose, xy)
    out[:, 2] = wrap_angle(yaw)
    return out


def local_increments(poses, index: int, horizon: int) -> np.ndarray:
    """Actions (horizon, 3) of paper eq. physical_action along a pose sequence, anchored at `poses[index]`.

    Increment j is (p_{j+1} - p_j) expressed in the one fixed frame of the anchor, with the
    wrapped heading change; samples past the end repeat the last pose, so those actions are zero
    motion (the policy learns to stop).
    """
    poses = np.asarray(poses, dtype=np.float64)
    idx = np.minimum(np.arange(index, index + horizon + 1), len(poses) - 1)
    window = poses[idx]
    local = world_to_local(poses[index], window[:, :2])
    out = np.empty((horizon, 3))
    out[:, :2] = np.diff(local, axis=0)
    out[:, 2] = wrap_angle(np.diff(window[:, 2]))
    return out


def focal_from_fov(size: int, fov_deg: float) -> float:
    """The focal length in pixels of a pinhole whose `size` pixels span `fov_deg` degrees."""
    return 0.5 * size / math.tan(math.radians(fov_deg) / 2.0)


def fov_from_focal(size: int, focal: float) -> float:
    """The field of view in degrees that `size` pixels span at focal length `focal` (pixels)."""
    return math.degrees(2.0 * math.atan(0.5 * size / focal))


def pinhole_intrinsics(focal: float, height: int, width: int) -> np.ndarray:
    """3x3 K of a square-pixel pinhole in the OpenCV convention, pixel (0, 0)'s centre at image
    coordinate (0, 0): u = f X/Z + (W - 1)/2 (the raycaster's and the splat renderer's cameras)."""
    return np.array([[focal, 0.0, (width - 1) / 2.0], [0.0, focal, (height - 1) / 2.0], [0.0, 0.0, 1.0]])
