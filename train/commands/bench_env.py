"""`gtrl bench-env`: a quick env-throughput table on this machine (steps/s incl. rendering)."""
from __future__ import annotations

import argparse

NAME = "bench-env"
HELP = "Print env steps/s (physics + render + auto-reset) for a few batch sizes on this machine."


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--world", default="lab", help="lab | office | procedural[:SEED] | JSON path")
    parser.add_argument("--n-envs", type=int, nargs="+", default=[1, 64], help="numbers of vmapped envs")
    parser.add_argument("--sizes", nargs="+", default=["80x60"], help="image sizes WIDTHxHEIGHT")
    parser.add_argument("--raycasters", nargs="+", default=["analytic"], choices=["analytic", "mjx"])
    parser.add_argument("--steps", type=int, default=10, help="env steps per timed call")
    parser.add_argument("--repeats", type=int, default=2, help="timed calls per row; the best counts")
    parser.add_argument("--breakdown", action=argparse.BooleanOptionalAction, default=False,
                        help="also time the renderer alone and the physics alone (largest N only)")
    parser.add_argument("--json", default=None, help="also write the results as JSON here")


def run(args) -> int:
    from envs.throughput import format_table, parse_size, run_grid
    from gtrl_jax.errors import GTRLError
    if min(args.n_envs) < 1 or args.steps < 1 or args.repeats < 1:
        raise GTRLError("--n-envs, --steps and --repeats must be >= 1")
    sizes = [parse_size(s) for s in args.sizes]
    print(format_table([]).splitlines()[0], flush=True)
    result = run_grid(args.world, args.n_envs, sizes, args.raycasters, args.steps, args.repeats,
                      args.breakdown, args.json, log=lambda line: print(line, flush=True))
    env = result["env"]
    print(f"device: {env['device']} ({env['platform']}, {env['cpu_count']} CPU cores), "
          f"jax {env['jax']}, world {args.world}")
    return 0
