#!/usr/bin/env python
"""Where a SAC update (and a training chunk) spends its work: XLA's own numbers, and on a GPU
a profiler trace. Prints a table and writes JSON.

Per seed count of --seeds (vmapped agents, the preset's batch and model):
  compile   seconds to lower + compile the vmapped `updates_per_step` SAC updates (and the
            whole chunk with --chunk)
  hlo       fusions and other kernels in the optimised HLO, XLA's cost analysis (FLOPs and
            bytes accessed per update): device-independent proxies of launches and traffic
  time      updates/s after the compile (all seeds, and per agent)
  trace     (--trace) jax.profiler over --trace-calls calls: device kernels per update, the
            top kernels by device time, and device-busy vs wall time (launch/sync overhead)

    python bench/profile_train.py --preset paper --seeds 1,5,32 --trace --out prof.json
    python bench/profile_train.py --preset smoke --seeds 1 --chunk       # a quick CPU check
"""
from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import re
import sys
import tempfile
import time
from pathlib import Path


def hlo_counts(compiled) -> dict:
    """Kernel-like instructions of an optimised HLO module, counted over all computations
    that XLA emits as kernels (fusions, custom calls such as cuBLAS GEMMs, copies...)."""
    text = compiled.as_text()
    ops = collections.Counter()
    for m in re.finditer(r"=\s+\S+\s+(fusion|custom-call|copy|convolution|dot|while|"
                         r"conditional|all-reduce|sort|scatter|gather)\(", text):
        ops[m.group(1)] += 1
    cost = compiled.cost_analysis()
    if isinstance(cost, list):       # older jax: one dict per computation
        cost = cost[0] if cost else {}
    cost = cost or {}
    return {"ops": dict(ops), "flops": float(cost.get("flops", float("nan"))),
            "bytes_accessed": float(cost.get("bytes accessed", float("nan"))),
            "hlo_lines": text.count("\n")}


def trace_summary(log_dir: str, calls: int, updates_per_call: int, top: int = 15) -> dict:
    """Device kernels from the perfetto trace that jax.profiler wrote under log_dir."""
    files = glob.glob(f"{log_dir}/**/perfetto_trace.json.gz", recursive=True)
    if not files:
        return {"error": "no perfetto trace written"}
    with gzip.open(files[0], "rt") as f:
        trace = json.load(f)
    events = trace["traceEvents"] if isinstance(trace, dict) else trace
    names = {e["pid"]: e.get("args", {}).get("name", "") for e in events
             if e.get("ph") == "M" and e.get("name") == "process_name"}
    device_pids = {p for p, n in names.items() if "/device:" in n and "CPU" not in n.upper()}
    kernels = [e for e in events if e.get("ph") == "X" and e.get("pid") in device_pids]
    if not kernels:
        return {"error": "no device events in the trace", "processes": sorted(set(names.values()))}
    by_name = collections.defaultdict(lambda: [0, 0.0])
    for e in kernels:
        by_name[e["name"]][0] += 1
        by_name[e["name"]][1] += float(e.get("dur", 0.0))
    busy_us = sum(v[1] for v in by_name.values())
    span_us = max(e["ts"] + e.get("dur", 0) for e in kernels) - min(e["ts"] for e in kernels)
    updates = calls * updates_per_call
    rows = sorted(by_name.items(), key=lambda kv: -kv[1][1])[:top]
    return {"kernels_per_update": len(kernels) / updates, "device_busy_us_per_update": busy_us / updates,
            "device_span_us_per_update": span_us / updates,
            "top": [{"name": n[:120], "count_per_update": c / updates, "us_per_update": t / updates,
                     "share": t / busy_us} for n, (c, t) in rows]}


def profile(preset: str, seeds: int, updates: int, repeats: int, chunk: bool, trace: bool,
            trace_calls: int, overrides: dict) -> dict:
    import jax
    import jax.numpy as jnp

    from train import train_config as tc
    from train import loop

    cfg = tc.build(tc.preset(preset), {"seeds": seeds, "updates_per_step": updates,
                                       "progress": False, **overrides.get("train", {})},
                   overrides.get("env", {}), overrides.get("model", {}))
    prog = loop.get_program(cfg)
    state = prog.init()
    keys = jax.random.split(jax.random.PRNGKey(0), seeds)
    allowed = jnp.ones((seeds,), bool)
    fn = jax.jit(jax.vmap(prog.sac_updates))
    t0 = time.perf_counter()
    compiled = fn.lower(state.agent, state.replay, keys, allowed).compile()
    out = {"seeds": seeds, "batch_size": cfg.batch_size, "updates_per_call": updates,
           "compile_updates_s": time.perf_counter() - t0, "hlo_updates": hlo_counts(compiled)}
    # XLA's cost analysis counts a while-loop body once: with updates >= 2 (a lax.scan over
    # the updates) its totals are one update of every seed.
    per_update = out["hlo_updates"]
    for k in ("flops", "bytes_accessed"):
        per_update[k + "_per_update_per_agent"] = per_update[k] / seeds
    agent, _ = compiled(state.agent, state.replay, keys, allowed)
    jax.block_until_ready(agent)
    t0 = time.perf_counter()
    for _ in range(repeats):
        agent, _ = compiled(agent, state.replay, keys, allowed)
    jax.block_until_ready(agent)
    per_call = (time.perf_counter() - t0) / repeats
    out["updates_per_s"] = seeds * updates / per_call
    out["updates_per_s_per_agent"] = updates / per_call
    if trace:
        with tempfile.TemporaryDirectory() as d:
            with jax.profiler.trace(d, create_perfetto_trace=True):
                for _ in range(trace_calls):
                    agent, _ = compiled(agent, state.replay, keys, allowed)
                jax.block_until_ready(agent)
            out["trace_updates"] = trace_summary(d, trace_calls, updates)
    if chunk:
        t0 = time.perf_counter()
        compiled_chunk = jax.jit(prog.chunk_program).lower(state, prog.schedule()).compile()
        out["compile_chunk_s"] = time.perf_counter() - t0
        out["hlo_chunk"] = hlo_counts(compiled_chunk)
    return out


