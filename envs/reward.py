"""The paper's goal state (eqs. 16-18) and reward (eqs. 19-22) as pure jnp functions.

Kept tiny and free of env state so that tests can check them against hand-computed numbers
and the numpy robot runtime can mirror them line by line.
"""
from __future__ import annotations

import math

import jax.numpy as jnp


def wrap_angle(angle):
    """Angle wrapped to (-pi, pi]."""
    return jnp.arctan2(jnp.sin(angle), jnp.cos(angle))


def goal_state(pose, goal_xy, lam: float = 15.0):
    """(d_hat, dphi_hat) float32 (..., 2): d_hat = min(|q - p| / lam, 1) and
    dphi_hat = wrap(atan2(qy - py, qx - px) - yaw) / pi, for pose (..., 3) = (px, py, yaw)."""
    pose, goal_xy = jnp.asarray(pose, jnp.float32), jnp.asarray(goal_xy, jnp.float32)
    delta = goal_xy - pose[..., :2]
    dist = jnp.sqrt(jnp.sum(delta * delta, axis=-1))
    heading = wrap_angle(jnp.arctan2(delta[..., 1], delta[..., 0]) - pose[..., 2])
    return jnp.stack([jnp.minimum(dist / lam, 1.0), heading / jnp.pi], axis=-1)


def reward(prev_dist, dist, v, omega, prev_omega, success, collision, cfg):
    """(total, terms) with terms r_h, r_a, r_g, r_c, r_s (all float32 scalars/arrays).

    r_h = eta_h (d_{t-1} - d_t); r_a = v - eta_a |omega| (commanded v, omega);
    r_g = goal_reward on success; r_c = collision_penalty on collision;
    r_s = -smoothness_weight |omega - omega_prev| (the reference code's extra term, default 0).
    `cfg` is anything with those attribute names (e.g. an EnvConfig).
    """
    f32 = lambda x: jnp.asarray(x, jnp.float32)
    terms = {
        "r_h": cfg.eta_h * (f32(prev_dist) - f32(dist)),
        "r_a": f32(v) - cfg.eta_a * jnp.abs(f32(omega)),
        "r_g": jnp.where(success, f32(cfg.goal_reward), 0.0),
        "r_c": jnp.where(collision, f32(cfg.collision_penalty), 0.0),
        "r_s": 0.0 - cfg.smoothness_weight * jnp.abs(f32(omega) - f32(prev_omega)),
    }
    total = terms["r_h"] + terms["r_a"] + terms["r_g"] + terms["r_c"] + terms["r_s"]
    return total.astype(jnp.float32), terms


def horizon_values(cfg, gamma: float) -> dict[str, float]:
    """Two discounted returns that decide whether the reward leads to the goal at all.

    `driving_on`: driving straight on at v_max for ever, r_a = v_max every step. Time-outs are
    truncations and bootstrap, so an episode's end does not stop this stream: it is worth
    v_max / (1 - gamma). `reaching_goal`: driving straight at v_max to a goal at
    goal_max_distance, collecting r_a + r_h every step and goal_reward on the last. When the
    first exceeds the second, a policy that roams without arriving beats one that arrives (the
    reference code's gamma = 0.999 with v_max = 1 m/s: 1000 against about 420), and SAC learns to
    avoid goals once it can avoid walls. Plain floats (no arrays), for config checks.
    """
    step = cfg.v_max * cfg.dt
    steps = max(1, math.ceil((cfg.goal_max_distance - cfg.goal_radius) / step))
    per_step = cfg.v_max + cfg.eta_h * step
    geometric = (1 - gamma ** steps) / (1 - gamma)
    return {"driving_on": cfg.v_max / (1 - gamma),
            "reaching_goal": per_step * geometric + gamma ** (steps - 1) * cfg.goal_reward}
