"""The paper's goal state (eqs. 16-18) and reward (eqs. 19-22) as pure jnp functions.

Kept tiny and free of env state so that tests can check them against hand-computed numbers
and the numpy robot runtime can mirror them line by line.
"""
from __future__ import annotations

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
