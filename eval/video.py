"""Episode videos of a trained agent: per frame the camera view (with the goal/class token's
attention over the patches for GoT/ViT), and a top-down map with the robot, its path and the goal.

    frames = episode_frames(run_dir, world="office", episodes=4)      # list of uint8 (H, W, 3)
    write_video(frames, "ep.gif", fps=5)                               # .gif, or .mp4 with ffmpeg

Episodes are the first `episodes` of the world's fixed evaluation set (eval/protocol.py), run
with the deterministic policy, so a video shows exactly what `gtrl eval` scores. Drawn with
matplotlib (one figure, artists updated per frame), written with imageio (GIF through pillow;
MP4 needs the `imageio-ffmpeg` package: the `video` extra).
"""
from __future__ import annotations

import math
import os
import pathlib

import imageio.v3 as iio
import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from envs import make_env
from envs.rollout import run_episodes
from envs.views import top_down_map
from eval import protocol
from gtrl_common.errors import GTRLError
from gtrl_common.atomic import umask_mode
from gtrl_jax import encoders
from gtrl_jax.compile_options import fast_compile_options
from gtrl_jax.networks import make_networks
from gtrl_jax.runtime import frame_stack
from train.policies import load_agent


def record_episodes(env, nets, params, keys, max_steps: int,
                    jit_options: dict | None = None) -> list[dict]:
    """Deterministic episodes from `keys` with per-step frame, pose and (GoT/ViT) readout
    attention over the patches (head mean of the last block); one dict per episode."""
    ch = env.config.channels
    attentive = encoders.get(nets.config.encoder).readout_token(nets.config)

    def policy(state, t):
        if not attentive:
            return nets.deterministic_action(params, state.obs), jnp.zeros((keys.shape[0], 0))
        latent, attention = nets.encode(params, state.obs, return_attention=True)
        mean, _ = nets.actor(params, latent)
        return jnp.tanh(mean), attention[-1][:, :, 0, 1:].mean(axis=1)

    def record(state, attention):
        return {"frame": frame_stack.newest(state.obs["image"], ch), "pose": state.info["pose"],
                "goal": state.obs["goal"], "attention": attention}

    run = jax.jit(lambda k: run_episodes(env, k, max_steps, policy, record), **(jit_options or {}))
    out = jax.tree_util.tree_map(np.asarray, run(keys))
    episodes = []
    for e in range(keys.shape[0]):
        n = int(out["steps"][e])
        episodes.append({"frames": out["frame"][:n, e], "poses": out["pose"][:n, e],
                         "goal_state": out["goal"][:n, e], "goal_xy": out["goal_xy"][e],
                         "attention": out["attention"][:n, e] if attentive else None,
                         "outcome": int(out["outcome"][e]), "return": float(out["return"][e])})
    return episodes


OUTCOMES = {0: "unfinished", 1: "goal reached", 2: "collision", 3: "time-out"}


