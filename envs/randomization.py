"""Domain randomisation: one draw of looks, camera and dynamics per episode, on device.

EnvConfig's `dr_*` fields are all off by default, and then nothing here runs: the plain env's
program (and its numbers) stay exactly as they were. When any is on (`EnvConfig.randomized`),
every episode draws an `Episode` dict at reset, per env, from a key folded out of the reset key
(so the start, goal and pixel-noise streams are those of the plain env), and keeps it in
`state.info["dr"]` until the next reset:
- lighting: the light's azimuth and elevation, diffuse and ambient factors, an exposure curve
  c -> c ** gamma applied to the linear colour before noise and quantisation;
- colours: each primitive's (and the floor's) hue shifted, saturation and value scaled (HSV);
  the floor checker's tile size scaled;
- camera: mount height, pitch and yaw jitter, a field-of-view factor (the lens circle still
  spans the image width), a factor on the pixel noise, 2x2 box blur with probability
  `dr_blur_p`; per step, the previous frame repeated with probability `dr_frame_drop_p`;
- dynamics: factors on the commanded v and omega; per step, the previous command applied
  instead of the new one with probability `dr_latency_p` (a one-step latency);
- layout: each primitive not named wall* absent with probability `dr_remove_p` (invisible to
  the caster and to the collision checks; the episode sampler and the expert plan around the
  full world, which stays valid: removing obstacles only frees space).
Obstacles are not moved or added (the procedural worlds vary layouts between runs).
`training_ranges()` and `held_out_ranges()` are the two sets of ranges the project trains and
tests with (the held-out one lies outside the training one wherever it can).
"""
from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from envs import shading
from envs.env_config import EnvConfig
from gtrl_common.errors import GTRLError

DR_SALT = 0x0D12   # folded into the reset key: the randomisation's own stream
_STEP_SALT = 0x0D13  # folded into a step's key for its frame-drop and latency coins


def training_ranges() -> dict:
    """EnvConfig overrides of the randomisation the project trains with (`--randomize`)."""
    return dict(dr_light_deg=40.0, dr_light_intensity=(0.6, 1.4), dr_ambient=(0.7, 1.3),
                dr_gamma=(0.8, 1.25), dr_hue=0.08, dr_saturation=(0.6, 1.4),
                dr_value=(0.7, 1.3), dr_floor_tile=(0.7, 1.4), dr_camera_height=0.03,
                dr_camera_pitch_deg=3.0, dr_camera_yaw_deg=3.0, dr_fov_scale=(0.95, 1.05),
                dr_noise_scale=(0.5, 2.0), dr_blur_p=0.2, dr_frame_drop_p=0.03,
                dr_v_scale=(0.9, 1.1), dr_omega_scale=(0.9, 1.1), dr_latency_p=0.05)


def held_out_ranges() -> dict:
    """Wider ranges than training_ranges() (a randomised lab that training never saw)."""
    return dict(dr_light_deg=70.0, dr_light_intensity=(0.3, 1.8), dr_ambient=(0.5, 1.5),
                dr_gamma=(0.6, 1.6), dr_hue=0.2, dr_saturation=(0.3, 1.7),
                dr_value=(0.5, 1.5), dr_floor_tile=(0.5, 2.0), dr_camera_height=0.06,
                dr_camera_pitch_deg=6.0, dr_camera_yaw_deg=6.0, dr_fov_scale=(0.9, 1.1),
                dr_noise_scale=(0.25, 3.0), dr_blur_p=0.4, dr_frame_drop_p=0.08,
                dr_v_scale=(0.8, 1.2), dr_omega_scale=(0.8, 1.2), dr_latency_p=0.15)


def ranges(name: str) -> dict:
    """EnvConfig overrides of every dr_ field for "off", "training" or "held-out"."""
    table = {"training": training_ranges, "held-out": held_out_ranges, "off": dict}
    if name not in table:
        raise GTRLError(f"unknown randomisation {name!r}; choose one of {sorted(table)}")
    off = {f.name: f.default for f in dataclasses.fields(EnvConfig) if f.name.startswith("dr_")}
    return {**off, **table[name]()}


