"""Shared worlds and helpers for the env tests (imported by tests/test_*.py of envs)."""
from __future__ import annotations

import math

import numpy as np

from envs.world import Box, Cylinder, World

RED = (1.0, 0.0, 0.0, 1.0)


def mixed_world() -> World:
    """A 10 x 10 m room with aligned and rotated boxes (tall and low) and cylinders (tall and low)."""
    wall = (0.8, 0.8, 0.8, 1.0)
    boxes = (
        Box((-5.1, 0.0), (0.1, 5.2), 2.0, 0.0, wall, "w"), Box((5.1, 0.0), (0.1, 5.2), 2.0, 0.0, wall, "e"),
        Box((0.0, -5.1), (5.0, 0.1), 2.0, 0.0, wall, "s"), Box((0.0, 5.1), (5.0, 0.1), 2.0, 0.0, wall, "n"),
        Box((2.0, 2.0), (0.6, 0.3), 1.2, 0.0, (0.2, 0.4, 0.8, 1.0), "tall_aligned"),
        Box((-2.0, 2.5), (0.5, 0.4), 0.3, 0.0, (0.8, 0.4, 0.2, 1.0), "low_aligned"),
        Box((-2.5, -2.0), (0.7, 0.25), 1.5, 0.6, (0.3, 0.7, 0.3, 1.0), "tall_rotated"),
        Box((2.5, -2.5), (0.4, 0.4), 0.35, -0.9, (0.7, 0.7, 0.2, 1.0), "low_rotated"),
        Box((0.0, 3.5), (0.3, 0.8), 1.0, math.pi / 2, (0.5, 0.2, 0.6, 1.0), "quarter_turned"),
    )
    cylinders = (
        Cylinder((0.5, -3.5), 0.4, 1.8, (0.9, 0.9, 0.9, 1.0), "tall_cyl"),
        Cylinder((-3.5, 0.5), 0.3, 0.25, (0.2, 0.2, 0.2, 1.0), "low_cyl"),
    )
    return World(name="mixed", bounds=(-5.2, -5.2, 5.2, 5.2), boxes=boxes, cylinders=cylinders)


def boxes_only(world: World) -> World:
    return World(name=world.name + "_boxes", bounds=world.bounds, boxes=world.boxes)


def footprint_points(pose, length: float, width: float, n: int = 25) -> np.ndarray:
    """(n * n', 2) world points filling the footprint rectangle at pose, boundary included."""
    x, y, yaw = pose
    u = np.linspace(-0.5 * length, 0.5 * length, n)
    v = np.linspace(-0.5 * width, 0.5 * width, max(3, int(n * width / length)))
    uu, vv = (a.ravel() for a in np.meshgrid(u, v))
    c, s = math.cos(yaw), math.sin(yaw)
    return np.stack([x + c * uu - s * vv, y + s * uu + c * vv], axis=-1)


def points_inside_world(world: World, pts: np.ndarray) -> np.ndarray:
    """Boolean per point: inside some obstacle or outside the bounds (brute force, no SAT)."""
    xmin, ymin, xmax, ymax = world.bounds
    bad = (pts[:, 0] < xmin) | (pts[:, 0] > xmax) | (pts[:, 1] < ymin) | (pts[:, 1] > ymax)
    for b in world.boxes:
        c, s = math.cos(b.yaw), math.sin(b.yaw)
        d = pts - np.asarray(b.center)
        lx, ly = c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]
        bad |= (np.abs(lx) < b.half_size[0]) & (np.abs(ly) < b.half_size[1])
    for cyl in world.cylinders:
        bad |= np.hypot(pts[:, 0] - cyl.center[0], pts[:, 1] - cyl.center[1]) < cyl.radius
    return bad


THIN_WALL = Box((0.0, -1.0), (1.2, 0.01), 1.0, 0.0, (0.9, 0.1, 0.1, 1.0), "thin_wall")


def env_world() -> World:
    """mixed_world plus a 2 cm thin wall across x in [-1.2, 1.2] at y = -1 (tunnelling probe)."""
    w = mixed_world()
    return World(name="env_test", bounds=w.bounds, boxes=w.boxes + (THIN_WALL,), cylinders=w.cylinders)
