"""Seeded random worlds: a walled room with boxes and cylinders that keeps passable free space.

Obstacles are placed one by one (a bounded number of tries each) and accepted only if their
2D clearance to every wall and every earlier obstacle is at least `min_gap`. With min_gap
above the robot's turning diameter (2 x (circumradius + margin) = 0.82 m for the default
footprint) every gap is drivable and the free space stays connected: obstacles grown by
min_gap / 2 remain disjoint and off the walls, so none can cut the room in two.
Same seed -> same world (numpy's PCG64).
"""
from __future__ import annotations

import colorsys
import math

import numpy as np

from envs.collision import rect_point_sdf, rect_rect_clearance
from envs.world import Box, Cylinder, World, validate_world
from gtrl_common.errors import GTRLError

WALL_THICKNESS = 0.2
WALL_RGBA = (0.85, 0.84, 0.80, 1.0)


def _random_rgba(rng) -> tuple[float, float, float, float]:
    r, g, b = colorsys.hsv_to_rgb(rng.uniform(), rng.uniform(0.3, 0.8), rng.uniform(0.35, 0.9))
    return (round(r, 3), round(g, 3), round(b, 3), 1.0)


def _clearance(a, b) -> float:
    """Exact 2D clearance between two obstacles (Box or Cylinder)."""
    if isinstance(a, Cylinder) and isinstance(b, Cylinder):
        return float(np.hypot(a.center[0] - b.center[0], a.center[1] - b.center[1]) - a.radius - b.radius)
    if isinstance(a, Cylinder):
        a, b = b, a
    rect = (a.center[0], a.center[1], math.cos(a.yaw), math.sin(a.yaw), *a.half_size)
    if isinstance(b, Cylinder):
        return float(rect_point_sdf(b.center[0], b.center[1], *rect, xp=np) - b.radius)
    other = (b.center[0], b.center[1], math.cos(b.yaw), math.sin(b.yaw), *b.half_size)
    return float(rect_rect_clearance(rect, other, xp=np))


def generate(seed: int = 0, size: tuple[float, float] = (12.0, 12.0), n_boxes: int = 10,
             n_cylinders: int = 6, min_gap: float = 1.0, wall_height: float = 2.0,
             tries: int = 200) -> World:
    """A random room of `size` (inner x, y extent in metres) centred on the origin."""
    if not (isinstance(seed, int) and seed >= 0):
        raise GTRLError(f"procedural seed must be an integer >= 0, got {seed!r}")
    if not (len(size) == 2 and min(size) >= 2 * min_gap + 1.0):
        raise GTRLError(f"procedural size must be two extents >= 2 * min_gap + 1 m, got {size}")
    if n_boxes < 0 or n_cylinders < 0 or n_boxes + n_cylinders == 0:
        raise GTRLError(f"procedural worlds need n_boxes + n_cylinders >= 1, got {n_boxes}, {n_cylinders}")
    if min_gap <= 0:
        raise GTRLError(f"procedural min_gap must be > 0 m, got {min_gap}")
    rng = np.random.default_rng(seed)
    hx, hy = 0.5 * size[0], 0.5 * size[1]
    t = WALL_THICKNESS
    walls = [
        Box((-hx - t / 2, 0.0), (t / 2, hy + t), wall_height, 0.0, WALL_RGBA, "wall_west"),
        Box((hx + t / 2, 0.0), (t / 2, hy + t), wall_height, 0.0, WALL_RGBA, "wall_east"),
        Box((0.0, -hy - t / 2), (hx, t / 2), wall_height, 0.0, WALL_RGBA, "wall_south"),
        Box((0.0, hy + t / 2), (hx, t / 2), wall_height, 0.0, WALL_RGBA, "wall_north"),
    ]
    placed: list = []
    kinds = ["box"] * n_boxes + ["cylinder"] * n_cylinders
    rng.shuffle(kinds)
    for i, kind in enumerate(kinds):
        for _ in range(tries):
            x, y = rng.uniform(-hx, hx), rng.uniform(-hy, hy)
            height = round(float(rng.uniform(0.3, 2.0)), 3)
            if kind == "box":
                yaw = 0.0 if rng.uniform() < 0.5 else round(float(rng.uniform(-math.pi / 2, math.pi / 2)), 4)
                half = (round(float(rng.uniform(0.2, 1.2)), 3), round(float(rng.uniform(0.2, 1.2)), 3))
                obj = Box((round(x, 3), round(y, 3)), half, height, yaw, _random_rgba(rng), f"box_{i}")
            else:
                obj = Cylinder((round(x, 3), round(y, 3)), round(float(rng.uniform(0.12, 0.6)), 3),
                               height, _random_rgba(rng), f"cylinder_{i}")
            if all(_clearance(obj, other) >= min_gap for other in walls + placed):
                placed.append(obj)
                break
    boxes = tuple(walls + [o for o in placed if isinstance(o, Box)])
    cylinders = tuple(o for o in placed if isinstance(o, Cylinder))
    world = World(name=f"procedural_{seed}", bounds=(-hx - t, -hy - t, hx + t, hy + t),
                  boxes=boxes, cylinders=cylinders,
                  description=f"procedural world: seed {seed}, {size[0]} x {size[1]} m room, "
                              f"{len(placed)} obstacles at least {min_gap} m apart")
    return validate_world(world, world.name)
