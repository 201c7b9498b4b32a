"""How much per-tile culling could save the analytic caster (not a test; issue 15's "cull
primitives before the ray loop" lever).

A compiled XLA program has static shapes, so a culled cast tests every ray of a tile against a
fixed number K of primitives; it is exact only if no tile of any pose can overlap more than K.
This counts, for camera poses drawn uniformly over a world's free floor (a pose is kept when
its camera is 0.3 m clear of every primitive's bounding circle), how many primitives' bounding
circles overlap the azimuth interval of each vertical strip of the fisheye image (the
conservative test a culled caster would run per tile): mean, p99 and max per strip count.
An exact static K is at least the max, so the ray tests fall at best by primitives / max.

    python bench/culling_bound.py --worlds lab office --strips 8 16 32 --out bench/culling_bound.json
"""
from __future__ import annotations

import argparse
import json
import math
import sys

import numpy as np


def strip_intervals(camera, strips: int) -> list[tuple[float, float]]:
    """Robot-frame azimuth interval (lo, hi) of the lens pixels of each vertical strip."""
    rays, mask = camera.rays()
    h, w = camera.height, camera.width
    az = np.arctan2(rays[:, 1], rays[:, 0]).reshape(h, w)
    inside = mask.reshape(h, w)
    width = w // strips
    out = []
    for s in range(strips):
        cols = slice(s * width, (s + 1) * width)
        a = az[:, cols][inside[:, cols]]
        if a.size:
            out.append((float(a.min()), float(a.max())))
    return out


def overlap_counts(arrays, intervals, poses: int, seed: int = 0, clearance: float = 0.3):
    """Per (pose, strip): primitives whose bounding circle overlaps the strip's interval."""
    cx = np.concatenate([arrays.box_center[:, 0], arrays.cyl_center[:, 0]])
    cy = np.concatenate([arrays.box_center[:, 1], arrays.cyl_center[:, 1]])
    rho = np.concatenate([np.hypot(arrays.box_half[:, 0], arrays.box_half[:, 1]),
                          arrays.cyl_radius])
    xmin, ymin, xmax, ymax = arrays.bounds
    rng = np.random.default_rng(seed)
    counts = []
    while len(counts) < poses * len(intervals):
        ox, oy = rng.uniform(xmin, xmax), rng.uniform(ymin, ymax)
        d = np.hypot(cx - ox, cy - oy)
        # walls are long boxes: their circles cover the room, so test "clear" on the nearer
        # of circle and box rectangle (axis-aligned half sizes)
        box_clear = np.maximum(np.abs(arrays.box_center[:, 0] - ox) - arrays.box_half[:, 0],
                               np.abs(arrays.box_center[:, 1] - oy) - arrays.box_half[:, 1])
        cyl_clear = d[len(arrays.box_center):] - arrays.cyl_radius
        if min(box_clear.min(initial=np.inf), cyl_clear.min(initial=np.inf)) < clearance:
            continue
        yaw = rng.uniform(-math.pi, math.pi)
        beta = np.arctan2(cy - oy, cx - ox)
        half = np.where(d > rho, np.arcsin(np.minimum(rho / np.maximum(d, 1e-9), 1.0)), math.pi)
        for lo, hi in intervals:
            centre, width = yaw + 0.5 * (lo + hi), 0.5 * (hi - lo)
            gap = np.abs((beta - centre + math.pi) % (2 * math.pi) - math.pi)
            counts.append(int(np.sum(gap <= width + half)))
    return np.asarray(counts), len(cx)


def main(argv=None) -> int:
    from envs.camera import FisheyeCamera
    from envs.world import world_arrays
    from envs.world_catalog import load_world

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--worlds", nargs="+", default=["lab", "office"])
    p.add_argument("--strips", nargs="+", type=int, default=[8, 16, 32])
    p.add_argument("--poses", type=int, default=2000)
    p.add_argument("--out", default="bench/culling_bound.json")
    args = p.parse_args(argv)
    camera = FisheyeCamera()
    rows = []
    print(f"{'world':8} {'strips':>6} {'primitives':>10} {'mean':>6} {'p99':>5} {'max':>5} "
          f"{'best exact saving':>18}")
    for world in args.worlds:
        arrays = world_arrays(load_world(world))
        for strips in args.strips:
            counts, total = overlap_counts(arrays, strip_intervals(camera, strips), args.poses)
            row = {"world": world, "strips": strips, "primitives": total, "poses": args.poses,
                   "mean": float(counts.mean()), "p99": float(np.percentile(counts, 99)),
                   "max": int(counts.max()), "best_exact_saving": total / max(int(counts.max()), 1)}
            rows.append(row)
            print(f"{world:8} {strips:6d} {total:10d} {row['mean']:6.1f} {row['p99']:5.0f} "
                  f"{row['max']:5d} {row['best_exact_saving']:17.2f}x")
    with open(args.out, "w") as f:
        json.dump({"camera": f"{camera.width}x{camera.height}, fov {camera.fov_deg} deg",
                   "rows": rows}, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
