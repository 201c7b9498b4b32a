"""EnvConfig: every number of the navigation env (defaults from docs/REFERENCE.md); its domain
randomisation is one nested group, RandomizationConfig (`EnvConfig.randomization`)."""
from __future__ import annotations

import dataclasses
import math
from typing import Literal

from gtrl_common import dataclass_flags
from gtrl_common.errors import check
from gtrl_jax.runtime import frame_stack


@dataclasses.dataclass(frozen=True)
class RandomizationConfig:
    """Domain randomisation of NavEnv (envs/randomization.py): one draw of looks, camera and
    dynamics per episode; every field off by default, and then the plain env's program runs."""

    light_deg: float = 0.0
    """Light direction jitter: azimuth +- this many degrees, elevation +- half of it."""
    light_intensity: tuple[float, float] = (1.0, 1.0)
    """Range of the factor on the directional (diffuse) light."""
    ambient: tuple[float, float] = (1.0, 1.0)
    """Range of the factor on the ambient light."""
    gamma: tuple[float, float] = (1.0, 1.0)
    """Range of the per-episode exposure curve: linear colour c -> c ** gamma."""
    hue: float = 0.0
    """Hue shift of every primitive (and of the floor), +- this fraction of the colour circle."""
    saturation: tuple[float, float] = (1.0, 1.0)
    """Range of the per-primitive saturation factor."""
    value: tuple[float, float] = (1.0, 1.0)
    """Range of the per-primitive brightness (HSV value) factor."""
    floor_tile: tuple[float, float] = (1.0, 1.0)
    """Range of the factor on the floor checker's tile size."""
    camera_height: float = 0.0
    """Camera mount height jitter, +- metres."""
    camera_pitch_deg: float = 0.0
    """Camera pitch jitter, +- degrees (positive: the optical axis tilts up)."""
    camera_yaw_deg: float = 0.0
    """Camera yaw jitter against the robot's heading, +- degrees."""
    fov_scale: tuple[float, float] = (1.0, 1.0)
    """Range of the factor on the field of view (the lens circle still spans the width)."""
    noise_scale: tuple[float, float] = (1.0, 1.0)
    """Range of the factor on image_noise_std (no effect when that is 0)."""
    blur_p: float = 0.0
    """Probability that an episode's frames are blurred (a 2x2 box filter)."""
    frame_drop_p: float = 0.0
    """Probability per step that the camera repeats its previous frame."""
    remove_p: float = 0.0
    """Probability that each primitive not named wall* is absent from an episode (seen and felt)."""
    v_scale: tuple[float, float] = (1.0, 1.0)
    """Range of the factor on the commanded linear speed (the robot's true v_max)."""
    omega_scale: tuple[float, float] = (1.0, 1.0)
    """Range of the factor on the commanded angular speed."""
    latency_p: float = 0.0
    """Probability per step that the previous command is applied instead of the new one."""

    @property
    def enabled(self) -> bool:
        """Whether any field differs from its default (the plain env's program otherwise)."""
        return self != RandomizationConfig()

    def __post_init__(self):
        label = lambda name: f"EnvConfig.randomization.{name}"
        for name in ("light_intensity", "ambient", "saturation", "value", "noise_scale",
                     "v_scale", "omega_scale"):
            _check_range(label(name), getattr(self, name), 0.0)
        _check_range(label("gamma"), self.gamma, 0.1, 10.0)
        _check_range(label("floor_tile"), self.floor_tile, 0.1)
        _check_range(label("fov_scale"), self.fov_scale, 0.1)
        for name in ("light_deg", "hue", "camera_height", "camera_pitch_deg", "camera_yaw_deg",
                     "blur_p", "frame_drop_p", "latency_p", "remove_p"):
            _check_number(label(name), getattr(self, name), 0.0)
        for name in ("blur_p", "frame_drop_p", "latency_p", "remove_p"):
            check(getattr(self, name) <= 1.0, f"{label(name)} is a probability (<= 1), "
                                               f"got {getattr(self, name)!r}")
        check(self.hue <= 0.5, f"{label('hue')} must be <= 0.5 (half the colour circle), "
                               f"got {self.hue}")
        check(self.camera_pitch_deg < 45.0 and self.camera_yaw_deg < 45.0,
              f"{label('camera_pitch_deg')} and camera_yaw_deg must be < 45 degrees")


def _check_number(label: str, v, low=None, strict: bool = False) -> None:
    check(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v),
          f"{label} must be a finite number, got {v!r}")
    if low is not None:
        ok = v > low if strict else v >= low
        check(ok, f"{label} must be {'>' if strict else '>='} {low}, got {v!r}")


