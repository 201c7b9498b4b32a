"""Wall time and env steps until a training preset's policy reaches a success rate on the
fixed evaluation set (issue: the `fast` preset to 90 % on the lab in <= 5 min of one GPU).

The clock starts before anything is built, so compilation (and with --gtrl the expert's
demonstrations and the pre-training) count. After every --eval-every chunks the current
policy of each agent (deterministic, as `gtrl eval`) plays the world's fixed evaluation set
(--eval-seeds x --eval-episodes, the protocol of eval/protocol.py); the run stops at the first
evaluation whose success, mean over agents, reaches --target, or at --max-minutes. Evaluation
time is reported apart: `train_wall_s` excludes it, `wall_s` includes it. With --sweep
(`gtrl train --sweep`: hyper-parameter combinations as agents of one program; --seeds a
multiple of the combinations) the success is averaged per combination, the run stops when the
first combination reaches --target, and `reached_by` names it.

    python bench/time_to_success.py --preset fast --out bench/time_to_success.json
    python bench/time_to_success.py --preset fast --gtrl --out /tmp/tts_gtrl.json   # GTRL-fast
    python bench/time_to_success.py --preset smoke --target 0.5 --max-minutes 1     # CPU check
    python bench/time_to_success.py --preset fast --seeds 4 --sweep actor_lr=1e-3,3e-4 \
        critic_lr=1e-3,3e-4                     # four learning-rate settings in one program
"""
from __future__ import annotations

import argparse
import json
import pathlib
import sys
import tempfile
import time

_now = time.perf_counter


def _pretrained(cfg, world: str, episodes: int, epochs: int, folder: pathlib.Path) -> dict:
    """Expert demonstrations + GoT pre-training (as `gtrl collect` / `gtrl pretrain`): the path
    of the policy file and what each phase took."""
    import dataclasses

    from envs.expert import Expert
    from envs.nav_env import make_env
    from train import demonstrations
    from train import pretrain as pt
    from train.demonstrations import collect

    t0 = _now()
    env = make_env(world, cfg.env)
    frames, goal, action, start, stats = collect(env, Expert(env), world, episodes, seed=0,
                                                 batch=min(episodes, 100))
    demonstrations.save(folder / "demos", frames, goal, action, start,
                        {"world": world, "seed": 0, "count": episodes, "noise": 0.0,
                         "env": dataclasses.asdict(cfg.env), "collection": stats})
    collect_s = _now() - t0
    t0 = _now()
    summary = pt.pretrain(demonstrations.load(folder / "demos"), cfg.model,
                          pt.PretrainConfig(epochs=epochs), folder / "pretrain", kind="got")
    return {"policy": folder / "pretrain" / "policy.npz", "collect_s": collect_s,
            "pretrain_s": _now() - t0, "demo_steps": int(len(frames)),
            "best_val_rmse": summary["best_val_rmse"]}


