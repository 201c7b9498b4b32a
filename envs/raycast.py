"""Ray casting for the fisheye camera: a fast analytic caster and an `mjx.ray` caster.

Both answer the same question: for a camera at (ox, oy, oz) with yaw (cos, sin) and pixel
rays fixed in the robot frame, the distance `t` along each ray to the first surface and the
geom id hit (0 floor, 1..nb boxes, nb+1.. cylinders, -1 nothing: see `envs.world.WorldArrays`).

Analytic caster (default). Primitives are grouped by kind into small constant column
arrays; for each group one reduction computes, per ray, the nearest hit over the group's
primitives, so XLA fuses the per-(ray, primitive) arithmetic into the reduction kernel and
never materialises an (envs, pixels, geoms) array. No gathers, float32 throughout, and
distance + geom id travel as ONE packed int32 (`HitCode`), so the minimum is a plain min.
(Measured on CPU: a fully unrolled per-primitive chain was re-computed by XLA inside every
consumer of its result — 6x slower end to end; reductions are natural fusion boundaries.)
Per ray and primitive it costs a few tens of flops:
- floor z = 0: t = -oz / dz, a per-pixel constant (rays do not depend on yaw in z);
- boxes whose yaw is a multiple of 90 deg (walls, furniture) are treated as axis-aligned in
  the world frame and share one reciprocal ray direction per pixel (2D slab test); the z slab
  only bounds upward rays for boxes taller than the camera and is the top-face entry for
  lower ones;
- other boxes rotate the ray into the box frame first;
- vertical cylinders: a 2D quadratic for the side (z range checked) and the top cap for
  cylinders lower than the camera.
This relies on the camera never being inside an obstacle, which the footprint collision
check guarantees (the mount lies inside the footprint).

`mjx.ray` caster: vmaps `mujoco.mjx.ray` over the pixels against the env's mjx.Data.
`mjx.ray` silently skips cylinders (so they are invisible with this caster) and costs
rays x geoms memory and time; it is kept as an independent reference and for comparison.
"""
from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from envs.mjx_import import mjx
from envs.randomization import blur, camera_rays
from envs.shading import shade, shading_tables, to_uint8
from envs.world import WorldArrays
from gtrl_common.errors import GTRLError

_EPS = 1e-9
_AXIS_TOL = 1e-9  # |yaw - k pi/2| below which a box is treated as axis-aligned


@dataclasses.dataclass(frozen=True, eq=False)
class AnalyticScene:
    """The world's primitives as float32 row arrays (shape (G, 1)) for a camera at height
    `oz`, grouped by the cheapest exact test: each group maps "tall" (top above the camera)
    and "low" to column dicts; `gid` columns hold the geom ids (int32)."""
    oz: float
    aligned: dict    # {"tall"|"low"|"mid": gid, x0, x1, y0, y1, h}: boxes with yaw = k * 90 deg
    rotated: dict    # {"tall"|"low"|"mid": gid, cx, cy, cos, sin, hx, hy, h}: other boxes
    cylinders: dict  # {"tall"|"low"|"mid": gid, cx, cy, r, h}
    num_geoms: int   # floor + boxes + cylinders


def _groups(rows: list, names: tuple, oz: float, jitter: float = 0.0) -> dict:
    """Split rows (last entry = height) into tall/low column dicts, and "mid" for heights that
    a camera at oz +- jitter may be above or below; empty groups left out."""
    out = {}
    for kind, keep in (("tall", lambda h: h >= oz + jitter), ("low", lambda h: h < oz - jitter),
                       ("mid", lambda h: oz - jitter <= h < oz + jitter)):
        sel = [r for r in rows if keep(r[-1])]
        if sel:
            table = np.asarray(sel, np.float64)
            out[kind] = {n: table[:, i:i + 1].astype(np.int32 if n == "gid" else np.float32)
                         for i, n in enumerate(names)}
    return out


