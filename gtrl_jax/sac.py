"""SAC agent state and one gradient step (critic → actor → temperature → Polyak), pure and jittable.

Order as the reference code: the critic step uses the current α; the actor step reads the
freshly updated critic; the temperature step uses the actor step's log-probs; then the
target critic moves by τ (every `target_every` updates; the paper preset uses 1). With
`actor_delay` > 0 the first that many updates move the critic only (actor and α stay), the
critic warm-up of a hot start from a pre-trained actor.

The numbers come from a `SACConfig` (gtrl_jax/sac_config.py), the critic layout from the
networks' ModelConfig. The hot-start numbers (the fields marked RUN: init_alpha, actor_delay,
bc_weight, bc_decay) are fixed constants, or passed to `update` as a traced `HotStart`: then one
compiled program serves every run that differs only in them (the study's GoT-SAC and GTRL); a
zero bc_weight and actor_delay give the same steps. Likewise the fields marked AGENT (learning
rates, γ, τ) can come as traced `Rates` (a hyper-parameter sweep vmaps them over agents, as
rejax does): Adam then runs at learning rate 1 and its step is scaled by the traced rate, the
same float32 operations as optax.adam(rate) (equal to rounding).
"""
from __future__ import annotations

import typing

import jax
import jax.numpy as jnp
import optax
from flax import struct

from gtrl_jax import losses
from gtrl_jax import sac_config
from gtrl_jax.sac_config import SACConfig
from gtrl_common.errors import check


# The float32 scalars `update` reports (fixed, so that callers know their shapes untraced).
METRICS = ("critic_loss", "actor_loss", "alpha_loss", "alpha", "q", "entropy")


def _traced(name: str, varies: str, doc: str):
    """A flax struct of one array per SACConfig field marked `varies` (int32 for an int
    field, float32 otherwise): the marks are the one list of what a program takes as traced."""
    hints = typing.get_type_hints(SACConfig)
    names = sac_config.marked(varies)
    cls = type(name, (), {"__annotations__": {n: jax.Array for n in names},
                          "__doc__": doc, "__module__": __name__})
    cls.dtypes = {n: jnp.int32 if hints[n] is int else jnp.float32 for n in names}
    return struct.dataclass(cls)


HotStart = _traced("HotStart", sac_config.RUN,
                   "The SACConfig fields marked RUN (the hot-start numbers) as (traced) arrays: "
                   "see `hot_start` and `update`.")
Rates = _traced("Rates", sac_config.AGENT,
                "The SACConfig fields marked AGENT (learning rates, gamma, tau) as (traced) "
                "arrays, one per agent in a sweep: see `rates` and `update`.")


def _arrays(cls, cfg: SACConfig, values: dict):
    return cls(**{n: jnp.asarray(values.get(n, getattr(cfg, n)), dt)
                  for n, dt in cls.dtypes.items()})


def rates(cfg: SACConfig, **values) -> Rates:
    """cfg's per-agent numbers (with `values` in place of some) as arrays."""
    return _arrays(Rates, cfg, values)


def hot_start(cfg: SACConfig) -> HotStart:
    """The hot-start numbers of `cfg` as arrays (arguments of a compiled program)."""
    return _arrays(HotStart, cfg, {})


def target_entropy(cfg: SACConfig, action_dim: int) -> float:
    """cfg.target_entropy, or -action_dim where it is None."""
    return -float(action_dim) if cfg.target_entropy is None else cfg.target_entropy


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


def _optimisers(h: SACConfig, unit: bool = False):
    """Adam of the actor, critic and temperature; at learning rate 1 if `unit` (the caller
    scales the steps by traced rates). The states do not depend on the rate."""
    if unit:
        return optax.adam(1.0), optax.adam(1.0), optax.adam(1.0)
    return optax.adam(h.actor_lr), optax.adam(h.critic_lr), optax.adam(h.alpha_lr)


def _scaled(updates, rate):
    """Adam(1)'s step times a traced learning rate: (−u)·lr, the bits of Adam(lr)'s u·(−lr)."""
    return updates if rate is None else jax.tree_util.tree_map(lambda u: u * rate, updates)


def _subset(params, keys):
    return {k: params[k] for k in keys}


def init_state(params: dict, h: SACConfig, layout: str, init_alpha=None) -> SACState:
    """Fresh optimiser states, target critic = online critic, α = init_alpha (h's, or the
    (traced) `init_alpha` given); `layout`: the critic layout (ModelConfig.critic_layout)."""
    check(layout in ("shared", "separate"), f"unknown critic layout {layout!r}")
    missing = [k for k in losses.critic_keys(layout) + losses.actor_keys(layout)
               if k not in params]
    check(not missing, f"params lack {missing} for the {layout!r} critic layout")
    actor_tx, critic_tx, alpha_tx = _optimisers(h)
    log_alpha = jnp.log(jnp.asarray(h.init_alpha if init_alpha is None else init_alpha,
                                    jnp.float32))
    return SACState(
        params=params,
        target_params=jax.tree_util.tree_map(jnp.copy, _subset(params, losses.critic_keys(layout))),
        actor_opt=actor_tx.init(_subset(params, losses.actor_keys(layout))),
        critic_opt=critic_tx.init(_subset(params, losses.critic_keys(layout))),
        alpha_opt=alpha_tx.init(log_alpha),
        log_alpha=log_alpha,
        updates=jnp.zeros((), jnp.int32),
    )


