"""Start poses and goals in free space, sampled in one bounded vectorised shot.

At construction (host side, numpy) the world is rasterised at 0.1 m: cells where the robot
can turn in place (clearance >= footprint circumradius + margin) that belong to the largest
connected free region are the places an episode may use, so every goal is reachable from
every start. Sampling (jitted, per env) then draws `reset_candidates` candidates at once,
checks them exactly and takes the first valid one — no unbounded rejection loop:
- start: a random cell jittered within the cell, a uniform yaw, exact footprint clearance
  >= start_clearance; if no candidate passes, a pose from a precomputed list of valid poses.
- goal: half the candidates are random cells, half lie in the annulus [goal_min_distance,
  goal_max_distance] around the start (so near-goal curricula work too); a candidate must
  have clearance >= goal_clearance, lie in the reachable region and be in the distance range.
  If none passes, the cell candidate closest to the distance range is used (cells are free).
"""
from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from envs.collision import footprint_circumradius, footprint_clearance, point_clearance
from envs.occupancy import largest_free_component, occupancy_grid
from envs.world import World, world_arrays
from gtrl_common.errors import GTRLError

GRID_RESOLUTION = 0.1  # metres per cell of the sampling grid
_FALLBACK_YAWS = np.linspace(-math.pi, math.pi, 8, endpoint=False)
_MAX_FALLBACK = 4096


@functools.lru_cache(maxsize=32)
def _free_space(world: World, footprint_length: float, footprint_width: float,
                collision_margin: float, start_clearance: float, goal_clearance: float,
                goal_min_distance: float, goal_max_distance: float):
    """Host-side (numpy) places of one world and footprint: start cells, goal cells, fallback
    start poses, the reachable mask and the grid origin. Cached (the world and the sizes are
    its key; the arrays are read-only): every env of the same world and footprint shares it,
    and building it is most of an env's construction (half a second for the lab)."""
    res = GRID_RESOLUTION
    turn_radius = footprint_circumradius(footprint_length, footprint_width) + collision_margin
    grid = occupancy_grid(world, res, inflate=turn_radius)
    reachable = largest_free_component(grid)
    if not reachable.any():
        raise GTRLError(f"{world.label} has no place where the robot (footprint "
                        f"{footprint_length} x {footprint_width} m, margin "
                        f"{collision_margin} m) can turn in place")
    centers, clear = grid.centers(), grid.clearance
    start_cells = centers[reachable & (clear >= 0.5 * footprint_width + start_clearance)]
    goal_cells = centers[reachable & (clear >= goal_clearance)]
    if len(goal_cells) == 0:
        raise GTRLError(f"{world.label}: no reachable point has goal_clearance "
                        f">= {goal_clearance} m; lower goal_clearance")
    fallback = _fallback_poses(world_arrays(world), start_cells, footprint_length,
                               footprint_width, start_clearance, np.random.default_rng(0))
    if len(fallback) == 0:
        raise GTRLError(f"{world.label}: no reachable start pose has a footprint "
                        f"clearance >= start_clearance = {start_clearance} m; lower it")
    _check_distance_range(world, fallback[:, :2], goal_cells, goal_min_distance, goal_max_distance)
    out = (start_cells, goal_cells, fallback, reachable, np.asarray(grid.origin, np.float32))
    for a in out:
        a.setflags(write=False)
    return out


def _fallback_poses(arrays, cells: np.ndarray, length: float, width: float,
                    start_clearance: float, rng) -> np.ndarray:
    if len(cells) > _MAX_FALLBACK:
        cells = cells[rng.choice(len(cells), _MAX_FALLBACK, replace=False)]
    poses = np.concatenate([np.column_stack([cells, np.full(len(cells), yaw)])
                            for yaw in _FALLBACK_YAWS])
    clear = footprint_clearance(arrays, poses, length, width, xp=np)
    return poses[clear >= start_clearance]


def _check_distance_range(world, starts, goals, lo: float, hi: float) -> None:
    rng = np.random.default_rng(0)
    s = starts[rng.choice(len(starts), min(len(starts), 1500), replace=False)]
    g = goals[rng.choice(len(goals), min(len(goals), 1500), replace=False)]
    d = np.linalg.norm(s[:, None] - g[None], axis=-1)
    ok = (d >= lo) & (d <= hi)
    if not ok.any():
        raise GTRLError(
            f"{world.label}: no start/goal pair is {lo}..{hi} m apart (distances in this "
            f"world range {d.min():.1f}..{d.max():.1f} m); change goal_min_distance/goal_max_distance")


