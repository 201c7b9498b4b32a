"""EnvConfig: every number of the navigation env (defaults from docs/REFERENCE.md)."""
from __future__ import annotations

import dataclasses
import math
from typing import Literal

from gtrl_common import dataclass_flags
from gtrl_common.errors import check


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    """Camera, robot, episode and reward settings of NavEnv."""

    image_width: int = 160
    """Image width in pixels (the fisheye's field of view spans the width)."""
    image_height: int = 120
    """Image height in pixels."""
    channels: int = 3
    """Colour channels per frame: 3 (RGB) or 1 (grey)."""
    frames: int = 4
    """Frames stacked in obs['image'], newest last; reset repeats the first frame."""
    fov_deg: float = 220.0
    """Equidistant fisheye field of view across the image width, degrees."""
    camera_forward: float = 0.21
    """Camera mount ahead of the robot centre, metres (must lie inside the footprint)."""
    camera_height: float = 0.5
    """Camera mount height above the floor, metres."""
    image_noise_std: float = 0.05
    """Std of the Gaussian pixel noise on [0, 1] colours, drawn every render (0 = off)."""
    raycaster: Literal["analytic", "mjx"] = "analytic"
    """Renderer: 'analytic' (fast, all primitives) or 'mjx' (mjx.ray; cannot see cylinders)."""
    v_max: float = 1.0
    """Linear speed at action a0 = +1, m/s; v = (a0 + 1) / 2 * v_max."""
    omega_max: float = math.pi / 2
    """Turn rate at action a1 = +-1, rad/s; omega = a1 * omega_max."""
    dt: float = 0.2
    """Control period in seconds (one env step)."""
    physics_substeps: int = 4
    """MJX steps per control step; clearance is checked after each one."""
    footprint_length: float = 0.6
    """Robot footprint length along its heading, metres."""
    footprint_width: float = 0.4
    """Robot footprint width, metres."""
    collision_margin: float = 0.05
    """Footprint clearance below which a collision is declared, metres."""
    start_clearance: float = 0.2
    """Minimum footprint clearance of a sampled start pose, metres."""
    goal_clearance: float = 0.5
    """Minimum distance from a sampled goal to any obstacle or wall, metres."""
    goal_min_distance: float = 6.0
    """Minimum start-goal distance of a sampled episode, metres (reference code: 6)."""
    goal_max_distance: float = 14.0
    """Maximum start-goal distance, metres (reference code: within +-10 m per axis)."""
    reset_candidates: int = 32
    """Candidates drawn at once per start/goal sample (bounded; a precomputed fallback follows)."""
    lambda_goal: float = 15.0
    """Distance normaliser lambda of the goal state d_hat = min(d / lambda, 1), metres."""
    eta_h: float = 20.0
    """Weight of the progress reward eta_h * (d_{t-1} - d_t)."""
    eta_a: float = 0.5
    """Weight of the turning penalty in r_a = v - eta_a * |omega|."""
    goal_reward: float = 100.0
    """Reward on reaching the goal (terminal)."""
    goal_radius: float = 0.5
    """Success when the robot centre is within this distance of the goal, metres (xi)."""
    collision_penalty: float = -100.0
    """Reward on collision (terminal)."""
    smoothness_weight: float = 0.0
    """Weight of -|omega_t - omega_{t-1}| (reference code: 0.25; paper: 0)."""
    max_steps: int = 200
    """Steps per episode before a time-out (a truncation, not a terminal state)."""

    def __post_init__(self):
        def integer(name, low):
            v = getattr(self, name)
            check(isinstance(v, int) and not isinstance(v, bool) and v >= low,
                  f"EnvConfig.{name} must be an integer >= {low}, got {v!r}")

        def number(name, low=None, strict=False):
            v = getattr(self, name)
            check(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v),
                  f"EnvConfig.{name} must be a finite number, got {v!r}")
            if low is not None:
                ok = v > low if strict else v >= low
                check(ok, f"EnvConfig.{name} must be {'>' if strict else '>='} {low}, got {v!r}")

        integer("image_width", 2)
        integer("image_height", 2)
        integer("frames", 1)
        integer("physics_substeps", 1)
        integer("reset_candidates", 1)
        integer("max_steps", 1)
        check(self.channels in (1, 3), f"EnvConfig.channels must be 1 (grey) or 3 (RGB), got {self.channels!r}")
        check(self.raycaster in ("analytic", "mjx"),
              f"EnvConfig.raycaster must be 'analytic' or 'mjx', got {self.raycaster!r}")
        for name in ("fov_deg", "camera_height", "v_max", "omega_max", "dt", "footprint_length",
                     "footprint_width", "goal_radius", "lambda_goal"):
            number(name, 0.0, strict=True)
        for name in ("image_noise_std", "collision_margin", "start_clearance", "goal_clearance",
                     "goal_min_distance", "eta_h", "eta_a", "smoothness_weight"):
            number(name, 0.0)
        number("camera_forward")
        number("goal_max_distance")
        number("goal_reward")
        number("collision_penalty")
        check(self.fov_deg < 360.0, f"EnvConfig.fov_deg must be < 360, got {self.fov_deg}")
        check(abs(self.camera_forward) < 0.5 * self.footprint_length,
              f"EnvConfig.camera_forward ({self.camera_forward} m) must lie inside the footprint "
              f"(|x| < footprint_length / 2 = {0.5 * self.footprint_length} m), or the camera "
              f"could sit inside an obstacle")
        check(self.start_clearance >= self.collision_margin,
              f"EnvConfig.start_clearance ({self.start_clearance}) must be >= collision_margin "
              f"({self.collision_margin}), or episodes could start in collision")
        check(self.goal_max_distance >= self.goal_min_distance,
              f"EnvConfig.goal_max_distance ({self.goal_max_distance}) must be >= "
              f"goal_min_distance ({self.goal_min_distance})")


def default_config(**overrides) -> EnvConfig:
    """EnvConfig with the docs/REFERENCE.md defaults, plus any field overrides (GTRLError on typos)."""
    return dataclass_flags.replace(EnvConfig(), **overrides) if overrides else EnvConfig()
