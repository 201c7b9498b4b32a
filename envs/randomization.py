"""Domain randomisation: one draw of looks, camera and dynamics per episode, on device.

EnvConfig.randomization's fields (a `RandomizationConfig`) are all off by default, and then
nothing here runs: the plain env's program (and its numbers) stay exactly as they were. When any
is on (`RandomizationConfig.enabled`),
every episode draws an `Episode` dict at reset, per env, from a key folded out of the reset key
(so the start, goal and pixel-noise streams are those of the plain env), and keeps it in
`state.info["dr"]` until the next reset:
- lighting: the light's azimuth and elevation, diffuse and ambient factors, an exposure curve
  c -> c ** gamma applied to the linear colour before noise and quantisation;
- colours: each primitive's (and the floor's) hue shifted, saturation and value scaled (HSV);
  the floor checker's tile size scaled;
- camera: mount height, pitch and yaw jitter, a field-of-view factor (the lens circle still
  spans the image width), a factor on the pixel noise, 2x2 box blur with probability
  `blur_p`; per step, the previous frame repeated with probability `frame_drop_p`;
- dynamics: factors on the commanded v and omega; per step, the previous command applied
  instead of the new one with probability `latency_p` (a one-step latency);
- layout: each primitive not named wall* absent with probability `remove_p` (invisible to
  the caster and to the collision checks; the episode sampler and the expert plan around the
  full world, which stays valid: removing obstacles only frees space).
Obstacles are not moved or added (the procedural worlds vary layouts between runs).
`training_ranges()` and `held_out_ranges()` are the two sets of ranges the project trains and
tests with (the held-out one lies outside the training one wherever it can); `ranges(name)` is
one of them as EnvConfig overrides (`randomization.NAME` keys, as the
`--env.randomization.*` flags give them).
"""
from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from envs import shading
from envs.env_config import RandomizationConfig
from gtrl_common.errors import GTRLError

DR_SALT = 0x0D12   # folded into the reset key: the randomisation's own stream
_STEP_SALT = 0x0D13  # folded into a step's key for its frame-drop and latency coins


def training_ranges() -> RandomizationConfig:
    """The randomisation the project trains with (`--randomize`)."""
    return RandomizationConfig(
        light_deg=40.0, light_intensity=(0.6, 1.4), ambient=(0.7, 1.3), gamma=(0.8, 1.25),
        hue=0.08, saturation=(0.6, 1.4), value=(0.7, 1.3), floor_tile=(0.7, 1.4),
        camera_height=0.03, camera_pitch_deg=3.0, camera_yaw_deg=3.0, fov_scale=(0.95, 1.05),
        noise_scale=(0.5, 2.0), blur_p=0.2, frame_drop_p=0.03, v_scale=(0.9, 1.1),
        omega_scale=(0.9, 1.1), latency_p=0.05)


def held_out_ranges() -> RandomizationConfig:
    """Wider ranges than training_ranges() (a randomised lab that training never saw)."""
    return RandomizationConfig(
        light_deg=70.0, light_intensity=(0.3, 1.8), ambient=(0.5, 1.5), gamma=(0.6, 1.6),
        hue=0.2, saturation=(0.3, 1.7), value=(0.5, 1.5), floor_tile=(0.5, 2.0),
        camera_height=0.06, camera_pitch_deg=6.0, camera_yaw_deg=6.0, fov_scale=(0.9, 1.1),
        noise_scale=(0.25, 3.0), blur_p=0.4, frame_drop_p=0.08, v_scale=(0.8, 1.2),
        omega_scale=(0.8, 1.2), latency_p=0.15)


def ranges(name: str) -> dict:
    """EnvConfig overrides setting every randomisation field (`randomization.NAME` keys) for
    "off", "training" or "held-out"."""
    table = {"training": training_ranges, "held-out": held_out_ranges, "off": RandomizationConfig}
    if name not in table:
        raise GTRLError(f"unknown randomisation {name!r}; choose one of {sorted(table)}")
    return overrides_of(table[name]())


