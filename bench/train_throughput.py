"""Training throughput of the compiled GoT-SAC program (not a test).

Measures, on the default device (an H100 in bench/RESULTS.md):
  env     env steps/s of the training chunk with updates switched off (policy + env step +
          auto-reset + replay insert), for each vmapped seed count of --seeds
  update  SAC gradient updates/s (sample a batch of 32 from the frame-sharing replay, critic,
          actor, alpha, Polyak), for each seed count and each --layouts critic layout
  fast    the `fast` preset's whole chunk: env steps/s and updates/s as it trains
  paper   wall time of the `paper` preset x --paper-seeds seeds, compilation included, over
          --paper-steps env steps per agent (extrapolated to 100 k when fewer)
  memory  replay bytes at 100 k transitions of 160x120 RGB (array sizes, and the device's
          bytes_in_use delta where the backend reports it)
Every phase is skipped once --budget-s seconds have passed (noted in the JSON), so one call
stays within a machine's command limit. Timings exclude compilation except `paper`.

    python bench/train_throughput.py --out bench/train_throughput.json
    python bench/train_throughput.py --seeds 1,5 --paper-steps 10000 --budget-s 420
"""
from __future__ import annotations

import argparse
import gc
import json
import sys
import time
from pathlib import Path


def _now():
    return time.perf_counter()


def _block(x):
    import jax
    return jax.block_until_ready(x)


def _time_chunks(prog, state, chunks: int):
    """(state, seconds per chunk) after one compile+warm-up chunk."""
    t0 = _now()
    state, _ = prog.chunk_fn(state)
    _block(state)
    compile_s = _now() - t0
    t0 = _now()
    for _ in range(chunks):
        state, _ = prog.chunk_fn(state)
    _block(state)
    return state, (_now() - t0) / chunks, compile_s


def bench_env(cfg, seeds: int, chunks: int) -> dict:
    from train import train_config as tc
    from train import loop
    c = tc.build(cfg, {"seeds": seeds, "updates_per_step": 0})
    prog = loop.get_program(c)
    state = prog.init()
    _, per_chunk, compile_s = _time_chunks(prog, state, chunks)
    agg = seeds * c.chunk_steps / per_chunk
    return {"seeds": seeds, "num_envs": c.num_envs, "env_steps_per_s": agg,
            "env_steps_per_s_per_agent": agg / seeds, "compile_s": compile_s}


def bench_updates(cfg, seeds: int, layout: str, updates: int, repeats: int) -> dict:
    import jax
    import jax.numpy as jnp

    from train import train_config as tc
    from train import loop
    c = tc.build(cfg, {"seeds": seeds, "updates_per_step": updates}, model={"critic_layout": layout})
    prog = loop.get_program(c)
    state = prog.init()
    keys = jax.random.split(jax.random.PRNGKey(0), seeds)
    allowed = jnp.ones((seeds,), bool)
    fn = jax.jit(jax.vmap(prog.sac_updates))
    t0 = _now()
    agent, _ = fn(state.agent, state.replay, keys, allowed)
    _block(agent)
    compile_s = _now() - t0
    t0 = _now()
    for _ in range(repeats):
        agent, _ = fn(agent, state.replay, keys, allowed)
    _block(agent)
    per = (_now() - t0) / repeats
    return {"seeds": seeds, "layout": layout, "batch_size": c.batch_size,
            "updates_per_s": seeds * updates / per, "updates_per_s_per_agent": updates / per,
            "compile_s": compile_s}


def bench_fast(chunks: int, overrides: dict) -> dict:
    from train import train_config as tc
    from train import loop
    c = tc.build(tc.preset("fast"), overrides["train"], overrides["env"], overrides["model"])
    prog = loop.get_program(c)
    state = prog.init()
    # warm the replay past learning_starts so the timed chunks run their updates
    state, per_chunk, compile_s = _time_chunks(prog, state, chunks)
    it = c.chunk_steps // c.num_envs
    return {"num_envs": c.num_envs, "batch_size": c.batch_size,
            "updates_per_step": c.updates_per_step,
            "env_steps_per_s": c.chunk_steps / per_chunk,
            "updates_per_s": it * c.updates_per_step / per_chunk, "compile_s": compile_s}


