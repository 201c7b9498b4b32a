"""Actor and twin-critic networks on top of the encoders: the interface training code uses.

    from gtrl_jax.networks import ModelConfig, make_networks
    nets = make_networks(ModelConfig(), (120, 160, 12))   # config + image (H, W, C·K), e.g.
                                             # env.observation_size["image"]; no parameters
    params = nets.init(key)                  # {"encoder", "actor", "critic"[, "critic_encoder"]}
    latent = nets.encode(params, obs)        # (B, nets.latent_dim); ViT/ConvNet: goal included
    latent, attn = nets.encode(params, obs, return_attention=True)   # GoT/ViT: per-block
                                             # (B, heads, T, T), same forward pass
    mean, log_std = nets.actor(params, latent)             # (B, A) each, log_std clipped
    q1, q2 = nets.critic(params, obs, action, latent=None)  # (B,) each
    act = nets.deterministic_action(params, obs)            # tanh(mean), (B, A)
    a, logp = nets.sample_action(params, obs, key)          # (B, A) in [-1, 1], (B,)

Critic layouts (ModelConfig.critic_layout):
- "shared" (paper text; DrQ): the Q heads read the actor encoder's latent. `critic` uses the
  `latent` you pass (so you decide where to stop gradients: DrQ passes the live latent in the
  critic loss, which trains the encoder, and stop_gradient(latent) in the actor loss); with
  latent=None it encodes obs with params["encoder"] itself. There is no "critic_encoder" entry.
- "separate" (reference code): the critic owns params["critic_encoder"] (kind
  ModelConfig.critic_encoder, default the ConvNet) and encodes obs itself; `latent` is ignored.

Parameter tree (names are stable: '/'-joined they are the keys of the numpy export):
  encoder/   GoT: goal_token/{kernel,bias}, patch_embed/{kernel,bias}, pos_embed (T, D),
             block_<i>/{ln1/{scale,bias}, qkv/kernel, out/{kernel,bias}, ln2/{scale,bias},
             mlp_in/{kernel,bias}, mlp_out/{kernel,bias}}, ln_out/{scale,bias};
             ViT: the same with cls_token (D,) instead of goal_token, plus goal_embed;
             ConvNet: conv_<i>/{kernel (k,k,in,out), bias}, goal_embed/{kernel,bias}.
  actor/     hidden_<i>/{kernel,bias}, mean/{kernel,bias}, log_std/{kernel,bias}
  critic/    q1/{hidden_<i>, out}, q2/{hidden_<i>, out}   (input: concat(latent, action))
Kernels are (in, out): y = x @ kernel + bias.

Attention perturbation (the paper's perturbation study): `make_networks(cfg, image_shape,
attention_perturbation=AttentionPerturbation("scale"))` builds the same networks (same
parameter tree, so any checkpoint's params fit) whose actor encoder perturbs its attention
(gtrl_jax/attention_perturbation.py): `deterministic_action`, `encode` (whose attention is then
the perturbed one) and, with the shared layout, `critic` all see it; a separate critic encoder
does not. None (default) gives exactly today's programs.
"""
from __future__ import annotations

import dataclasses
import functools

import flax.linen as nn
import jax
import jax.numpy as jnp

from gtrl_jax import distributions
from gtrl_jax.attention_perturbation import AttentionPerturbation
from gtrl_jax.encoders.flax_layers import Linear, dummy_observation, make_encoder
from gtrl_common.errors import GTRLError
from gtrl_jax.compile_options import quick_compile
from gtrl_jax.model_config import ModelConfig

__all__ = ["ModelConfig", "Networks", "make_networks", "ActorHead", "TwinCritic"]


class ActorHead(nn.Module):
    """latent -> ReLU MLP -> (mean, log_std clipped to [log_std_min, log_std_max])."""
    cfg: ModelConfig

    @nn.compact
    def __call__(self, latent):
        x = latent
        for i, width in enumerate(self.cfg.actor_hidden):
            x = nn.relu(Linear(width, name=f"hidden_{i}")(x))
        mean = Linear(self.cfg.action_dim, name="mean")(x)
        log_std = Linear(self.cfg.action_dim, name="log_std")(x)
        return mean, jnp.clip(log_std, self.cfg.log_std_min, self.cfg.log_std_max)


class QHead(nn.Module):
    """One Q function: ReLU MLP on concat(latent, action) -> scalar (B,)."""
    cfg: ModelConfig

    @nn.compact
    def __call__(self, x):
        for i, width in enumerate(self.cfg.critic_hidden):
            x = nn.relu(Linear(width, name=f"hidden_{i}")(x))
        return Linear(1, name="out")(x)[..., 0]


class TwinCritic(nn.Module):
    """Two independent Q heads (clipped double-Q) on the same (latent, action)."""
    cfg: ModelConfig

    @nn.compact
    def __call__(self, latent, action):
        x = jnp.concatenate([latent, action.astype(latent.dtype)], axis=-1)
        return QHead(self.cfg, name="q1")(x), QHead(self.cfg, name="q2")(x)


