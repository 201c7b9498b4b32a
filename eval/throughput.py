"""Env throughput (the harness of `gtrl bench-env`): env steps/s (physics + collision + reward + render + auto-reset) per config.

Each measurement jit-compiles `steps` auto-reset steps of N vmapped envs with random
actions inside one lax.scan (no Python in the loop), runs it once to compile and warm up,
then times `repeats` runs and keeps the best. Optional breakdown: frames/s of the renderer
alone and steps/s of the physics alone, for the same N.
"""
from __future__ import annotations

import ast
import json
import math
import os
import platform
import sys
import time
import traceback
from importlib.metadata import version

import jax
import jax.numpy as jnp
import mujoco

from envs import AutoReset, make_env, VmapWrapper
from gtrl_common.errors import GTRLError
from gtrl_common.machine import cpu_model


def parse_size(text: str) -> tuple[int, int]:
    """'160x120' -> (160, 120)."""
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise GTRLError(f"image size must look like 160x120, got {text!r}") from None
    if w < 2 or h < 2:
        raise GTRLError(f"image size must be at least 2x2, got {text!r}")
    return w, h


def parse_override(text: str) -> tuple[str, object]:
    """'physics_substeps=2' -> ('physics_substeps', 2); values parse as Python literals or stay strings."""
    name, sep, value = text.partition("=")
    if not sep or not name:
        raise GTRLError(f"config overrides look like FIELD=VALUE, got {text!r}")
    try:
        return name, ast.literal_eval(value)
    except (ValueError, SyntaxError):
        return name, value


def _timed(fn, args, repeats: int):
    """(first-call seconds incl. compile, best of `repeats` later calls, last output)."""
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t0
    best = math.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn(*args))
        best = min(best, time.perf_counter() - t0)
    return first, best, out


def measure(world: str, n_envs: int, size: tuple[int, int], raycaster: str, steps: int = 20,
            repeats: int = 3, breakdown: bool = False, seed: int = 0, **config) -> dict:
    """One benchmark row (a dict) for N envs at an image size with one raycaster."""
    width, height = size
    env = make_env(world, image_width=width, image_height=height, raycaster=raycaster, **config)
    step = VmapWrapper(AutoReset(env)).step

    def rollout(states, key):
        def body(carry, _):
            s, k = carry
            k, ka = jax.random.split(k)
            a = jax.random.uniform(ka, (n_envs, 2), minval=-1.0, maxval=1.0)
            return (step(s, a), k), None
        (states, key), _ = jax.lax.scan(body, (states, key), None, length=steps)
        return states, key

    states = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.key(seed), n_envs))
    run = jax.jit(rollout)
    first, best, (states, _) = _timed(run, (states, jax.random.key(seed + 1)), repeats)
    row = {"raycaster": raycaster, "n_envs": n_envs, "width": width, "height": height,
           "steps_per_call": steps, "env_steps_per_s": n_envs * steps / best,
           "ms_per_batched_step": 1e3 * best / steps, "compile_and_first_run_s": first,
           "rays_per_s": n_envs * steps * width * height / best, "status": "ok"}
    if breakdown:
        poses, data = states.info["pose"], states.pipeline_state

        def render_only(poses, key):
            # the poses turn a little every frame: fixed poses would let XLA hoist the cast
            # out of the loop and time the shading alone
            def body(carry, _):
                p, k = carry
                k, kr = jax.random.split(k)
                frames = jax.vmap(env.renderer.render)(p, jax.random.split(kr, n_envs), data)
                return (p.at[:, 2].add(0.01), k), jnp.sum(frames, axis=(1, 2, 3), dtype=jnp.int32)
            return jax.lax.scan(body, (poses, key), None, length=steps)[1]

        def physics_only(data):
            def body(d, _):
                d, _, clear = jax.vmap(env.physics)(d, jnp.full(n_envs, 0.5), jnp.full(n_envs, 0.3))
                return d, clear
            return jax.lax.scan(body, data, None, length=steps)[1]

        _, best_r, _ = _timed(jax.jit(render_only), (poses, jax.random.key(seed + 2)), repeats)
        _, best_p, _ = _timed(jax.jit(physics_only), (data,), repeats)
        row["render_frames_per_s"] = n_envs * steps / best_r
        row["physics_steps_per_s"] = n_envs * steps / best_p
    return row


