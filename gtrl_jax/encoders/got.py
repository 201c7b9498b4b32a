"""GoT, the paper's Goal-guided Transformer: the goal token at index 0 attends over the patches.

    x_0 = [W_g g + b_g; E p_1; ...; E p_P] + pos,   L blocks,   latent = LN(x_L[0])  (width D)

ModelConfig fields: the transformer's (gtrl_jax/encoders/transformer.py) and goal_dim; tokens
T = 1 + P. Parameters: goal_token/{kernel,bias}, patch_embed/{kernel,bias}, pos_embed (T, D),
block_<i>/{ln1, qkv, out, ln2, mlp_in, mlp_out}, ln_out/{scale,bias}.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from gtrl_jax.encoders import transformer
from gtrl_jax.encoders.registry import Encoder, linear_shapes, register

NAME = "got"


def tokens(cfg) -> int:
    return 1 + transformer.num_patches(cfg)


def latent_dim(cfg) -> int:
    return cfg.dim


def check(cfg, image_shape=None) -> None:
    if image_shape is not None:
        transformer.check_grid(cfg, image_shape)


def flax_forward(module, obs, return_attention: bool = False):
    """The Flax GoT (`module`: its cfg, image_shape and optional attention perturbation)."""
    import flax.linen as nn  # robot: numpy-only at import
    import jax.numpy as jnp

    from gtrl_jax.encoders import flax_layers as fl  # robot: numpy-only at import

    cfg = module.cfg
    image, goal = fl.module_inputs(module, obs, NAME)
    goal_token = fl.Linear(cfg.dim, name="goal_token")(goal)[:, None, :]
    dt = fl.compute_dtype(cfg)
    patches = fl.cast(fl.Linear(cfg.dim, name="patch_embed", dtype=dt)(fl.patchify(image, cfg.grid)),
                      jnp.float32, dt)
    pos = module.param("pos_embed", nn.initializers.normal(1.0), (tokens(cfg), cfg.dim))
    x = jnp.concatenate([goal_token, patches], axis=1) + pos
    x, attention = fl.run_blocks(cfg, x, module.perturbation, readout_only=not return_attention)
    latent = fl.layer_norm(cfg, "ln_out")(x[:, 0])
    return (latent, attention) if return_attention else latent


def param_shapes(cfg, image_shape) -> dict:
    return {**transformer.patch_embed_shapes(cfg, image_shape),
            **linear_shapes("goal_token", cfg.goal_dim, cfg.dim),
            "pos_embed": (tokens(cfg), cfg.dim),
            **transformer.block_shapes(cfg)}


@dataclasses.dataclass
class FoldedGoT(transformer.FoldedTransformer):
    """The robot runtime's GoT: the goal token is goal @ goal_w (+ its bias in token_add)."""
    goal_w: np.ndarray

    def encode(self, image, goal):
        tokens = self.embed_patches(image)
        np.matmul(goal, self.goal_w, out=tokens[0])
        return self.normalize(self.run_blocks(tokens, readout_only=True)[0])


def fold(cfg, p: dict, image_shape, actor_first):
    folded = FoldedGoT(**transformer.fold_tokens(cfg, p, first=p["goal_token/bias"],
                                                 pos=p["pos_embed"]),
                       goal_w=transformer.centre(p["goal_token/kernel"]))
    return folded, transformer.fold_readout_norm(p, actor_first)


ENCODER = register(Encoder(
    name=NAME, module_name="GoT", latent_dim=latent_dim, check=check, flax_forward=flax_forward,
    param_shapes=param_shapes, check_meta=transformer.check_meta, fold=fold, tokens=tokens,
    readout_token=lambda cfg: True))