def analytic_scene(arrays: WorldArrays, oz: float, jitter: float = 0.0,
                   moving: int = 0) -> AnalyticScene:
    """Group the world's primitives for a camera at height oz (+- jitter: domain
    randomisation's mount height, cast with a traced height); `moving` tall cylinders
    (pedestrians) get the geom ids after the world's and are cast from traced centres. Boxes whose yaw is within 1e-9
    rad of a multiple of 90 deg count as axis-aligned (half sizes swapped for odd multiples)."""
    aligned, rotated = [], []
    nb = len(arrays.box_yaw)
    for k in range(nb):
        (cx, cy), (hx, hy) = arrays.box_center[k], arrays.box_half[k]
        h, yaw = float(arrays.box_height[k]), float(arrays.box_yaw[k])
        quarter = round(yaw / (0.5 * math.pi))
        if abs(yaw - quarter * 0.5 * math.pi) < _AXIS_TOL:
            if quarter % 2:
                hx, hy = hy, hx
            aligned.append((k + 1, cx - hx, cx + hx, cy - hy, cy + hy, h))
        else:
            rotated.append((k + 1, cx, cy, math.cos(yaw), math.sin(yaw), hx, hy, h))
    cylinders = [(nb + 1 + k, c[0], c[1], r, h) for k, (c, r, h)
                 in enumerate(zip(arrays.cyl_center, arrays.cyl_radius, arrays.cyl_height))]
    return AnalyticScene(
        oz=float(oz),
        aligned=_groups(aligned, ("gid", "x0", "x1", "y0", "y1", "h"), oz, jitter),
        rotated=_groups(rotated, ("gid", "cx", "cy", "cos", "sin", "hx", "hy", "h"), oz, jitter),
        cylinders=_groups(cylinders, ("gid", "cx", "cy", "r", "h"), oz, jitter),
        num_geoms=1 + nb + len(cylinders) + moving)


def _safe_recip(d):
    """1/d with |d| kept >= _EPS, sign preserved (a ray parallel to a slab never enters it
    through that axis: the huge t values lose every min/max they take part in)."""
    return 1.0 / jnp.where(d >= 0, jnp.maximum(d, _EPS), jnp.minimum(d, -_EPS))


@dataclasses.dataclass(frozen=True)
class HitCode:
    """Packs (distance, geom id) into one int32 so the running minimum is a single array.

    key = floor(t * scale) << id_bits | id, with t capped at MAX_RANGE metres: comparing keys
    compares distances (to 1 / scale m), and a single output keeps XLA from computing the
    cast twice, once per output (it did on CPU with separate distance and id). id = 2^id_bits - 1
    means no hit. Resolution: 3e-5 m for worlds of up to 63 geoms, 6e-5 m up to 127.
    """
    num_geoms: int
    MAX_RANGE = 1024.0

    @property
    def id_bits(self) -> int:
        return max(1, math.ceil(math.log2(self.num_geoms + 1)))

    @property
    def scale(self) -> float:
        return float(2 ** (31 - self.id_bits)) / self.MAX_RANGE * (1 - 1e-6)

    @property
    def miss(self) -> int:
        return 2 ** self.id_bits - 1

    def encode(self, t, gid, valid=True):
        """Key of hits at distance t >= 0 on geom `gid` where `valid` (no hit elsewhere, and
        for t >= MAX_RANGE or t = inf)."""
        ok = valid & (t < self.MAX_RANGE)
        q = jnp.where(ok, t, 0.0) * np.float32(self.scale)  # truncation = floor for t >= 0
        return jnp.where(ok, (q.astype(jnp.int32) << self.id_bits) | gid,
                         jnp.int32(np.iinfo(np.int32).max))

    def decode(self, key):
        """(t float32 with inf for no hit, gid int32 with -1 for no hit)."""
        gid = key & self.miss
        hit = gid != self.miss
        t = (key >> self.id_bits).astype(jnp.float32) / np.float32(self.scale)
        return jnp.where(hit, t, jnp.inf), jnp.where(hit, gid, -1).astype(jnp.int32)


def cast_analytic(scene: AnalyticScene, ox, oy, cos, sin, dirs_robot, oz=None, moving=None,
                  present=None):
    """(t, gid) per ray for a camera at (ox, oy, oz) with yaw (cos, sin).

    dirs_robot: (dx, dy, dz) robot-frame ray components, each of shape (P,) (constants in the
    env; XLA folds everything that depends on them alone).
    ox, oy, cos, sin: scalars (vmap them for batches). oz: scene.oz if None, else a (traced)
    height within the scene's jitter of it. moving: None, or {"gid", "cx", "cy", "r", "h"}
    (N, 1) columns of tall cylinders at traced positions (pedestrians). present: None, or a
    traced mask by geom id (0: the primitive is removed for this episode, rays pass it).
    Returns t (P,) float32 (inf where nothing is hit) and gid (P,) int32.
    """
    code = HitCode(scene.num_geoms)
    return code.decode(cast_analytic_key(scene, ox, oy, cos, sin, dirs_robot, oz, moving, present))