def overrides_of(rc: RandomizationConfig, changed_only: bool = False) -> dict:
    """EnvConfig overrides (`randomization.NAME` keys) of every field of `rc`, or of those that
    differ from the defaults."""
    off = RandomizationConfig()
    return {f"randomization.{f.name}": getattr(rc, f.name) for f in dataclasses.fields(rc)
            if not changed_only or getattr(rc, f.name) != getattr(off, f.name)}


def draw(key, cfg, tables: shading.ShadingTables, removable=None) -> dict:
    """One episode's randomisation (a dict of float32 arrays; see the module docstring) under
    the EnvConfig `cfg`; `removable`: (G,) bool by geom id, the primitives `remove_p` may take
    out."""
    r = cfg.randomization
    k = iter(jax.random.split(key, 24))   # one key per draw below (17), room to add
    uni = lambda lo_hi, shape=(): jax.random.uniform(next(k), shape, jnp.float32, *lo_hi)
    sym = lambda a, shape=(): jax.random.uniform(next(k), shape, jnp.float32, -a, a)
    az0 = math.atan2(shading.LIGHT_DIR[1], shading.LIGHT_DIR[0])
    el0 = math.asin(shading.LIGHT_DIR[2])
    az = az0 + jnp.deg2rad(sym(r.light_deg))
    el = jnp.clip(el0 + jnp.deg2rad(sym(0.5 * r.light_deg)), math.radians(10), math.pi / 2)
    light = jnp.stack([jnp.cos(el) * jnp.cos(az), jnp.cos(el) * jnp.sin(az), jnp.sin(el)])
    # colours: the primitives' rows 1.., then the floor's two tiles sharing one jitter
    n = tables.geoms.shape[0] - 1
    hue, sat, val = sym(r.hue, (n + 1,)), uni(r.saturation, (n + 1,)), \
        uni(r.value, (n + 1,))
    base = jnp.concatenate([jnp.asarray(tables.geoms[1:, 9:12]), jnp.asarray(tables.floor_rgb)])
    idx = jnp.concatenate([jnp.arange(n), jnp.array([n, n])])
    rgb = jitter_colours(base, hue[idx], sat[idx], val[idx])
    out = {}
    if r.remove_p > 0:
        keep = ~jax.random.bernoulli(next(k), r.remove_p, (tables.geoms.shape[0],))
        out["present"] = (keep | ~np.asarray(removable, bool)).astype(jnp.float32)
    return {
        **out,
        "light_dir": light,
        "diffuse": shading.DIFFUSE * uni(r.light_intensity),
        "ambient": shading.AMBIENT * uni(r.ambient),
        "gamma": uni(r.gamma),
        # row 0 of the geom table is the floor (shaded from floor_rgb): it keeps its colour
        "geom_rgb": jnp.concatenate([jnp.asarray(tables.geoms[:1, 9:12]), rgb[:n]]),
        "floor_rgb": rgb[n:],
        "floor_tile": tables.floor_tile * uni(r.floor_tile),
        "camera_height": cfg.camera_height + sym(r.camera_height),
        "camera_pitch": jnp.deg2rad(sym(r.camera_pitch_deg)),
        "camera_yaw": jnp.deg2rad(sym(r.camera_yaw_deg)),
        "fov_scale": uni(r.fov_scale),
        "noise_scale": uni(r.noise_scale),
        "blur": jax.random.bernoulli(next(k), r.blur_p).astype(jnp.float32),
        "v_scale": uni(r.v_scale),
        "omega_scale": uni(r.omega_scale),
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
    """(frame dropped, command late) booleans of one step under the EnvConfig `cfg` (False
    where their p is 0)."""
    k_drop, k_late = jax.random.split(jax.random.fold_in(key, _STEP_SALT))
    coin = lambda k, p: jax.random.bernoulli(k, p) if p > 0 else jnp.bool_(False)
    r = cfg.randomization
    return coin(k_drop, r.frame_drop_p), coin(k_late, r.latency_p)


__all__ = ["ranges", "overrides_of", "draw", "training_ranges", "held_out_ranges",
           "jitter_colours", "rgb_to_hsv", "hsv_to_rgb", "camera_rays", "blur", "step_coins",
           "DR_SALT"]
