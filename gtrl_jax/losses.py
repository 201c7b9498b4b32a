"""SAC losses (twin critics, target critics, automatic temperature) for both critic layouts.

Conventions (the reference PyTorch code's, see docs/REFERENCE.md, with its TD bug fixed):
    y       = r + γ (1 − terminal) (min(Q̄1, Q̄2)(s', a') − α log π(a'|s')),  a' ~ π(·|s')
    L_Q     = mean (Q1(s, a) − y)² + mean (Q2(s, a) − y)²
    L_π     = mean (α log π(ã|s) − min(Q1, Q2)(s, ã)),  ã ~ π(·|s)
    L_α     = −mean (log α · (log π(ã|s) + H̄)),  H̄ = −|A|
    θ̄       ← τ θ + (1 − τ) θ̄
`terminal` is 1 only for true terminals (goal reached, collision). A time-out is a truncation:
the state after it is not terminal, so y bootstraps through it — the reference code had no
mask at all and bootstrapped through terminals too.

Layouts (`ModelConfig.critic_layout`):
- shared (DrQ): one encoder; the critic loss trains encoder + Q heads, the actor loss sees a
  stop-gradient latent and trains the actor head only. The target critic has its own copy of
  the encoder (Polyak-averaged with the Q heads).
- separate (reference code): the actor loss trains the actor's encoder + head, the critic
  loss trains the critic's own encoder + Q heads.

`nets` is any object with `encode(params, obs)`, `actor(params, latent) -> (mean, log_std)`
and `critic(params, obs, action, latent=None) -> (q1, q2)` (gtrl_jax.networks.Networks).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from gtrl_jax import distributions


def td_target(reward, terminal, next_q1, next_q2, next_logp, alpha, gamma):
    """Soft TD target; `terminal` (float, 1 = goal/collision) stops bootstrapping."""
    soft_next = jnp.minimum(next_q1, next_q2) - alpha * next_logp
    return reward + gamma * (1.0 - terminal) * soft_next


def twin_mse(q1, q2, target):
    """Sum of the two critics' mean squared TD errors (the reference code's qf1_loss + qf2_loss)."""
    return jnp.mean((q1 - target) ** 2) + jnp.mean((q2 - target) ** 2)


def policy_objective(logp, q1, q2, alpha):
    """Actor loss mean(α log π − min Q)."""
    return jnp.mean(alpha * logp - jnp.minimum(q1, q2))


def temperature_loss(log_alpha, logp, target_entropy):
    """−mean(log α (log π + H̄)): α grows when the policy's entropy −log π falls below H̄."""
    return -jnp.mean(log_alpha * jax.lax.stop_gradient(logp + target_entropy))


def polyak(target, online, tau):
    """θ̄ ← τ θ + (1 − τ) θ̄, leaf by leaf."""
    return jax.tree_util.tree_map(lambda t, o: tau * o + (1.0 - tau) * t, target, online)


def critic_keys(layout: str) -> tuple[str, ...]:
    """Params trained by the critic loss (and Polyak-averaged into the target critic)."""
    return ("encoder", "critic") if layout == "shared" else ("critic", "critic_encoder")


def actor_keys(layout: str) -> tuple[str, ...]:
    """Params trained by the actor loss."""
    return ("actor",) if layout == "shared" else ("encoder", "actor")


def _q(nets, params, obs, action, layout):
    latent = nets.encode(params, obs) if layout == "shared" else None
    return nets.critic(params, obs, action, latent=latent)


def critic_loss(critic_params, params, target_params, alpha, batch, key, nets, gamma,
                layout: str, two_passes: bool = False):
    """L_Q as a function of the critic-trained params (see `critic_keys`).

    The next action comes from the current actor, the bootstrap value from the target critic.
    Returns (loss, aux) with aux = {"q": Q1(s, a), "target": y, "latent": the obs latent with
    its gradient stopped (shared layout)}, q and target (B,).

    `two_passes` (shared layout only): two encoder passes instead of three here (and four per
    update): the next action is sampled from the actor head on the TARGET encoder's latent of
    s' (the one the target Q heads read; the target encoder is the online one averaged over
    the last ~1/τ updates) instead of a separate online pass over s', and the returned latent
    of s serves the actor loss (`actor_loss(..., latent=)`).
    """
    online = {**params, **critic_params}
    target_net = {**params, **target_params}
    if two_passes and layout == "shared":
        next_latent = jax.lax.stop_gradient(nets.encode(target_net, batch.next_obs))
        mean, log_std = nets.actor(params, next_latent)
        next_action, next_logp = distributions.sample(key, mean, log_std)
        tq1, tq2 = nets.critic(target_net, None, next_action, latent=next_latent)
    else:
        next_latent = jax.lax.stop_gradient(nets.encode(params, batch.next_obs))
        mean, log_std = nets.actor(params, next_latent)
        next_action, next_logp = distributions.sample(key, mean, log_std)
        tq1, tq2 = _q(nets, target_net, batch.next_obs, next_action, layout)
    target = jax.lax.stop_gradient(td_target(batch.reward, batch.terminal, tq1, tq2,
                                             next_logp, alpha, gamma))
    latent = nets.encode(online, batch.obs) if layout == "shared" else None
    q1, q2 = nets.critic(online, batch.obs, batch.action, latent=latent)
    aux = {"q": q1, "target": target}
    if latent is not None:
        aux["latent"] = jax.lax.stop_gradient(latent)
    return twin_mse(q1, q2, target), aux


def actor_loss(actor_params, params, alpha, obs, key, nets, layout: str, latent=None,
               bc_weight=None, data_action=None):
    """L_π as a function of the actor-trained params (see `actor_keys`); aux = {"logp": log π}.
    `latent`: the critic loss's stop-gradient latent of obs (shared layout, two passes), else
    obs is encoded here. `bc_weight` w > 0 adds w · mean|Q| · mean ||tanh(μ(s)) − a||² with a
    the replay's action (TD3+BC's behaviour term with its Q-scale normalisation: w = 1/2.5 is
    TD3+BC's α = 2.5), which keeps a hot-started actor near the data while the critic is still
    poor away from it."""
    online = {**params, **actor_params}
    if latent is None:
        latent = nets.encode(online, obs)
    if layout == "shared":
        latent = jax.lax.stop_gradient(latent)     # the critic loss alone trains the encoder
    mean, log_std = nets.actor(online, latent)
    action, logp = distributions.sample(key, mean, log_std)
    q1, q2 = nets.critic(online, obs, action, latent=latent if layout == "shared" else None)
    loss = policy_objective(logp, q1, q2, alpha)
    if bc_weight is not None:
        q_scale = jax.lax.stop_gradient(jnp.mean(jnp.abs(jnp.minimum(q1, q2))))
        behaviour = jnp.mean(jnp.sum(jnp.square(jnp.tanh(mean) - data_action), axis=-1))
        loss = loss + bc_weight * q_scale * behaviour
    return loss, {"logp": logp}
