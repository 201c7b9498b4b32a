"""Parity of the numpy robot runtime with the JAX actor of a run's checkpoint, on real env
observations (what `gtrl demo` checks after exporting)."""
from __future__ import annotations

import time

import jax
import numpy as np

from envs import make_env
from gtrl_jax.runtime import inference
from train.policies import jax_policy, load_agent


def runtime_parity(run_dir, policy_path, observations: int = 8, seed: int = 123,
                   agent: int = 0) -> dict:
    """Max |a_numpy - a_jax| over `observations` env reset observations of the run's world,
    and the numpy runtime's median decision time (ms) on them."""
    policy = inference.load(policy_path)
    _, cfg, _ = load_agent(run_dir, None, agent)
    twin = jax_policy(run_dir, agent=agent)
    env = make_env(cfg.world, cfg.env)
    worst, times = 0.0, []
    states = [env.reset(k) for k in jax.random.split(jax.random.PRNGKey(seed), observations)]
    for st in states:
        image, goal = np.asarray(st.obs["image"]), np.asarray(st.obs["goal"])
        t = time.perf_counter()
        a = policy.act_normalized(image, goal)
        times.append(time.perf_counter() - t)
        worst = max(worst, float(np.max(np.abs(a - twin.act_normalized(image, goal)))))
    return {"parity_max_abs": worst, "parity_observations": len(states),
            "numpy_median_ms": float(np.median(times) * 1e3)}
