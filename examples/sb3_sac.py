"""Train Stable-Baselines3's SAC on the navigation world through the Gymnasium adapter.

    pip install -e '.[sb3]'
    python examples/sb3_sac.py --steps 5000 --out runs/sb3_sac
    python examples/sb3_sac.py --world lab --envs 8 --steps 50000 --width 80 --height 60

The envs are one NavSB3VecEnv (envs/sb3.py: every env stepped by one jitted JAX step), wrapped
in VecMonitor for episode returns and lengths; SAC's default "MultiInputPolicy" puts SB3's
NatureCNN on the stacked camera frames and an MLP on the goal. The console log shows
rollout/success_rate (from info["is_success"]); an EvalCallback evaluates every --eval-every
steps on --eval-episodes episodes, keeps the best model in OUT/best/best_model.zip and its
history in OUT/evaluations.npz; the final model is OUT/sac.zip, and a last evaluation prints
its success rate.

NatureCNN needs a camera of at least 36 px a side; --small-extractor uses
envs.sb3.SmallImageExtractor instead, which takes any camera (e.g. --width 32 --height 24).
The replay buffer holds observations twice (obs and next_obs): --buffer 10000 at 64x48 with 4
RGB frames is about 0.75 GB.
"""
from __future__ import annotations

import argparse
import pathlib
import sys


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter,
                                 allow_abbrev=False)
    ap.add_argument("--world", default="open_room", help="world name or JSON path (default: open_room)")
    ap.add_argument("--steps", type=int, default=5000, help="environment steps to train, all envs together")
    ap.add_argument("--envs", type=int, default=4, help="envs stepped together (one batched JAX step)")
    ap.add_argument("--width", type=int, default=64, help="camera width, px")
    ap.add_argument("--height", type=int, default=48, help="camera height, px")
    ap.add_argument("--max-episode-steps", type=int, default=100, help="episode length before a time-out")
    ap.add_argument("--buffer", type=int, default=10_000, help="replay buffer size, transitions")
    ap.add_argument("--learning-starts", type=int, default=500, help="random steps before learning")
    ap.add_argument("--batch-size", type=int, default=128)
    ap.add_argument("--eval-every", type=int, default=1000, help="evaluate every this many steps")
    ap.add_argument("--eval-episodes", type=int, default=16)
    ap.add_argument("--small-extractor", action="store_true",
                    help="envs.sb3.SmallImageExtractor instead of NatureCNN (cameras under 36 px a side)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--device", default="auto", help="torch device for SAC (auto: CUDA if there is one)")
    ap.add_argument("--out", type=pathlib.Path, default=pathlib.Path("runs/sb3_sac"))
    args = ap.parse_args(argv)
    for name in ("steps", "envs", "width", "height", "max_episode_steps", "buffer", "batch_size",
                 "eval_every", "eval_episodes"):
        if getattr(args, name) < 1:
            ap.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if min(args.width, args.height) < 36 and not args.small_extractor:
        ap.error(f"a {args.width}x{args.height} camera is too small for SB3's default NatureCNN "
                 "(36 px a side): use --width/--height >= 36 or --small-extractor")

    try:
        from stable_baselines3 import SAC
        from stable_baselines3.common.callbacks import EvalCallback
        from stable_baselines3.common.evaluation import evaluate_policy
        from stable_baselines3.common.vec_env import VecMonitor, VecTransposeImage
    except ImportError:
        print("error: this example needs Stable-Baselines3: pip install -e '.[sb3]'", file=sys.stderr)
        return 2
    from envs.sb3 import NavSB3VecEnv, SmallImageExtractor
    from gtrl_common.errors import GTRLError

    env_kwargs = dict(image_width=args.width, image_height=args.height, max_episode_steps=args.max_episode_steps)
    policy_kwargs = {}
    if args.small_extractor:
        import warnings
        from envs.gym import SmallImageWarning
        warnings.filterwarnings("ignore", category=SmallImageWarning)   # the extractor takes any size
        policy_kwargs["features_extractor_class"] = SmallImageExtractor
    try:
        venv = VecMonitor(NavSB3VecEnv(args.envs, args.world, **env_kwargs))
        # SB3 wraps the training env in VecTransposeImage (channel-first images); the eval env alike
        eval_env = VecTransposeImage(VecMonitor(NavSB3VecEnv(min(args.envs, args.eval_episodes), args.world,
                                                             seed=args.seed + 10_000, **env_kwargs)))
    except GTRLError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2

    args.out.mkdir(parents=True, exist_ok=True)
    callback = EvalCallback(eval_env, n_eval_episodes=args.eval_episodes,
                            eval_freq=max(1, args.eval_every // args.envs),
                            best_model_save_path=str(args.out / "best"), log_path=str(args.out), verbose=1)
    model = SAC("MultiInputPolicy", venv, buffer_size=args.buffer, learning_starts=args.learning_starts,
                batch_size=args.batch_size, policy_kwargs=policy_kwargs, seed=args.seed, device=args.device,
                verbose=1)
    print(f"SAC on {args.world}: {args.envs} envs, camera {args.width}x{args.height}, "
          f"{args.steps} steps (the first one compiles the JAX env)", flush=True)
    model.learn(args.steps, callback=callback, log_interval=10)
    model.save(args.out / "sac.zip")

    successes = []

    def record(local_vars, _globals):
        if local_vars["done"]:
            successes.append(bool(local_vars["info"].get("is_success", False)))

    returns, _ = evaluate_policy(model, eval_env, n_eval_episodes=args.eval_episodes, deterministic=True,
                                 return_episode_rewards=True, callback=record)
    print(f"final policy: success {sum(successes)}/{len(successes)} = {sum(successes) / len(successes):.1%}, "
          f"mean return {sum(returns) / len(returns):.1f} over {len(returns)} episodes; "
          f"saved {args.out / 'sac.zip'}, best {args.out / 'best' / 'best_model.zip'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