def draw_episodes(world, episodes: list[dict], grid: tuple[int, int], dt: float,
                  progress: bool = True) -> list[np.ndarray]:
    """RGB frames (uint8 (H, W, 3)) of `episodes` (from `record_episodes`)."""
    # start-up: matplotlib only when plotting
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    xmin, ymin, xmax, ymax = world.bounds
    base_map = np.asarray(top_down_map(world, [], 360, numbers=False))
    fig = Figure(figsize=(8.4, 3.6), dpi=100, layout="constrained")
    canvas = FigureCanvasAgg(fig)
    cam_ax, map_ax = fig.subplots(1, 2, gridspec_kw={"width_ratios": [1.25, 1]})
    frames = []
    total = sum(len(ep["frames"]) for ep in episodes)
    bar = tqdm(total=total, unit="frame", desc="drawing", disable=not progress)
    for i, ep in enumerate(episodes):
        cam_ax.clear()
        map_ax.clear()
        first = ep["frames"][0]
        image = np.repeat(first, 3, axis=-1) if first.shape[-1] == 1 else first
        h, w = image.shape[:2]
        cam = cam_ax.imshow(image, interpolation="nearest")
        heat = None
        if ep["attention"] is not None:
            heat = cam_ax.imshow(np.zeros(grid), cmap="jet", alpha=0.45, vmin=0.0, vmax=1.0,
                                 interpolation="nearest", extent=(-0.5, w - 0.5, h - 0.5, -0.5))
        cam_ax.set_xticks([])
        cam_ax.set_yticks([])
        map_ax.imshow(base_map, extent=(xmin, xmax, ymin, ymax))
        gx, gy = ep["goal_xy"]
        map_ax.plot([gx], [gy], marker="*", ms=14, color="gold", mec="k")
        path, = map_ax.plot([], [], color="tab:blue", lw=1.8)
        robot, = map_ax.plot([], [], marker="o", ms=7, color="tab:red", mec="k")
        heading, = map_ax.plot([], [], color="tab:red", lw=2)
        map_ax.set_xticks([])
        map_ax.set_yticks([])
        poses = ep["poses"]
        for t in range(len(ep["frames"])):
            frame = ep["frames"][t]
            cam.set_data(np.repeat(frame, 3, axis=-1) if frame.shape[-1] == 1 else frame)
            if heat is not None:
                a = ep["attention"][t]
                heat.set_data((a / max(float(a.max()), 1e-12)).reshape(grid))
            x, y, yaw = poses[t]
            path.set_data(poses[:t + 1, 0], poses[:t + 1, 1])
            robot.set_data([x], [y])
            heading.set_data([x, x + 0.6 * math.cos(yaw)], [y, y + 0.6 * math.sin(yaw)])
            d_hat, dphi_hat = ep["goal_state"][t]
            cam_ax.set_title(f"camera{' + goal-token attention' if heat is not None else ''}  "
                             f"goal d={d_hat * 15:.1f} m, Δφ={math.degrees(dphi_hat * math.pi):+.0f}°",
                             fontsize=8)
            last = t == len(ep["frames"]) - 1
            map_ax.set_title(f"episode {i + 1}/{len(episodes)}, t = {t * dt:.1f} s"
                             + (f": {OUTCOMES[ep['outcome']]}" if last else ""), fontsize=9)
            canvas.draw()
            frames.append(np.asarray(canvas.buffer_rgba())[..., :3].copy())
            bar.update(1)
    bar.close()
    return frames


def episode_frames(run_dir, world: str | None = None, episodes: int = 4, agent: int = 0,
                   progress: bool = True) -> list[np.ndarray]:
    """Frames of `episodes` evaluation episodes of agent `agent` of a run's newest checkpoint."""
    if not (isinstance(episodes, int) and episodes >= 1):
        raise GTRLError(f"episodes must be an integer >= 1, got {episodes!r}")
    params, cfg, _ = load_agent(run_dir, None, agent)
    world = world or cfg.world
    env = make_env(world, cfg.env)
    nets = make_networks(cfg.model, cfg.image_shape)
    keys = protocol.evaluation_keys(world, 1, episodes).reshape(-1, 2)
    recorded = record_episodes(env, nets, params, keys, cfg.env.max_steps,
                               fast_compile_options(cfg.fast_compile))
    return draw_episodes(env.world, recorded, cfg.model.grid, cfg.env.dt, progress)


def check_video_path(path) -> pathlib.Path:
    """GTRLError unless a video can be written at `path`: a .gif or .mp4 name in an existing
    folder, and for .mp4 the imageio-ffmpeg package. Cheap: callers check before rendering."""
    path = pathlib.Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".gif", ".mp4"):
        raise GTRLError(f"video file must end in .gif or .mp4, got {path.name!r}")
    if not path.parent.is_dir():
        raise GTRLError(f"output folder {path.parent} does not exist; create it first")
    if suffix == ".mp4":
        try:
            import imageio_ffmpeg  # noqa: F401  # optional: the video extra
        except ImportError:
            raise GTRLError("writing .mp4 needs the imageio-ffmpeg package (pip install "
                            "'gtrl-jax[video]'); or write a .gif") from None
    return path


def write_video(frames: list[np.ndarray], path, fps: float = 5.0) -> pathlib.Path:
    """Write frames as a GIF or MP4 (by the suffix), atomically: a temp file, then rename."""
    path = check_video_path(path)
    suffix = path.suffix.lower()
    if not frames:
        raise GTRLError("no frames to write")
    tmp = path.with_name(f".tmp-{os.getpid()}-{path.name}")
    try:
        if suffix == ".gif":
            iio.imwrite(tmp, np.stack(frames), extension=".gif", duration=1000.0 / fps, loop=0)
        else:
            iio.imwrite(tmp, np.stack(frames), extension=".mp4", fps=fps, codec="libx264",
                        macro_block_size=1)
        os.chmod(tmp, umask_mode())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path
