"""Pictures of a world: a top-down map with poses, and a grid of camera frames from random free
poses (what `gtrl render` writes). PIL only; jax/mujoco load inside `render_grid`."""
from __future__ import annotations

import math

import jax
import numpy as np
from PIL import Image, ImageDraw

from envs import make_env
from envs.expert import Expert
from gtrl_jax.runtime import frame_stack


def top_down_map(world, poses, height_px: int, numbers: bool = True):
    """PIL image of the world seen from above with the poses drawn as numbered arrows."""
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


def frame_grid(frames, labels, cols: int, scale: int):
    """PIL image of uint8 (H, W, 1|3) frames in rows of `cols`, each upscaled and labelled."""
    frames = [np.repeat(f, 3, axis=-1) if f.shape[-1] == 1 else f for f in frames]
    h, w = frames[0].shape[0] * scale, frames[0].shape[1] * scale
    rows, label = int(math.ceil(len(frames) / cols)), 12
    grid = Image.new("RGB", (min(len(frames), cols) * w, rows * (h + label)), (255, 255, 255))
    draw = ImageDraw.Draw(grid)
    for i, (frame, text) in enumerate(zip(frames, labels)):
        x0, y0 = (i % cols) * w, (i // cols) * (h + label)
        grid.paste(Image.fromarray(frame).resize((w, h), Image.NEAREST), (x0, y0 + label))
        draw.text((x0 + 2, y0), text, fill=(0, 0, 0))
    return grid


def beside(left, right):
    """The two PIL images side by side (4 px apart, white), as tall as the left one."""
    out = Image.new("RGB", (left.width + right.width + 4, left.height), (255, 255, 255))
    out.paste(left, (0, 0))
    out.paste(right, (left.width + 4, 0))
    return out


def render_grid(world_spec, config, count: int, seed: int, cols: int, scale: int, with_map: bool,
                same_pose: bool = False):
    """(PIL image, poses) of `count` frames from random free poses (or all from the first one:
    with domain randomisation on, its randomised looks side by side)."""
    env = make_env(world_spec, config)
    keys = jax.random.split(jax.random.key(seed), count)
    states = jax.jit(jax.vmap(env.reset))(keys)
    if same_pose:
        first = jax.tree_util.tree_map(lambda x: x[0], states.info)
        states = jax.jit(jax.vmap(env.reset_to, in_axes=(0, None, None)))(
            keys, first["pose"], first["goal_xy"])
    frames = np.asarray(frame_stack.newest(states.obs["image"], config.channels))
    poses = np.asarray(states.info["pose"])
    grid = frame_grid(frames, [f"{i}: x={x:.1f} y={y:.1f} yaw={math.degrees(yaw):.0f}deg"
                               for i, (x, y, yaw) in enumerate(poses)], cols, scale)
    if with_map:
        grid = beside(grid, top_down_map(env.world, poses, grid.height))
    return grid, poses


def walk_grid(world_spec, config, count: int, seed: int, cols: int, scale: int, every: int):
    """(PIL image, poses): one episode driven by the privileged expert, the camera frame every
    `every` steps, beside a map with the robot's poses and every pedestrian's track."""
    env = make_env(world_spec, config)
    expert = Expert(env)
    state = jax.jit(env.reset)(jax.random.key(seed))
    field = jax.jit(expert.field)(state.info["goal_xy"])
    act, step = jax.jit(expert.action), jax.jit(env.step)
    frames, poses, tracks = [], [], []
    for t in range(count * every):
        if t % every == 0:
            frames.append(np.asarray(frame_stack.newest(state.obs["image"], config.channels)))
            poses.append(np.asarray(state.info["pose"]))
        if "peds" in state.info:
            tracks.append(np.asarray(state.info["peds"]["xy"]))
        if float(state.done):
            break
        state = step(state, act(field, state.info["pose"], state.info["goal_xy"],
                                state.info.get("peds")))
    grid = frame_grid(frames, [f"{i}: step {i * every}" for i in range(len(frames))], cols, scale)
    panel = top_down_map(env.world, poses, grid.height)
    if tracks:
        pd = ImageDraw.Draw(panel)
        xmin, _, _, ymax = env.world.bounds
        s = grid.height / (env.world.bounds[3] - env.world.bounds[1])
        px = lambda p: ((p[0] - xmin) * s, (ymax - p[1]) * s)
        arr = np.stack(tracks)                               # (T, N, 2)
        r = config.pedestrian_radius * s
        for k in range(arr.shape[1]):
            pd.line([px(p) for p in arr[:, k]], fill=(30, 90, 200), width=1)
            x, y = px(arr[-1, k])
            pd.ellipse([x - r, y - r, x + r, y + r], outline=(30, 90, 200), width=2)
    return beside(grid, panel), np.stack(poses)