def jit_once(fn):
    """jax.jit for a program that runs once (parameter and optimiser initialisation): one
    program compiled without backend optimisation. Run eagerly, Flax's initialisers compile a
    small XLA program per parameter shape (about 8 s of a smoke study's CPU time); fully
    optimised, the single program takes 2-4 times longer to compile than this
    (gtrl_jax.compile_options.quick_compile). Called while tracing (inside jit, vmap,
    eval_shape) it is plain `fn`, part of the caller's program."""
    compiled = jax.jit(fn, compiler_options=quick_compile())

    def call(*args):
        traced = any(isinstance(a, jax.core.Tracer) for a in jax.tree_util.tree_leaves(args))
        return fn(*args) if traced else compiled(*args)
    return call


@dataclasses.dataclass(frozen=True, eq=False)
class Networks:
    """Stateless bundle of the Flax modules; all parameters live in the dict `init` returns."""
    config: ModelConfig
    image_shape: tuple[int, int, int]
    encoder: nn.Module
    actor_head: ActorHead
    critic_head: TwinCritic
    critic_encoder: nn.Module | None
    attention_perturbation: AttentionPerturbation | None = None

    @property
    def latent_dim(self) -> int:
        """Width of the actor encoder's latent."""
        return self.config.latent_dim(self.config.encoder)

    @property
    def critic_latent_dim(self) -> int:
        """Width of the latent the Q heads read (without the action)."""
        cfg = self.config
        kind = cfg.critic_encoder if cfg.critic_layout == "separate" else cfg.encoder
        return cfg.latent_dim(kind)

    def init(self, key) -> dict:
        """Fresh parameters; the same key gives the same parameters."""
        return self._init_program(key)

    @functools.cached_property
    def _init_program(self):
        return jit_once(self._fresh_params)

    def _fresh_params(self, key) -> dict:
        k_enc, k_actor, k_critic, k_cenc = jax.random.split(key, 4)
        obs = dummy_observation(self.config, self.image_shape)
        action = jnp.zeros((1, self.config.action_dim), jnp.float32)
        params = {
            "encoder": self.encoder.init(k_enc, obs)["params"],
            "actor": self.actor_head.init(k_actor, jnp.zeros((1, self.latent_dim)))["params"],
            "critic": self.critic_head.init(
                k_critic, jnp.zeros((1, self.critic_latent_dim)), action)["params"],
        }
        if self.critic_encoder is not None:
            params["critic_encoder"] = self.critic_encoder.init(k_cenc, obs)["params"]
        return params

    def encode(self, params, obs, return_attention: bool = False):
        """Actor encoder latent (B, latent_dim), or (latent, attention per block)."""
        return self.encoder.apply({"params": params["encoder"]}, obs,
                                  return_attention=return_attention)

    def actor(self, params, latent):
        """(mean, log_std) of the pre-tanh Gaussian, each (B, action_dim)."""
        return self.actor_head.apply({"params": params["actor"]}, latent)

    def policy(self, params, obs):
        """(mean, log_std) straight from an observation."""
        return self.actor(params, self.encode(params, obs))

    def critic(self, params, obs, action, latent=None):
        """Twin Q values (q1, q2), each (B,). See the module docstring for `latent`."""
        if self.critic_encoder is not None:
            latent = self.critic_encoder.apply({"params": params["critic_encoder"]}, obs)
        elif latent is None:
            latent = self.encode(params, obs)
        if action.ndim != 2 or action.shape != (latent.shape[0], self.config.action_dim):
            raise GTRLError(f"action must have shape (B, {self.config.action_dim}) with the "
                            f"latent's batch B={latent.shape[0]}, got {tuple(action.shape)}")
        return self.critic_head.apply({"params": params["critic"]}, latent, action)

    def deterministic_action(self, params, obs):
        """Evaluation action tanh(mean), (B, action_dim) in [-1, 1]."""
        mean, _ = self.policy(params, obs)
        return distributions.deterministic_action(mean)

    def sample_action(self, params, obs, key):
        """Reparameterised tanh-Gaussian sample and its log-prob: ((B, A), (B,))."""
        mean, log_std = self.policy(params, obs)
        return distributions.sample(key, mean, log_std)


def make_networks(cfg: ModelConfig, image_shape: tuple[int, int, int],
                  attention_perturbation: AttentionPerturbation | None = None) -> Networks:
    """Build the encoder, actor head, twin critic (and the critic's own encoder if separate)
    for observations whose image is uint8 (H, W, C·K) = image_shape (the env's
    `observation_size["image"]`). `attention_perturbation`: applied in the actor encoder's
    blocks (module docstring); GTRLError for a ConvNet encoder."""
    if not isinstance(cfg, ModelConfig):
        raise GTRLError(f"make_networks needs a ModelConfig, got {type(cfg).__name__}")
    cfg.check_image(tuple(image_shape))
    image_shape = tuple(int(v) for v in image_shape)
    critic_encoder = (make_encoder(cfg, image_shape, cfg.critic_encoder)
                      if cfg.critic_layout == "separate" else None)
    encoder = make_encoder(cfg, image_shape, perturbation=attention_perturbation)
    return Networks(config=cfg, image_shape=image_shape, encoder=encoder,
                    actor_head=ActorHead(cfg), critic_head=TwinCritic(cfg),
                    critic_encoder=critic_encoder, attention_perturbation=attention_perturbation)
