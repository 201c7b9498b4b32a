"""Pictures of a world: a top-down map with poses, and a grid of camera frames from random free
poses (what `gtrl render` writes). PIL only; jax/mujoco load inside `render_grid`."""
from __future__ import annotations

import math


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
