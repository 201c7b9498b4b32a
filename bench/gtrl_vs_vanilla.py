"""GTRL (imitation pre-training + SAC from it) vs vanilla GoT-SAC on one GPU, in one call.

Phases (each timed; a phase that would start after --budget-s is skipped and noted):
  expert    the scripted expert's own success on the world's fixed evaluation set
  collect   --episodes expert demonstrations (gtrl collect)
  pretrain  GoT encoder + actor on them (gtrl pretrain), loss curve
  bc        the pre-trained (BC) policy on its own: success on the fixed evaluation set
  gtrl      `gtrl train --init pretrain/policy.npz`, --seeds seeds (paper preset, --total-steps)
  vanilla   the same without --init (the paper's vanilla GoT-SAC)
  final     both runs' final checkpoints on the fixed evaluation set (mean over agents)
Writes OUT/results.json and OUT/learning_curves.png (success rate and return vs env steps, mean
± std over seeds), plus the demos/, pretrain/, runs/ folders.

    python bench/gtrl_vs_vanilla.py --out /tmp/gvv --total-steps 20000        # ~9 min on an H100
    python bench/gtrl_vs_vanilla.py --out /tmp/gvv --total-steps 100000 --budget-s 100000
"""
from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import math
import pathlib
import sys
import time


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True)
    p.add_argument("--preset", default="paper", help="training preset (smoke: a CPU check of the script)")
    p.add_argument("--world", default=None, help="world (default: the preset's)")
    p.add_argument("--episodes", type=int, default=200, help="demonstration episodes (paper: 200)")
    p.add_argument("--noise", type=float, default=0.0, help="DART noise of the collection")
    p.add_argument("--pretrain-epochs", type=int, default=40)
    p.add_argument("--patience", type=int, default=5)
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--total-steps", type=int, default=20_000, help="env steps per agent (paper: 100000)")
    p.add_argument("--chunk-steps", type=int, default=None,
                   help="env steps per chunk (default: the preset's, a multiple of its num_envs)")
    p.add_argument("--eval-seeds", type=int, default=20)
    p.add_argument("--eval-episodes", type=int, default=50)
    p.add_argument("--budget-s", type=float, default=520.0, help="skip phases starting after this")
    args = p.parse_args()

    import jax

    from envs.expert import Expert
    from envs.nav_env import make_env
    from eval.evaluate import evaluate_expert, evaluate_imitation, evaluate_run
    from train import demonstrations
    from train import pretrain as pt
    from train import train_config as tc
    from train.demonstrations import collect
    from train.run import train

    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    res = {"device": str(jax.devices()[0].device_kind), "args": vars(args), "phases": {}, "skipped": []}

    def phase(name, fn):
        if time.perf_counter() - t_start > args.budget_s:
            res["skipped"].append(name)
            print(f"[{name}] skipped (budget)", flush=True)
            return None
        t0 = time.perf_counter()
        value = fn()
        res["phases"][name] = round(time.perf_counter() - t0, 1)
        print(f"[{name}] {res['phases'][name]} s: {short(value)}", flush=True)
        _write(out / "results.json", res)
        return value

    args.world = args.world or tc.preset(args.preset).world
    overrides = {"world": args.world, "seeds": args.seeds, "total_steps": args.total_steps,
                 "progress": False}
    if args.chunk_steps is not None:
        overrides["chunk_steps"] = args.chunk_steps
    base = tc.build(tc.preset(args.preset), overrides)
    env = make_env(args.world, base.env)
    expert = Expert(env)
    print(f"gtrl_vs_vanilla on {res['device']}: {args.preset} preset, world {args.world}", flush=True)
    es, ep = args.eval_seeds, args.eval_episodes

    r = phase("expert", lambda: evaluate_expert(env, expert, args.world, es, ep)["summary"])
    res["expert"] = r

    def do_collect():
        frames, goal, action, start, stats = collect(env, expert, args.world, args.episodes,
                                                     seed=0, noise=args.noise, batch=100)
        demonstrations.save(out / "demos", frames, goal, action, start,
                            {"world": args.world, "seed": 0, "count": args.episodes,
                             "noise": args.noise, "env": dataclasses.asdict(base.env),
                             "collection": stats})
        return {"steps": int(len(frames)), **stats}
    res["collect"] = phase("collect", do_collect)

    def do_pretrain():
        d = demonstrations.load(out / "demos")
        cfg = pt.PretrainConfig(epochs=args.pretrain_epochs, patience=args.patience)
        s = pt.pretrain(d, base.model, cfg, out / "pretrain", kind="got")
        return {k: s[k] for k in ("best_val_rmse", "untrained_val_rmse", "best_epoch", "epochs_run")}
    res["pretrain"] = phase("pretrain", do_pretrain)
    policy = out / "pretrain" / "policy.npz"

    res["bc"] = phase("bc", lambda: evaluate_imitation(policy, args.world, base.env, es, ep)
                      ["summary"] if policy.is_file() else None)
    runs = {"gtrl": out / "runs" / "gtrl", "vanilla": out / "runs" / "vanilla"}
    # As `gtrl train --init`: the hot-start defaults (no random warm-up, critic warm-up, small α0).
    gtrl_cfg = tc.hot_start(base, {})
    res["gtrl_train"] = phase("gtrl", lambda: train(gtrl_cfg, runs["gtrl"], init_path=policy,
                                                    preset=args.preset)
                              if policy.is_file() else None)
    res["vanilla_train"] = phase("vanilla", lambda: train(base, runs["vanilla"], preset=args.preset))

    def do_final():
        final = {}
        for name, run_dir in runs.items():
            if (run_dir / "checkpoints").is_dir():
                ev = evaluate_run(run_dir, None, args.world, es, ep)["results"]
                final[name] = {"success_per_agent": [a["summary"]["success"]["mean"] for a in ev]}
        return final
    res["final"] = phase("final", do_final)
    res["curves"] = {name: _curve(run_dir / "metrics.csv") for name, run_dir in runs.items()}
    _plot(res["curves"], out / "learning_curves.png", res)
    res["total_s"] = round(time.perf_counter() - t_start, 1)
    _write(out / "results.json", res)
    print(json.dumps({k: res[k] for k in ("device", "expert", "pretrain", "bc", "final", "skipped",
                                          "total_s")}, default=str, indent=1))
    return 0


def short(v):
    s = json.dumps(v, default=str)
    return s if len(s) < 300 else s[:300] + "..."


def _write(path, obj):
    from eval import protocol
    protocol.write_json(path, json.loads(json.dumps(obj, default=str)))


def _curve(path: pathlib.Path) -> dict:
    if not path.is_file():
        return {}
    rows = list(csv.DictReader(open(path)))
    f = lambda k: [float(r[k]) if r[k] not in ("", "nan") else math.nan for r in rows]
    return {k: f(k) for k in ("env_steps", "success_rate", "success_rate_std", "return", "return_std")}


def _plot(curves: dict, path, res) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    for name, c in curves.items():
        if not c:
            continue
        x = np.asarray(c["env_steps"])
        for ax, key in zip(axes, ("success_rate", "return")):
            m, s = np.asarray(c[key]), np.asarray(c[key + "_std"])
            ax.plot(x, m, label="GTRL (pre-trained)" if name == "gtrl" else "vanilla GoT-SAC")
            ax.fill_between(x, m - s, m + s, alpha=0.2)
            ax.set_xlabel("env steps per agent")
            ax.set_ylabel(key.replace("_", " ") + " (training episodes)")
    axes[0].legend()
    fig.suptitle(f"{res['args']['world']}, {res['args']['seeds']} seeds, {res['device']}")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