def parse_overrides(items: list[str]) -> dict:
    """['model.dtype=bfloat16', 'batch_size=64', 'sac.tau=0.01'] -> {'train': {...}, 'env':
    {...}, 'model': {...}} (a sac.* or other dotted training field stays dotted in 'train')."""
    import ast
    out = {"train": {}, "env": {}, "model": {}}
    for item in items:
        name, _, value = item.partition("=")
        try:
            value = ast.literal_eval(value)
        except (ValueError, SyntaxError):
            pass
        group, dot, field = name.partition(".")
        if dot and group in ("env", "model"):
            out[group][field] = value
        else:
            out["train"][name] = value
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", default="paper", help="training preset (paper, fast, demo, smoke)")
    p.add_argument("--seeds", default="1,5,32", help="comma-separated vmapped seed counts")
    p.add_argument("--updates", type=int, default=20,
                   help="SAC updates per compiled call (>= 2: one scan, see the cost note)")
    p.add_argument("--repeats", type=int, default=5, help="timed calls")
    p.add_argument("--chunk", action="store_true", help="also compile the whole training chunk")
    p.add_argument("--trace", action="store_true", help="profile device kernels (GPU)")
    p.add_argument("--trace-calls", type=int, default=3, help="calls inside the trace")
    p.add_argument("--set", nargs="*", default=[], metavar="[env.|model.]FIELD=VALUE",
                   help="config overrides, e.g. --set model.dtype=bfloat16 batch_size=64")
    p.add_argument("--out", default="bench/profile_train.json")
    args = p.parse_args(argv)
    if args.updates < 2:
        p.error("--updates must be >= 2 (the per-update HLO numbers read the scan's body)")
    import jax
    dev = jax.devices()[0]
    report = {"device": f"{dev.platform}:{getattr(dev, 'device_kind', '')}", "jax": jax.__version__,
              "preset": args.preset, "set": args.set, "results": []}
    for s in (int(x) for x in args.seeds.split(",") if x):
        try:
            row = profile(args.preset, s, args.updates, args.repeats, args.chunk, args.trace,
                          args.trace_calls, parse_overrides(args.set))
        except Exception as e:  # noqa: BLE001 - OOM at a large seed count: keep the others
            row = {"seeds": s, "error": f"{type(e).__name__}: {str(e)[:300]}"}
        report["results"].append(row)
        print(json.dumps(row), flush=True)
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(report, indent=1))
    print(f"\n{report['device']}, jax {report['jax']}, preset {args.preset} {' '.join(args.set)}")
    print(f"{'seeds':>5} {'compile s':>9} {'fusions':>8} {'GFLOP/upd':>10} {'MB/upd':>8} "
          f"{'upd/s':>9} {'upd/s/agent':>11} {'kern/upd':>9} {'busy %':>7}")
    for r in report["results"]:
        if "error" in r:
            print(f"{r['seeds']:>5} error: {r['error'][:100]}")
            continue
        h, t = r["hlo_updates"], r.get("trace_updates", {})
        busy = (100 * t["device_busy_us_per_update"] / t["device_span_us_per_update"]
                if "device_span_us_per_update" in t else float("nan"))
        print(f"{r['seeds']:>5} {r['compile_updates_s']:>9.1f} {h['ops'].get('fusion', 0):>8} "
              f"{h['flops_per_update_per_agent'] / 1e9:>10.2f} "
              f"{h['bytes_accessed_per_update_per_agent'] / 1e6:>8.1f} {r['updates_per_s']:>9.0f} "
              f"{r['updates_per_s_per_agent']:>11.0f} {t.get('kernels_per_update', float('nan')):>9.0f} "
              f"{busy:>7.0f}")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
