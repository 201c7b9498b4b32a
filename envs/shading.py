"""Hit distance + geom id -> pixel colour: wrapped-Lambert shading, floor tiles, sky, noise.

Deliberately simple and cheap (one small gather per ray): the colour is the hit geom's rgb
times 0.55 + 0.45 * (n . light) (a wrapped Lambert term, so faces turned away from the light
stay visible but darker) times a distance falloff 1 / (1 + 0.06 t). The floor is a two-colour
checker of `floor_tile` metres so that motion is visible; rays that hit nothing get a
vertical sky/ceiling gradient; pixels outside the lens circle are black (also after noise).
"""
from __future__ import annotations

import dataclasses
from statistics import NormalDist

import jax
import jax.numpy as jnp
import numpy as np

from envs.world import WorldArrays

LIGHT_DIR = np.array([0.5, 0.3, 0.8]) / np.linalg.norm([0.5, 0.3, 0.8])
AMBIENT, DIFFUSE, FALLOFF_PER_M = 0.55, 0.45, 0.06
SKY_HORIZON = np.array([0.80, 0.85, 0.92])
SKY_ZENITH = np.array([0.42, 0.58, 0.85])
GREY_WEIGHTS = np.array([0.299, 0.587, 0.114])
_FLOOR, _BOX, _CYL = 0.0, 1.0, 2.0
CYLINDER = _CYL   # the kind column of a cylinder's row (envs/pedestrians.py adds such rows)


@dataclasses.dataclass(frozen=True, eq=False)
class ShadingTables:
    """Per-geom rows [kind, cx, cy, cos, sin, hx, hy, height, radius, r, g, b], floor colours."""
    geoms: np.ndarray      # (G, 12) float32
    floor_rgb: np.ndarray  # (2, 3) float32
    floor_tile: float


def shading_tables(arrays: WorldArrays) -> ShadingTables:
    """Build the small per-geom table that shading gathers from (geom id = row)."""
    rows = [[_FLOOR, 0, 0, 1, 0, 0, 0, 0, 0]]
    for (cx, cy), (hx, hy), h, yaw in zip(arrays.box_center, arrays.box_half,
                                          arrays.box_height, arrays.box_yaw):
        rows.append([_BOX, cx, cy, np.cos(yaw), np.sin(yaw), hx, hy, h, 0])
    for (cx, cy), r, h in zip(arrays.cyl_center, arrays.cyl_radius, arrays.cyl_height):
        rows.append([_CYL, cx, cy, 1, 0, 0, 0, h, r])
    geoms = np.concatenate([np.asarray(rows, np.float64), arrays.geom_rgb], axis=1)
    return ShadingTables(geoms.astype(np.float32), arrays.floor_rgb.astype(np.float32),
                         float(arrays.floor_tile))


def shade(tables: ShadingTables, origin, dirs, t, gid, look: dict | None = None, extra_rows=None):
    """Linear (r, g, b), each (P,) float32 in [0, 1], for rays dirs = (dx, dy, dz) from origin.

    `look`: an episode's domain randomisation (envs/randomization.py: light, colours, floor
    tile, exposure); None = the world's own looks. `extra_rows`: (N, 12) traced rows of moving
    geoms (pedestrians) after the world's, gid G.. G+N-1. Everything is computed per pixel on
    (P,)-shaped arrays (no colour axis) so that XLA evaluates the normal and light terms once
    per pixel, not once per channel."""
    dx, dy, dz = dirs
    hit = gid >= 0
    tt = jnp.where(hit, t, 0.0)
    px, py, pz = origin[0] + tt * dx, origin[1] + tt * dy, origin[2] + tt * dz
    table = jnp.asarray(tables.geoms)
    if look is not None:
        table = jnp.concatenate([table[:, :9], look["geom_rgb"]], axis=1)
    if extra_rows is not None:
        table = jnp.concatenate([table, extra_rows.astype(jnp.float32)])
    row = table[jnp.maximum(gid, 0)]
    kind, cx, cy, c, s, hx, hy, h, r, red, green, blue = (row[..., i] for i in range(12))

    # box: the face whose plane the hit point is closest to, rotated back to the world
    qx, qy = px - cx, py - cy
    lx, ly = c * qx + s * qy, -s * qx + c * qy
    ex, ey, ez = jnp.abs(hx - jnp.abs(lx)), jnp.abs(hy - jnp.abs(ly)), jnp.abs(h - pz)
    face_x = (ex <= ey) & (ex <= ez)
    face_y = ~face_x & (ey <= ez)
    nlx = jnp.where(face_x, jnp.sign(lx), 0.0)
    nly = jnp.where(face_y, jnp.sign(ly), 0.0)
    box_n = (c * nlx - s * nly, s * nlx + c * nly, jnp.where(face_x | face_y, 0.0, 1.0))
    # cylinder: radial normal on the side, up on the top cap
    rad = jnp.sqrt(qx * qx + qy * qy)
    top = jnp.abs(pz - h) < jnp.abs(rad - r)
    inv = 1.0 / jnp.maximum(rad, 1e-6)
    cyl_n = (jnp.where(top, 0.0, qx * inv), jnp.where(top, 0.0, qy * inv), jnp.where(top, 1.0, 0.0))
    is_box, is_cyl = kind == _BOX, kind == _CYL
    n = [jnp.where(is_box, b, jnp.where(is_cyl, cc, f)) for b, cc, f in zip(box_n, cyl_n, (0.0, 0.0, 1.0))]
    if look is None:
        ambient, diffuse, ld, tile, floor_rgb = AMBIENT, DIFFUSE, LIGHT_DIR, tables.floor_tile, \
            tables.floor_rgb
    else:
        ambient, diffuse, ld, tile, floor_rgb = look["ambient"], look["diffuse"], \
            look["light_dir"], look["floor_tile"], look["floor_rgb"]
    light = (ambient + diffuse * (n[0] * ld[0] + n[1] * ld[1] + n[2] * ld[2])) \
        / (1.0 + FALLOFF_PER_M * tt)

    odd_tile = ((jnp.floor(px / tile) + jnp.floor(py / tile)) % 2) > 0.5
    on_floor = kind == _FLOOR
    up = jnp.clip(dz, 0.0, 1.0)
    out = []
    for ch, base in enumerate((red, green, blue)):
        floor = jnp.where(odd_tile, floor_rgb[1, ch], floor_rgb[0, ch])
        sky = SKY_HORIZON[ch] * (1.0 - up) + SKY_ZENITH[ch] * up
        c = jnp.where(hit, jnp.where(on_floor, floor, base) * light, sky).astype(jnp.float32)
        if look is not None:                        # the episode's exposure curve
            c = jnp.clip(c, 0.0, 1.0) ** look["gamma"]
        out.append(c)
    return tuple(out)


