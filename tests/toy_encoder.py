"""A toy encoder in one file: the mean colour of the image stack, embedded linearly, beside the
goal (tests/test_encoder_registry.py registers it, trains it one SAC step, exports it and runs
it in the numpy runtime).

    latent = [mean_hw(image / 255) @ W + b, g]        (width dim + goal_dim)

ModelConfig fields: dim, goal_dim. Parameters: embed/{kernel (C·K, dim), bias (dim,)}.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from gtrl_jax.encoders import Encoder, register

NAME = "toy_mean"


def latent_dim(cfg) -> int:
    return cfg.dim + cfg.goal_dim


def check(cfg, image_shape=None) -> None:
    """Any image fits: the mean pools it away."""


def flax_forward(module, obs, return_attention: bool = False):
    import jax.numpy as jnp

    from gtrl_jax.encoders import Linear, check_observation

    image, goal = check_observation(obs, module.cfg, module.image_shape)
    colour = image.astype(jnp.float32).mean(axis=(1, 2)) / 255.0
    return jnp.concatenate([Linear(module.cfg.dim, name="embed")(colour), goal], axis=-1)


def param_shapes(cfg, image_shape) -> dict:
    return {"embed/kernel": (image_shape[2], cfg.dim), "embed/bias": (cfg.dim,)}


def check_meta(c, model: dict, meta: dict) -> None:
    c.integer("model.dim", model.get("dim"))


@dataclasses.dataclass
class FoldedToy:
    kernel: np.ndarray            # 1/255 folded in
    bias: np.ndarray

    def encode(self, image, goal):
        colour = image.reshape(-1, image.shape[-1]).mean(axis=0, dtype=np.float32)
        return np.concatenate([colour @ self.kernel + self.bias, goal])


def fold(cfg, p: dict, image_shape, actor_first):
    return FoldedToy(p["embed/kernel"] / np.float32(255.0), p["embed/bias"]), actor_first


ENCODER = register(Encoder(
    name=NAME, module_name="ToyMean", latent_dim=latent_dim, check=check,
    flax_forward=flax_forward, param_shapes=param_shapes, check_meta=check_meta, fold=fold))
