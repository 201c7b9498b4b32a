"""Evaluation schedules side by side (not a test): every episode in its own env (a scan of
max_steps) vs a queue of fewer envs (envs/rollout.py), on one world's fixed evaluation set.

For the DWA planner and a policy (a trained run's first agent with --run, else a freshly
initialised network of the study scale's GoT), per schedule: compile seconds, run seconds,
the episodes' steps, success, and whether the per-episode outcomes and lengths agree. JAX's persistent compilation cache is off, so every compile is cold.

    python bench/eval_schedule.py --scale demo --world lab --out bench/eval_schedule_demo_cpu.json
"""
from __future__ import annotations

import argparse
import json
import pathlib
import platform
import time


def _time(run, keys) -> tuple[dict, float, float]:
    import jax
    import numpy as np
    t0 = time.perf_counter()
    compiled = jax.jit(run).lower(keys).compile()
    t1 = time.perf_counter()
    out = jax.tree_util.tree_map(np.asarray, compiled(keys))
    return out, t1 - t0, time.perf_counter() - t1


def measure(name: str, rollout, keys, max_steps: int, slots: int) -> list[dict]:
    """Both schedules of rollout(keys, slots) (slots None = all at once)."""
    import numpy as np
    rows, ref = [], None
    for label, s in (("all at once", None), (f"queue of {slots}", slots)):
        out, compile_s, run_s = _time(lambda k, s=s: rollout(k, s), keys)
        same = None if ref is None else bool(np.array_equal(ref["outcome"], out["outcome"]) and
                                             np.array_equal(ref["steps"], out["steps"]))
        ref = out if ref is None else ref
        # all at once steps every env max_steps times; the queue about the episodes' steps
        rows.append({"what": name, "schedule": label, "episodes": int(keys.shape[0]),
                     "compile_s": compile_s, "run_s": run_s, "max_steps": max_steps,
                     "episode_steps": int(out["steps"].sum()),
                     "success": float((out["outcome"] == 1).mean()),
                     "same_outcomes_and_lengths": same})
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scale", default="demo", help="study scale whose env settings are used")
    p.add_argument("--world", default="lab")
    p.add_argument("--seeds", type=int, default=20, help="evaluation seeds")
    p.add_argument("--episodes", type=int, default=50, help="episodes per seed")
    p.add_argument("--slots", type=int, default=0, help="queue envs (0: an eighth of the "
                                                        "episodes, at least 64, as on a CPU)")
    p.add_argument("--run", help="trained run folder whose first agent is the policy")
    p.add_argument("--skip", default="", help="comma list of planner,policy")
    p.add_argument("--out", default="bench/eval_schedule.json")
    args = p.parse_args(argv)
    import jax

    from envs import make_env
    from envs.planner import DWAPlanner, PlannerConfig
    from envs.planner import rollout as planner_rollout
    from eval import protocol
    from eval.study.scales import scale
    from gtrl_jax.networks import make_networks
    from train import train_config as tc

    jax.config.update("jax_enable_compilation_cache", False)
    sc = scale(args.scale)
    cfg = tc.build(tc.preset(sc.preset), {"world": args.world, "seeds": 1}, sc.env,
                   {**sc.model, "encoder": "got"})
    keys = protocol.evaluation_keys(args.world, args.seeds, args.episodes).reshape(-1, 2)
    n = keys.shape[0]
    slots = args.slots or max(64, n // 8)
    skip = set(filter(None, args.skip.split(",")))
    rows = []
    if args.run:
        from train.policies import load_agents
        params, cfg, _ = load_agents(args.run, None)
        params = jax.tree_util.tree_map(lambda x: x[0], params)
    env = make_env(args.world, cfg.env)
    max_steps = cfg.env.max_steps
    if "planner" not in skip:
        planner = DWAPlanner(env, PlannerConfig(**sc.planner))
        rows += measure("DWA planner", lambda k, s: planner_rollout(env, planner, k, max_steps,
                                                                    slots=s),
                        keys, max_steps, slots)
    if "policy" not in skip:
        from envs.rollout import run_episodes
        nets = make_networks(cfg.model, cfg.image_shape)
        if not args.run:
            params = nets.init(jax.random.PRNGKey(0))
        act = lambda state, t: (nets.deterministic_action(params, state.obs), None)
        rows += measure(f"policy ({cfg.model.encoder}{', trained' if args.run else ', untrained'})",
                        lambda k, s: run_episodes(env, k, max_steps, act, slots=s),
                        keys, max_steps, slots)
    dev = jax.devices()[0]
    report = {"device": f"{dev.platform}: {getattr(dev, 'device_kind', '')}",
              "cpu": platform.processor() or platform.machine(), "jax": jax.__version__,
              "scale": args.scale, "world": args.world, "seeds": args.seeds,
              "episodes_per_seed": args.episodes, "max_steps": max_steps, "run": args.run,
              "rows": rows}
    print(f"{'what':<28}{'schedule':<16}{'compile s':>10}{'run s':>8}{'success':>9}  same")
    for r in rows:
        print(f"{r['what']:<28}{r['schedule']:<16}{r['compile_s']:>10.1f}{r['run_s']:>8.1f}"
              f"{r['success']:>9.3f}  {'' if r['same_outcomes_and_lengths'] is None else r['same_outcomes_and_lengths']}")
    out = pathlib.Path(args.out)
    tmp = out.with_suffix(".tmp")
    tmp.write_text(json.dumps(report, indent=1))
    tmp.replace(out)
    print(f"device {report['device']}, jax {report['jax']}; JSON: {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