def environment_info() -> dict:
    """Device, versions and machine facts to store next to the numbers."""
    info = {"jax": jax.__version__, "python": platform.python_version(),
            "platform": jax.default_backend(), "device": jax.devices()[0].device_kind,
            "device_count": jax.device_count(), "cpu_count": os.cpu_count(),
            "machine": platform.machine(), "processor": platform.processor() or platform.machine(),
            "cpu_model": cpu_model()}
    try:
        info["mujoco"] = mujoco.__version__
        info["mujoco_mjx"] = version("mujoco-mjx")
    except Exception:  # versions are informative only
        pass
    return info


def format_table(rows: list[dict]) -> str:
    """Fixed-width text table of benchmark rows."""
    head = f"{'raycaster':9} {'image':>8} {'N':>6} {'env steps/s':>12} {'ms/step':>9} {'Mrays/s':>9} {'compile s':>9}  extra"
    lines = [head, "-" * len(head)]
    for r in rows:
        size = f"{r['width']}x{r['height']}"
        if r["status"] != "ok":
            lines.append(f"{r['raycaster']:9} {size:>8} {r['n_envs']:>6} {r['status']}")
            continue
        extra = ""
        if "render_frames_per_s" in r:
            extra = f"render {r['render_frames_per_s']:,.0f} fr/s, physics {r['physics_steps_per_s']:,.0f} st/s"
        lines.append(f"{r['raycaster']:9} {size:>8} {r['n_envs']:>6} {r['env_steps_per_s']:>12,.0f} "
                     f"{r['ms_per_batched_step']:>9.2f} {r['rays_per_s'] / 1e6:>9,.0f} "
                     f"{r['compile_and_first_run_s']:>9.1f}  {extra}")
    return "\n".join(lines)


def run_grid(world: str, n_envs: list[int], sizes: list[tuple[int, int]], raycasters: list[str],
             steps: int, repeats: int, breakdown: bool, json_path: str | None = None,
             max_seconds: float = math.inf, mjx_max_envs: int = 1024, log=print,
             config: dict | None = None) -> dict:
    """Measure every (raycaster, size, N); failures and skips become rows with a status."""
    result = {"world": world, "env": environment_info(), "command": " ".join(sys.argv),
              "config_overrides": config or {},
              "time": time.strftime("%Y-%m-%d %H:%M:%S"), "results": []}
    start = time.perf_counter()
    for raycaster in raycasters:
        for size in sizes:
            for n in n_envs:
                row = {"raycaster": raycaster, "n_envs": n, "width": size[0], "height": size[1]}
                if time.perf_counter() - start > max_seconds:
                    row["status"] = "skipped: time budget"
                elif raycaster == "mjx" and n > mjx_max_envs:
                    row["status"] = f"skipped: mjx caster above {mjx_max_envs} envs"
                else:
                    try:  # the breakdown only for the largest batch: each costs two compilations
                        row = measure(world, n, size, raycaster, steps, repeats,
                                      breakdown and n == max(n_envs), **(config or {}))
                    except GTRLError:
                        raise
                    except Exception as e:  # OOM and the like: record, go on
                        row["status"] = f"failed: {type(e).__name__}: {str(e).splitlines()[0][:160]}"
                        traceback.print_exc(file=sys.stderr)
                result["results"].append(row)
                log(format_table([row]).splitlines()[-1])
                if json_path:
                    with open(json_path, "w") as f:
                        json.dump(result, f, indent=2)
    return result
