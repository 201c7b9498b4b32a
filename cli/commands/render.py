"""`gtrl render`: a PNG grid of what the fisheye camera sees from random free poses.

    gtrl render --world lab --out runs/render/lab.png
    gtrl render --randomize --same-pose --out runs/render/dr.png      # one pose, 8 randomised looks
    gtrl render --randomize held-out --randomization.hue 0.3 --out runs/render/wide.png
    gtrl render --pedestrians 8 --walk 4 --out runs/render/crowd.png  # one expert episode
"""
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
    parser.add_argument("--randomize", nargs="?", const="training", default=None,
                        choices=("training", "held-out"),
                        help="domain randomisation with the training ranges (or the wider "
                             "held-out ones) of envs/randomization.py; --randomization.* flags "
                             "override them")
    parser.add_argument("--walk", type=int, default=None, metavar="EVERY",
                        help="one episode driven by the expert instead: a frame every EVERY "
                             "steps, the map with its poses and the pedestrians' tracks")
    parser.add_argument("--same-pose", action="store_true",
                        help="every frame from the first pose (to compare the randomised looks)")
    dataclass_flags.add_arguments(parser, EnvConfig, skip=("image_width", "image_height"))


def _check(args) -> None:
    if args.walk is not None and args.walk < 1:
        raise GTRLError(f"--walk must be >= 1, got {args.walk}")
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
    if args.randomize:
        from envs import randomization
        fields = {**randomization.ranges(args.randomize), **fields}
    if args.width is not None:
        fields["image_width"] = args.width
    if args.height is not None:
        fields["image_height"] = args.height
    config = dataclass_flags.replace(EnvConfig(), **fields)
    from envs.views import render_grid, walk_grid
    if args.walk is not None:
        image, poses = walk_grid(args.world, config, args.count, args.seed, args.cols,
                                 args.scale, args.walk)
    else:
        image, poses = render_grid(args.world, config, args.count, args.seed, args.cols,
                                   args.scale, args.map, same_pose=args.same_pose)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    image.save(out)
    drawn = len(poses)          # a walk's episode may end before its last frame
    ended = (f"; the episode ended before step {drawn * args.walk}, so {drawn} of the "
             f"{args.count} asked for" if drawn < args.count else "")
    print(f"wrote {out} ({drawn} frames of {config.image_width}x{config.image_height}, "
          f"world {args.world}, raycaster {config.raycaster}"
          + (f", {args.randomize} randomisation" if args.randomize else "") + ended + ")")
    return 0

