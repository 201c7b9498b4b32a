"""Compile time of the training chunk per preset and physics (not a test; issue: chunk compile
<= 15 s for the paper preset).

For each --presets x --physics: trace + lower seconds and XLA compile seconds of the training
chunk program (`train.loop.Program.chunk_program`, the program `gtrl train` runs; lowered
from the state's shapes, so no replay is allocated), and the same for one vmapped env step
of that preset's env. JAX's persistent compilation cache is switched off for the process, so
every number is a cold compile.

    python bench/compile_time.py --presets smoke demo paper --out bench/compile_time_cpu.json
    python bench/compile_time.py --presets paper --seeds 5 --set sac.two_encoder_passes=True
"""
from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time

_now = time.perf_counter


def _lower_compile(fn, *args, **jit_kw) -> dict:
    import jax
    t0 = _now()
    lowered = jax.jit(fn, **jit_kw).lower(*args)
    t1 = _now()
    lowered.compile()
    return {"trace_lower_s": t1 - t0, "compile_s": _now() - t1}


def measure(preset: str, physics: str, seeds: int, overrides: dict) -> dict:
    import jax
    import jax.numpy as jnp

    from train import loop
    from train import train_config as tc
    cfg = tc.build(tc.preset(preset), {"seeds": seeds, "progress": False, **overrides["train"]},
                   {**overrides["env"], "physics": physics}, overrides["model"])
    prog = loop.get_program(cfg)
    state = prog.abstract_state()
    chunk = _lower_compile(prog.chunk_program, state, prog.schedule(), donate_argnums=0,
                           **prog.jit_options)
    env, n = prog.env, cfg.num_envs
    keys = jax.random.split(jax.random.PRNGKey(0), n)
    env_state = jax.eval_shape(jax.vmap(env.reset), keys)
    step = _lower_compile(jax.vmap(env.step), env_state, jnp.zeros((n, 2), jnp.float32),
                          **prog.jit_options)
    loop.clear_programs()
    jax.clear_caches()
    return {"preset": preset, "physics": physics, "seeds": seeds, "num_envs": n,
            "image": [cfg.env.image_height, cfg.env.image_width], "chunk": chunk, "env_step": step}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--presets", nargs="+", default=["smoke", "demo", "paper"])
    p.add_argument("--physics", nargs="+", default=["closed_form", "mjx"],
                   choices=["closed_form", "mjx"])
    p.add_argument("--seeds", type=int, default=1, help="vmapped seeds of the chunk")
    p.add_argument("--set", nargs="*", default=[], metavar="[env.|model.]FIELD=VALUE",
                   help="config overrides, e.g. sac.two_encoder_passes=True model.dtype=bfloat16")
    p.add_argument("--out", default="bench/compile_time.json")
    args = p.parse_args(argv)

    import jax
    jax.config.update("jax_enable_compilation_cache", False)
    from profile_train import parse_overrides
    overrides = parse_overrides(args.set)
    dev = jax.devices()[0]
    report = {"device": f"{dev.platform}:{getattr(dev, 'device_kind', '')}", "jax": jax.__version__,
              "args": vars(args), "rows": []}
    print(f"{'preset':<8}{'physics':<13}{'seeds':>6}{'envs':>6}  {'chunk trace+lower s':>20}"
          f"{'chunk compile s':>16}{'env step trace s':>17}{'env step compile s':>19}", flush=True)
    for preset in args.presets:
        for physics in args.physics:
            r = measure(preset, physics, args.seeds, overrides)
            report["rows"].append(r)
            print(f"{preset:<8}{physics:<13}{r['seeds']:>6}{r['num_envs']:>6}  "
                  f"{r['chunk']['trace_lower_s']:>20.1f}{r['chunk']['compile_s']:>16.1f}"
                  f"{r['env_step']['trace_lower_s']:>17.1f}{r['env_step']['compile_s']:>19.1f}",
                  flush=True)
            out = pathlib.Path(args.out)
            out.parent.mkdir(parents=True, exist_ok=True)
            out.write_text(json.dumps(report, indent=1))
    print(f"device {report['device']}, jax {report['jax']}; JSON: {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
