"""Tanh-squashed diagonal Gaussian policy distribution (SAC), pure functions.

u ~ N(mean, exp(log_std)^2), a = tanh(u) in (-1, 1)^n, and by change of variables
    log pi(a) = sum_i [ log N(u_i; mean_i, std_i) - log(1 - tanh(u_i)^2) ].
log(1 - tanh(u)^2) is computed as 2 (log 2 - u - softplus(-2u)), exact and finite for every u,
instead of the reference code's log(1 - a^2 + 1e-6), which biases log pi by up to ~1e-6/(1-a^2)
and saturates at |u| > ~7. Log-probs are summed over the last axis: shape (B,).
"""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp

_LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)


def gaussian_log_prob(u, mean, log_std):
    """Elementwise log N(u; mean, exp(log_std)^2)."""
    z = (u - mean) * jnp.exp(-log_std)
    return -0.5 * z * z - log_std - _LOG_SQRT_2PI


def tanh_log_abs_det(u):
    """Elementwise log |d tanh(u) / du| = log(1 - tanh(u)^2), stable for large |u|."""
    return 2.0 * (math.log(2.0) - u - jax.nn.softplus(-2.0 * u))


def log_prob_pre_tanh(u, mean, log_std):
    """log pi(tanh(u)) given the pre-squash sample u; summed over the action axis."""
    return jnp.sum(gaussian_log_prob(u, mean, log_std) - tanh_log_abs_det(u), axis=-1)


def log_prob(action, mean, log_std, clip: float = 1.0 - 1e-6):
    """log pi(action) of a squashed action in (-1, 1) (clipped to +-clip before atanh).

    Prefer `sample`'s own log-prob (exact, via u) during SAC updates; this one is for scoring
    given actions (e.g. expert demonstrations), where atanh near +-1 is ill-conditioned."""
    u = jnp.arctanh(jnp.clip(action, -clip, clip))
    return log_prob_pre_tanh(u, mean, log_std)


def sample(key, mean, log_std):
    """Reparameterised sample: (action = tanh(mean + std * eps) in [-1, 1], log pi(action) (B,))."""
    u = mean + jnp.exp(log_std) * jax.random.normal(key, jnp.shape(mean), jnp.result_type(mean))
    return jnp.tanh(u), log_prob_pre_tanh(u, mean, log_std)


def deterministic_action(mean):
    """The evaluation action: tanh(mean) (the squashed mode of u, as the reference code)."""
    return jnp.tanh(mean)
