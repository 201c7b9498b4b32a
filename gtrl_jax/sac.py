"""SAC agent state and one gradient step (critic → actor → temperature → Polyak), pure and jittable.

Order as the reference code: the critic step uses the current α; the actor step reads the
freshly updated critic; the temperature step uses the actor step's log-probs; then the
target critic moves by τ (every `target_every` updates; the paper preset uses 1). With
`actor_delay` > 0 the first that many updates move the critic only (actor and α stay), the
critic warm-up of a hot start from a pre-trained actor.

The hot-start numbers (actor_delay, bc_weight, bc_decay) are fixed in SACHyper, or passed to
`update` as a traced `HotStart`: then one compiled program serves every run that differs only in
them (the study's GoT-SAC and GTRL); a zero bc_weight and actor_delay give the same steps.
Likewise the learning rates, γ and τ can come as traced `Rates` (a hyper-parameter sweep vmaps
them over agents, as rejax does): Adam then runs at learning rate 1 and its step is scaled by
the traced rate, the same float32 operations as optax.adam(rate) (equal to rounding).
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import optax
from flax import struct

from gtrl_jax import losses
from gtrl_common.errors import check


# The float32 scalars `update` reports (fixed, so that callers know their shapes untraced).
METRICS = ("critic_loss", "actor_loss", "alpha_loss", "alpha", "q", "entropy")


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
    actor_delay: int = 0      # updates that move only the critic (a warm-up for hot starts)
    two_passes: bool = False  # shared layout: 2 encoder forward passes per update, not 4
    bc_weight: float = 0.0    # behaviour term of the actor loss (hot starts), fading out over
    bc_decay: int = 1         #   bc_decay updates after the actor starts moving

    def __post_init__(self):
        for name in ("actor_lr", "critic_lr", "alpha_lr", "init_alpha"):
            check(getattr(self, name) > 0, f"{name} must be > 0, got {getattr(self, name)}")
        check(0 <= self.gamma < 1, f"gamma must be in [0, 1), got {self.gamma}")
        check(0 < self.tau <= 1, f"tau must be in (0, 1], got {self.tau}")
        check(self.target_every >= 1, f"target_every must be >= 1, got {self.target_every}")
        check(self.layout in ("shared", "separate"), f"unknown critic layout {self.layout!r}")
        check(self.actor_delay >= 0, f"actor_delay must be >= 0, got {self.actor_delay}")
        check(self.bc_weight >= 0 and self.bc_decay >= 1,
              f"bc_weight must be >= 0 and bc_decay >= 1, got {self.bc_weight}, {self.bc_decay}")


@struct.dataclass
class HotStart:
    """SACHyper's hot-start numbers as (traced) arrays: see `hot_start` and `update`."""
    actor_delay: jax.Array    # int32
    bc_weight: jax.Array      # float32
    bc_decay: jax.Array       # float32


@struct.dataclass
class Rates:
    """SACHyper's learning rates, γ and τ as (traced) float32 arrays: see `rates` and `update`."""
    actor_lr: jax.Array
    critic_lr: jax.Array
    alpha_lr: jax.Array
    gamma: jax.Array
    tau: jax.Array


def rates(h: SACHyper, **values) -> Rates:
    """h's rates (with `values` in place of some) as float32 arrays."""
    return Rates(**{f.name: jnp.asarray(values.get(f.name, getattr(h, f.name)), jnp.float32)
                    for f in dataclasses.fields(Rates)})


def hot_start(h: SACHyper) -> HotStart:
    """The hot-start numbers of `h` as arrays (arguments of a compiled program)."""
    return HotStart(actor_delay=jnp.asarray(h.actor_delay, jnp.int32),
                    bc_weight=jnp.asarray(h.bc_weight, jnp.float32),
                    bc_decay=jnp.asarray(h.bc_decay, jnp.float32))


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


def _optimisers(h: SACHyper, unit: bool = False):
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