def draw(key, cfg, tables: shading.ShadingTables, removable=None) -> dict:
    """One episode's randomisation (a dict of float32 arrays; see the module docstring);
    `removable`: (G,) bool by geom id, the primitives `dr_remove_p` may take out."""
    k = iter(jax.random.split(key, 24))   # one key per draw below (17), room to add
    uni = lambda lo_hi, shape=(): jax.random.uniform(next(k), shape, jnp.float32, *lo_hi)
    sym = lambda a, shape=(): jax.random.uniform(next(k), shape, jnp.float32, -a, a)
    az0 = math.atan2(shading.LIGHT_DIR[1], shading.LIGHT_DIR[0])
    el0 = math.asin(shading.LIGHT_DIR[2])
    az = az0 + jnp.deg2rad(sym(cfg.dr_light_deg))
    el = jnp.clip(el0 + jnp.deg2rad(sym(0.5 * cfg.dr_light_deg)), math.radians(10), math.pi / 2)
    light = jnp.stack([jnp.cos(el) * jnp.cos(az), jnp.cos(el) * jnp.sin(az), jnp.sin(el)])
    # colours: the primitives' rows 1.., then the floor's two tiles sharing one jitter
    n = tables.geoms.shape[0] - 1
    hue, sat, val = sym(cfg.dr_hue, (n + 1,)), uni(cfg.dr_saturation, (n + 1,)), \
        uni(cfg.dr_value, (n + 1,))
    base = jnp.concatenate([jnp.asarray(tables.geoms[1:, 9:12]), jnp.asarray(tables.floor_rgb)])
    idx = jnp.concatenate([jnp.arange(n), jnp.array([n, n])])
    rgb = jitter_colours(base, hue[idx], sat[idx], val[idx])
    out = {}
    if cfg.dr_remove_p > 0:
        keep = ~jax.random.bernoulli(next(k), cfg.dr_remove_p, (tables.geoms.shape[0],))
        out["present"] = (keep | ~np.asarray(removable, bool)).astype(jnp.float32)
    return {
        **out,
        "light_dir": light,
        "diffuse": shading.DIFFUSE * uni(cfg.dr_light_intensity),
        "ambient": shading.AMBIENT * uni(cfg.dr_ambient),
        "gamma": uni(cfg.dr_gamma),
        # row 0 of the geom table is the floor (shaded from floor_rgb): it keeps its colour
        "geom_rgb": jnp.concatenate([jnp.asarray(tables.geoms[:1, 9:12]), rgb[:n]]),
        "floor_rgb": rgb[n:],
        "floor_tile": tables.floor_tile * uni(cfg.dr_floor_tile),
        "camera_height": cfg.camera_height + sym(cfg.dr_camera_height),
        "camera_pitch": jnp.deg2rad(sym(cfg.dr_camera_pitch_deg)),
        "camera_yaw": jnp.deg2rad(sym(cfg.dr_camera_yaw_deg)),
        "fov_scale": uni(cfg.dr_fov_scale),
        "noise_scale": uni(cfg.dr_noise_scale),
        "blur": jax.random.bernoulli(next(k), cfg.dr_blur_p).astype(jnp.float32),
        "v_scale": uni(cfg.dr_v_scale),
        "omega_scale": uni(cfg.dr_omega_scale),
        "prev_action": jnp.array([-1.0, 0.0], jnp.float32),   # at rest: v = 0, omega = 0
    }


def jitter_colours(rgb, hue, sat, val):
    """(N, 3) rgb in [0, 1] with hue shifted by `hue` (fraction of the circle), saturation and
    value scaled by `sat` and `val` (each (N,)), clipped to [0, 1]."""
    h, s, v = rgb_to_hsv(rgb)
    return hsv_to_rgb((h + hue) % 1.0, jnp.clip(s * sat, 0.0, 1.0), jnp.clip(v * val, 0.0, 1.0))


def rgb_to_hsv(rgb):
    """(h, s, v), each (N,), of (N, 3) rgb in [0, 1] (colorsys's definition, vectorised)."""
    r, g, b = rgb[:, 0], rgb[:, 1], rgb[:, 2]
    mx, mn = jnp.max(rgb, axis=1), jnp.min(rgb, axis=1)
    d = mx - mn
    safe = jnp.where(d > 0, d, 1.0)
    h = jnp.where(mx == r, (g - b) / safe, jnp.where(mx == g, 2.0 + (b - r) / safe,
                                                     4.0 + (r - g) / safe))
    h = jnp.where(d > 0, (h / 6.0) % 1.0, 0.0)
    s = jnp.where(mx > 0, d / jnp.where(mx > 0, mx, 1.0), 0.0)
    return h, s, mx


def hsv_to_rgb(h, s, v):
    """(N, 3) rgb of hue, saturation, value (each (N,), in [0, 1])."""
    i = jnp.floor(h * 6.0)
    f = h * 6.0 - i
    p, q, t = v * (1.0 - s), v * (1.0 - s * f), v * (1.0 - s * (1.0 - f))
    i = i.astype(jnp.int32) % 6
    table = jnp.stack([jnp.stack(c, -1) for c in
                       ((v, t, p), (q, v, p), (p, v, t), (p, q, v), (t, p, v), (v, p, q))])
    return jnp.take_along_axis(table, i[None, :, None], axis=0)[0]


def camera_rays(theta: np.ndarray, phi: np.ndarray, ep: dict):
    """Robot-frame unit rays (dx, dy, dz), each (P,), of the fisheye pixels (theta, phi from
    `FisheyeCamera.pixel_angles`, flattened) under the episode's fov factor, pitch and yaw."""
    th = jnp.asarray(theta, jnp.float32) * ep["fov_scale"]
    ph = jnp.asarray(phi, jnp.float32)
    x, y, z = jnp.cos(th), -jnp.sin(th) * jnp.cos(ph), jnp.sin(th) * jnp.sin(ph)
    cp, sp = jnp.cos(ep["camera_pitch"]), jnp.sin(ep["camera_pitch"])
    x, z = x * cp - z * sp, x * sp + z * cp
    cy, sy = jnp.cos(ep["camera_yaw"]), jnp.sin(ep["camera_yaw"])
    return x * cy - y * sy, x * sy + y * cy, z


def blur(frame):
    """2x2 box filter of a uint8 (H, W, C) frame (the last row and column repeat)."""
    f = frame.astype(jnp.float32)
    right = jnp.concatenate([f[:, 1:], f[:, -1:]], axis=1)
    down = jnp.concatenate([f[1:], f[-1:]], axis=0)
    diag = jnp.concatenate([right[1:], right[-1:]], axis=0)
    return jnp.round(0.25 * (f + right + down + diag)).astype(jnp.uint8)


def step_coins(key, cfg):
    """(frame dropped, command late) booleans of one step (False where their p is 0)."""
    k_drop, k_late = jax.random.split(jax.random.fold_in(key, _STEP_SALT))
    coin = lambda k, p: jax.random.bernoulli(k, p) if p > 0 else jnp.bool_(False)
    return coin(k_drop, cfg.dr_frame_drop_p), coin(k_late, cfg.dr_latency_p)


__all__ = ["ranges", "draw", "training_ranges", "held_out_ranges", "jitter_colours", "rgb_to_hsv",
           "hsv_to_rgb", "camera_rays", "blur", "step_coins", "DR_SALT"]
