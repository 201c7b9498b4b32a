"""GTRL's hot start: how much of the imitation policy's success survives the first SAC chunk.

SAC from a pre-trained actor (`gtrl train --init`) can throw the pre-training away at once: an
untrained log-std head and α = 1 make the first actions nearly random, and the actor follows
a critic that has not learned yet. This script pre-trains once (expert demonstrations on the
world, the preset's model) and trains GTRL in several variants from it, same seeds:

  baseline   the log-std head untrained (pre-training without fit_log_std), α0 = 1, no warm-up
  logstd     + the log-std head fitted to the imitation policy's validation RMSE
  delay      + the critic warmed up for --delay updates before the actor, α and (shared layout)
             the encoder move
  alpha      + α0 = --alpha (the entropy bonus starts small)
  bc         + a behaviour term in the actor loss (TD3+BC's, w = 0.4) fading over --bc-decay updates
  default    what `gtrl train --init` does now (train_config.HOT_START)

and reports per variant the training success of the first chunk and of every chunk (stochastic
policy, mean over seeds), against the imitation policy's own success on the fixed evaluation
set (deterministic). Writes OUT/results.json and OUT/hot_start.png.

    python bench/hot_start.py --out /tmp/hs --preset demo --world lab --seeds 3
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import sys
import time


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True)
    p.add_argument("--preset", default="demo")
    p.add_argument("--world", default="lab")
    p.add_argument("--episodes", type=int, default=200, help="demonstration episodes")
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--total-steps", type=int, default=10_240)
    p.add_argument("--delay", type=int, default=500, help="critic warm-up updates (delay variant)")
    p.add_argument("--alpha", type=float, default=0.05, help="initial alpha (alpha variant)")
    p.add_argument("--bc-decay", type=int, default=2000, help="updates the behaviour term fades over")
    p.add_argument("--variants", default="baseline,logstd,delay,alpha,bc,default")
    p.add_argument("--eval-seeds", type=int, default=10)
    p.add_argument("--eval-episodes", type=int, default=20)
    args = p.parse_args(argv)

    import jax

    from envs.expert import Expert
    from envs.nav_env import make_env
    from eval.evaluate import evaluate_imitation
    from train import demonstrations
    from train import pretrain as pt
    from train import train_config as tc
    from train.train_config import HOT_START
    from train.run import train
    from train.run_log import read_csv

    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    base = tc.build(tc.preset(args.preset), {"world": args.world, "seeds": args.seeds,
                                              "total_steps": args.total_steps, "progress": False,
                                              "random_steps": 0})
    env = make_env(args.world, base.env)
    res = {"device": str(jax.devices()[0].device_kind), "args": vars(args), "variants": {}}
    t0 = time.perf_counter()
    if not (out / "demos" / "manifest.json").is_file():
        frames, goal, action, start, stats = demonstrations.collect(
            env, Expert(env), args.world, args.episodes, seed=0, batch=100)
        demonstrations.save(out / "demos", frames, goal, action, start,
                            {"world": args.world, "env": dataclasses.asdict(base.env),
                             "collection": stats})
    demos = demonstrations.load(out / "demos")
    policies = {}
    for fit in (False, True):
        folder = out / f"pretrain_{'fit' if fit else 'plain'}"
        if not (folder / "policy.npz").is_file():
            pt.pretrain(demos, base.model, pt.PretrainConfig(epochs=40, patience=5, fit_log_std=fit),
                        folder, kind="got", log=lambda *_: None)
        policies[fit] = folder / "policy.npz"
    bc = evaluate_imitation(policies[True], args.world, base.env, args.eval_seeds,
                            args.eval_episodes)["summary"]["success"]["mean"]
    res["bc_success"] = bc
    print(f"imitation policy alone: success {bc:.3f} (deterministic, fixed set)", flush=True)
    settings = {
        "baseline": (False, {}),
        "logstd": (True, {}),
        "delay": (True, {"sac.actor_delay": args.delay}),
        "alpha": (True, {"sac.actor_delay": args.delay, "sac.init_alpha": args.alpha}),
        "bc": (True, {"sac.actor_delay": args.delay, "sac.init_alpha": args.alpha,
                      "sac.bc_weight": 0.4, "sac.bc_decay": args.bc_decay}),
        "default": (True, dict(HOT_START)),
    }
    for name in args.variants.split(","):
        fit, overrides = settings[name]
        run_dir = out / "runs" / name
        cfg = tc.build(base, overrides)
        if not (run_dir / "metrics.csv").is_file():
            train(cfg, run_dir, init_path=policies[fit], preset=args.preset)
        rows = read_csv(run_dir / "metrics.csv")
        curve = [r["success_rate"] for r in rows]
        res["variants"][name] = {"overrides": overrides, "fit_log_std": fit,
                                 "success_per_chunk": curve, "first_chunk": curve[0],
                                 "first_chunk_vs_bc": curve[0] / bc if bc else None,
                                 "last_chunk": curve[-1],
                                 "env_steps": [r["env_steps"] for r in rows]}
        print(f"{name:>9}: first chunk {curve[0]:.3f} ({curve[0] / max(bc, 1e-9):.0%} of the "
              f"imitation policy), per chunk {[round(c, 2) for c in curve]}", flush=True)
        (out / "results.json").write_text(json.dumps(res, indent=1))
    res["wall_s"] = round(time.perf_counter() - t0, 1)
    (out / "results.json").write_text(json.dumps(res, indent=1))
    _plot(res, out / "hot_start.png")
    return 0


def _plot(res, path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 3.6))
    for name, v in res["variants"].items():
        ax.plot(v["env_steps"], v["success_per_chunk"], marker="o", label=name)
    ax.axhline(res["bc_success"], color="k", ls="--", lw=1, label="imitation policy (det.)")
    ax.set_xlabel("env steps per agent")
    ax.set_ylabel("training success (stochastic)")
    ax.set_title(f"GTRL hot start, {res['args']['world']}, {res['args']['seeds']} seeds")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
