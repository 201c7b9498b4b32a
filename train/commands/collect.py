"""`gtrl collect`: scripted-expert demonstrations for imitation pre-training (DIL).

    gtrl collect --world lab --episodes 200 --out demos/            # the paper's 200 trajectories
    gtrl collect --world lab --episodes 200 --out demos/ --noise 0.2   # DART: noisy execution
    gtrl collect --world open_room --episodes 8 --out /tmp/d --env.image-width 16 --env.image-height 12

Episodes run `--batch` at a time (vmapped, one jit) with the privileged expert of envs/expert.py;
only successful episodes are kept (unless --keep-failed) until --episodes are stored. Each step
stores the newest frame, the goal state of the same observation and the expert's clean action
(see gtrl_jax/demos.py for the folder layout).
"""
from __future__ import annotations

import dataclasses
import time

from gtrl_jax import configs
from gtrl_jax.errors import GTRLError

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
    configs.add_arguments(parser, EnvConfig, prefix="env.")
    configs.add_arguments(parser, ExpertConfig, prefix="expert.")


def collect(env, expert, world_name: str, episodes: int, seed: int = 0, noise: float = 0.0,
            batch: int = 50, keep_failed: bool = False, max_attempts: int | None = None,
            jit_options: dict | None = None):
    """Run the expert until `episodes` are kept. Returns (frames, goal, action, episode_start, stats)."""
    import jax
    import numpy as np

    from envs.expert import rollout

    if not (isinstance(episodes, int) and episodes >= 1):
        raise GTRLError(f"--episodes must be an integer >= 1, got {episodes!r}")
    if not (isinstance(batch, int) and batch >= 1):
        raise GTRLError(f"--batch must be an integer >= 1, got {batch!r}")
    if not (noise >= 0 and np.isfinite(noise)):
        raise GTRLError(f"--noise must be >= 0, got {noise}")
    batch = min(batch, episodes)
    max_attempts = max_attempts or 4 * episodes + batch
    run = jax.jit(lambda k: rollout(env, expert, k, env.config.max_steps, noise, record=True),
                  **(jit_options or {}))
    base = jax.random.PRNGKey(seed)
    frames, goals, actions, lengths = [], [], [], []
    attempts, outcomes, i = 0, [], 0
    while len(lengths) < episodes:
        if attempts >= max_attempts:
            raise GTRLError(f"the expert kept only {len(lengths)} of {attempts} episodes in world "
                            f"{world_name!r} (outcomes: {np.bincount(outcomes, minlength=4)[1:]} "
                            f"success/collision/time-out); check the world or --expert.* settings")
        keys = jax.random.split(jax.random.fold_in(base, i), batch)
        out = jax.tree_util.tree_map(np.asarray, run(keys))
        i += 1
        attempts += batch
        outcomes += out["outcome"].tolist()
        for e in range(batch):
            if len(lengths) >= episodes:
                break
            if out["outcome"][e] != 1 and not keep_failed:
                continue
            n = int(out["steps"][e])
            if n == 0:
                continue
            frames.append(out["frame"][:n, e])
            goals.append(out["goal"][:n, e])
            actions.append(out["action"][:n, e])
            lengths.append(n)
    oc = np.bincount(np.asarray(outcomes), minlength=4)
    stats = {"attempts": attempts, "success": int(oc[1]), "collision": int(oc[2]),
             "timeout": int(oc[3] + oc[0]), "expert_success_rate": float(oc[1] / attempts)}
    start = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
    return (np.concatenate(frames), np.concatenate(goals), np.concatenate(actions), start, stats)


def run(args) -> int:
    from envs.env_config import EnvConfig
    from envs.expert import Expert, ExpertConfig
    from envs.nav_env import make_env
    from gtrl_jax import demos

    import pathlib
    out = pathlib.Path(args.out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise GTRLError(f"--out {out} already exists and is not empty; choose a new folder")
    if args.episodes < 1 or args.batch < 1 or not args.noise >= 0:
        raise GTRLError(f"--episodes and --batch must be >= 1 and --noise >= 0, got "
                        f"{args.episodes}, {args.batch}, {args.noise}")
    env_cfg = EnvConfig(**configs.overrides(args, EnvConfig, prefix="env."))
    expert_cfg = ExpertConfig(**configs.overrides(args, ExpertConfig, prefix="expert."))
    env = make_env(args.world, env_cfg)
    expert = Expert(env, expert_cfg)
    t0 = time.perf_counter()
    frames, goal, action, start, stats = collect(env, expert, args.world, args.episodes, args.seed,
                                                 args.noise, args.batch, args.keep_failed)
    manifest = {"world": args.world, "seed": args.seed, "count": args.episodes, "noise": args.noise,
                "keep_failed": bool(args.keep_failed), "env": dataclasses.asdict(env_cfg),
                "expert": dataclasses.asdict(expert_cfg), "collection": stats,
                "seconds": round(time.perf_counter() - t0, 2)}
    demos.save(out, frames, goal, action, start, manifest)
    print(f"gtrl collect: {out}: {len(start) - 1} episodes, {len(frames)} steps "
          f"(expert success {stats['success']}/{stats['attempts']}) in {manifest['seconds']} s")
    return 0
