"""`gtrl render`: a PNG grid of what the fisheye camera sees from random free poses."""
from __future__ import annotations

import argparse
import math
from pathlib import Path

from gtrl_jax import configs
from gtrl_jax.errors import GTRLError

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
    configs.add_arguments(parser, EnvConfig, skip=("image_width", "image_height"))


def _check(args) -> None:
    for name, low in (("count", 1), ("cols", 1), ("scale", 1)):
        if getattr(args, name) < low:
            raise GTRLError(f"--{name} must be >= {low}, got {getattr(args, name)}")
    if args.seed < 0:
        raise GTRLError(f"--seed must be >= 0, got {args.seed}")
    if not str(args.out).lower().endswith(".png"):
        raise GTRLError(f"--out must name a .png file, got {args.out}")


def top_down_map(world, poses, height_px: int, numbers: bool = True):
    """PIL image of the world seen from above with the poses drawn as numbered arrows."""
    from PIL import Image, ImageDraw
    xmin, ymin, xmax, ymax = world.bounds
    scale = height_px / (ymax - ymin)
    width_px = int(math.ceil((xmax - xmin) * scale))
    img = Image.new("RGB", (width_px, height_px), (235, 235, 230))
    draw = ImageDraw.Draw(img)
    px = lambda x, y: ((x - xmin) * scale, (ymax - y) * scale)
    col = lambda rgba: tuple(int(round(255 * c)) for c in rgba[:3])
    for box in world.boxes:
        draw.polygon([px(x, y) for x, y in box.corners()], fill=col(box.rgba), outline=(40, 40, 40))
    for cyl in world.cylinders:
        (x, y), r = px(*cyl.center), cyl.radius * scale
        draw.ellipse([x - r, y - r, x + r, y + r], fill=col(cyl.rgba), outline=(40, 40, 40))
    for i, (x, y, yaw) in enumerate(poses):
        tip = px(x + 0.6 * math.cos(yaw), y + 0.6 * math.sin(yaw))
        left = px(x + 0.25 * math.cos(yaw + 2.5), y + 0.25 * math.sin(yaw + 2.5))
        right = px(x + 0.25 * math.cos(yaw - 2.5), y + 0.25 * math.sin(yaw - 2.5))
        draw.polygon([tip, left, right], fill=(220, 30, 30), outline=(0, 0, 0))
        if numbers:
            cx, cy = px(x, y)
            draw.text((cx + 4, cy + 2), str(i), fill=(0, 0, 0))
    return img


def render_grid(world_spec, config, count: int, seed: int, cols: int, scale: int, with_map: bool):
    """(PIL image, poses) of `count` frames from random free poses."""
    import jax
    import numpy as np
    from PIL import Image, ImageDraw

    from envs import make_env
    env = make_env(world_spec, config)
    keys = jax.random.split(jax.random.key(seed), count)
    states = jax.jit(jax.vmap(env.reset))(keys)
    c = config.channels
    frames = np.asarray(states.obs["image"][..., -c:])  # the newest frame of each stack
    if c == 1:
        frames = np.repeat(frames, 3, axis=-1)
    poses = np.asarray(states.info["pose"])
    h, w = frames.shape[1] * scale, frames.shape[2] * scale
    rows = int(math.ceil(count / cols))
    label = 12
    grid = Image.new("RGB", (min(count, cols) * w, rows * (h + label)), (255, 255, 255))
    draw = ImageDraw.Draw(grid)
    for i, frame in enumerate(frames):
        tile = Image.fromarray(frame).resize((w, h), Image.NEAREST)
        x0, y0 = (i % cols) * w, (i // cols) * (h + label)
        grid.paste(tile, (x0, y0 + label))
        x, y, yaw = poses[i]
        draw.text((x0 + 2, y0), f"{i}: x={x:.1f} y={y:.1f} yaw={math.degrees(yaw):.0f}deg", fill=(0, 0, 0))
    if with_map:
        panel = top_down_map(env.world, poses, grid.height)
        out = Image.new("RGB", (grid.width + panel.width + 4, grid.height), (255, 255, 255))
        out.paste(grid, (0, 0))
        out.paste(panel, (grid.width + 4, 0))
        grid = out
    return grid, poses


def run(args) -> int:
    _check(args)
    from envs.env_config import EnvConfig
    fields = configs.overrides(args, EnvConfig)
    if args.width is not None:
        fields["image_width"] = args.width
    if args.height is not None:
        fields["image_height"] = args.height
    config = configs.replace(EnvConfig(), **fields)
    image, _ = render_grid(args.world, config, args.count, args.seed, args.cols, args.scale, args.map)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    image.save(out)
    print(f"wrote {out} ({args.count} frames of {config.image_width}x{config.image_height}, "
          f"world {args.world}, raycaster {config.raycaster})")
    return 0

