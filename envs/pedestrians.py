"""Pedestrians: N vertical cylinders that walk between random waypoints of the world's free space.

`EnvConfig.pedestrians = N` (0 = none, and then nothing here runs). Each episode places them at
reset, per env, from a key folded out of the reset key: on free cells of the episode sampler
(clearance >= goal_clearance), at least `pedestrian_keepout` metres from the robot's start and
2 radii + 0.1 m apart, each with a waypoint and a speed drawn from `pedestrian_speed`. Every
control step (before the robot moves) each one walks speed x dt towards its waypoint unless
that step would bring it closer than its radius (+ 2 cm) to an obstacle, within 2 radii +
0.1 m of another pedestrian (where it is or where it steps), or within `pedestrian_robot_gap` of the robot's footprint circle
(crude courtesy: they wait for the robot, they do not dodge it): then it stays, and a wall or
(with probability 1/2) a peer or the robot makes it pick a new waypoint, as does arriving. So
a pedestrian's centre never enters an obstacle (every position it takes has clearance >=
radius + 2 cm, and a step of at most 0.24 m cannot cross one). The robot touching a pedestrian
(footprint clearance below collision_margin) ends the episode as a collision, checked at every
physics substep.
The analytic caster renders them (shirt colours from a small palette); the mjx caster and the
DWA planner's laser do not see them.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from envs import shading
from envs.collision import footprint_circumradius, point_clearance, rect_point_sdf

PED_SALT = 0x9ED5
PALETTE = np.array([[0.20, 0.25, 0.62], [0.62, 0.16, 0.16], [0.16, 0.46, 0.22],
                    [0.55, 0.42, 0.12], [0.35, 0.35, 0.38], [0.50, 0.22, 0.50]], np.float32)
_WALL_GAP = 0.02    # a pedestrian's clearance to obstacles never falls below radius + this
_PEER_GAP = 0.10    # nor its distance to another one below 2 radii + this
_CANDIDATES = 24    # free-cell candidates drawn per pedestrian at reset


def _cells(sampler, key, shape):
    """Random free cells (jittered within the cell) of the sampler's goal set."""
    k_idx, k_jit = jax.random.split(key)
    idx = jax.random.randint(k_idx, shape, 0, sampler.goal_cells.shape[0])
    half = 0.5 * sampler.resolution
    return sampler.goal_cells[idx] + jax.random.uniform(k_jit, (*shape, 2), minval=-half, maxval=half)


def place(key, sampler, arrays, cfg, robot_xy) -> dict:
    """{"xy", "target" (N, 2), "speed" (N,)} of an episode's pedestrians (module docstring)."""
    n, r = cfg.pedestrians, cfg.pedestrian_radius
    k_pos, k_target, k_speed = jax.random.split(key, 3)
    cand = _cells(sampler, k_pos, (n, _CANDIDATES))                          # (N, C, 2)
    free = point_clearance(arrays, cand[..., 0], cand[..., 1]) >= r + _WALL_GAP
    away = jnp.linalg.norm(cand - robot_xy, axis=-1) >= cfg.pedestrian_keepout
    placed = []
    for i in range(n):                  # one by one, so that each keeps clear of the earlier ones
        ok = free[i] & away[i]
        for p in placed:
            ok = ok & (jnp.linalg.norm(cand[i] - p, axis=-1) >= 2 * r + _PEER_GAP)
        # no candidate fits: the one farthest from the robot (it still has obstacle clearance)
        far = jnp.argmax(jnp.where(free[i], jnp.linalg.norm(cand[i] - robot_xy, axis=-1), -1.0))
        placed.append(cand[i, jnp.where(ok.any(), jnp.argmax(ok), far)])
    lo, hi = cfg.pedestrian_speed
    return {"xy": jnp.stack(placed), "target": _cells(sampler, k_target, (n,)),
            "speed": jax.random.uniform(k_speed, (n,), minval=lo, maxval=hi)}


def walk_on(peds: dict, dt: float):
    """(positions after dt walking straight at their speeds towards their waypoints (N, 2),
    distances to the waypoints (N,)): the unobstructed step (the expert's prediction too)."""
    to = peds["target"] - peds["xy"]
    dist = jnp.linalg.norm(to, axis=-1)
    stride = jnp.minimum(peds["speed"] * dt, dist)
    return peds["xy"] + to * (stride / jnp.maximum(dist, 1e-6))[:, None], dist


def walk(key, peds: dict, sampler, arrays, cfg, robot_xy) -> dict:
    """The pedestrians one control step later (module docstring)."""
    r, dt = cfg.pedestrian_radius, cfg.dt
    xy, target, speed = peds["xy"], peds["target"], peds["speed"]
    nxt, dist = walk_on(peds, dt)
    wall = point_clearance(arrays, nxt[:, 0], nxt[:, 1]) < r + _WALL_GAP
    n = xy.shape[0]
    near = lambda other: (jnp.linalg.norm(nxt[:, None] - other[None], axis=-1) < 2 * r + _PEER_GAP) \
        & ~jnp.eye(n, dtype=bool)
    peer = (near(xy) | near(nxt)).any(axis=1)   # where the others are, and where they head
    robot = jnp.linalg.norm(nxt - robot_xy, axis=-1) < (
        footprint_circumradius(cfg.footprint_length, cfg.footprint_width) + r
        + cfg.pedestrian_robot_gap)
    move = ~wall & ~peer & ~robot
    k_new, k_coin = jax.random.split(key)
    retarget = (dist <= speed * dt + 1e-3) | wall | \
        ((peer | robot) & jax.random.bernoulli(k_coin, 0.5, (n,)))
    return {"xy": jnp.where(move[:, None], nxt, xy),
            "target": jnp.where(retarget[:, None], _cells(sampler, k_new, (n,)), target),
            "speed": speed}


def footprint_clearance(xy, pose, length: float, width: float, radius: float):
    """Clearance of the robot footprint at pose (3,) to the nearest pedestrian (xy (N, 2))."""
    c, s = jnp.cos(pose[2]), jnp.sin(pose[2])
    sdf = rect_point_sdf(xy[:, 0], xy[:, 1], pose[0], pose[1], c, s, 0.5 * length, 0.5 * width)
    return jnp.min(sdf) - radius


def shading_rows(xy, cfg):
    """(N, 12) rows of the shading table (envs/shading.py's layout) for the pedestrians."""
    n = xy.shape[0]
    colour = jnp.asarray(PALETTE[np.arange(n) % len(PALETTE)])
    one, zero = jnp.ones((n, 1)), jnp.zeros((n, 1))
    return jnp.concatenate([shading.CYLINDER * one, xy, one, zero, zero, zero,
                            cfg.pedestrian_height * one, cfg.pedestrian_radius * one, colour], axis=1)


__all__ = ["place", "walk", "walk_on", "footprint_clearance", "shading_rows", "PED_SALT"]