def cast_analytic_key(scene: AnalyticScene, ox, oy, cos, sin, dirs_robot, oz=None, moving=None,
                      present=None):
    """The packed `HitCode` key per ray (int32 (P,)); see `cast_analytic`."""
    code = HitCode(scene.num_geoms)
    oz = scene.oz if oz is None else oz
    rx, ry, dz = (jnp.asarray(d, jnp.float32) for d in dirs_robot)
    dx = cos * rx - sin * ry            # (P,) world-frame ray directions
    dy = sin * rx + cos * ry
    iz, down = _safe_recip(dz), dz < -_EPS   # z needs no rotation: constants for the camera
    inf = jnp.float32(jnp.inf)
    key = jnp.broadcast_to(code.encode(-oz * iz, 0, down), dx.shape)  # the floor z = 0

    def z_slab(tn, tf, h, kind: str):
        if kind == "mid":   # the camera may be above or below the top: the general slab
            z0, z1 = -oz * iz, (h - oz) * iz
            return jnp.maximum(tn, jnp.minimum(z0, z1)), jnp.minimum(tf, jnp.maximum(z0, z1))
        if kind == "tall":  # camera inside the z slab: upward rays may leave through the top
            return tn, jnp.minimum(tf, jnp.where(iz > 0, (h - oz) * iz, inf))
        # camera above the box: only downward rays enter, through the top face
        return jnp.maximum(tn, jnp.where(down, (h - oz) * iz, inf)), tf

    def slab_2d(lo_x, hi_x, lo_y, hi_y, ix, iy):
        ta, tb = lo_x * ix, hi_x * ix
        tn, tf = jnp.minimum(ta, tb), jnp.maximum(ta, tb)
        ta, tb = lo_y * iy, hi_y * iy
        return jnp.maximum(tn, jnp.minimum(ta, tb)), jnp.minimum(tf, jnp.maximum(ta, tb))

    def nearest(t, gid, valid):  # (G, P) candidates -> (P,) key of the nearest
        if present is not None and gid.shape[0] and int(np.max(gid)) < present.shape[0]:
            valid = valid & (present[gid] > 0)      # removed primitives: rays pass through
        return code.encode(t, gid, valid).min(axis=0)

    if scene.aligned:
        ix, iy = _safe_recip(dx), _safe_recip(dy)   # shared by all aligned boxes
    for kind, b in scene.aligned.items():
        tn, tf = slab_2d(b["x0"] - ox, b["x1"] - ox, b["y0"] - oy, b["y1"] - oy, ix, iy)
        tn, tf = z_slab(tn, tf, b["h"], kind)
        key = jnp.minimum(key, nearest(tn, b["gid"], (tn <= tf) & (tn > 0)))

    for kind, b in scene.rotated.items():
        c, s = b["cos"], b["sin"]
        px = c * (ox - b["cx"]) + s * (oy - b["cy"])   # camera in the box frame
        py = -s * (ox - b["cx"]) + c * (oy - b["cy"])
        jx, jy = _safe_recip(c * dx + s * dy), _safe_recip(-s * dx + c * dy)
        tn, tf = slab_2d(-b["hx"] - px, b["hx"] - px, -b["hy"] - py, b["hy"] - py, jx, jy)
        tn, tf = z_slab(tn, tf, b["h"], kind)
        key = jnp.minimum(key, nearest(tn, b["gid"], (tn <= tf) & (tn > 0)))

    cylinders = list(scene.cylinders.items()) + ([("tall", moving)] if moving else [])
    if cylinders:
        a = dx * dx + dy * dy
        inv_a = 1.0 / jnp.maximum(a, _EPS)
    for kind, cy in cylinders:
        px, py, r, h = ox - cy["cx"], oy - cy["cy"], cy["r"], cy["h"]
        b_half = px * dx + py * dy
        disc = b_half * b_half - a * (px * px + py * py - r * r)
        ts = (-b_half - jnp.sqrt(jnp.maximum(disc, 0.0))) * inv_a   # side, nearer root
        z = oz + ts * dz
        side = (disc >= 0) & (ts > 0) & (z >= 0) & (z <= h)
        if kind == "tall":
            key = jnp.minimum(key, nearest(ts, cy["gid"], side))
            continue
        tt = (h - oz) * iz                                          # top cap plane
        qx, qy = px + tt * dx, py + tt * dy
        cap = down & (qx * qx + qy * qy <= r * r)
        if kind == "mid":                                           # only from above
            cap = cap & (oz > h)
        t = jnp.where(side, ts, jnp.where(cap, tt, inf))            # a side hit comes first
        key = jnp.minimum(key, nearest(t, cy["gid"], side | cap))
    return key


def cast_mjx(mjx_model: Any, data: Any, robot_body: int, origin, dirs_world):
    """(t, gid) per ray with `mujoco.mjx.ray` (cylinders are invisible to it).

    origin: (3,) camera position; dirs_world: (P, 3) unit directions in the world frame.
    """
    def one(vec):
        return mjx.ray(mjx_model, data, origin, vec, bodyexclude=robot_body)

    dist, gid = jax.vmap(one)(dirs_world)
    hit = gid >= 0
    return jnp.where(hit, dist, jnp.inf).astype(jnp.float32), jnp.where(hit, gid, -1).astype(jnp.int32)