def _check_range(label: str, v, low, high=math.inf) -> None:
    check(isinstance(v, tuple) and len(v) == 2
          and all(isinstance(x, (int, float)) and not isinstance(x, bool)
                  and math.isfinite(x) for x in v) and low <= v[0] <= v[1] <= high,
          f"{label} must be a range (low, high) with {low} <= low <= high"
          f"{f' <= {high}' if math.isfinite(high) else ''}, got {v!r}")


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
    """Physics substeps per control step; clearance is checked after each one."""
    physics: Literal["closed_form", "mjx"] = "closed_form"
    """Substep integrator: 'closed_form' (what mjx.step does to this model's deadbeat velocity servos, qvel = target and qpos += substep * qvel, without tracing the MuJoCo pipeline: compiles seconds faster) or 'mjx' (mjx.step itself)."""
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
    # ---- moving obstacles (envs/pedestrians.py): none by default
    pedestrians: int = 0
    """Pedestrians walking between random waypoints; touching one is a collision."""
    pedestrian_radius: float = 0.25
    """Radius of a pedestrian's cylinder, metres."""
    pedestrian_height: float = 1.7
    """Height of a pedestrian's cylinder, metres (above the camera)."""
    pedestrian_speed: tuple[float, float] = (0.3, 1.2)
    """Range of a pedestrian's walking speed, m/s (drawn per pedestrian and episode)."""
    pedestrian_keepout: float = 1.5
    """Pedestrians start at least this far from the robot's start, metres."""
    pedestrian_robot_gap: float = 0.1
    """A pedestrian waits rather than step within this gap of the robot's footprint circle, m."""
    randomization: RandomizationConfig = dataclasses.field(default_factory=RandomizationConfig)
    """Domain randomisation drawn per episode (envs/randomization.py); all off by default."""

    def __post_init__(self):
        def integer(name, low):
            v = getattr(self, name)
            check(isinstance(v, int) and not isinstance(v, bool) and v >= low,
                  f"EnvConfig.{name} must be an integer >= {low}, got {v!r}")

        def number(name, low=None, strict=False):
            _check_number(f"EnvConfig.{name}", getattr(self, name), low, strict)

        integer("image_width", 2)
        integer("image_height", 2)
        integer("frames", 1)
        integer("physics_substeps", 1)
        integer("reset_candidates", 1)
        integer("max_steps", 1)
        integer("pedestrians", 0)
        check(self.channels in (1, 3), f"EnvConfig.channels must be 1 (grey) or 3 (RGB), got {self.channels!r}")
        check(self.physics in ("closed_form", "mjx"),
              f"EnvConfig.physics must be 'closed_form' or 'mjx', got {self.physics!r}")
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
        self._check_randomization()
        number("pedestrian_radius", 0.0, strict=True)
        number("pedestrian_keepout", 0.0)
        number("pedestrian_robot_gap", 0.0)
        _check_range("EnvConfig.pedestrian_speed", self.pedestrian_speed, 0.0, 3.0)
        top = self.camera_height + self.randomization.camera_height
        check(self.pedestrian_height > top,
              f"EnvConfig.pedestrian_height ({self.pedestrian_height} m) must be above the "
              f"camera (camera_height + randomization.camera_height = {top} m)")
        check(self.pedestrian_speed[1] * self.dt <= 2 * (self.pedestrian_radius + 0.02),
              "EnvConfig.pedestrian_speed's high end x dt must be <= 2 x (pedestrian_radius + "
              "0.02 m), or a pedestrian could step through a thin wall")
        check(self.goal_max_distance >= self.goal_min_distance,
              f"EnvConfig.goal_max_distance ({self.goal_max_distance}) must be >= "
              f"goal_min_distance ({self.goal_min_distance})")

    @property
    def frame_shape(self) -> tuple[int, int, int]:
        """(H, W, C) of one camera frame."""
        return self.image_height, self.image_width, self.channels

    @property
    def image_shape(self) -> tuple[int, int, int]:
        """(H, W, C·K) of obs['image'], the stack of `frames` frames: what the networks take."""
        return frame_stack.stack_shape(self.frame_shape, self.frames)

    def _check_randomization(self) -> None:
        """What the randomisation may do to this camera (its own ranges check themselves)."""
        r = self.randomization
        check(isinstance(r, RandomizationConfig),
              f"EnvConfig.randomization must be a RandomizationConfig, got {type(r).__name__}")
        check(r.camera_height < self.camera_height - 0.05,
              f"EnvConfig.randomization.camera_height ({r.camera_height} m) must keep the camera "
              f"at least 0.05 m above the floor (camera_height {self.camera_height} m)")
        check(self.fov_deg * r.fov_scale[1] < 360.0,
              f"EnvConfig.fov_deg x randomization.fov_scale's high end must stay < 360 degrees, "
              f"got {self.fov_deg * r.fov_scale[1]}")


def default_config(**overrides) -> EnvConfig:
    """EnvConfig with the docs/REFERENCE.md defaults, plus any field overrides (GTRLError on typos)."""
    return dataclass_flags.replace(EnvConfig(), **overrides) if overrides else EnvConfig()


LEGACY_PREFIX = "dr_"
"""Prefix of the randomisation fields in configs written before they were grouped."""


def legacy_overrides(overrides: dict) -> dict:
    """EnvConfig overrides by name with a flat `dr_NAME` of an older config (a study folder's
    settings) renamed to its `randomization.NAME`."""
    return {("randomization." + k[len(LEGACY_PREFIX):] if k.startswith(LEGACY_PREFIX) else k): v
            for k, v in overrides.items()}


def from_dict(d: dict) -> EnvConfig:
    """EnvConfig of its JSON dict (`dataclasses.asdict`: a run's config.json, a checkpoint's or
    a dataset's metadata), also of one written with the flat `dr_*` fields (TypeError on fields
    this version does not know)."""
    d = dict(d)
    legacy = {k[len(LEGACY_PREFIX):]: d.pop(k) for k in list(d) if k.startswith(LEGACY_PREFIX)}
    if legacy:
        d["randomization"] = {**legacy, **d.get("randomization", {})}
    return dataclass_flags.from_dict(EnvConfig, d)
