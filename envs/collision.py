"""Exact 2D clearance between the robot footprint (a yawed rectangle) and the world.

Collision is geometric, not physical: MuJoCo never sees a contact. After every physics
substep the env asks `footprint_clearance`; below the margin the robot is stopped at the
last substep that was still clear, so it can never end up inside an obstacle or tunnel
through a thin wall (a substep moves at most v_max * dt / substeps, far less than the
footprint's 0.4 m width).

Method (exact, not a bound):
- rectangle vs rectangle: if the separating-axis test (4 edge normals) finds a gap, the two
  shapes are disjoint and their distance is the smallest vertex-to-rectangle distance taken
  both ways (for disjoint convex polygons the closest pair always contains a vertex); if
  there is no gap they overlap and the (negative) SAT gap is returned as penetration depth.
- rectangle vs cylinder: signed distance from the circle's centre to the rectangle, minus r.
- rectangle vs bounds: the smallest distance from a footprint corner to a bound edge
  (a convex shape lies inside a rectangle iff all its corners do).
Every function takes `xp` (numpy or jax.numpy) so the same code serves jitted env steps
and host-side precomputation (free-space grids, procedural placement).
"""
from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from envs.world import WorldArrays

_SIGNS = ((1.0, 1.0), (-1.0, 1.0), (-1.0, -1.0), (1.0, -1.0))


def rect_point_sdf(px, py, cx, cy, cos, sin, hx, hy, xp=jnp):
    """Signed distance from points to yawed rectangles (negative inside); broadcasts."""
    dx, dy = px - cx, py - cy
    lx = xp.abs(cos * dx + sin * dy) - hx
    ly = xp.abs(-sin * dx + cos * dy) - hy
    outside = xp.sqrt(xp.maximum(lx, 0.0) ** 2 + xp.maximum(ly, 0.0) ** 2)
    return outside + xp.minimum(xp.maximum(lx, ly), 0.0)


def rect_corners(cx, cy, cos, sin, hx, hy):
    """The four corners (x, y) of yawed rectangles, as a list of 4 (x, y) pairs."""
    return [(cx + cos * sx * hx - sin * sy * hy, cy + sin * sx * hx + cos * sy * hy)
            for sx, sy in _SIGNS]


def rect_rect_clearance(a, b, xp=jnp):
    """Distance between yawed rectangles a and b, or minus the overlap depth; broadcasts.

    a, b: tuples (cx, cy, cos, sin, hx, hy) of scalars or arrays.
    """
    acx, acy, ac, as_, ahx, ahy = a
    bcx, bcy, bc, bs, bhx, bhy = b
    dx, dy = bcx - acx, bcy - acy

    def gap(ux, uy):  # separation along unit axis u
        ra = ahx * xp.abs(ac * ux + as_ * uy) + ahy * xp.abs(-as_ * ux + ac * uy)
        rb = bhx * xp.abs(bc * ux + bs * uy) + bhy * xp.abs(-bs * ux + bc * uy)
        return xp.abs(dx * ux + dy * uy) - ra - rb

    sep = xp.maximum(xp.maximum(gap(ac, as_), gap(-as_, ac)),
                     xp.maximum(gap(bc, bs), gap(-bs, bc)))
    d = None
    for x, y in rect_corners(*a):
        v = rect_point_sdf(x, y, *b, xp=xp)
        d = v if d is None else xp.minimum(d, v)
    for x, y in rect_corners(*b):
        d = xp.minimum(d, rect_point_sdf(x, y, *a, xp=xp))
    return xp.where(sep > 0, d, sep)


def point_clearance(arrays: WorldArrays, x, y, xp=jnp):
    """Signed distance from points (x, y) to the nearest obstacle or bound edge."""
    xmin, ymin, xmax, ymax = (float(v) for v in arrays.bounds)
    d = xp.minimum(xp.minimum(x - xmin, xmax - x), xp.minimum(y - ymin, ymax - y))
    x, y = xp.asarray(x)[..., None], xp.asarray(y)[..., None]
    if len(arrays.box_yaw):
        c, s = np.cos(arrays.box_yaw), np.sin(arrays.box_yaw)
        sdf = rect_point_sdf(x, y, arrays.box_center[:, 0], arrays.box_center[:, 1], c, s,
                             arrays.box_half[:, 0], arrays.box_half[:, 1], xp=xp)
        d = xp.minimum(d, sdf.min(axis=-1))
    if len(arrays.cyl_radius):
        r = xp.sqrt((x - arrays.cyl_center[:, 0]) ** 2 + (y - arrays.cyl_center[:, 1]) ** 2)
        d = xp.minimum(d, (r - arrays.cyl_radius).min(axis=-1))
    return d


def footprint_clearance(arrays: WorldArrays, pose, length: float, width: float, xp=jnp,
                        present=None):
    """Clearance of the robot footprint at pose (..., 3) = (x, y, yaw) to the whole world.

    Positive: exact distance to the nearest obstacle or bound edge; <= 0: overlapping.
    `present`: None, or a (1 + nb + nc,) mask by geom id (domain randomisation's removed
    primitives are 0: they do not count).
    """
    nb, nc = len(arrays.box_yaw), len(arrays.cyl_radius)
    absent = (lambda ids: 0.0) if present is None else \
        (lambda ids: xp.where(xp.asarray(present)[ids] > 0, 0.0, xp.inf))
    pose = xp.asarray(pose)
    x, y, yaw = pose[..., 0], pose[..., 1], pose[..., 2]
    c, s = xp.cos(yaw), xp.sin(yaw)
    hx, hy = 0.5 * length, 0.5 * width
    xmin, ymin, xmax, ymax = (float(v) for v in arrays.bounds)
    d = None
    for cx, cy in rect_corners(x, y, c, s, hx, hy):
        v = xp.minimum(xp.minimum(cx - xmin, xmax - cx), xp.minimum(cy - ymin, ymax - cy))
        d = v if d is None else xp.minimum(d, v)
    foot = tuple(v[..., None] for v in (x, y, c, s)) + (hx, hy)
    if nb:
        boxes = (arrays.box_center[:, 0], arrays.box_center[:, 1], np.cos(arrays.box_yaw),
                 np.sin(arrays.box_yaw), arrays.box_half[:, 0], arrays.box_half[:, 1])
        d = xp.minimum(d, (rect_rect_clearance(foot, boxes, xp=xp)
                           + absent(np.arange(1, 1 + nb))).min(axis=-1))
    if nc:
        sdf = rect_point_sdf(arrays.cyl_center[:, 0], arrays.cyl_center[:, 1], *foot, xp=xp)
        d = xp.minimum(d, (sdf - arrays.cyl_radius + absent(np.arange(1 + nb, 1 + nb + nc))).min(axis=-1))
    return d


def footprint_circumradius(length: float, width: float) -> float:
    """Radius of the circle around the footprint: the robot fits at any yaw inside it."""
    return 0.5 * float(np.hypot(length, width))