RAYCASTERS = ("analytic", "mjx")


class Renderer:
    """Fisheye frames of one world: camera rays + a caster + shading + noise.

    `render(pose, key, data)` is a pure function of one env (vmap it for batches);
    `data` (the env's mjx.Data) is needed only by the "mjx" caster.
    """

    def __init__(self, camera, arrays: WorldArrays, kind: str = "analytic", channels: int = 3,
                 noise_std: float = 0.05, mjx_model: Any = None, robot_body: int = -1,
                 height_jitter: float = 0.0, moving: int = 0, moving_radius: float = 0.25,
                 moving_height: float = 1.7):
        if kind not in RAYCASTERS:
            raise GTRLError(f"raycaster must be one of {RAYCASTERS}, got {kind!r}")
        if kind == "mjx" and mjx_model is None:
            raise GTRLError("the 'mjx' raycaster needs the world's mjx.Model")
        self.camera, self.kind, self.channels, self.noise_std = camera, kind, channels, noise_std
        self.scene = analytic_scene(arrays, camera.mount_height, height_jitter, moving)
        self.moving = (moving, moving_radius, moving_height)
        self.tables = shading_tables(arrays)
        rays, self.mask = camera.rays()
        theta, phi = camera.pixel_angles()
        self.angles = (theta.reshape(-1), phi.reshape(-1))   # for randomised rays
        self.rays = tuple(np.ascontiguousarray(rays[:, i]) for i in range(3))
        self.mjx_model, self.robot_body = mjx_model, robot_body

    def moving_columns(self, xy):
        """The caster's columns of the moving cylinders at xy (N, 2)."""
        n, r, h = self.moving
        first = self.scene.num_geoms - n
        col = lambda v: jnp.full((n, 1), v, jnp.float32)
        return {"gid": np.arange(first, first + n, dtype=np.int32)[:, None], "cx": xy[:, :1],
                "cy": xy[:, 1:2], "r": col(r), "h": col(h)}

    def cast(self, pose, data=None, look=None, moving_xy=None):
        """(t, gid, world-frame ray directions, camera origin) for a robot pose (x, y, yaw);
        `look` (an episode's randomisation) moves and turns the camera; `moving_xy` (N, 2):
        where the moving cylinders (pedestrians) are."""
        c, s = jnp.cos(pose[2]), jnp.sin(pose[2])
        ox = pose[0] + self.camera.mount_forward * c
        oy = pose[1] + self.camera.mount_forward * s
        if look is None:
            rays, oz, traced_oz = self.rays, jnp.float32(self.camera.mount_height), None
        else:
            rays = camera_rays(*self.angles, look)
            oz = traced_oz = look["camera_height"]
        rx, ry, rz = rays
        dirs = (c * rx - s * ry, s * rx + c * ry, jnp.asarray(rz))
        origin = jnp.stack([ox, oy, oz])
        if self.kind == "analytic":
            moving = None if moving_xy is None else self.moving_columns(moving_xy)
            present = None if look is None else look.get("present")
            t, gid = cast_analytic(self.scene, ox, oy, c, s, rays, traced_oz, moving, present)
        else:
            if data is None:
                raise GTRLError("the 'mjx' raycaster needs the env's mjx.Data")
            t, gid = cast_mjx(self.mjx_model, data, self.robot_body, origin, jnp.stack(dirs, -1))
        return t, gid, dirs, origin

    def render(self, pose, key, data=None, look=None, moving=None):
        """uint8 (H, W, channels) frame seen from robot pose (x, y, yaw); `look`: an episode's
        domain randomisation (envs/randomization.py), None for the world as it is; `moving`:
        (positions (N, 2), shading rows (N, 12)) of the pedestrians, or None."""
        xy, rows = (None, None) if moving is None else moving
        t, gid, dirs, origin = self.cast(pose, data, look, xy)
        rgb = shade(self.tables, origin, dirs, t, gid, look, rows)
        pixels = to_uint8(rgb, self.mask, key, self.noise_std, self.channels,
                          None if look is None else look["noise_scale"])
        frame = pixels.reshape(self.camera.height, self.camera.width, self.channels)
        if look is not None:
            frame = jnp.where(look["blur"] > 0, blur(frame), frame)
        return frame


def render_frame(renderer: Renderer, pose, key, data=None):
    """Functional alias of `renderer.render`: uint8 (H, W, C) frame at pose (x, y, yaw)."""
    return renderer.render(pose, key, data)
