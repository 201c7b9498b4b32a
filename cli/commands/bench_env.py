"""`gtrl bench-env`: env steps/s (physics + collision + reward + render + auto-reset) on this machine.

    gtrl bench-env                                               # a quick table (N 1, 64 at 80x60)
    gtrl bench-env --n-envs 1 64 1024 4096 --sizes 160x120 80x60 --raycasters analytic mjx \\
        --breakdown --json bench/env_throughput.json                # the full benchmark
    gtrl bench-env --set physics_substeps=2 image_noise_std=0       # EnvConfig overrides
    gtrl bench-env --randomize --set pedestrians=8                   # the cost of DR and a crowd

Each row jit-compiles `--steps` auto-reset steps of N vmapped envs with random actions in one
lax.scan, runs it once to compile, then keeps the best of `--repeats` timed runs (eval/throughput.py).
Rows that run out of memory or time are recorded with a status instead of numbers.
"""
from __future__ import annotations

import argparse
import math
import os

from gtrl_common.errors import GTRLError

NAME = "bench-env"
HELP = "Print env steps/s (physics + render + auto-reset) per batch size, image size and caster."


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--world", default="lab", help="lab | office | procedural[:SEED] | JSON path")
    parser.add_argument("--n-envs", type=int, nargs="+", default=[1, 64], help="numbers of vmapped envs")
    parser.add_argument("--sizes", nargs="+", default=["80x60"],
                        help="image sizes as WIDTHxHEIGHT, e.g. 160x120 80x60")
    parser.add_argument("--raycasters", nargs="+", default=["analytic"], choices=["analytic", "mjx"])
    parser.add_argument("--steps", type=int, default=10, help="env steps per timed call")
    parser.add_argument("--repeats", type=int, default=2, help="timed calls per row; the best counts")
    parser.add_argument("--breakdown", action=argparse.BooleanOptionalAction, default=False,
                        help="also time the renderer alone and the physics alone (largest N only)")
    parser.add_argument("--mjx-max-envs", type=int, default=1024,
                        help="skip the mjx caster above this many envs (its memory is rays x geoms)")
    parser.add_argument("--max-seconds", type=float, default=math.inf,
                        help="skip the remaining rows once this much wall time has passed")
    parser.add_argument("--set", nargs="*", default=[], metavar="FIELD=VALUE",
                        help="EnvConfig overrides, e.g. --set physics_substeps=2 image_noise_std=0")
    parser.add_argument("--randomize", nargs="?", const="training", default=None,
                        choices=("training", "held-out"),
                        help="with domain randomisation (envs/randomization.py's ranges)")
    parser.add_argument("--json", default=None, help="also write the results as JSON here")


def run(args) -> int:
    from eval.throughput import format_table, parse_override, parse_size, run_grid
    if min(args.n_envs) < 1 or args.steps < 1 or args.repeats < 1:
        raise GTRLError("--n-envs, --steps and --repeats must be >= 1")
    sizes = [parse_size(s) for s in args.sizes]
    config = dict(parse_override(item) for item in args.set)
    if args.randomize:
        from envs.randomization import ranges
        config = {**ranges(args.randomize), **config}
    if args.json:
        os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
    print(format_table([]).splitlines()[0], flush=True)
    result = run_grid(args.world, args.n_envs, sizes, args.raycasters, args.steps, args.repeats,
                      args.breakdown, args.json, args.max_seconds, args.mjx_max_envs,
                      log=lambda line: print(line, flush=True), config=config)
    env = result["env"]
    print(f"device: {env['device']} ({env['platform']}, {env['cpu_count']} CPU cores), "
          f"jax {env['jax']}, world {args.world}" + (f"; wrote {args.json}" if args.json else ""))
    return 0