def run(args) -> dict:
    import jax
    import numpy as np

    from envs.nav_env import make_env
    from eval import protocol
    from gtrl_jax.compile_options import fast_compile_options
    from train import loop
    from train import policies
    from train import run_log
    from train import train_config as tc
    from profile_train import parse_overrides

    t_start = _now()
    o = parse_overrides(args.set)
    train_kw = {"seeds": args.seeds, "progress": False, **o["train"]}
    if args.sweep:
        train_kw["sweep"] = tuple(args.sweep)
    if args.world:
        train_kw["world"] = args.world
    cfg = tc.build(tc.preset(args.preset), train_kw, o["env"], o["model"])
    if args.gtrl:                     # as `gtrl train --init`: the hot-start defaults
        cfg = tc.hot_start(cfg, o["train"])
    dev = jax.devices()[0]
    report = {"device": f"{dev.platform}:{getattr(dev, 'device_kind', '')}", "jax": jax.__version__,
              "args": vars(args), "config": cfg.to_dict(), "rows": [], "reached": False}
    init_params, tmp = None, None
    prog = loop.get_program(cfg)
    if args.gtrl:
        tmp = tempfile.TemporaryDirectory(prefix="tts_")
        pre = _pretrained(cfg, cfg.world, args.episodes, args.pretrain_epochs, pathlib.Path(tmp.name))
        report["pretraining"] = {k: v for k, v in pre.items() if k != "policy"}
        template = jax.eval_shape(prog.nets.init, jax.random.PRNGKey(0))
        init_params = policies.load_pretrained(pre["policy"], cfg.model, cfg.env, template)
    state = prog.init(init_params)
    env = make_env(cfg.world, cfg.env)
    jit = fast_compile_options(cfg.fast_compile)
    eval_s, deadline = 0.0, t_start + 60.0 * args.max_minutes
    for chunk in range(cfg.num_chunks):
        t_chunk = _now()
        state, m = prog.run_chunk(state)
        jax.block_until_ready(state.env_steps)
        if chunk == 0:
            report["first_chunk_s"] = _now() - t_chunk      # compile + one chunk
        last = chunk == cfg.num_chunks - 1 or _now() > deadline
        if (chunk + 1) % args.eval_every and not last:
            continue
        t_eval = _now()
        params = state.agent.params
        success = []
        for a in range(cfg.seeds):
            p = jax.tree_util.tree_map(lambda x: x[a], params)
            res = protocol.evaluate(env, prog.nets, p, cfg.world, cfg.env.max_steps, cfg.env.dt,
                                    args.eval_seeds, args.eval_episodes, jit)
            success.append(res["summary"]["success"]["mean"])
        eval_s += _now() - t_eval
        with np.errstate(invalid="ignore", divide="ignore"):
            train_success = float(np.nanmean(np.asarray(m["success"]) /
                                             np.maximum(np.asarray(m["episodes"]), 1)))
        row = {"chunk": chunk, "env_steps_per_agent": (chunk + 1) * cfg.chunk_steps,
               "wall_s": _now() - t_start, "train_wall_s": _now() - t_start - eval_s,
               "eval_success": float(np.mean(success)), "eval_success_per_agent": success,
               "train_success": train_success}
        groups = {label: float(np.mean([success[a] for a in agents]))
                  for label, agents in run_log.sweep_groups(cfg)}
        if cfg.sweep:
            row["eval_success_per_combination"] = groups
        best = max(groups, key=groups.get)
        report["rows"].append(row)
        print(f"chunk {chunk}: {row['env_steps_per_agent']} env steps/agent, "
              f"{row['train_wall_s']:.1f} s training ({row['wall_s']:.1f} s with evaluations), "
              f"eval success {row['eval_success']:.3f}"
              + (f" (best: {best} {groups[best]:.3f})" if cfg.sweep else ""), flush=True)
        _write(args.out, report)
        if groups[best] >= args.target:
            report["reached"] = True
            report["reached_by"] = best
            break
        if _now() > deadline:
            report["stopped"] = f"--max-minutes {args.max_minutes}"
            break
    report["eval_s"] = eval_s
    report["total_s"] = _now() - t_start
    if tmp is not None:
        tmp.cleanup()
    _write(args.out, report)
    return report


def _write(path, report) -> None:
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(report, indent=1, default=str))
    tmp.replace(path)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", default="fast", help="training preset (fast, paper, demo, smoke)")
    p.add_argument("--world", default=None, help="world (default: the preset's)")
    p.add_argument("--seeds", type=int, default=1, help="vmapped agents (success: their mean)")
    p.add_argument("--target", type=float, default=0.9, help="evaluation success to reach")
    p.add_argument("--eval-every", type=int, default=1, help="chunks between evaluations")
    p.add_argument("--eval-seeds", type=int, default=20)
    p.add_argument("--eval-episodes", type=int, default=50)
    p.add_argument("--max-minutes", type=float, default=8.0, help="stop after this much wall time")
    p.add_argument("--gtrl", action="store_true",
                   help="collect expert demonstrations and pre-train first (counted), then "
                        "train from them with the --init hot start")
    p.add_argument("--episodes", type=int, default=200, help="demonstrations with --gtrl")
    p.add_argument("--pretrain-epochs", type=int, default=40)
    p.add_argument("--sweep", nargs="+", default=[], metavar="NAME=V1,V2,...",
                   help="hyper-parameter combinations as agents (gtrl train --sweep)")
    p.add_argument("--set", nargs="*", default=[], metavar="[env.|model.]FIELD=VALUE",
                   help="config overrides, e.g. num_envs=128 model.dtype=bfloat16")
    p.add_argument("--out", default="bench/time_to_success.json")
    args = p.parse_args(argv)
    r = run(args)
    last = r["rows"][-1] if r["rows"] else {}
    print(f"\n{r['device']}: preset {args.preset}{' (GTRL)' if args.gtrl else ''}, target "
          f"{args.target}: {'reached' if r['reached'] else 'NOT reached'} at "
          f"{last.get('env_steps_per_agent')} env steps/agent"
          + (f" by {r['reached_by']}" if r.get("reached_by") and args.sweep else "")
          + f", {last.get('train_wall_s', 0):.1f} s "
          f"training ({last.get('wall_s', 0):.1f} s with evaluations); first chunk "
          f"(compile) {r.get('first_chunk_s', 0):.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