def update(state: SACState, batch, key, nets, h: SACConfig, layout: str,
           hot: HotStart | None = None, rates: Rates | None = None):
    """One SAC gradient step on `batch` under the critic `layout`; returns (state, metrics dict
    of scalars). `hot`: the hot-start numbers as arrays, in place of h's (the behaviour term and
    the warm-up freeze are then always in the program, with weight 0 / no frozen update where
    they are off; init_alpha is init_state's). `rates`: the learning rates, γ and τ as arrays,
    in place of h's."""
    actor_tx, critic_tx, alpha_tx = _optimisers(h, unit=rates is not None)
    lr = (None, None, None) if rates is None else (rates.actor_lr, rates.critic_lr, rates.alpha_lr)
    gamma, tau = (h.gamma, h.tau) if rates is None else (rates.gamma, rates.tau)
    ckeys, akeys = losses.critic_keys(layout), losses.actor_keys(layout)
    if hot is None:                 # fixed numbers: the terms that are off stay out of the program
        with_bc, with_delay, hot = h.bc_weight > 0, h.actor_delay > 0, hot_start(h)
    else:
        with_bc = with_delay = True
    critic_key, actor_key = jax.random.split(key)
    alpha = jnp.exp(state.log_alpha)

    (c_loss, c_aux), c_grads = jax.value_and_grad(losses.critic_loss, has_aux=True)(
        _subset(state.params, ckeys), state.params, state.target_params, alpha, batch,
        critic_key, nets, gamma, layout, h.two_encoder_passes)
    c_updates, critic_opt = critic_tx.update(c_grads, state.critic_opt)
    c_updates = _scaled(c_updates, lr[1])
    params = {**state.params, **optax.apply_updates(_subset(state.params, ckeys), c_updates)}

    reused = c_aux.get("latent") if h.two_encoder_passes else None   # the pre-update encoder's latent
    bc = None
    if with_bc:
        fade = (1.0 - (state.updates - hot.actor_delay).astype(jnp.float32)
                / hot.bc_decay.astype(jnp.float32))
        bc = hot.bc_weight * jnp.clip(fade, 0.0, 1.0)
    (a_loss, a_aux), a_grads = jax.value_and_grad(losses.actor_loss, has_aux=True)(
        _subset(params, akeys), params, alpha, batch.obs, actor_key, nets, layout, reused,
        bc, batch.action)
    a_updates, actor_opt = actor_tx.update(a_grads, state.actor_opt)
    a_updates = _scaled(a_updates, lr[0])
    params = {**params, **optax.apply_updates(_subset(params, akeys), a_updates)}

    logp = a_aux["logp"]
    t_loss, t_grad = jax.value_and_grad(losses.temperature_loss)(
        state.log_alpha, logp, target_entropy(h, batch.action.shape[-1]))
    t_update, alpha_opt = alpha_tx.update(t_grad, state.alpha_opt)
    t_update = _scaled(t_update, lr[2])
    log_alpha = optax.apply_updates(state.log_alpha, t_update)
    if with_delay:
        # Critic warm-up: for the first actor_delay updates the actor and α keep their values
        # (a pre-trained actor must not follow a critic that has not learned its values yet),
        # and so does the encoder the actor reads: in the shared layout the critic loss trains
        # it, and a moving encoder degrades the pre-trained actor even while its head is frozen
        # (bench/hot_start.py); the Q heads learn on the pre-trained features meanwhile.
        keep = state.updates < hot.actor_delay
        frozen = tuple(dict.fromkeys(akeys + (("encoder",) if layout == "shared" else ())))
        old = (_subset(state.params, frozen), state.actor_opt, state.log_alpha, state.alpha_opt)
        new = (_subset(params, frozen), actor_opt, log_alpha, alpha_opt)
        kept, actor_opt, log_alpha, alpha_opt = jax.tree_util.tree_map(
            lambda o, n: jnp.where(keep, o, n), old, new)
        params = {**params, **kept}

    updates = state.updates + 1
    moved = losses.polyak(state.target_params, _subset(params, ckeys), tau)
    do_move = (updates % h.target_every) == 0
    target_params = jax.tree_util.tree_map(lambda m, t: jnp.where(do_move, m, t), moved,
                                           state.target_params)
    metrics = dict(zip(METRICS, (c_loss, a_loss, t_loss, alpha, jnp.mean(c_aux["q"]),
                                 -jnp.mean(logp))))
    metrics = {k: v.astype(jnp.float32) for k, v in metrics.items()}
    return SACState(params=params, target_params=target_params, actor_opt=actor_opt,
                    critic_opt=critic_opt, alpha_opt=alpha_opt, log_alpha=log_alpha,
                    updates=updates), metrics
