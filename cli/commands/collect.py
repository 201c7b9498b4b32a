"""`gtrl collect`: scripted-expert demonstrations for imitation pre-training (DIL).

    gtrl collect --world lab --episodes 200 --out demos/            # the paper's 200 trajectories
    gtrl collect --world lab --episodes 200 --out demos/ --noise 0.2   # DART: noisy execution
    gtrl collect --world open_room --episodes 8 --out /tmp/d --env.image-width 16 --env.image-height 12

Episodes run `--batch` at a time (vmapped, one jit) with the privileged expert of envs/expert.py;
only successful episodes are kept (unless --keep-failed) until --episodes are stored. Each step
stores the newest frame, the goal state of the same observation and the expert's clean action
(see train/demonstrations.py for the folder layout).
"""
from __future__ import annotations

import dataclasses
import time

from gtrl_common import dataclass_flags
from gtrl_common.errors import GTRLError

NAME = "collect"
HELP = "Collect scripted-expert demonstrations (image frames, goal states, expert actions)"


def add_arguments(parser) -> None:
    from envs.env_config import EnvConfig
    from envs.expert import ExpertConfig

    parser.add_argument("--world", default="lab", help="world: lab, office, open_room, procedural:SEED or a JSON path")
    parser.add_argument("--episodes", type=int, default=200, help="episodes to store (paper: 200)")
    parser.add_argument("--out", required=True, help="dataset folder to create (must be new or empty)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the start/goal draws and noise")
    parser.add_argument("--noise", type=float, default=0.0,
                        help="DART: std of Gaussian noise on the EXECUTED action (labels stay clean)")
    parser.add_argument("--batch", type=int, default=50, help="episodes run in parallel per jit call")
    parser.add_argument("--keep-failed", action="store_true",
                        help="also store episodes that collided or timed out")
    dataclass_flags.add_arguments(parser, EnvConfig, prefix="env.")
    dataclass_flags.add_arguments(parser, ExpertConfig, prefix="expert.")


def run(args) -> int:
    from envs.env_config import EnvConfig
    from envs.expert import Expert, ExpertConfig
    from envs.nav_env import make_env
    from train import demonstrations

    import pathlib
    from gtrl_common.folders import check_new_folder
    out = check_new_folder(args.out, f"--out {args.out}")
    if args.episodes < 1 or args.batch < 1 or not args.noise >= 0:
        raise GTRLError(f"--episodes and --batch must be >= 1 and --noise >= 0, got "
                        f"{args.episodes}, {args.batch}, {args.noise}")
    env_cfg = dataclass_flags.replace(EnvConfig(),
                                      **dataclass_flags.overrides(args, EnvConfig, prefix="env."))
    expert_cfg = ExpertConfig(**dataclass_flags.overrides(args, ExpertConfig, prefix="expert."))
    env = make_env(args.world, env_cfg)
    expert = Expert(env, expert_cfg)
    t0 = time.perf_counter()
    frames, goal, action, start, stats = demonstrations.collect(
        env, expert, args.world, args.episodes, args.seed, args.noise, args.batch,
        args.keep_failed)
    manifest = {"world": args.world, "seed": args.seed, "count": args.episodes, "noise": args.noise,
                "keep_failed": bool(args.keep_failed), "env": dataclasses.asdict(env_cfg),
                "expert": dataclasses.asdict(expert_cfg), "collection": stats,
                "seconds": round(time.perf_counter() - t0, 2)}
    demonstrations.save(out, frames, goal, action, start, manifest)
    print(f"gtrl collect: {out}: {len(start) - 1} episodes, {len(frames)} steps "
          f"(expert success {stats['success']}/{stats['attempts']}) in {manifest['seconds']} s")
    return 0