class EpisodeSampler:
    """Draws (start pose, goal xy) pairs for one world and config; `sample(key)` is jittable."""

    def __init__(self, world: World, cfg):
        self.cfg = cfg
        self.arrays = world_arrays(world)
        start_cells, goal_cells, fallback, reachable, origin = _free_space(
            world, cfg.footprint_length, cfg.footprint_width, cfg.collision_margin,
            cfg.start_clearance, cfg.goal_clearance, cfg.goal_min_distance, cfg.goal_max_distance)
        self.resolution = GRID_RESOLUTION
        self.origin = origin
        self.start_cells = jnp.asarray(start_cells, jnp.float32)
        self.goal_cells = jnp.asarray(goal_cells, jnp.float32)
        self.fallback_poses = jnp.asarray(fallback, jnp.float32)
        self.reachable = jnp.asarray(reachable)

    def _is_reachable(self, xy):
        ny, nx = self.reachable.shape
        col = jnp.clip(jnp.floor((xy[..., 0] - self.origin[0]) / self.resolution).astype(jnp.int32), 0, nx - 1)
        row = jnp.clip(jnp.floor((xy[..., 1] - self.origin[1]) / self.resolution).astype(jnp.int32), 0, ny - 1)
        return self.reachable[row, col]

    def sample_start(self, key):
        """A start pose (x, y, yaw) float32 (3,) with footprint clearance >= start_clearance."""
        cfg, m, half = self.cfg, self.cfg.reset_candidates, 0.5 * self.resolution
        k_idx, k_jit, k_yaw, k_fb = jax.random.split(key, 4)
        idx = jax.random.randint(k_idx, (m,), 0, self.start_cells.shape[0])
        xy = self.start_cells[idx] + jax.random.uniform(k_jit, (m, 2), minval=-half, maxval=half)
        yaw = jax.random.uniform(k_yaw, (m,), minval=-jnp.pi, maxval=jnp.pi)
        poses = jnp.concatenate([xy, yaw[:, None]], axis=1)
        ok = footprint_clearance(self.arrays, poses, cfg.footprint_length, cfg.footprint_width) >= cfg.start_clearance
        fallback = self.fallback_poses[jax.random.randint(k_fb, (), 0, self.fallback_poses.shape[0])]
        return jnp.where(ok.any(), poses[jnp.argmax(ok)], fallback)

    def sample_goal(self, key, start_xy):
        """A goal (x, y) float32 (2,) in the reachable region, in the distance range if possible."""
        cfg, m, half = self.cfg, self.cfg.reset_candidates, 0.5 * self.resolution
        k_idx, k_jit, k_r, k_a = jax.random.split(key, 4)
        m_cells, m_ring = (m + 1) // 2, m // 2
        cells = self.goal_cells[jax.random.randint(k_idx, (m_cells,), 0, self.goal_cells.shape[0])]
        from_cells = cells + jax.random.uniform(k_jit, (m_cells, 2), minval=-half, maxval=half)
        r = jnp.sqrt(jax.random.uniform(k_r, (m_ring,), minval=cfg.goal_min_distance ** 2,
                                        maxval=cfg.goal_max_distance ** 2))
        a = jax.random.uniform(k_a, (m_ring,), minval=-jnp.pi, maxval=jnp.pi)
        ring = start_xy + jnp.stack([r * jnp.cos(a), r * jnp.sin(a)], axis=1)
        xy = jnp.concatenate([from_cells, ring], axis=0)
        d = jnp.linalg.norm(xy - start_xy, axis=1)
        ok = ((point_clearance(self.arrays, xy[:, 0], xy[:, 1]) >= cfg.goal_clearance)
              & self._is_reachable(xy) & (d >= cfg.goal_min_distance) & (d <= cfg.goal_max_distance))
        dc = jnp.linalg.norm(cells - start_xy, axis=1)
        miss = jnp.maximum(cfg.goal_min_distance - dc, 0.0) + jnp.maximum(dc - cfg.goal_max_distance, 0.0)
        return jnp.where(ok.any(), xy[jnp.argmax(ok)], cells[jnp.argmin(miss)])

    def sample(self, key):
        """(start pose (3,), goal xy (2,)) for one episode."""
        k_start, k_goal = jax.random.split(key)
        start = self.sample_start(k_start)
        return start, self.sample_goal(k_goal, start[:2])
