"""SAC agent state and one gradient step (critic → actor → temperature → Polyak), pure and jittable.

Order as the reference code: the critic step uses the current α; the actor step reads the
freshly updated critic; the temperature step uses the actor step's log-probs; then the
target critic moves by τ (every `target_every` updates; the paper preset uses 1).
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import optax
from flax import struct

from gtrl_jax import losses
from gtrl_common.errors import check


@dataclasses.dataclass(frozen=True)
class SACHyper:
    """The optimisation numbers of one SAC update (a view of TrainConfig)."""
    actor_lr: float = 1e-3
    critic_lr: float = 1e-3
    alpha_lr: float = 1e-4
    gamma: float = 0.999
    tau: float = 0.005
    init_alpha: float = 1.0
    target_entropy: float = -2.0
    target_every: int = 1
    layout: str = "shared"

    def __post_init__(self):
        for name in ("actor_lr", "critic_lr", "alpha_lr", "init_alpha"):
            check(getattr(self, name) > 0, f"{name} must be > 0, got {getattr(self, name)}")
        check(0 <= self.gamma < 1, f"gamma must be in [0, 1), got {self.gamma}")
        check(0 < self.tau <= 1, f"tau must be in (0, 1], got {self.tau}")
        check(self.target_every >= 1, f"target_every must be >= 1, got {self.target_every}")
        check(self.layout in ("shared", "separate"), f"unknown critic layout {self.layout!r}")


@struct.dataclass
class SACState:
    """Everything SAC learns or counts (no env, no replay)."""
    params: dict          # {"encoder", "actor", "critic"[, "critic_encoder"]}
    target_params: dict   # copies of params[critic_keys(layout)]
    actor_opt: optax.OptState
    critic_opt: optax.OptState
    alpha_opt: optax.OptState
    log_alpha: jax.Array
    updates: jax.Array    # int32 gradient steps done


def _optimisers(h: SACHyper):
    return optax.adam(h.actor_lr), optax.adam(h.critic_lr), optax.adam(h.alpha_lr)


def _subset(params, keys):
    return {k: params[k] for k in keys}


def init_state(params: dict, h: SACHyper) -> SACState:
    """Fresh optimiser states, target critic = online critic, α = init_alpha."""
    missing = [k for k in losses.critic_keys(h.layout) + losses.actor_keys(h.layout)
               if k not in params]
    check(not missing, f"params lack {missing} for the {h.layout!r} critic layout")
    actor_tx, critic_tx, alpha_tx = _optimisers(h)
    log_alpha = jnp.log(jnp.asarray(h.init_alpha, jnp.float32))
    return SACState(
        params=params,
        target_params=jax.tree_util.tree_map(jnp.copy, _subset(params, losses.critic_keys(h.layout))),
        actor_opt=actor_tx.init(_subset(params, losses.actor_keys(h.layout))),
        critic_opt=critic_tx.init(_subset(params, losses.critic_keys(h.layout))),
        alpha_opt=alpha_tx.init(log_alpha),
        log_alpha=log_alpha,
        updates=jnp.zeros((), jnp.int32),
    )


def update(state: SACState, batch, key, nets, h: SACHyper):
    """One SAC gradient step on `batch`; returns (state, metrics dict of scalars)."""
    actor_tx, critic_tx, alpha_tx = _optimisers(h)
    ckeys, akeys = losses.critic_keys(h.layout), losses.actor_keys(h.layout)
    critic_key, actor_key = jax.random.split(key)
    alpha = jnp.exp(state.log_alpha)

    (c_loss, c_aux), c_grads = jax.value_and_grad(losses.critic_loss, has_aux=True)(
        _subset(state.params, ckeys), state.params, state.target_params, alpha, batch,
        critic_key, nets, h.gamma, h.layout)
    c_updates, critic_opt = critic_tx.update(c_grads, state.critic_opt)
    params = {**state.params, **optax.apply_updates(_subset(state.params, ckeys), c_updates)}

    (a_loss, a_aux), a_grads = jax.value_and_grad(losses.actor_loss, has_aux=True)(
        _subset(params, akeys), params, alpha, batch.obs, actor_key, nets, h.layout)
    a_updates, actor_opt = actor_tx.update(a_grads, state.actor_opt)
    params = {**params, **optax.apply_updates(_subset(params, akeys), a_updates)}

    logp = a_aux["logp"]
    t_loss, t_grad = jax.value_and_grad(losses.temperature_loss)(state.log_alpha, logp,
                                                                 h.target_entropy)
    t_update, alpha_opt = alpha_tx.update(t_grad, state.alpha_opt)
    log_alpha = optax.apply_updates(state.log_alpha, t_update)

    updates = state.updates + 1
    moved = losses.polyak(state.target_params, _subset(params, ckeys), h.tau)
    do_move = (updates % h.target_every) == 0
    target_params = jax.tree_util.tree_map(lambda m, t: jnp.where(do_move, m, t), moved,
                                           state.target_params)
    metrics = {"critic_loss": c_loss, "actor_loss": a_loss, "alpha_loss": t_loss,
               "alpha": alpha, "q": jnp.mean(c_aux["q"]), "entropy": -jnp.mean(logp)}
    return SACState(params=params, target_params=target_params, actor_opt=actor_opt,
                    critic_opt=critic_opt, alpha_opt=alpha_opt, log_alpha=log_alpha,
                    updates=updates), metrics
