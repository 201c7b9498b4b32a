"""ViT, the goal-conditional baseline: a class token (or mean pooling) reads the patches out and
the goal joins the latent after the transformer.

    x_0 = [c; E p_1; ...; E p_P] + pos,   L blocks,   latent = [LN(x_L[0]), W_g g + b_g]

vit_pool "cls": a learned class token c at index 0 (where GoT has its goal token); "mean": no
extra token, the readout is the mean of the P tokens (the reference code's SimpleViT).
vit_posemb "learned" (as GoT) or "sincos": SimpleViT's fixed 2-D embedding of the patches (a
class token then gets none). ModelConfig fields: the transformer's
(gtrl_jax/encoders/transformer.py), vit_pool, vit_posemb, goal_dim and goal_embed_dim; latent
width D + goal_embed_dim. Parameters: patch_embed, cls_token (D,) (cls), pos_embed (T, D)
(learned), block_<i>/..., ln_out, goal_embed/{kernel,bias}.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from gtrl_jax.encoders import transformer
from gtrl_jax.encoders.registry import Encoder, check as require, linear_shapes, register

NAME = "vit"


def sincos_posemb(rows: int, cols: int, dim: int, temperature: float = 10000.0) -> np.ndarray:
    """SimpleViT's fixed 2-D position embedding (rows*cols, dim), float32."""
    y, x = np.meshgrid(np.arange(rows), np.arange(cols), indexing="ij")
    quarter = dim // 4
    omega = 1.0 / temperature ** (np.arange(quarter) / (quarter - 1))
    y = y.reshape(-1)[:, None] * omega[None, :]
    x = x.reshape(-1)[:, None] * omega[None, :]
    return np.concatenate([np.sin(x), np.cos(x), np.sin(y), np.cos(y)], axis=1).astype(np.float32)


def tokens(cfg) -> int:
    return transformer.num_patches(cfg) + (cfg.vit_pool == "cls")


def latent_dim(cfg) -> int:
    return cfg.dim + cfg.goal_embed_dim


def check(cfg, image_shape=None) -> None:
    if cfg.vit_posemb == "sincos":
        require(cfg.dim % 4 == 0 and cfg.dim >= 8,
                f"sin-cos position embedding needs dim divisible by 4 and >= 8, got {cfg.dim}")
    if image_shape is not None:
        transformer.check_grid(cfg, image_shape)


def flax_forward(module, obs, return_attention: bool = False):
    """The Flax ViT (`module`: its cfg, image_shape and optional attention perturbation)."""
    import flax.linen as nn  # robot: numpy-only at import
    import jax.numpy as jnp

    from gtrl_jax.encoders import flax_layers as fl  # robot: numpy-only at import

    cfg = module.cfg
    image, goal = fl.module_inputs(module, obs, NAME)
    dt = fl.compute_dtype(cfg)
    x = fl.cast(fl.Linear(cfg.dim, name="patch_embed", dtype=dt)(fl.patchify(image, cfg.grid)),
                jnp.float32, dt)
    if cfg.vit_posemb == "sincos":
        x = x + jnp.asarray(sincos_posemb(*cfg.grid, cfg.dim))
    if cfg.vit_pool == "cls":
        cls = module.param("cls_token", nn.initializers.normal(1.0), (cfg.dim,))
        x = jnp.concatenate([jnp.broadcast_to(cls, (x.shape[0], 1, cfg.dim)), x], axis=1)
    if cfg.vit_posemb == "learned":
        x = x + module.param("pos_embed", nn.initializers.normal(1.0), (tokens(cfg), cfg.dim))
    x, attention = fl.run_blocks(cfg, x, module.perturbation,
                                 readout_only=cfg.vit_pool == "cls" and not return_attention)
    readout = x[:, 0] if cfg.vit_pool == "cls" else x.mean(axis=1)
    features = fl.layer_norm(cfg, "ln_out")(readout)
    latent = jnp.concatenate([features, fl.Linear(cfg.goal_embed_dim, name="goal_embed")(goal)],
                             axis=-1)
    return (latent, attention) if return_attention else latent


def param_shapes(cfg, image_shape) -> dict:
    shapes = transformer.patch_embed_shapes(cfg, image_shape)
    if cfg.vit_pool == "cls":
        shapes["cls_token"] = (cfg.dim,)
    if cfg.vit_posemb == "learned":
        shapes["pos_embed"] = (tokens(cfg), cfg.dim)
    shapes.update(transformer.block_shapes(cfg))
    shapes.update(linear_shapes("goal_embed", cfg.goal_dim, cfg.goal_embed_dim))
    return shapes


def check_meta(c, model: dict, meta: dict) -> None:
    c.integer("model.goal_embed_dim", model.get("goal_embed_dim"))
    transformer.check_meta(c, model, meta)
    c.choice("model.vit_pool", model.get("vit_pool"), ("cls", "mean"))
    dim = model.get("dim")
    if c.choice("model.vit_posemb", model.get("vit_posemb"), ("learned", "sincos")) == "sincos" \
            and (dim % 4 or dim < 8):
        c.fail("model.dim", dim, "divisible by 4 and >= 8 for the sin-cos position embedding")


@dataclasses.dataclass
class FoldedViT(transformer.FoldedTransformer):
    """The robot runtime's ViT: the goal embedding joins the latent, not the token stream."""
    pool: str
    goal_w: np.ndarray
    goal_b: np.ndarray

    def encode(self, image, goal):
        x = self.run_blocks(self.embed_patches(image), readout_only=self.pool == "cls")
        latent = self.normalize(x.mean(axis=0) if self.pool == "mean" else x[0])
        return np.concatenate([latent, goal @ self.goal_w + self.goal_b])


def fold(cfg, p: dict, image_shape, actor_first):
    sincos = cfg.vit_posemb == "sincos"
    stream = transformer.fold_tokens(
        cfg, p, first=p["cls_token"] if cfg.vit_pool == "cls" else None,
        pos=None if sincos else p["pos_embed"],
        patch_add=sincos_posemb(*cfg.grid, cfg.dim) if sincos else None)
    folded = FoldedViT(**stream, pool=cfg.vit_pool, goal_w=p["goal_embed/kernel"],
                       goal_b=p["goal_embed/bias"])
    return folded, transformer.fold_readout_norm(p, actor_first)


ENCODER = register(Encoder(
    name=NAME, module_name="ViT", latent_dim=latent_dim, check=check, flax_forward=flax_forward,
    param_shapes=param_shapes, check_meta=check_meta, fold=fold, tokens=tokens,
    readout_token=lambda cfg: cfg.vit_pool == "cls"))