def bench_paper(seeds: int, steps: int, overrides: dict | None = None) -> dict:
    import numpy as np

    from train import train_config as tc
    from train import loop
    base = tc.preset("paper")
    o = overrides or {}
    c = tc.build(base, {"seeds": seeds, "total_steps": steps, "progress": False, **o.get("train", {})},
                 o.get("env", {}), o.get("model", {}))
    t0 = _now()
    prog = loop.get_program(c)
    state = prog.init()
    _block(state)
    init_s = _now() - t0
    chunk_times, success = [], []
    for _ in range(c.num_chunks):
        t = _now()
        state, m = prog.run_chunk(state)
        chunk_times.append(_now() - t)
        with np.errstate(invalid="ignore", divide="ignore"):
            success.append(float(np.nanmean(m["success"] / np.maximum(m["episodes"], 1))))
    wall = _now() - t0
    steady = float(np.median(chunk_times[1:])) if len(chunk_times) > 1 else chunk_times[0]
    first = chunk_times[0]
    full_chunks = -(-base.total_steps // c.chunk_steps)
    extrapolated = init_s + first + steady * (full_chunks - 1)
    return {"seeds": seeds, "steps_per_agent": c.num_chunks * c.chunk_steps,
            "wall_s": wall, "init_and_compile_s": init_s + first - steady,
            "steady_chunk_s": steady, "env_steps_per_s_per_agent": c.chunk_steps / steady,
            "wall_s_100k_extrapolated": extrapolated, "success_rate_per_chunk": success}


def bench_memory() -> dict:
    import jax

    from gtrl_jax import replay as rb
    abstract = jax.eval_shape(lambda: rb.init(100_000, 1, (120, 160, 3), 2, 2))
    arrays = sum(x.size * x.dtype.itemsize for x in jax.tree_util.tree_leaves(abstract))
    out = {"slots": 100_000, "frame": [120, 160, 3], "array_bytes": arrays,
           "frame_bytes": 100_000 * 120 * 160 * 3}
    dev = jax.devices()[0]
    stats = dev.memory_stats() if hasattr(dev, "memory_stats") else None
    if stats and "bytes_in_use" in stats:
        before = stats["bytes_in_use"]
        state = jax.jit(lambda: rb.init(100_000, 1, (120, 160, 3), 2, 2))()
        _block(state)
        out["device_bytes_in_use_delta"] = dev.memory_stats()["bytes_in_use"] - before
        del state
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", default="1,5,32", help="vmapped seed counts for env/update")
    p.add_argument("--layouts", default="shared,separate", help="critic layouts for update")
    p.add_argument("--updates", type=int, default=50, help="SAC updates per timed call")
    p.add_argument("--repeats", type=int, default=3, help="timed calls per update measurement")
    p.add_argument("--chunks", type=int, default=2, help="timed chunks per env/fast measurement")
    p.add_argument("--env-chunk-steps", type=int, default=2_000,
                   help="chunk length (env steps per agent) of the env measurement")
    p.add_argument("--paper-seeds", type=int, default=5)
    p.add_argument("--paper-steps", type=int, default=20_000,
                   help="env steps per agent of the paper run (fewer: extrapolated to 100 k)")
    p.add_argument("--skip", default="", help="comma-separated phases to skip: "
                                              "memory,env,update,fast,paper")
    p.add_argument("--budget-s", type=float, default=540.0,
                   help="skip phases that would start after this many seconds")
    p.add_argument("--base", default="paper",
                   help="preset the env/update phases start from (smoke: a quick CPU check)")
    p.add_argument("--set", nargs="*", default=[], metavar="[env.|model.]FIELD=VALUE",
                   help="config overrides of every phase, e.g. sac.two_encoder_passes=True "
                        "model.dtype=bfloat16")
    p.add_argument("--out", default="bench/train_throughput.json")
    args = p.parse_args(argv)

    import jax

    from train import train_config as tc

    t_start = _now()
    seeds_list = [int(s) for s in args.seeds.split(",") if s]
    skip = set(filter(None, args.skip.split(",")))
    from profile_train import parse_overrides
    overrides = parse_overrides(args.set)
    paper = tc.build(tc.preset(args.base), {"chunk_steps": args.env_chunk_steps,
                                            "num_envs": 1, "progress": False,
                                            **overrides["train"]},
                     overrides["env"], overrides["model"])
    dev = jax.devices()[0]
    report = {"device": f"{dev.platform}:{getattr(dev, 'device_kind', '')}",
              "devices": len(jax.devices()), "jax": jax.__version__, "args": vars(args),
              "image": list(paper.env.frame_shape),
              "results": {}, "skipped": []}

    def phase(name, fn):
        if name.split(":")[0] in skip:
            return
        if _now() - t_start > args.budget_s:
            report["skipped"].append(name)
            print(f"[budget] skipped {name}", flush=True)
            return
        gc.collect()          # free the previous phase's device buffers first
        t = _now()
        try:
            res = fn()
        except Exception as e:  # noqa: BLE001 - keep the other phases' numbers
            res = {"error": f"{type(e).__name__}: {e}"}
        res["phase_s"] = _now() - t
        report["results"][name] = res
        print(f"{name}: {json.dumps(res)}", flush=True)
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(report, indent=1))

    phase("memory", bench_memory)
    for s in seeds_list:
        phase(f"env:{s}", lambda s=s: bench_env(paper, s, args.chunks))
    for layout in args.layouts.split(","):
        for s in seeds_list:
            phase(f"update:{layout}:{s}",
                  lambda s=s, layout=layout: bench_updates(paper, s, layout, args.updates,
                                                           args.repeats))
    phase("fast", lambda: bench_fast(args.chunks, overrides))
    phase("paper", lambda: bench_paper(args.paper_seeds, args.paper_steps,
                                       overrides))  # longest: last
    report["total_s"] = _now() - t_start
    Path(args.out).write_text(json.dumps(report, indent=1))
    print_table(report)
    return 0


