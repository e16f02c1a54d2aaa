"""Frame conventions, in one place.

World frame: highway-env's coordinates (metres; x right, y down on screen). A heading ``h`` points
along ``(cos h, sin h)``, so a positive heading change turns clockwise on screen, i.e. to the right.

Ego frame: x forward, y left, origin at the ego's centre (DESIGN §2). Every conversion between the
two goes through :func:`world_to_ego` / :func:`ego_to_world`.
"""

from __future__ import annotations

import numpy as np


def world_to_ego(points: np.ndarray, ego_xy: np.ndarray, ego_heading: float) -> np.ndarray:
    """Map world points ``(..., 2)`` into the ego frame (x forward, y left)."""
    d = np.asarray(points, dtype=np.float64) - np.asarray(ego_xy, dtype=np.float64)
    c, s = np.cos(ego_heading), np.sin(ego_heading)
    forward = d[..., 0] * c + d[..., 1] * s
    left = d[..., 0] * s - d[..., 1] * c
    return np.stack([forward, left], axis=-1)


def ego_to_world(points: np.ndarray, ego_xy: np.ndarray, ego_heading: float) -> np.ndarray:
    """Inverse of :func:`world_to_ego`."""
    p = np.asarray(points, dtype=np.float64)
    c, s = np.cos(ego_heading), np.sin(ego_heading)
    x = p[..., 0] * c + p[..., 1] * s
    y = p[..., 0] * s - p[..., 1] * c
    return np.stack([x, y], axis=-1) + np.asarray(ego_xy, dtype=np.float64)


def yaw_world_to_ego(yaw: np.ndarray | float, ego_heading: float) -> np.ndarray | float:
    """Heading of a world-frame direction in the ego frame (counter-clockwise positive), in (-pi, pi]."""
    return wrap_angle(-(np.asarray(yaw) - ego_heading))


def wrap_angle(a: np.ndarray | float) -> np.ndarray | float:
    """Wrap angles to (-pi, pi]."""
    return -((-np.asarray(a) + np.pi) % (2 * np.pi) - np.pi)


def box_corners(xy: np.ndarray, yaw: np.ndarray, length: np.ndarray, width: np.ndarray) -> np.ndarray:
    """Corners ``(N, 4, 2)`` of oriented rectangles (front-left, front-right, rear-right, rear-left in
    the world frame's screen sense); inputs broadcast over N."""
    xy = np.atleast_2d(xy)
    yaw = np.atleast_1d(yaw)
    c, s = np.cos(yaw), np.sin(yaw)
    fwd = np.stack([c, s], -1) * (np.atleast_1d(length)[:, None] / 2)
    lat = np.stack([-s, c], -1) * (np.atleast_1d(width)[:, None] / 2)
    return np.stack([xy + fwd - lat, xy + fwd + lat, xy - fwd + lat, xy - fwd - lat], axis=1)
