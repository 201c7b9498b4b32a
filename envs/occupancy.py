"""World -> 2D occupancy grid inflated by the robot, for planners and start/goal sampling.

A cell is free when its centre is at least `inflate` metres from every obstacle and bound
edge. With inflate = footprint circumradius + margin, a free cell is a place where the robot
can stand at ANY yaw, so a path of 4-connected free cells is drivable by turning in place
at corners (conservative: it ignores orientations that fit only in one heading).
"""
from __future__ import annotations

import collections
import dataclasses

import numpy as np

from envs.collision import point_clearance
from envs.world import World, world_arrays
from gtrl_common.errors import GTRLError


@dataclasses.dataclass(frozen=True)
class OccupancyGrid:
    """Boolean grid over the world bounds; row j, column i has its centre at `centers()[j, i]`."""
    occupied: np.ndarray      # (ny, nx) bool
    clearance: np.ndarray     # (ny, nx) signed distance of each cell centre to the world
    origin: tuple[float, float]  # (x, y) of the grid's lower-left corner
    resolution: float         # cell size in metres

    def centers(self) -> np.ndarray:
        """(ny, nx, 2) world coordinates of the cell centres."""
        ny, nx = self.occupied.shape
        xs = self.origin[0] + (np.arange(nx) + 0.5) * self.resolution
        ys = self.origin[1] + (np.arange(ny) + 0.5) * self.resolution
        return np.stack(np.meshgrid(xs, ys), axis=-1)

    def cell_of(self, xy) -> np.ndarray:
        """(..., 2) integer (row, col) of the cells containing world points xy (clipped)."""
        xy = np.asarray(xy, dtype=np.float64)
        col = np.floor((xy[..., 0] - self.origin[0]) / self.resolution).astype(int)
        row = np.floor((xy[..., 1] - self.origin[1]) / self.resolution).astype(int)
        ny, nx = self.occupied.shape
        return np.stack([np.clip(row, 0, ny - 1), np.clip(col, 0, nx - 1)], axis=-1)


def occupancy_grid(world: World, resolution: float = 0.1, inflate: float = 0.0) -> OccupancyGrid:
    """Occupancy of `world` at `resolution` metres per cell, obstacles grown by `inflate` metres."""
    if not (resolution > 0 and np.isfinite(resolution)):
        raise GTRLError(f"occupancy resolution must be a positive number of metres, got {resolution}")
    if not (inflate >= 0 and np.isfinite(inflate)):
        raise GTRLError(f"occupancy inflate must be >= 0 metres, got {inflate}")
    arrays = world_arrays(world)
    xmin, ymin, xmax, ymax = arrays.bounds
    nx = max(1, int(np.ceil((xmax - xmin) / resolution)))
    ny = max(1, int(np.ceil((ymax - ymin) / resolution)))
    xs = xmin + (np.arange(nx) + 0.5) * resolution
    ys = ymin + (np.arange(ny) + 0.5) * resolution
    gx, gy = np.meshgrid(xs, ys)
    clearance = np.asarray(point_clearance(arrays, gx, gy, xp=np))
    return OccupancyGrid(occupied=clearance < inflate, clearance=clearance,
                         origin=(float(xmin), float(ymin)), resolution=float(resolution))


def largest_free_component(grid: OccupancyGrid) -> np.ndarray:
    """Boolean mask of the largest 4-connected set of free cells (empty if none is free)."""
    free = ~grid.occupied
    label = np.zeros(free.shape, dtype=np.int32)
    ny, nx = free.shape
    best, best_size, current = 0, 0, 0
    for start in zip(*np.nonzero(free)):
        if label[start]:
            continue
        current += 1
        label[start] = current
        queue, size = collections.deque([start]), 0
        while queue:
            j, i = queue.popleft()
            size += 1
            for nj, ni in ((j + 1, i), (j - 1, i), (j, i + 1), (j, i - 1)):
                if 0 <= nj < ny and 0 <= ni < nx and free[nj, ni] and not label[nj, ni]:
                    label[nj, ni] = current
                    queue.append((nj, ni))
        if size > best_size:
            best, best_size = current, size
    return label == best if best else np.zeros_like(free)
