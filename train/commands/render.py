"""`gtrl render`: a PNG grid of what the fisheye camera sees from random free poses."""
from __future__ import annotations

import argparse
from pathlib import Path

from gtrl_common import dataclass_flags
from gtrl_common.errors import GTRLError

NAME = "render"
HELP = "Write a PNG grid of fisheye camera frames from random free poses of a world."


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from envs.env_config import EnvConfig
    parser.add_argument("--world", default="lab",
                        help="lab | office | procedural[:SEED] | path to a world JSON file")
    parser.add_argument("--out", default="runs/render/grid.png", help="output PNG path")
    parser.add_argument("--count", type=int, default=8, help="number of random poses")
    parser.add_argument("--seed", type=int, default=0, help="seed of the poses (and pixel noise)")
    parser.add_argument("--width", type=int, default=None, help="image width in pixels (EnvConfig.image_width)")
    parser.add_argument("--height", type=int, default=None, help="image height in pixels (EnvConfig.image_height)")
    parser.add_argument("--cols", type=int, default=4, help="frames per row of the grid")
    parser.add_argument("--scale", type=int, default=2, help="integer upscaling of each frame")
    parser.add_argument("--map", action=argparse.BooleanOptionalAction, default=True,
                        help="add a top-down map with the numbered poses")
    dataclass_flags.add_arguments(parser, EnvConfig, skip=("image_width", "image_height"))


def _check(args) -> None:
    for name, low in (("count", 1), ("cols", 1), ("scale", 1)):
        if getattr(args, name) < low:
            raise GTRLError(f"--{name} must be >= {low}, got {getattr(args, name)}")
    if args.seed < 0:
        raise GTRLError(f"--seed must be >= 0, got {args.seed}")
    if not str(args.out).lower().endswith(".png"):
        raise GTRLError(f"--out must name a .png file, got {args.out}")


def run(args) -> int:
    _check(args)
    from envs.env_config import EnvConfig
    fields = dataclass_flags.overrides(args, EnvConfig)
    if args.width is not None:
        fields["image_width"] = args.width
    if args.height is not None:
        fields["image_height"] = args.height
    config = dataclass_flags.replace(EnvConfig(), **fields)
    from envs.views import render_grid
    image, _ = render_grid(args.world, config, args.count, args.seed, args.cols, args.scale, args.map)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    image.save(out)
    print(f"wrote {out} ({args.count} frames of {config.image_width}x{config.image_height}, "
          f"world {args.world}, raycaster {config.raycaster})")
    return 0

