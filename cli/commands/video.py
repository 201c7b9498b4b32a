"""`gtrl video`: episodes of a trained agent as a GIF or MP4.

    gtrl video --run runs/paper --out ep.gif                       # 4 lab evaluation episodes
    gtrl video --run runs/paper --world office --episodes 2 --out office.mp4

Per frame: the camera view with the goal-token (GoT) or class-token (ViT) attention over the
patches, and a top-down map with the robot, its path and the goal (eval/video.py). The
episodes are the first of the world's fixed evaluation set, driven by the deterministic policy.
"""
from __future__ import annotations

import pathlib

from gtrl_common.errors import GTRLError

NAME = "video"
HELP = "Write evaluation episodes of a trained agent as a GIF/MP4 (camera + attention + map)"


def add_arguments(parser) -> None:
    parser.add_argument("--run", required=True, help="run folder written by `gtrl train`")
    parser.add_argument("--out", required=True, help="output file: .gif, or .mp4 (needs imageio-ffmpeg)")
    parser.add_argument("--world", default=None, help="world (default: the run's training world)")
    parser.add_argument("--episodes", type=int, default=4, help="evaluation episodes to show")
    parser.add_argument("--agent", type=int, default=0, help="which agent of a multi-seed run")
    parser.add_argument("--fps", type=float, default=5.0,
                        help="frames per second (5 = real time at the env's 0.2 s control period)")


def run(args) -> int:
    from eval.video import check_video_path, episode_frames, write_video

    out = pathlib.Path(args.out)
    if out.suffix.lower() not in (".gif", ".mp4"):
        raise GTRLError(f"--out {out} must end in .gif or .mp4")
    if args.episodes < 1 or not args.fps > 0:
        raise GTRLError("--episodes must be >= 1 and --fps > 0")
    if not pathlib.Path(args.run).is_dir():
        raise GTRLError(f"--run {args.run} is not a folder")
    try:                    # before the episodes are run and drawn, not after
        check_video_path(out)
    except GTRLError as e:
        raise GTRLError(f"--out {out}: {e}") from None
    frames = episode_frames(args.run, args.world, args.episodes, args.agent)
    write_video(frames, out, args.fps)
    print(f"gtrl video: wrote {out} ({len(frames)} frames, {args.episodes} episode(s))")
    return 0
