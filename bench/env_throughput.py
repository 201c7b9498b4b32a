#!/usr/bin/env python
"""Env throughput benchmark (issue 2): env steps/s including rendering, per raycaster, image
size and number of vmapped envs. Prints a table and writes JSON (device, versions, numbers).

    python bench/env_throughput.py                          # the full grid of the issue
    python bench/env_throughput.py --n-envs 1 64 --sizes 80x60 --raycasters analytic --steps 5

A step = physics substeps + collision check + reward + fisheye render + auto-reset, timed as
`--steps` steps inside one jitted lax.scan (best of `--repeats` runs after a warm-up run).
Rows that run out of memory or time are recorded with a status instead of numbers.
"""
from __future__ import annotations

import argparse
import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from envs.throughput import SIZES_HELP, format_table, parse_override, parse_size, run_grid  # noqa: E402


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--world", default="lab", help="world name or JSON path (default: lab)")
    p.add_argument("--n-envs", type=int, nargs="+", default=[1, 64, 1024, 4096], help="numbers of envs")
    p.add_argument("--sizes", nargs="+", default=["160x120", "80x60"], help=SIZES_HELP)
    p.add_argument("--raycasters", nargs="+", default=["analytic", "mjx"], choices=["analytic", "mjx"])
    p.add_argument("--steps", type=int, default=20, help="env steps per timed call (default: 20)")
    p.add_argument("--repeats", type=int, default=3, help="timed calls per row; the best counts")
    p.add_argument("--breakdown", action=argparse.BooleanOptionalAction, default=False,
                   help="also time the renderer alone and the physics alone (largest N only)")
    p.add_argument("--mjx-max-envs", type=int, default=1024,
                   help="skip the mjx caster above this many envs (its memory is rays x geoms)")
    p.add_argument("--max-seconds", type=float, default=float("inf"),
                   help="skip the remaining rows once this much wall time has passed")
    p.add_argument("--set", nargs="*", default=[], metavar="FIELD=VALUE",
                   help="EnvConfig overrides, e.g. --set physics_substeps=2 image_noise_std=0")
    p.add_argument("--json", default="bench/env_throughput.json", help="output JSON path")
    args = p.parse_args(argv)
    sizes = [parse_size(s) for s in args.sizes]
    config = dict(parse_override(item) for item in args.set)
    os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
    print(format_table([]).splitlines()[0], flush=True)
    result = run_grid(args.world, args.n_envs, sizes, args.raycasters, args.steps, args.repeats,
                      args.breakdown, args.json, args.max_seconds, args.mjx_max_envs,
                      log=lambda line: print(line, flush=True), config=config)
    env = result["env"]
    print(f"\n{env['device']} ({env['platform']}), jax {env['jax']}, world {args.world}")
    print(format_table(result["results"]))
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