def print_table(report) -> None:
    r = report["results"]
    print(f"\ndevice {report['device']}, jax {report['jax']}, image {report['image']}")
    print(f"{'measurement':<28}{'value':>16}  unit")
    for name, res in r.items():
        if "error" in res:
            print(f"{name:<28}{'error':>16}  {res['error'][:60]}")
        elif name == "memory":
            print(f"{'replay 100k slots':<28}{res['array_bytes'] / 1e9:>16.3f}  GB (arrays)")
            if "device_bytes_in_use_delta" in res:
                print(f"{'  on device':<28}{res['device_bytes_in_use_delta'] / 1e9:>16.3f}  GB")
        elif name.startswith("env:"):
            print(f"{name:<28}{res['env_steps_per_s']:>16.0f}  env steps/s (all seeds)")
        elif name.startswith("update:"):
            print(f"{name:<28}{res['updates_per_s']:>16.0f}  updates/s (all seeds)")
        elif name == "fast":
            print(f"{'fast env':<28}{res['env_steps_per_s']:>16.0f}  env steps/s")
            print(f"{'fast updates':<28}{res['updates_per_s']:>16.0f}  updates/s")
        elif name == "paper":
            print(f"{'paper x' + str(res['seeds']) + ' wall':<28}{res['wall_s']:>16.1f}  s for "
                  f"{res['steps_per_agent']} steps/agent")
            print(f"{'paper 100k extrapolated':<28}{res['wall_s_100k_extrapolated']:>16.1f}  s")
    if report["skipped"]:
        print("skipped (budget):", ", ".join(report["skipped"]))


if __name__ == "__main__":
    sys.exit(main())