def init_state(params: dict, h: SACHyper, init_alpha=None) -> SACState:
    """Fresh optimiser states, target critic = online critic, α = init_alpha (h's, or the
    (traced) `init_alpha` given)."""
    missing = [k for k in losses.critic_keys(h.layout) + losses.actor_keys(h.layout)
               if k not in params]
    check(not missing, f"params lack {missing} for the {h.layout!r} critic layout")
    actor_tx, critic_tx, alpha_tx = _optimisers(h)
    log_alpha = jnp.log(jnp.asarray(h.init_alpha if init_alpha is None else init_alpha,
                                    jnp.float32))
    return SACState(
        params=params,
        target_params=jax.tree_util.tree_map(jnp.copy, _subset(params, losses.critic_keys(h.layout))),
        actor_opt=actor_tx.init(_subset(params, losses.actor_keys(h.layout))),
        critic_opt=critic_tx.init(_subset(params, losses.critic_keys(h.layout))),
        alpha_opt=alpha_tx.init(log_alpha),
        log_alpha=log_alpha,
        updates=jnp.zeros((), jnp.int32),
    )


def update(state: SACState, batch, key, nets, h: SACHyper, hot: HotStart | None = None,
           rates: Rates | None = None):
    """One SAC gradient step on `batch`; returns (state, metrics dict of scalars). `hot`: the
    hot-start numbers as arrays, in place of h's (the behaviour term and the warm-up freeze are
    then always in the program, with weight 0 / no frozen update where they are off).
    `rates`: the learning rates, γ and τ as arrays, in place of h's."""
    actor_tx, critic_tx, alpha_tx = _optimisers(h, unit=rates is not None)
    lr = (None, None, None) if rates is None else (rates.actor_lr, rates.critic_lr, rates.alpha_lr)
    gamma, tau = (h.gamma, h.tau) if rates is None else (rates.gamma, rates.tau)
    ckeys, akeys = losses.critic_keys(h.layout), losses.actor_keys(h.layout)
    if hot is None:                 # fixed numbers: the terms that are off stay out of the program
        with_bc, with_delay, hot = h.bc_weight > 0, h.actor_delay > 0, hot_start(h)
    else:
        with_bc = with_delay = True
    critic_key, actor_key = jax.random.split(key)
    alpha = jnp.exp(state.log_alpha)

    (c_loss, c_aux), c_grads = jax.value_and_grad(losses.critic_loss, has_aux=True)(
        _subset(state.params, ckeys), state.params, state.target_params, alpha, batch,
        critic_key, nets, gamma, h.layout, h.two_passes)
    c_updates, critic_opt = critic_tx.update(c_grads, state.critic_opt)
    c_updates = _scaled(c_updates, lr[1])
    params = {**state.params, **optax.apply_updates(_subset(state.params, ckeys), c_updates)}

    reused = c_aux.get("latent") if h.two_passes else None   # the pre-update encoder's latent
    bc = None
    if with_bc:
        fade = 1.0 - (state.updates - hot.actor_delay).astype(jnp.float32) / hot.bc_decay
        bc = hot.bc_weight * jnp.clip(fade, 0.0, 1.0)
    (a_loss, a_aux), a_grads = jax.value_and_grad(losses.actor_loss, has_aux=True)(
        _subset(params, akeys), params, alpha, batch.obs, actor_key, nets, h.layout, reused,
        bc, batch.action)
    a_updates, actor_opt = actor_tx.update(a_grads, state.actor_opt)
    a_updates = _scaled(a_updates, lr[0])
    params = {**params, **optax.apply_updates(_subset(params, akeys), a_updates)}

    logp = a_aux["logp"]
    t_loss, t_grad = jax.value_and_grad(losses.temperature_loss)(state.log_alpha, logp,
                                                                 h.target_entropy)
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
        frozen = tuple(dict.fromkeys(akeys + (("encoder",) if h.layout == "shared" else ())))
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
