"""ConvNet, the reference code's CNN: unpadded convolutions with ReLU, global average pooling,
the goal embedded beside.

    x_0 = image / 255,  x_i = ReLU(conv_i(x_{i-1})),  latent = [mean_hw(x_n), W_g g + b_g]

ModelConfig fields: conv_channels, conv_kernel, conv_stride, goal_dim, goal_embed_dim; latent
width conv_channels[-1] + goal_embed_dim. No attention. Parameters: conv_<i>/{kernel
(k, k, in, out), bias}, goal_embed/{kernel,bias}.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from gtrl_jax.encoders.registry import Encoder, check as require, linear_shapes, register

NAME = "convnet"


def conv_output_size(size: int, layers: int, kernel: int, stride: int) -> int:
    """Spatial size after `layers` VALID (unpadded) convolutions, as PyTorch's Conv2d."""
    for _ in range(layers):
        size = (size - kernel) // stride + 1
    return size


def feature_size(cfg, image_shape) -> tuple[int, int]:
    """(h, w) of the last feature map before global average pooling."""
    n = len(cfg.conv_channels)
    return (conv_output_size(image_shape[0], n, cfg.conv_kernel, cfg.conv_stride),
            conv_output_size(image_shape[1], n, cfg.conv_kernel, cfg.conv_stride))


def latent_dim(cfg) -> int:
    return cfg.conv_channels[-1] + cfg.goal_embed_dim


def check(cfg, image_shape=None) -> None:
    if image_shape is None:
        return
    fh, fw = feature_size(cfg, image_shape)
    require(fh >= 1 and fw >= 1,
            f"ConvNet: {len(cfg.conv_channels)} convs of kernel {cfg.conv_kernel}, stride "
            f"{cfg.conv_stride} shrink a {image_shape[0]}x{image_shape[1]} image to nothing; use "
            f"a larger image, fewer conv_channels or a smaller conv_kernel")


def flax_forward(module, obs, return_attention: bool = False):
    """The Flax ConvNet (`module`: its cfg and image_shape)."""
    import flax.linen as nn  # robot: numpy-only at import
    import jax.numpy as jnp

    from gtrl_common.errors import GTRLError  # robot: numpy-only at import
    from gtrl_jax.encoders import flax_layers as fl

    cfg = module.cfg
    if return_attention:
        raise GTRLError("the convnet encoder has no attention; use encoder 'got' or 'vit'")
    image, goal = fl.check_observation(obs, cfg, module.image_shape)
    x = image.astype(jnp.float32) / 255.0
    for i, features in enumerate(cfg.conv_channels):
        x = nn.relu(fl.Conv(features, cfg.conv_kernel, cfg.conv_stride, name=f"conv_{i}")(x))
    features = x.mean(axis=(1, 2))
    return jnp.concatenate([features, fl.Linear(cfg.goal_embed_dim, name="goal_embed")(goal)],
                           axis=-1)


def param_shapes(cfg, image_shape) -> dict:
    shapes, k, c = {}, cfg.conv_kernel, image_shape[2]
    for i, out in enumerate(cfg.conv_channels):
        shapes[f"conv_{i}/kernel"] = (k, k, c, out)
        shapes[f"conv_{i}/bias"] = (out,)
        c = out
    return {**shapes, **linear_shapes("goal_embed", cfg.goal_dim, cfg.goal_embed_dim)}


def check_meta(c, model: dict, meta: dict) -> None:
    c.integer("model.goal_embed_dim", model.get("goal_embed_dim"))
    layers = c.int_list("model.conv_channels", model.get("conv_channels"))
    k = c.integer("model.conv_kernel", model.get("conv_kernel"))
    stride = c.integer("model.conv_stride", model.get("conv_stride"))
    h, w = meta["image_height"], meta["image_width"]
    if min(conv_output_size(h, len(layers), k, stride), conv_output_size(w, len(layers), k, stride)) < 1:
        c.fail("model.conv_channels", model.get("conv_channels"), f"a ConvNet that leaves a "
               f"feature map of an {h}x{w} image (kernel {k}, stride {stride})")


@dataclasses.dataclass
class FoldedConvNet:
    """The robot runtime's ConvNet: each conv as one matmul over strided windows (im2col)."""
    convs: list                   # [(kernel (k·k·in, out), bias, k)], 1/255 folded into the first
    stride: int
    goal_w: np.ndarray
    goal_b: np.ndarray

    def encode(self, image, goal):
        x, s = image.astype(np.float32), self.stride
        for w, b, k in self.convs:
            h, wd, c = x.shape
            oh, ow = (h - k) // s + 1, (wd - k) // s + 1
            st = x.strides
            cols = np.lib.stride_tricks.as_strided(
                x, (oh, ow, k, k, c), (st[0] * s, st[1] * s, st[0], st[1], st[2]), writeable=False)
            x = np.maximum(cols.reshape(oh * ow, k * k * c) @ w + b, 0.0).reshape(oh, ow, -1)
        return np.concatenate([x.mean(axis=(0, 1)), goal @ self.goal_w + self.goal_b])


def fold(cfg, p: dict, image_shape, actor_first):
    k, convs = cfg.conv_kernel, []
    for i in range(len(cfg.conv_channels)):
        w = p[f"conv_{i}/kernel"]  # (k, k, in, out)
        if i == 0:
            w = w / np.float32(255.0)
        convs.append((w.reshape(k * k * w.shape[2], w.shape[3]), p[f"conv_{i}/bias"], k))
    folded = FoldedConvNet(convs=convs, stride=cfg.conv_stride, goal_w=p["goal_embed/kernel"],
                           goal_b=p["goal_embed/bias"])
    return folded, actor_first


ENCODER = register(Encoder(
    name=NAME, module_name="ConvNet", latent_dim=latent_dim, check=check,
    flax_forward=flax_forward, param_shapes=param_shapes, check_meta=check_meta, fold=fold))