NOISE_BITS = 10  # per channel; 3 channels share one 32-bit random word per pixel


def gaussian_table(std: float) -> np.ndarray:
    """std * Phi^-1((k + 0.5) / 2^NOISE_BITS), k = 0..2^NOISE_BITS - 1: the Gaussian's quantiles."""
    levels = 2 ** NOISE_BITS
    q = NormalDist().inv_cdf
    return (std * np.array([q((k + 0.5) / levels) for k in range(levels)])).astype(np.float32)


def noise_levels(key, num_pixels: int, channels: int):
    """(channels,) tuple of (P,) int32 uniform levels in [0, 2^NOISE_BITS), one threefry word per pixel."""
    bits = jax.random.bits(key, (num_pixels,), jnp.uint32)
    mask = jnp.uint32(2 ** NOISE_BITS - 1)
    return tuple(((bits >> (NOISE_BITS * c)) & mask).astype(jnp.int32) for c in range(channels))


def pixel_noise(key, num_pixels: int, channels: int, std: float):
    """(P, channels) Gaussian noise of std `std`, one threefry word per pixel.

    Each channel takes NOISE_BITS bits of the word as a uniform level and maps it through the
    inverse normal CDF (a 1024-entry table): a Gaussian quantised to 1024 levels, truncated at
    +-3.3 std — indistinguishable after 8-bit quantisation, at a third of the random bits
    (threefry dominated the render cost when drawing one float per channel)."""
    table = jnp.asarray(gaussian_table(std))
    return jnp.stack([table[lv] for lv in noise_levels(key, num_pixels, channels)], axis=-1)


def to_uint8(rgb, mask, key, noise_std: float, channels: int, noise_scale=None):
    """(r, g, b) linear colour, each (P,) -> (P, channels) uint8 with Gaussian noise of std
    noise_std (times the traced `noise_scale` if given); black outside the lens (also after noise).

    The channels are packed into one uint32 per pixel and bit-cast to bytes: the pack is a
    per-pixel value, so XLA computes each pixel once even when the frame is used twice
    (the frame stack uses the newest frame in several places)."""
    if channels == 1:
        w = GREY_WEIGHTS
        rgb = (w[0] * rgb[0] + w[1] * rgb[1] + w[2] * rgb[2],)
    num_pixels = rgb[0].shape[0]
    if noise_std > 0:
        table = jnp.asarray(gaussian_table(noise_std))
        if noise_scale is not None:
            table = table * noise_scale
        rgb = tuple(v + table[lv] for v, lv in zip(rgb, noise_levels(key, num_pixels, channels)))
    inside = np.asarray(mask)
    packed = jnp.zeros((num_pixels,), jnp.uint32)
    for c, v in enumerate(rgb):
        q = jnp.round(jnp.clip(v, 0.0, 1.0) * 255.0).astype(jnp.uint32)
        packed = packed | (jnp.where(inside, q, 0) << (8 * c))
    return jax.lax.bitcast_convert_type(materialize(packed), jnp.uint8)[:, :channels]


def materialize(x):
    """x, computed once into memory: a max-reduction of [x, 0] (x >= 0) is a fusion root, so
    XLA cannot re-evaluate the whole shading inside each consumer of the frame — which it did
    on CPU for the frame stack (12x the work); optimization_barrier does not survive to fusion."""
    return jnp.max(jnp.stack([x, jnp.zeros_like(x)]), axis=0)
