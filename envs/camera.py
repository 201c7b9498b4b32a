"""Equidistant fisheye camera: one ray per pixel, fixed in the robot frame.

Model: a pixel at distance r (pixels) from the image centre looks at angle theta = r / f from
the optical axis, with f = (W / 2) / (fov / 2): the fov spans the image width. Pixels with
theta > fov / 2 lie outside the lens circle and are black. The robot is planar (no pitch or
roll), so the rays are constant in the robot frame and only need a yaw rotation per env.

Frames: robot x = forward (the optical axis), y = left, z = up. Image column 0 is on the
robot's left (image right = robot right), row 0 is up. Pixel (row i, col j) has its centre at
u = j + 0.5 - W/2 (right), v = i + 0.5 - H/2 (down).
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np

from gtrl_common.errors import GTRLError


@dataclasses.dataclass(frozen=True)
class FisheyeCamera:
    """Image size, field of view across the width, and mount on the robot."""
    width: int = 160
    height: int = 120
    fov_deg: float = 220.0
    mount_forward: float = 0.21
    mount_height: float = 0.5

    def __post_init__(self):
        if not (isinstance(self.width, int) and isinstance(self.height, int)
                and self.width >= 2 and self.height >= 2):
            raise GTRLError(f"camera image size must be integers >= 2, got {self.width}x{self.height}")
        if not (0.0 < self.fov_deg < 360.0):
            raise GTRLError(f"camera fov_deg must lie in (0, 360), got {self.fov_deg}")
        if not self.mount_height > 0:
            raise GTRLError(f"camera mount height must be > 0 m, got {self.mount_height}")

    @property
    def focal(self) -> float:
        """Pixels per radian of the equidistant model."""
        return (0.5 * self.width) / math.radians(0.5 * self.fov_deg)

    def pixel_angles(self) -> tuple[np.ndarray, np.ndarray]:
        """(theta, phi) per pixel, each (H, W): angle from the axis and direction in the image
        plane (phi = 0 towards image right, pi/2 towards image up)."""
        u = np.arange(self.width) + 0.5 - 0.5 * self.width
        v = np.arange(self.height) + 0.5 - 0.5 * self.height
        uu, vv = np.meshgrid(u, v)
        return np.hypot(uu, vv) / self.focal, np.arctan2(-vv, uu)

    def rays(self) -> tuple[np.ndarray, np.ndarray]:
        """Unit ray directions in the robot frame (H*W, 3) float32 and the lens mask (H*W,)."""
        theta, phi = self.pixel_angles()
        sin_t = np.sin(theta)
        dirs = np.stack([np.cos(theta), -sin_t * np.cos(phi), sin_t * np.sin(phi)], axis=-1)
        mask = theta <= math.radians(0.5 * self.fov_deg) + 1e-9
        return dirs.reshape(-1, 3).astype(np.float32), mask.reshape(-1)

    def project(self, direction) -> tuple[np.ndarray, np.ndarray]:
        """Continuous (col, row) pixel coordinates of robot-frame directions (..., 3);
        the centre of pixel (i, j) is at (j, i)."""
        d = np.asarray(direction, dtype=np.float64)
        theta = np.arctan2(np.hypot(d[..., 1], d[..., 2]), d[..., 0])
        phi = np.arctan2(d[..., 2], -d[..., 1])
        r = self.focal * theta
        col = 0.5 * self.width + r * np.cos(phi) - 0.5
        row = 0.5 * self.height - r * np.sin(phi) - 0.5
        return col, row
